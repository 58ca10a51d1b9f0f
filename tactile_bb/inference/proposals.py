"""Proposal distributions Q(.) of the blackboard moves, continuous or discrete.

Every family offers ``sample`` and ``log_density`` so that the reversible-jump rule
can weigh each move against its reverse. Continuous proposals live on the model's
quotient (``tactile_bb.models.board``): they return canonical headings (legs on
``[-pi/4, pi/4)``, tables on ``[-pi/2, pi/2)``), and their densities are densities of
the canonical pose, each the sum over the copies that map to it (wrapped normals for
headings; a table's two half-turn copies). The discrete variants restrict poses to a
finite candidate set taken as given (a test mode that makes the state space
enumerable).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from tactile_bb.geometry import CORNER_SIGNS, rect_corners, rotation, wrap_angle
from tactile_bb.models import LEG_HEADING_PERIOD, TABLE_HEADING_PERIOD, Board, Shapelets, canonical_table_heading

_MATCH_TOL = 1e-6


class ProposalScales(eqx.Module):
    """Spreads of the continuous proposals (dm, rad)."""

    birth_xy: float = eqx.field(static=True, default=0.1)
    birth_theta: float = eqx.field(static=True, default=0.05)
    child_xy: float = eqx.field(static=True, default=0.15)
    child_theta: float = eqx.field(static=True, default=0.05)
    table_xy: float = eqx.field(static=True, default=0.2)
    table_theta: float = eqx.field(static=True, default=0.05)
    walk_leg_xy: float = eqx.field(static=True, default=0.05)
    walk_leg_theta: float = eqx.field(static=True, default=0.03)
    walk_table_xy: float = eqx.field(static=True, default=0.1)
    walk_table_theta: float = eqx.field(static=True, default=0.03)
    uniform_weight: float = eqx.field(static=True, default=0.1)  # births uniform over the domain
    # A child's prior c_L + alpha exp(-Delta_TL) is mostly its flat c_L part, spread over
    # the adoption disc and every heading: child births draw from there this often.
    child_uniform_weight: float = eqx.field(static=True, default=0.3)
    # Likewise a table whose child is unaligned: this share of the data-driven table
    # proposals puts a uniformly drawn corner within corner_radius of the orphan, the
    # heading uniform (it carries most of a table's mass when tempered).
    table_broad_weight: float = eqx.field(static=True, default=0.2)
    corner_boost: float = eqx.field(static=True, default=2.0)  # log-weight per corner a table would fill
    corner_radius: float = eqx.field(static=True, default=0.6)
    max_partners: int = eqx.field(static=True, default=16)  # orphans compared pairwise for the weights


def in_domain(pose, domain: Float[Array, "4"]) -> Bool[Array, ""]:
    """Whether a pose's position lies in the box ``(xmin, xmax, ymin, ymax)``."""
    return (pose[0] >= domain[0]) & (pose[0] <= domain[1]) & (pose[1] >= domain[2]) & (pose[1] <= domain[3])


def _log_uniform(pose, domain, period):
    """Uniform over the domain and a heading period (the object's fundamental domain)."""
    volume = (domain[1] - domain[0]) * (domain[3] - domain[2]) * period
    return jnp.where(in_domain(pose, domain), -jnp.log(volume), -jnp.inf)


def _uniform_pose(u, domain, period):
    """The uniform pose that three uniform draws ``u`` on [0, 1) give."""
    return jnp.stack([domain[0] + u[0] * (domain[1] - domain[0]), domain[2] + u[1] * (domain[3] - domain[2]),
                      (u[2] - 0.5) * period])


def _sample_uniform(key, domain, period):
    return _uniform_pose(jax.random.uniform(key, (3,), domain.dtype), domain, period)


def _log_normal(x, mean, sigma):
    return -0.5 * ((x - mean) / sigma) ** 2 - jnp.log(sigma) - 0.5 * jnp.log(2 * jnp.pi)


def _num_images(sigma, period) -> int:
    """Images each side of the nearest that a wrapped normal needs: those left out lie
    beyond (n + 1/2) periods, where the normal is below 2^-60 of its peak (float64's
    resolution) once (n + 1/2) period > 9.2 sigma."""
    return max(0, math.ceil(9.2 * sigma / period - 0.5))


def log_wrapped_normal(d, sigma: float, period: float):
    """Log density on ``[-period/2, period/2)`` of a normal of spread ``sigma`` wrapped
    onto a circle of circumference ``period``, at offset ``d`` (any real): the images
    within float64 resolution of the peak, counted from the static spread."""
    d = wrap_angle(d, period)
    n = _num_images(sigma, period)
    if n == 0:
        return _log_normal(d, 0.0, sigma)
    shifts = jnp.arange(-n, n + 1, dtype=jnp.asarray(d).dtype) * period
    return jax.nn.logsumexp(_log_normal(d[..., None] + shifts, 0.0, sigma), -1)


def _canonical_leg_pose(pose):
    return pose.at[2].set(wrap_angle(pose[2], LEG_HEADING_PERIOD))


def canonical_table_pose(pose) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """A table pose with its heading on ``[-pi/2, pi/2)``, and whether that took a half
    turn (the table's children then change corner labels)."""
    theta, flipped = canonical_table_heading(pose[2])
    return pose.at[2].set(theta), flipped


def _wrap_pose(pose):
    return pose.at[2].set(wrap_angle(pose[2]))


def _matches(pose, candidates):
    gap = jnp.abs(candidates[:, :2] - pose[:2]).max(-1) + jnp.abs(wrap_angle(candidates[:, 2] - pose[2]))
    return gap < _MATCH_TOL


# The largest count ``below`` takes from one 32-bit word (its products stay in 32 bits).
BELOW_MAX = 2**16 - 1


def below(key: PRNGKeyArray, n, bound: int) -> Int[Array, ""]:
    """A uniform integer in ``[0, n)`` (0 where ``n < 1``); ``bound`` (static) is the
    largest ``n`` can be.

    One 32-bit word by the multiply-shift rule, ``floor(bits * n / 2^32)``, each value
    within ``n / 2^32`` of its probability ``1 / n`` (under 1.6e-5 relative for every
    ``n <= BELOW_MAX``). ``jax.random.randint`` spends a key split and two words on
    the same draw, and its threefry rounds are about a fifth of a sampler program's
    compile time on a CPU; where ``bound`` exceeds ``BELOW_MAX`` it is used instead."""
    n = jnp.maximum(jnp.asarray(n, jnp.int32), 1)
    if bound > BELOW_MAX:
        return jax.random.randint(key, (), 0, n)
    bits, m = jax.random.bits(key, (), jnp.uint32), n.astype(jnp.uint32)
    # floor(bits * n / 2^32) from 16-bit halves: floor((hi n + floor(lo n / 2^16)) / 2^16)
    # is exact, and hi n + n < 2^32 for n < 2^16.
    high, low = bits >> 16, bits & jnp.uint32(0xFFFF)
    return ((high * m + ((low * m) >> 16)) >> 16).astype(jnp.int32)


def choose(key: PRNGKeyArray, mask: Bool[Array, " N"]) -> tuple[Int[Array, ""], Int[Array, ""]]:
    """Uniform index among ``mask``'s true entries (0 if none), and how many there are.

    One random integer and a cumulative count: Gumbel noise over the whole mask would
    cost a random draw per slot."""
    rank = jnp.cumsum(mask)
    count = rank[-1]
    pick = below(key, count, mask.shape[0])
    return jnp.argmax(rank > pick).astype(jnp.int32), count


def categorical(key: PRNGKeyArray, log_p: Float[Array, " N"]) -> Int[Array, ""]:
    """An index drawn with probabilities ``exp(log_p)`` (normalised or not), by inverting
    the cumulative sum with one uniform draw."""
    cdf = jnp.cumsum(jnp.exp(log_p - jnp.max(log_p)))
    u = jax.random.uniform(key, (), cdf.dtype) * cdf[-1]
    return jnp.minimum(jnp.sum(cdf <= u), log_p.shape[0] - 1).astype(jnp.int32)


# ------------------------------------------------------------------ orphan-leg births
def shapelet_leg_means(shapelets: Shapelets, leg_width) -> Float[Array, "S 3"]:
    """A square leg placed so each shapelet lies mid-side, facing its normal."""
    normal = jnp.stack([jnp.cos(shapelets.theta), jnp.sin(shapelets.theta)], -1)
    centre = shapelets.xy - 0.5 * leg_width * normal
    return jnp.concatenate([centre, wrap_angle(shapelets.theta)[:, None]], -1)


def sample_orphan_leg(key, shapelets, leg_width, scales: ProposalScales, domain, leg_candidates=None):
    """Pose of a leg born from a shapelet, Q(pa(S)), mixed with a uniform pose over the
    domain (so that legs far from every shapelet can die); or candidate-uniform."""
    k_pick, k_noise, k_mix, k_uniform = jax.random.split(key, 4)
    if leg_candidates is not None:
        idx = below(k_pick, leg_candidates.shape[0], leg_candidates.shape[0])
        return leg_candidates[idx]
    s, _ = choose(k_pick, shapelets.mask)
    mean = shapelet_leg_means(shapelets, leg_width)[s]
    dtype = shapelets.xy.dtype  # draws in the problem's precision, whatever x64 says
    noise = jax.random.normal(k_noise, (3,), dtype) * jnp.array([scales.birth_xy, scales.birth_xy, scales.birth_theta], dtype)
    use_uniform = jax.random.bernoulli(k_mix, scales.uniform_weight) | ~jnp.any(shapelets.mask)
    return jnp.where(use_uniform, _sample_uniform(k_uniform, domain, LEG_HEADING_PERIOD),
                     _canonical_leg_pose(mean + noise))


def log_q_orphan_leg(pose, shapelets, leg_width, scales: ProposalScales, domain, leg_candidates=None):
    """Log density of ``sample_orphan_leg`` at ``pose``."""
    if leg_candidates is not None:
        return jnp.where(jnp.any(_matches(pose, leg_candidates)), -jnp.log(leg_candidates.shape[0]), -jnp.inf)
    means = shapelet_leg_means(shapelets, leg_width)
    per = (
        _log_normal(pose[0], means[:, 0], scales.birth_xy) + _log_normal(pose[1], means[:, 1], scales.birth_xy)
        + log_wrapped_normal(pose[2] - means[:, 2], scales.birth_theta, LEG_HEADING_PERIOD)
    )
    per = jnp.where(shapelets.mask, per, -jnp.inf)
    log_data = jax.nn.logsumexp(per) - jnp.log(jnp.maximum(jnp.sum(shapelets.mask), 1))
    weight = jnp.where(jnp.any(shapelets.mask), scales.uniform_weight, 1.0)
    log_uniform = _log_uniform(pose, domain, LEG_HEADING_PERIOD)
    mixed = jnp.logaddexp(jnp.log1p(-jnp.minimum(weight, 1 - 1e-12)) + log_data, jnp.log(weight) + log_uniform)
    return jnp.where(jnp.any(shapelets.mask), mixed, log_uniform)


# ------------------------------------------------------------------ child-leg births
def child_leg_mean(table_pose, table_size, corner) -> Float[Array, "3"]:
    """The ideal pose of a table's leg at ``corner``."""
    xy = rect_corners(table_pose, table_size[0], table_size[1])[corner]
    return jnp.concatenate([xy, table_pose[2:3]])


def sample_child_leg(key, mean, scales: ProposalScales, discrete: bool, radius):
    """Pose of a leg proposed by its table at a corner, Q(ch(T) | T): near the ideal
    pose ``mean``, or uniform over the disc of ``radius`` around the corner and every
    heading (weight ``child_uniform_weight``)."""
    if discrete:
        return _wrap_pose(mean)
    k_noise, k_mix, k_disc = jax.random.split(key, 3)
    noise = jax.random.normal(k_noise, (3,), mean.dtype) * jnp.array([scales.child_xy, scales.child_xy, scales.child_theta], mean.dtype)
    u = jax.random.uniform(k_disc, (3,), mean.dtype)
    r, angle = radius * jnp.sqrt(u[0]), 2 * jnp.pi * u[1]
    disc = jnp.stack([mean[0] + r * jnp.cos(angle), mean[1] + r * jnp.sin(angle), (u[2] - 0.5) * LEG_HEADING_PERIOD])
    use_disc = jax.random.bernoulli(k_mix, scales.child_uniform_weight)
    return jnp.where(use_disc, disc, _canonical_leg_pose(mean + noise))


def log_q_child_leg(pose, mean, scales: ProposalScales, discrete: bool, radius):
    """Log density of ``sample_child_leg`` at ``pose``."""
    if discrete:
        return jnp.where(_matches(pose, mean[None])[0], 0.0, -jnp.inf)
    log_near = jnp.sum(_log_normal(pose[:2], mean[:2], scales.child_xy)) + log_wrapped_normal(
        pose[2] - mean[2], scales.child_theta, LEG_HEADING_PERIOD)
    inside = jnp.sum((pose[:2] - mean[:2]) ** 2) < radius**2
    log_disc = jnp.where(inside, -jnp.log(jnp.pi * radius**2 * LEG_HEADING_PERIOD), -jnp.inf)
    w = scales.child_uniform_weight
    if w == 0:
        return log_near
    return jnp.logaddexp(jnp.log1p(-min(w, 1 - 1e-12)) + log_near, jnp.log(w) + log_disc)


# ------------------------------------------------------------------ table births
def table_means(leg_pose: Float[Array, "M 3"], table_size: Float[Array, "3"]) -> Float[Array, "M 4 4 3"]:
    """Table poses putting corner c at each leg, turned by q quarter turns: [leg, c, q]."""
    quarter = jnp.arange(4) * (jnp.pi / 2)
    theta = wrap_angle(leg_pose[:, None, 2] + quarter[None, :])  # [M, 4q]
    offset = jnp.asarray(CORNER_SIGNS, table_size.dtype) * table_size[:2] / 2  # [4c, 2]
    rotated = jnp.einsum("mqij,cj->mcqi", rotation(theta), offset)  # [M, 4c, 4q, 2]
    centre = leg_pose[:, None, None, :2] - rotated
    return jnp.concatenate([centre, jnp.broadcast_to(theta[:, None, :, None], centre.shape[:-1] + (1,))], -1)


def _nearest(poses, candidates):
    gap = jnp.sum((poses[..., None, :2] - candidates[:, :2]) ** 2, -1) + wrap_angle(poses[..., None, 2] - candidates[:, 2]) ** 2
    return jnp.argmin(gap, -1)


def _corner_offset_table():
    """The other corners' offsets from corner c of a table turned by q quarter turns, in
    the frame of the leg at c, as integer combinations ``A @ (width, breadth)``.

    Returns the distinct ``A``s ``[U, 2, 2]`` (16 for a rectangle) and, per (c, q, c'),
    the index of its ``A`` (-1 for c' = c): a static table, so that every orphan pair is
    compared with 16 offsets instead of 48."""
    half = CORNER_SIGNS / 2  # [c, 2]: corner c at (half[c, 0] * width, half[c, 1] * breadth)
    quarter = np.round(np.stack([[[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
                                 for a in np.arange(4) * np.pi / 2])).astype(int)  # [q, 2, 2]
    unique, index = [], np.full((4, 4, 4), -1)
    for c in range(4):
        for q in range(4):
            for c2 in range(4):
                if c2 == c:
                    continue
                a = (quarter[q] * (half[c2] - half[c])[None, :]).astype(int)  # R(q) diag(dx, dy)
                key = a.tobytes()
                keys = [u.tobytes() for u in unique]
                if key not in keys:
                    unique.append(a)
                    keys.append(key)
                index[c, q, c2] = keys.index(key)
    return np.stack(unique), index


_OFFSET_COEFFS, _OFFSET_INDEX = _corner_offset_table()
# _OFFSET_USES[u, c * 4 + q]: how many other corners of component (c, q) sit at offset u.
_OFFSET_USES = np.stack([np.sum(_OFFSET_INDEX == u, -1).reshape(-1) for u in range(len(_OFFSET_COEFFS))])


assert _OFFSET_USES.max() == 1  # a component's other corners sit at distinct offsets: bits count them
# _COMPONENT_MASKS[c * 4 + q]: the bit mask of the offsets of component (c, q)'s other corners.
_COMPONENT_MASKS = (_OFFSET_USES.astype(np.int64) << np.arange(len(_OFFSET_COEFFS))[:, None]).sum(0).astype(np.int32)


class TableComponents(eqx.Module):
    """The data-driven part of the table proposal: the orphans gathered into ``K`` slots
    and the normalised log-probabilities of the components (orphan, corner c, quarter
    turn q). ``usable`` is false with no orphan, or more than ``K`` (then tables are
    proposed uniformly: a rule on the set of orphans, not their slots, so the proposal
    stays label-free, which the set-valued birth/death acceptance relies on)."""

    slots: Int[Array, " K"]
    log_p: Float[Array, "K 4 4"]
    usable: Bool[Array, ""]


def filled_by_offsets(local_x, local_y, usable, table_size, radius) -> Float[Array, "K 4 4"]:
    """For each orphan j (rows) and component (c, q): how many of the table's other
    corners hold a usable orphan i within ``radius``, orphan i at ``(local_x, local_y)
    [j, i]`` in j's frame. Every pair is compared with every distinct offset; a hit is
    kept as the offset's bit, OR-reduced over partners and offsets at once, so that
    the pairwise gaps are never stored (one fused loop), and the bits of each
    component's corners are counted."""
    K = local_x.shape[0]
    offsets = jnp.einsum("uab,b->ua", jnp.asarray(_OFFSET_COEFFS, table_size.dtype), table_size[:2])  # [U, 2]
    gap = (local_x[..., None] - offsets[:, 0]) ** 2 + (local_y[..., None] - offsets[:, 1]) ** 2  # [j, i, U]
    bit = jnp.left_shift(1, jnp.arange(len(_OFFSET_COEFFS), dtype=jnp.int32))
    bits = jnp.where((gap < radius**2) & usable[..., None], bit, 0)
    hits = jax.lax.reduce(bits, np.int32(0), jax.lax.bitwise_or, (1, 2))  # [j]
    return jax.lax.population_count(hits[:, None] & jnp.asarray(_COMPONENT_MASKS)).astype(table_size.dtype).reshape(K, 4, 4)


def table_components(board: Board, orphan: Bool[Array, " M"], table_size, scales: ProposalScales) -> TableComponents:
    """Hough-like weights: ``corner_boost`` per other corner of the resulting table that
    an orphan already fills, found by comparing every orphan pair in the first one's
    frame with the 16 distinct corner offsets."""
    K = min(scales.max_partners, board.max_legs)
    n_orphans = jnp.sum(orphan)
    slots = jnp.nonzero(orphan, size=K, fill_value=0)[0].astype(jnp.int32)  # the orphans, in slot order
    present = jnp.arange(K) < n_orphans
    pose = board.leg_pose[slots]  # [K, 3]
    # x and y kept as separate arrays: a trailing axis of 2 vectorises badly on CPUs.
    dx, dy = pose[None, :, 0] - pose[:, None, 0], pose[None, :, 1] - pose[:, None, 1]  # [j, i]
    c, s = jnp.cos(pose[:, 2])[:, None], jnp.sin(pose[:, 2])[:, None]
    local_x, local_y = c * dx + s * dy, c * dy - s * dx  # in j's frame
    usable = present[None, :] & present[:, None] & ~jnp.eye(K, dtype=bool)
    filled = filled_by_offsets(local_x, local_y, usable, table_size, scales.corner_radius)  # [j, c, q]
    log_w = jnp.where(present[:, None, None], scales.corner_boost * filled, -jnp.inf)
    log_p = log_w - jax.nn.logsumexp(jnp.where(jnp.any(present), log_w, 0.0))
    return TableComponents(slots, log_p, (n_orphans > 0) & (n_orphans <= K))


def sample_table(key, board: Board, components: TableComponents, table_size, scales: ProposalScales, domain,
                 table_candidates=None):
    """Pose of a table proposed by an orphan leg at one of its corners, Q(pa(L) | L),
    components weighted as ``table_components`` says (a ``table_broad_weight`` share
    of them with any heading and the corner anywhere within ``corner_radius`` of the
    orphan), mixed with a uniform pose (over the domain, or over the candidates)."""
    k_orphan, k_component, k_noise, k_mix, k_uniform = jax.random.split(key, 5)
    # The orphan, then its (corner, quarter): two cumulative sums of 16 instead of one
    # of 256, which XLA lowers to a windowed reduction (benchmarks/NOTES.md: the GPU rate).
    log_p = jnp.where(components.usable, components.log_p.reshape(-1, 16), 0.0)
    row = categorical(k_orphan, jax.nn.logsumexp(log_p, -1))
    flat = categorical(k_component, log_p[row])
    j, cq = components.slots[row], jnp.stack([flat // 4, flat % 4])
    mean = table_means(board.leg_pose[j][None], table_size)[0, cq[0], cq[1]]
    # One draw picks the mixture's part: uniform below w, broad in the next (1 - w) b.
    part = jax.random.uniform(k_mix, (), mean.dtype)
    use_uniform = (part < scales.uniform_weight) | ~components.usable
    if table_candidates is not None:
        uniform = table_candidates[below(k_uniform, table_candidates.shape[0], table_candidates.shape[0])]
        return jnp.where(use_uniform, uniform, table_candidates[_nearest(mean, table_candidates)])
    # Heading first, then the centre that puts the chosen corner on the leg; the
    # centre does not depend on which of the table's two copies is kept.
    theta = wrap_angle(mean[2] + scales.table_theta * jax.random.normal(k_noise, (), mean.dtype))
    offset = jnp.asarray(CORNER_SIGNS, table_size.dtype)[cq[0]] * table_size[:2] / 2
    centre = board.leg_pose[j, :2] - rotation(theta) @ offset
    centre = centre + scales.table_xy * jax.random.normal(jax.random.fold_in(k_noise, 1), (2,), mean.dtype)
    data, _ = canonical_table_pose(jnp.concatenate([centre, theta[None]]))
    u = jax.random.uniform(k_uniform, (7,), mean.dtype)  # 3 for the uniform part, 4 for the broad one
    broad_theta = (u[3] - 0.5) * TABLE_HEADING_PERIOD
    broad_corner = jnp.minimum((4 * u[4]).astype(jnp.int32), 3)
    r, angle = scales.corner_radius * jnp.sqrt(u[5]), 2 * jnp.pi * u[6]
    point = board.leg_pose[j, :2] + r * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    broad_offset = jnp.asarray(CORNER_SIGNS, table_size.dtype)[broad_corner] * table_size[:2] / 2
    broad = jnp.concatenate([point - rotation(broad_theta) @ broad_offset, broad_theta[None]])
    use_broad = part < scales.uniform_weight + (1 - scales.uniform_weight) * scales.table_broad_weight
    data = jnp.where(use_broad, broad, data)
    return jnp.where(use_uniform, _uniform_pose(u[:3], domain, TABLE_HEADING_PERIOD), data)


def log_q_table(pose, board: Board, components: TableComponents, table_size, scales: ProposalScales, domain,
                table_candidates=None):
    """Log density of ``sample_table`` at ``pose``: the weighted mixture over (orphan,
    corner, quarter) and the uniform component."""
    weight = jnp.where(components.usable, scales.uniform_weight, 1.0)
    legs = board.leg_pose[components.slots]  # [K, 3]
    if table_candidates is not None:
        means = table_means(legs, table_size)  # [K, 4, 4, 3]
        is_candidate = _matches(pose, table_candidates).any()
        hit = _nearest(means, table_candidates) == _nearest(pose, table_candidates)
        data = jnp.where(is_candidate & components.usable, jnp.sum(jnp.where(hit, jnp.exp(components.log_p), 0.0)), 0.0)
        uniform = jnp.where(is_candidate, 1.0 / table_candidates.shape[0], 0.0)
        return jnp.log((1 - weight) * data + weight * uniform)
    quarter = jnp.arange(4) * (jnp.pi / 2)
    offset = jnp.asarray(CORNER_SIGNS, table_size.dtype) * table_size[:2] / 2  # [c, 2]

    log_theta = log_wrapped_normal(pose[2] - legs[:, None, 2] - quarter, scales.table_theta, 2 * jnp.pi)  # [K, q]
    rotated = rotation(pose[2]) @ offset.T  # [2, c]
    log_xy = (_log_normal(pose[0], legs[:, 0, None] - rotated[0], scales.table_xy)
              + _log_normal(pose[1], legs[:, 1, None] - rotated[1], scales.table_xy))  # [K, c]
    # The canonical pose is reached from both half-turn copies of the table. The copy
    # at theta + pi is the one at theta with corner c + 2 and quarter q + 2 (the
    # rotation flips sign, and so does a corner's offset from its opposite), so both
    # are one evaluation over the half-turn-symmetrised component weights.
    # The sum factorises per orphan over corners and quarters: in linear scale with a
    # maximum per orphan taken out, it costs 256 exponentials, as one copy would.
    p = jnp.exp(components.log_p)  # [K, c, q]
    p_sym = p + jnp.roll(p, (2, 2), (1, 2))
    top_theta, top_xy = jnp.max(log_theta, -1, keepdims=True), jnp.max(log_xy, -1, keepdims=True)
    inner = jnp.einsum("jcq,jq,jc->j", p_sym, jnp.exp(log_theta - top_theta), jnp.exp(log_xy - top_xy))
    log_aligned = jax.nn.logsumexp(jnp.log(inner) + top_theta[:, 0] + top_xy[:, 0])
    # The broad part: orphan j (its marginal weight), a uniform corner within the radius
    # of it, a uniform heading; drawn on the canonical heading range directly.
    corners = pose[:2, None] + rotated  # [2, c]
    near = ((corners[0] - legs[:, 0, None]) ** 2 + (corners[1] - legs[:, 1, None]) ** 2
            < scales.corner_radius**2)  # [K, c]
    row_p = jnp.exp(jax.nn.logsumexp(components.log_p, (1, 2)))  # [K]
    broad = jnp.sum(row_p[:, None] * near) / (4 * TABLE_HEADING_PERIOD * jnp.pi * scales.corner_radius**2)
    b = scales.table_broad_weight
    log_data = log_aligned if b == 0 else jnp.logaddexp(jnp.log1p(-min(b, 1 - 1e-12)) + log_aligned,
                                                         jnp.log(b) + jnp.log(broad))
    log_uniform = _log_uniform(pose, domain, TABLE_HEADING_PERIOD)
    mixed = jnp.logaddexp(jnp.log1p(-jnp.minimum(weight, 1 - 1e-12)) + log_data, jnp.log(weight) + log_uniform)
    return jnp.where(components.usable, mixed, log_uniform)


# ------------------------------------------------------------------ random walks
def walk(key, pose, sigma_xy, sigma_theta, candidates=None):
    """Symmetric pose move: a Gaussian step (heading on the full circle: the caller
    takes it to the object's fundamental domain), or a uniform jump among candidates."""
    if candidates is not None:
        return candidates[below(key, candidates.shape[0], candidates.shape[0])]
    step = jax.random.normal(key, (3,), pose.dtype) * jnp.array([sigma_xy, sigma_xy, sigma_theta], pose.dtype)
    return _wrap_pose(pose + step)


def walk_leg(key, pose, sigma_xy, sigma_theta, candidates=None):
    """``walk`` for a leg: the heading wrapped onto ``[-pi/4, pi/4)`` (a random walk on
    that circle, still symmetric)."""
    moved = walk(key, pose, sigma_xy, sigma_theta, candidates)
    return moved if candidates is not None else _canonical_leg_pose(moved)
