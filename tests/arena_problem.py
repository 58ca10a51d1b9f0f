"""A tiny arena board (one table slot, one leg slot, one wall-piece slot) over five
shapelets and a swept region, and its exact structure probabilities by importance
sampling, independent of the fused sampler's proposals.

Three shapelets lie on two sides of a leg at a table corner (``continuous_problem``'s
scene); two more lie along a wall 1.6 dm from it, whose far half was swept free, and
whisker sweeps end at the leg's shapelets. Every factor of the arena model enters:
wall pieces (prior, shapelet terms, free space behind them), tables crossing or
standing behind a piece, legs in free space, the soft side rule.

Structures are ``(tables, legs, walls)``. With one slot of each kind every structure
is a set of at most one object per kind, so no ``1/n!`` enters. The support is the
fused sampler's: an orphan leg or a wall piece explains some shapelet within
``link_delta``, a table has its linked child within ``adopt_radius`` of the named
corner, every object's position lies in the domain. Every proposal is a defensive
mixture with a uniform part over a box that holds the whole support.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import tactile_bb as tbb
from tactile_bb.inference import Problem, SamplerConfig
from tactile_bb.inference import blackboard as bb
from tactile_bb.inference.fused import FusedProblem
from tactile_bb.models import LEG_HEADING_PERIOD, TABLE_HEADING_PERIOD, leg_row
from tactile_bb.models.arena import (ArenaBoard, ArenaModel, arena_data, arena_log_joint, leg_shapelet_log_terms,
                                     rasterise_free_space, wall_shapelet_log_terms)

from continuous_problem import ExactStructure, _Mixture, make_problem as leg_problem

STRUCTURES = ((0, 0, 0), (0, 1, 0), (0, 0, 1), (0, 1, 1), (1, 1, 0), (1, 1, 1))
STRUCTURE_NAMES = ("empty board", "one orphan leg", "one wall piece", "orphan leg + wall piece",
                   "table + child", "table + child + wall piece")
WALL_SIGMA_NORMAL, WALL_SIGMA_THETA = 0.15, 0.15


def make_problem() -> FusedProblem:
    base = leg_problem()
    sh = base.shapelets
    leg_xy, leg_theta = np.asarray(sh.xy), np.asarray(sh.theta)
    centre = leg_xy.mean(0)
    # A wall facing +x, 1.6 dm to the leg's -x side, felt at two points.
    wall_x = centre[0] - 1.6
    wall_xy = np.array([[wall_x, centre[1] - 0.2], [wall_x + 0.02, centre[1] + 0.25]])
    xy = np.concatenate([leg_xy, wall_xy])
    theta = np.concatenate([leg_theta, [0.0, 0.03]])
    domain = np.asarray(base.domain)
    # Sweeps that ended on the leg's reports, coming along their normals, and a swept
    # band behind the upper half of the wall.
    normal = np.stack([np.cos(leg_theta), np.sin(leg_theta)], -1)
    starts = [leg_xy + 1.2 * normal]
    ends = [leg_xy]
    ys = np.linspace(centre[1] + 0.1, centre[1] + 1.0, 10)
    starts.append(np.stack([np.full_like(ys, wall_x - 0.05), ys], -1))
    ends.append(np.stack([np.full_like(ys, wall_x - 0.6), ys], -1))
    free = rasterise_free_space(np.concatenate(starts), np.concatenate(ends), domain)
    model = ArenaModel(base.params)
    data, overflow = arena_data(xy, theta, np.ones(len(theta), bool), free, domain, model.cell)
    assert overflow == 0
    return FusedProblem(model, data)


def structure_code(tables, legs, walls) -> np.ndarray:
    """Index into ``STRUCTURES`` of counts (any shape), -1 for any other structure."""
    code = np.full(np.shape(tables), -1, np.int32)
    for i, (t, n, w) in enumerate(STRUCTURES):
        code = np.where((tables == t) & (legs == n) & (walls == w), i, code)
    return code


@eqx.filter_jit
def _structure_log_joints(model: ArenaModel, data, config: SamplerConfig, template, columns):
    """The arena log-joint of each one-slot board of ``columns`` (table pose and
    activity, leg pose, activity, parent and corner, wall pose and activity), -inf off
    the sampler's support. One compiled program for every model of one shape: the
    cells of a test differ in the values of ``model`` and ``template`` only."""
    params, sh = model.params, data.shapelets

    def one(t, ta, lp, la, par, cor, wp, wa):
        board = tbb.Board(t[None], template.table_size, template.table_texture, ta[None], lp[None],
                          template.leg_width, template.leg_texture, par[None], cor[None], la[None])
        arena = ArenaBoard(board, wp[None], wa[None])
        lj = arena_log_joint(model, arena, data)
        # Over every shapelet, not the grid block the sampler reads: the same links
        # when the block holds every shapelet within the cut radius.
        leg_terms = leg_shapelet_log_terms(model, leg_row(board, 0), sh.xy, sh.theta, sh.texture, sh.mask)
        link = la & jnp.any((jnp.log(params.alpha_S) - leg_terms) < config.link_delta)
        placed = bb._leg_placed(config, board, leg_row(board, 0), link)
        table_ok = bb._table_supported(board, link[None], jnp.int32(0))
        wall_terms = wall_shapelet_log_terms(model, wp, wa, sh.xy, sh.theta, sh.mask)
        wall_ok = ~wa | jnp.any((jnp.log(params.alpha_S) - wall_terms) < config.link_delta)
        return jnp.where(placed & table_ok & wall_ok, lj, -jnp.inf)

    return jax.vmap(one)(*columns)


class ArenaExact:
    """Importance-sampling estimates of every structure's probability under P_arena^beta."""

    def __init__(self, problem: FusedProblem, config: SamplerConfig, table_size=None):
        """``table_size`` (width, breadth, leg width) of the table, the model's by default;
        the leg's width is always the model's ``params.leg_width``."""
        self.problem, self.config = problem, config
        model, data = problem.model, problem.data
        params = model.params
        sh = data.shapelets
        mask = np.asarray(sh.mask)
        self.sh_xy, self.sh_theta = np.asarray(sh.xy)[mask], np.asarray(sh.theta)[mask]
        # The leg and table proposals of the continuous scene, read over all five shapelets.
        base = Problem(params, tbb.Shapelets.from_list(np.column_stack([self.sh_xy, self.sh_theta]).tolist()),
                       data.domain)
        self.legs = ExactStructure(base, config, LEG_HEADING_PERIOD, TABLE_HEADING_PERIOD)
        # Under the soft side rule Delta >= min_m Delta_m - log 4, so a linked leg lies
        # within sqrt(link_delta + log 4) sigma_r of a side: widen the box to match.
        reach = math.sqrt(config.link_delta + math.log(4)) * float(params.sigma_r) + float(params.leg_width) / math.sqrt(2) + 0.05
        self.legs.leg_box = self._box(reach)
        # A linked wall piece has a shapelet's foot on it and within sqrt(link_delta) sigma_r.
        self.wall_box = self._box(model.wall_length / 2 + math.sqrt(config.link_delta) * float(params.sigma_r) + 0.05)
        self.half_length = model.wall_length / 2
        self.wall_heading = _Mixture(2 * math.pi, WALL_SIGMA_THETA, 0.1)

        template = tbb.Board.empty(1, 1, params)
        if table_size is not None:
            template = eqx.tree_at(lambda b: b.table_size, template,
                                   jnp.asarray(table_size, template.table_size.dtype)[None])
        self._template = template

    def _box(self, reach):
        xy = self.sh_xy
        return np.array([xy[:, 0].min() - reach, xy[:, 0].max() + reach, xy[:, 1].min() - reach, xy[:, 1].max() + reach])

    # --- wall pieces: through a shapelet along its surface, or uniform over the box
    def sample_wall(self, rng, n):
        s = rng.integers(0, len(self.sh_xy), n)
        normal = np.stack([np.cos(self.sh_theta[s]), np.sin(self.sh_theta[s])], -1)
        tangent = np.stack([-normal[:, 1], normal[:, 0]], -1)
        a = WALL_SIGMA_NORMAL * rng.normal(size=n)
        b = rng.uniform(-self.half_length, self.half_length, n)
        xy = self.sh_xy[s] + a[:, None] * normal + b[:, None] * tangent
        theta = self.wall_heading.sample(rng, self.sh_theta[s])
        box = self.wall_box
        uniform = rng.uniform(size=n) < 0.2
        xy = np.where(uniform[:, None], np.stack([rng.uniform(box[0], box[1], n), rng.uniform(box[2], box[3], n)], -1), xy)
        theta = np.where(uniform, rng.uniform(-math.pi, math.pi, n), theta)
        return np.concatenate([xy, theta[:, None]], -1)

    def log_q_wall(self, pose):
        n = np.stack([np.cos(self.sh_theta), np.sin(self.sh_theta)], -1)  # [S, 2]
        d = pose[:, None, :2] - self.sh_xy[None]  # [n, S, 2]
        a = np.sum(d * n[None], -1)
        b = n[None, :, 0] * d[..., 1] - n[None, :, 1] * d[..., 0]
        log_a = -0.5 * (a / WALL_SIGMA_NORMAL) ** 2 - math.log(WALL_SIGMA_NORMAL * math.sqrt(2 * math.pi))
        log_b = np.where(np.abs(b) <= self.half_length, -math.log(2 * self.half_length), -np.inf)
        log_theta = self.wall_heading.log_density(pose[:, None, 2], self.sh_theta[None])
        log_g = np.logaddexp.reduce(log_a + log_b + log_theta, -1) - math.log(len(self.sh_xy))
        box = self.wall_box
        inside = (pose[:, 0] >= box[0]) & (pose[:, 0] <= box[1]) & (pose[:, 1] >= box[2]) & (pose[:, 1] <= box[3])
        log_u = np.where(inside, -math.log((box[1] - box[0]) * (box[3] - box[2]) * 2 * math.pi), -np.inf)
        return np.logaddexp(math.log(0.8) + log_g, math.log(0.2) + log_u)

    # --- the integrand
    def _log_f(self, table, table_active, leg, leg_active, parent, corner, wall, wall_active, betas):
        dom = np.asarray(self.problem.data.domain)
        args = [jnp.asarray(a) for a in (table, table_active, leg, leg_active, parent, corner, wall, wall_active)]
        problem = self.problem
        lj = np.concatenate([np.asarray(_structure_log_joints(problem.model, problem.data, self.config, self._template,
                                                              tuple(a[i:i + 65536] for a in args)))
                             for i in range(0, table.shape[0], 65536)])

        def inside(p):
            return (p[..., 0] >= dom[0]) & (p[..., 0] <= dom[1]) & (p[..., 1] >= dom[2]) & (p[..., 1] <= dom[3])

        ok = (~table_active | inside(table)) & (~leg_active | inside(leg)) & (~wall_active | inside(wall))
        lj = np.where(ok, lj, -np.inf)
        return np.stack([b * lj for b in betas])

    def log_weights(self, rng, structure, n, betas):
        """Log importance weights ``[len(betas), n]`` of one structure."""
        tables, legs, walls = STRUCTURES[structure]
        zeros = np.zeros((n, 3))
        log_q = np.zeros(n)
        leg, parent, corner = zeros, np.full(n, -1, np.int32), np.full(n, -1, np.int32)
        table, wall = zeros, zeros
        if legs:
            leg = self.legs.sample_leg(rng, n)
            log_q = log_q + self.legs.log_q_leg(leg)
        if tables:  # the child anchors the table at a uniformly drawn corner
            corner = rng.integers(0, 4, n).astype(np.int32)
            table = self.legs.sample_table(rng, leg, corner)
            parent = np.zeros(n, np.int32)
            log_q = log_q - math.log(4) + self.legs.log_q_table(table, leg, corner)
        if walls:
            wall = self.sample_wall(rng, n)
            log_q = log_q + self.log_q_wall(wall)
        full = lambda on: np.full(n, bool(on))
        lf = self._log_f(table, full(tables), leg, full(legs), parent, corner, wall, full(walls), betas)
        return lf - log_q

    def masses(self, seed: int, n: int, betas, structures=range(len(STRUCTURES))) -> tuple[np.ndarray, np.ndarray]:
        """Unnormalised masses ``[len(betas), len(structures)]`` of the structures and
        the variances of their estimates."""
        rng = np.random.default_rng(seed)
        means, variances = [], []
        for s in structures:
            lw = self.log_weights(rng, s, 1 if s == 0 else n, betas)
            top = np.max(lw, -1, keepdims=True)
            top = np.where(np.isfinite(top), top, 0.0)  # a structure off the support has no mass
            w = np.exp(lw - top)
            scale = np.exp(top[:, 0])
            means.append(w.mean(-1) * scale)
            variances.append((w.var(-1) / w.shape[-1] if s else np.zeros(len(betas))) * scale**2)
        return np.stack(means, -1), np.stack(variances, -1)

    def probabilities(self, seed: int, n: int, betas) -> tuple[np.ndarray, np.ndarray]:
        """Structure probabilities ``[len(betas), 6]`` and their standard errors (delta
        method over the independent estimates of each structure's mass)."""
        return normalised(*self.masses(seed, n, betas))


def normalised(z: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Probabilities from independent mass estimates ``z, var [B, S]``, and their
    standard errors by the delta method."""
    total = z.sum(-1, keepdims=True)
    p = z / total
    jac = (np.eye(z.shape[-1])[None] - p[:, :, None]) / total[:, :, None]
    se = np.sqrt(np.sum(jac**2 * var[:, None, :], -1))
    return p, se
