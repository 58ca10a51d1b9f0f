"""A tiny continuous scene (one table slot, two leg slots, three shapelets on one leg
at a table corner) and its exact structure probabilities, computed independently of
the sampler's proposals by importance sampling over poses and corner labels.

Structures are ``(tables, legs, orphans)``. A board is a set: the probability of a
structure with ``n`` legs is ``1/n!`` times the integral of ``exp(beta * log_joint)``
over labelled slots (the reference measure the set-valued birth/death moves target),
restricted to the sampler's support and to the pose domain. Headings range over the
fundamental domains the model declares (``leg_period``, ``table_period``), so the
same code gives the answer for the full circle or for the quotient by the objects'
symmetries.

Every proposal here is a defensive mixture (a Gaussian part near the data and a
uniform part over a region that contains the whole support), so the weights are
bounded and their variance finite.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

import tactile_bb as tbb
from tactile_bb.inference import Problem, SamplerConfig, support_ok

STRUCTURES = ((0, 0, 0), (0, 1, 1), (0, 2, 2), (1, 1, 0), (1, 2, 1), (1, 2, 0))
STRUCTURE_NAMES = ("empty board", "one orphan leg", "two orphan legs", "table + one child",
                   "table + child + orphan", "table + two children")
QUARTER = math.pi / 2


def make_problem(params=None) -> Problem:
    """Three shapelets on two sides of a leg at corner 0 of a table at (0, 0, 0.3)."""
    params = tbb.ModelParams.paper() if params is None else params
    table = np.array([0.0, 0.0, 0.3])
    corner = np.asarray(tbb.geometry.rect_corners(jnp.asarray(table), 6.0, 4.0))[0]
    heading, half = table[2], 0.25
    rows = []
    for side, along, jitter in ((0, 0.0, (0.03, 0.02)), (1, 0.05, (-0.02, -0.03)), (0, -0.15, (0.01, 0.04))):
        normal = heading + side * QUARTER
        n, t = np.array([math.cos(normal), math.sin(normal)]), np.array([-math.sin(normal), math.cos(normal)])
        xy = corner + (half + jitter[0]) * n + along * t
        rows.append((xy[0], xy[1], normal + jitter[1]))
    shapelets = tbb.Shapelets.from_list(rows, capacity=len(rows))
    domain = jnp.array([corner[0] - 5.0, corner[0] + 5.0, corner[1] - 5.0, corner[1] + 5.0])
    return Problem(params, shapelets, domain)


def structure_code(board) -> jnp.ndarray:
    """Index into ``STRUCTURES`` of each board (batched), -1 for any other structure."""
    tables = jnp.sum(board.table_active, -1)
    orphan = board.leg_active & ((board.leg_parent < 0) | ~jnp.take_along_axis(
        board.table_active, jnp.clip(board.leg_parent, 0), -1))
    legs, orphans = jnp.sum(board.leg_active, -1), jnp.sum(orphan, -1)
    code = jnp.full(tables.shape, -1, jnp.int32)
    for i, (t, n, o) in enumerate(STRUCTURES):
        code = jnp.where((tables == t) & (legs == n) & (orphans == o), i, code)
    return code


def structure_codes_from_counts(tables, legs, orphans) -> np.ndarray:
    """``structure_code`` from per-step counts (NumPy arrays of one shape)."""
    code = np.full(np.shape(tables), -1, np.int32)
    for i, (t, n, o) in enumerate(STRUCTURES):
        code = np.where((tables == t) & (legs == n) & (orphans == o), i, code)
    return code


def z_scores(codes, exact, exact_se):
    """Per structure of ``codes`` ``[chains, steps]``: frequency, MCSE (ArviZ's ESS over
    chains), and z against the exact answer."""
    from tactile_bb.inference.diagnostics import ess

    assert np.all(codes >= 0), "a chain visited a structure outside the six of this scene"
    rows = []
    for i in range(len(STRUCTURES)):
        indicator = (codes == i).astype(float)
        freq = indicator.mean()
        mcse = math.sqrt(freq * (1 - freq) / ess(indicator)) if 0 < freq < 1 else 0.0
        rows.append((freq, mcse, (freq - exact[i]) / math.hypot(mcse, exact_se[i])))
    return rows


# ------------------------------------------------------------------ proposals (NumPy)
def _wrap(x, period):
    return (x + period / 2) % period - period / 2


def _log_wrapped_normal(d, sigma, period, images=3):
    d = _wrap(d, period)
    k = np.arange(-images, images + 1) * period
    z = (d[..., None] + k) / sigma
    return np.logaddexp.reduce(-0.5 * z**2, -1) - math.log(sigma * math.sqrt(2 * math.pi))


class _Mixture:
    """Heading proposal on ``[-period/2, period/2)``: wrapped normals around ``centres``
    (every quarter turn of them, those being the same square) and a uniform part."""

    def __init__(self, period, sigma, uniform_weight):
        self.period, self.sigma, self.w = period, sigma, uniform_weight

    def copies(self, centre):
        # A leg's sides repeat every quarter turn, so its heading, and a table heading
        # read off one, is only known up to one; within the period that is period/QUARTER copies.
        n = max(1, round(self.period / QUARTER))
        return centre[..., None] + np.arange(n) * QUARTER  # [..., n]

    def sample(self, rng, centre):
        shape = centre.shape
        cs = self.copies(centre)
        pick = rng.integers(0, cs.shape[-1], shape)
        gauss = np.take_along_axis(cs, pick[..., None], -1)[..., 0] + self.sigma * rng.normal(size=shape)
        uniform = rng.uniform(-self.period / 2, self.period / 2, shape)
        return _wrap(np.where(rng.uniform(size=shape) < self.w, uniform, gauss), self.period)

    def log_density(self, theta, centre):
        cs = self.copies(centre)
        comp = _log_wrapped_normal(theta[..., None] - cs, self.sigma, self.period)
        log_g = np.logaddexp.reduce(comp, -1) - math.log(cs.shape[-1])
        return np.logaddexp(math.log(1 - self.w) + log_g, math.log(self.w) - math.log(self.period))


class ExactStructure:
    """Importance-sampling estimates of every structure's probability under P^beta."""

    def __init__(self, problem: Problem, config: SamplerConfig, leg_period: float, table_period: float):
        self.problem, self.config = problem, config
        self.params = problem.params
        self.leg_period, self.table_period = leg_period, table_period
        sh = problem.shapelets
        self.sh_xy, self.sh_theta = np.asarray(sh.xy), np.asarray(sh.theta)
        width = float(self.params.leg_width)
        normal = np.stack([np.cos(self.sh_theta), np.sin(self.sh_theta)], -1)
        self.leg_means = np.concatenate([self.sh_xy - 0.5 * width * normal, self.sh_theta[:, None]], -1)
        # A linked leg explains some shapelet with Delta_LS < link_delta, so its perimeter
        # lies within sqrt(link_delta) sigma_r of it and its centre within that plus half
        # a diagonal: this box holds every linked leg.
        reach = math.sqrt(config.link_delta) * float(self.params.sigma_r) + width / math.sqrt(2) + 0.05
        self.leg_box = np.array([self.sh_xy[:, 0].min() - reach, self.sh_xy[:, 0].max() + reach,
                                 self.sh_xy[:, 1].min() - reach, self.sh_xy[:, 1].max() + reach])
        self.size = np.asarray(self.params.table_size)[:2]
        self.radius = config.adopt_radius
        self.leg_heading = _Mixture(leg_period, 0.2, 0.2)
        self.table_heading = _Mixture(table_period, 0.15, 0.3)
        self.child_heading = _Mixture(leg_period, 0.2, 0.3)
        template = tbb.Board.empty(1, 2, problem.params)

        def one(t, ta, lp, la, par, cor):
            board = tbb.Board(t[None], template.table_size, template.table_texture, ta[None], lp,
                              template.leg_width, template.leg_texture, par, cor, la)
            lj = tbb.log_joint(problem.params, board, problem.shapelets)
            return jnp.where(support_ok(problem, config, board), lj, -jnp.inf)

        self._log_joints = jax.jit(jax.vmap(one))  # on the support; -inf off it

    # --- linked legs: near a shapelet, or anywhere in the box that holds them all
    def sample_leg(self, rng, n):
        s = rng.integers(0, len(self.sh_xy), n)
        xy = self.leg_means[s, :2] + 0.35 * rng.normal(size=(n, 2))
        box = self.leg_box
        uniform = rng.uniform(size=n) < 0.2
        xy = np.where(uniform[:, None], np.stack([rng.uniform(box[0], box[1], n), rng.uniform(box[2], box[3], n)], -1), xy)
        # The uniform part is uniform in the heading too, as log_q_leg says.
        theta = np.where(uniform, rng.uniform(-self.leg_period / 2, self.leg_period / 2, n),
                         self.leg_heading.sample(rng, self.leg_means[s, 2]))
        return np.concatenate([xy, theta[:, None]], -1)

    def log_q_leg(self, pose):
        d = pose[:, None, :2] - self.leg_means[None, :, :2]
        log_xy = -0.5 * np.sum(d**2, -1) / 0.35**2 - math.log(2 * math.pi * 0.35**2)  # [n, S]
        log_theta = self.leg_heading.log_density(pose[:, None, 2], self.leg_means[None, :, 2])
        log_g = np.logaddexp.reduce(log_xy + log_theta, -1) - math.log(len(self.sh_xy))
        box = self.leg_box
        inside = (pose[:, 0] >= box[0]) & (pose[:, 0] <= box[1]) & (pose[:, 1] >= box[2]) & (pose[:, 1] <= box[3])
        log_u = np.where(inside, -math.log((box[1] - box[0]) * (box[3] - box[2]) * self.leg_period), -np.inf)
        return np.logaddexp(math.log(0.8) + log_g, math.log(0.2) + log_u)

    # --- points near a centre: Gaussian, or uniform on the disc of the adoption radius
    def _sample_near(self, rng, centre, sigma, uniform_weight):
        n = centre.shape[0]
        r, a = self.radius * np.sqrt(rng.uniform(size=n)), rng.uniform(0, 2 * math.pi, n)
        disc = centre + np.stack([r * np.cos(a), r * np.sin(a)], -1)
        gauss = centre + sigma * rng.normal(size=(n, 2))
        return np.where((rng.uniform(size=n) < uniform_weight)[:, None], disc, gauss)

    def _log_q_near(self, xy, centre, sigma, uniform_weight):
        d2 = np.sum((xy - centre) ** 2, -1)
        log_g = -0.5 * d2 / sigma**2 - math.log(2 * math.pi * sigma**2)
        log_u = np.where(d2 < self.radius**2, -math.log(math.pi * self.radius**2), -np.inf)
        return np.logaddexp(math.log(1 - uniform_weight) + log_g, math.log(uniform_weight) + log_u)

    # --- a table whose corner c stands near an anchor leg
    def _corner_offset(self, theta, c):
        signs = tbb.geometry.CORNER_SIGNS[c] * self.size / 2
        cos, sin = np.cos(theta), np.sin(theta)
        return np.stack([cos * signs[:, 0] - sin * signs[:, 1], sin * signs[:, 0] + cos * signs[:, 1]], -1)

    def sample_table(self, rng, anchor, c):
        theta = self.table_heading.sample(rng, anchor[:, 2])
        point = self._sample_near(rng, anchor[:, :2], 0.25, 0.3)
        return np.concatenate([point - self._corner_offset(theta, c), theta[:, None]], -1)

    def log_q_table(self, table, anchor, c):
        point = table[:, :2] + self._corner_offset(table[:, 2], c)
        return self.table_heading.log_density(table[:, 2], anchor[:, 2]) + self._log_q_near(point, anchor[:, :2], 0.25, 0.3)

    # --- a child at corner c of a table
    def sample_child(self, rng, table, c):
        corner = table[:, :2] + self._corner_offset(table[:, 2], c)
        xy = self._sample_near(rng, corner, 0.3, 0.3)
        return np.concatenate([xy, self.child_heading.sample(rng, table[:, 2])[:, None]], -1)

    def log_q_child(self, leg, table, c):
        corner = table[:, :2] + self._corner_offset(table[:, 2], c)
        return self._log_q_near(leg[:, :2], corner, 0.3, 0.3) + self.child_heading.log_density(leg[:, 2], table[:, 2])

    # --- the integrand
    def _log_f(self, tables, table_active, legs, leg_active, parent, corner, betas):
        """``beta * log_joint`` on the support and domain, for each beta: [len(betas), n]."""
        dom = np.asarray(self.problem.domain)
        args = [jnp.asarray(a) for a in (tables, table_active, legs, leg_active, parent, corner)]
        lj = np.concatenate([np.asarray(self._log_joints(*[a[i:i + 65536] for a in args]))
                             for i in range(0, tables.shape[0], 65536)])

        def inside(p):
            return (p[..., 0] >= dom[0]) & (p[..., 0] <= dom[1]) & (p[..., 1] >= dom[2]) & (p[..., 1] <= dom[3])

        ok = (~table_active | inside(tables)) & np.all(~leg_active | inside(legs), -1)
        lj = np.where(ok, lj, -np.inf)
        return np.stack([b * lj for b in betas])

    def log_weights(self, rng, structure, n, betas):
        """Log importance weights ``[len(betas), n]`` of one structure (their mean is its
        unnormalised probability, the ``1/n!`` included)."""
        zeros = np.zeros((n, 3))
        inactive = np.zeros(n, bool)
        none = np.full((n, 2), -1, np.int32)
        if structure == 0:
            lf = self._log_f(zeros, inactive, np.zeros((n, 2, 3)), np.zeros((n, 2), bool), none, none, betas)
            return lf
        if structure in (1, 2):
            k = structure
            legs = np.stack([self.sample_leg(rng, n) for _ in range(2)], 1)
            active = np.arange(2)[None] < k
            log_q = sum(self.log_q_leg(legs[:, i]) for i in range(k))
            lf = self._log_f(zeros, inactive, legs, np.broadcast_to(active, (n, 2)), none, none, betas)
            return lf - log_q - math.lgamma(k + 1)
        # Tables: an anchor child at corner c, the table from it, then the second leg.
        anchor = self.sample_leg(rng, n)
        c = rng.integers(0, 4, n)
        table = self.sample_table(rng, anchor, c)
        log_q = self.log_q_leg(anchor) - math.log(4) + self.log_q_table(table, anchor, c)
        active_t = np.ones(n, bool)
        if structure == 3:
            legs = np.stack([anchor, np.zeros((n, 3))], 1)
            parent = np.stack([np.zeros(n, np.int32), np.full(n, -1, np.int32)], 1)
            corner = np.stack([c, np.full(n, -1)], 1).astype(np.int32)
            lf = self._log_f(table, active_t, legs, np.broadcast_to([True, False], (n, 2)), parent, corner, betas)
            return lf - log_q
        if structure == 4:
            # Child in slot 0, orphan in slot 1: half of the labelled integral, which is
            # the structure's 1/2! times both labellings.
            orphan = self.sample_leg(rng, n)
            legs = np.stack([anchor, orphan], 1)
            parent = np.stack([np.zeros(n, np.int32), np.full(n, -1, np.int32)], 1)
            corner = np.stack([c, np.full(n, -1)], 1).astype(np.int32)
            lf = self._log_f(table, active_t, legs, np.ones((n, 2), bool), parent, corner, betas)
            return lf - log_q - self.log_q_leg(orphan)
        # Two children: the anchor and a leg near corner c2, in random slot order; the
        # proposal density is the mixture over both orders.
        c2 = rng.integers(0, 4, n)
        other = self.sample_child(rng, table, c2)
        swap = rng.uniform(size=n) < 0.5
        legs = np.where(swap[:, None, None], np.stack([other, anchor], 1), np.stack([anchor, other], 1))
        corner = np.where(swap[:, None], np.stack([c2, c], 1), np.stack([c, c2], 1)).astype(np.int32)

        def log_g(a, ca, b, cb):
            return self.log_q_leg(a) - math.log(4) + self.log_q_table(table, a, ca) - math.log(4) + self.log_q_child(b, table, cb)

        l0, l1 = legs[:, 0], legs[:, 1]
        log_q_sym = np.logaddexp(log_g(l0, corner[:, 0], l1, corner[:, 1]), log_g(l1, corner[:, 1], l0, corner[:, 0])) - math.log(2)
        lf = self._log_f(table, active_t, legs, np.ones((n, 2), bool), np.zeros((n, 2), np.int32), corner, betas)
        return lf - log_q_sym - math.lgamma(3)

    def probabilities(self, seed: int, n: int, betas) -> tuple[np.ndarray, np.ndarray]:
        """Structure probabilities ``[len(betas), 6]`` and their standard errors (delta
        method over the independent estimates of each structure's mass)."""
        rng = np.random.default_rng(seed)
        means, variances = [], []
        for s in range(len(STRUCTURES)):
            lw = self.log_weights(rng, s, 1 if s == 0 else n, betas)  # [B, n]
            top = np.max(lw, -1, keepdims=True)
            w = np.exp(lw - top)
            scale = np.exp(top[:, 0])
            means.append(w.mean(-1) * scale)
            variances.append((w.var(-1) / w.shape[-1] if s else np.zeros(len(betas))) * scale**2)
        z, var = np.stack(means, -1), np.stack(variances, -1)  # [B, 6]
        total = z.sum(-1, keepdims=True)
        p = z / total
        # d p_i / d z_j = (delta_ij - p_i) / total
        jac = (np.eye(len(STRUCTURES))[None] - p[:, :, None]) / total[:, :, None]  # [B, i, j]
        se = np.sqrt(np.sum(jac**2 * var[:, None, :], -1))
        return p, se
