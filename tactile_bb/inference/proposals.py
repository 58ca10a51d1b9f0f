"""Proposal distributions Q(.) of the blackboard moves, continuous or discrete.

Every family offers ``sample`` and ``log_density`` so that the reversible-jump rule
can weigh each move against its reverse. The discrete variants restrict poses to a
finite candidate set (a test mode that makes the state space enumerable).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from tactile_bb.geometry import CORNER_SIGNS, rect_corners, rotation, wrap_angle
from tactile_bb.models import Board, Shapelets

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
    corner_boost: float = eqx.field(static=True, default=2.0)  # log-weight per corner a table would fill
    corner_radius: float = eqx.field(static=True, default=0.6)
    neighbours: int = eqx.field(static=True, default=6)  # orphans checked per leg for the weights


def in_domain(pose, domain: Float[Array, "4"]) -> Bool[Array, ""]:
    """Whether a pose's position lies in the box ``(xmin, xmax, ymin, ymax)``."""
    return (pose[0] >= domain[0]) & (pose[0] <= domain[1]) & (pose[1] >= domain[2]) & (pose[1] <= domain[3])


def _log_uniform(pose, domain):
    volume = (domain[1] - domain[0]) * (domain[3] - domain[2]) * 2 * jnp.pi
    return jnp.where(in_domain(pose, domain), -jnp.log(volume), -jnp.inf)


def _sample_uniform(key, domain):
    u = jax.random.uniform(key, (3,))
    return jnp.stack([domain[0] + u[0] * (domain[1] - domain[0]), domain[2] + u[1] * (domain[3] - domain[2]),
                      (2 * u[2] - 1) * jnp.pi])




def _log_normal(x, mean, sigma):
    return -0.5 * ((x - mean) / sigma) ** 2 - jnp.log(sigma) - 0.5 * jnp.log(2 * jnp.pi)


def _wrap_pose(pose):
    return pose.at[2].set(wrap_angle(pose[2]))


def _matches(pose, candidates):
    gap = jnp.abs(candidates[:, :2] - pose[:2]).max(-1) + jnp.abs(wrap_angle(candidates[:, 2] - pose[2]))
    return gap < _MATCH_TOL


def choose(key: PRNGKeyArray, mask: Bool[Array, " N"]) -> tuple[Int[Array, ""], Int[Array, ""]]:
    """Uniform index among ``mask``'s true entries, and how many there are."""
    count = jnp.sum(mask)
    noise = jax.random.gumbel(key, mask.shape)
    return jnp.argmax(jnp.where(mask, noise, -jnp.inf)).astype(jnp.int32), count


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
        idx = jax.random.randint(k_pick, (), 0, leg_candidates.shape[0])
        return leg_candidates[idx]
    s, _ = choose(k_pick, shapelets.mask)
    mean = shapelet_leg_means(shapelets, leg_width)[s]
    noise = jax.random.normal(k_noise, (3,)) * jnp.array([scales.birth_xy, scales.birth_xy, scales.birth_theta])
    use_uniform = jax.random.bernoulli(k_mix, scales.uniform_weight) | ~jnp.any(shapelets.mask)
    return jnp.where(use_uniform, _sample_uniform(k_uniform, domain), _wrap_pose(mean + noise))


def log_q_orphan_leg(pose, shapelets, leg_width, scales: ProposalScales, domain, leg_candidates=None):
    """Log density of ``sample_orphan_leg`` at ``pose``."""
    if leg_candidates is not None:
        return jnp.where(jnp.any(_matches(pose, leg_candidates)), -jnp.log(leg_candidates.shape[0]), -jnp.inf)
    means = shapelet_leg_means(shapelets, leg_width)
    per = (
        jnp.sum(_log_normal(pose[:2], means[:, :2], scales.birth_xy), -1)
        + _log_normal(wrap_angle(pose[2] - means[:, 2]), 0.0, scales.birth_theta)
    )
    per = jnp.where(shapelets.mask, per, -jnp.inf)
    log_data = jax.nn.logsumexp(per) - jnp.log(jnp.maximum(jnp.sum(shapelets.mask), 1))
    weight = jnp.where(jnp.any(shapelets.mask), scales.uniform_weight, 1.0)
    mixed = jnp.logaddexp(jnp.log1p(-jnp.minimum(weight, 1 - 1e-12)) + log_data, jnp.log(weight) + _log_uniform(pose, domain))
    return jnp.where(jnp.any(shapelets.mask), mixed, _log_uniform(pose, domain))


# ------------------------------------------------------------------ child-leg births
def child_leg_mean(table_pose, table_size, corner) -> Float[Array, "3"]:
    """The ideal pose of a table's leg at ``corner``."""
    xy = rect_corners(table_pose, table_size[0], table_size[1])[corner]
    return jnp.concatenate([xy, table_pose[2:3]])


def sample_child_leg(key, mean, scales: ProposalScales, discrete: bool):
    """Pose of a leg proposed by its table at a corner, Q(ch(T) | T)."""
    if discrete:
        return _wrap_pose(mean)
    noise = jax.random.normal(key, (3,)) * jnp.array([scales.child_xy, scales.child_xy, scales.child_theta])
    return _wrap_pose(mean + noise)


def log_q_child_leg(pose, mean, scales: ProposalScales, discrete: bool):
    """Log density of ``sample_child_leg`` at ``pose``."""
    if discrete:
        return jnp.where(_matches(pose, mean[None])[0], 0.0, -jnp.inf)
    return jnp.sum(_log_normal(pose[:2], mean[:2], scales.child_xy)) + _log_normal(
        wrap_angle(pose[2] - mean[2]), 0.0, scales.child_theta
    )


# ------------------------------------------------------------------ table births
def table_means(leg_pose: Float[Array, "M 3"], table_size: Float[Array, "3"]) -> Float[Array, "M 4 4 3"]:
    """Table poses putting corner c at each leg, turned by q quarter turns: [leg, c, q]."""
    quarter = jnp.arange(4) * (jnp.pi / 2)
    theta = wrap_angle(leg_pose[:, None, 2] + quarter[None, :])  # [M, 4q]
    offset = CORNER_SIGNS * table_size[:2] / 2  # [4c, 2]
    rotated = jnp.einsum("mqij,cj->mcqi", rotation(theta), offset)  # [M, 4c, 4q, 2]
    centre = leg_pose[:, None, None, :2] - rotated
    return jnp.concatenate([centre, jnp.broadcast_to(theta[:, None, :, None], centre.shape[:-1] + (1,))], -1)


def _nearest(poses, candidates):
    gap = jnp.sum((poses[..., None, :2] - candidates[:, :2]) ** 2, -1) + wrap_angle(poses[..., None, 2] - candidates[:, 2]) ** 2
    return jnp.argmin(gap, -1)


def table_component_log_weights(board: Board, orphan, table_size, scales: ProposalScales) -> Float[Array, "M 4 4"]:
    """Data-driven ("Hough-like") weights of the table proposal's components
    (orphan leg j at corner c, quarter turn q): ``corner_boost`` per other corner of
    the resulting table that an orphan already fills; -inf for legs with parents.

    Works in each leg's frame, where the other corners sit at fixed offsets
    R(q pi/2)(o_c' - o_c), against each leg's ``neighbours`` nearest orphans (a
    function of the set of legs, so the proposal stays label-free)."""
    offsets = CORNER_SIGNS * table_size[:2] / 2  # [4, 2]
    quarter = rotation(jnp.arange(4) * (jnp.pi / 2))  # [4q, 2, 2]
    rel = offsets[None, :, :] - offsets[:, None, :]  # [c, c', 2]
    targets = jnp.einsum("qij,ckj->cqki", quarter, rel)  # [c, q, c', 2]
    M = board.max_legs
    k = min(scales.neighbours, M)
    d = board.leg_pose[None, :, :2] - board.leg_pose[:, None, :2]  # [j, i, 2]
    usable = orphan[None, :] & ~jnp.eye(M, dtype=bool)
    _, nearest = jax.lax.top_k(jnp.where(usable, -jnp.sum(d**2, -1), -jnp.inf), k)  # [j, k]
    d = jnp.take_along_axis(d, nearest[..., None], 1)  # [j, k, 2]
    ok = jnp.take_along_axis(usable, nearest, 1)  # [j, k]
    c, s = jnp.cos(board.leg_pose[:, 2]), jnp.sin(board.leg_pose[:, 2])
    local = jnp.stack([c[:, None] * d[..., 0] + s[:, None] * d[..., 1],
                       -s[:, None] * d[..., 0] + c[:, None] * d[..., 1]], -1)  # [j, k, 2] in j's frame
    gap = jnp.sum((local[:, None, None, None] - targets[None, :, :, :, None]) ** 2, -1)  # [j, c, q, c', k]
    not_self = jnp.arange(4)[None, :] != jnp.arange(4)[:, None]  # [c, c']
    filled = jnp.any((gap < scales.corner_radius**2) & ok[:, None, None, None, :], -1) & not_self[None, :, None, :]
    return jnp.where(orphan[:, None, None], scales.corner_boost * jnp.sum(filled, -1), -jnp.inf)


def component_log_probs(board, orphan, table_size, scales):
    """Normalised log-weights of the table proposal's components ``[M, 4, 4]``."""
    log_w = table_component_log_weights(board, orphan, table_size, scales)
    return log_w - jax.nn.logsumexp(log_w)


def sample_table(key, board: Board, orphan: Bool[Array, " M"], table_size, scales: ProposalScales, domain,
                 table_candidates=None, log_p=None):
    """Pose of a table proposed by an orphan leg at one of its corners, Q(pa(L) | L),
    components weighted by the other corners they would fill, mixed with a uniform
    pose (over the domain, or over the candidates)."""
    k_pick, k_noise, k_mix, k_uniform = jax.random.split(key, 4)
    log_p = (component_log_probs(board, orphan, table_size, scales) if log_p is None else log_p).reshape(-1)
    flat = jax.random.categorical(k_pick, jnp.where(jnp.any(orphan), log_p, 0.0))
    j, cq = flat // 16, jnp.stack([(flat // 4) % 4, flat % 4])
    mean = table_means(board.leg_pose[j][None], table_size)[0, cq[0], cq[1]]
    use_uniform = jax.random.bernoulli(k_mix, scales.uniform_weight) | ~jnp.any(orphan)
    if table_candidates is not None:
        uniform = table_candidates[jax.random.randint(k_uniform, (), 0, table_candidates.shape[0])]
        return jnp.where(use_uniform, uniform, table_candidates[_nearest(mean, table_candidates)])
    # Heading first, then the centre that puts the chosen corner on the leg.
    theta = wrap_angle(mean[2] + scales.table_theta * jax.random.normal(k_noise, ()))
    offset = jnp.asarray(CORNER_SIGNS)[cq[0]] * table_size[:2] / 2
    centre = board.leg_pose[j, :2] - rotation(theta) @ offset
    centre = centre + scales.table_xy * jax.random.normal(jax.random.fold_in(k_noise, 1), (2,))
    return jnp.where(use_uniform, _sample_uniform(k_uniform, domain), jnp.concatenate([centre, theta[None]]))


def log_q_table(pose, board: Board, orphan: Bool[Array, " M"], table_size, scales: ProposalScales, domain,
                table_candidates=None, log_p=None):
    """Log density of ``sample_table`` at ``pose``: the weighted mixture over (leg,
    corner, quarter) and the uniform component."""
    weight = jnp.where(jnp.any(orphan), scales.uniform_weight, 1.0)
    log_p = component_log_probs(board, orphan, table_size, scales) if log_p is None else log_p  # [M, 4, 4]
    means = table_means(board.leg_pose, table_size)  # [M, 4, 4, 3]
    if table_candidates is not None:
        is_candidate = _matches(pose, table_candidates).any()
        hit = _nearest(means, table_candidates) == _nearest(pose, table_candidates)
        data = jnp.where(is_candidate & jnp.any(orphan), jnp.sum(jnp.where(hit, jnp.exp(log_p), 0.0)), 0.0)
        uniform = jnp.where(is_candidate, 1.0 / table_candidates.shape[0], 0.0)
        return jnp.log((1 - weight) * data + weight * uniform)
    d_theta = wrap_angle(pose[2] - means[..., 2])
    log_theta = _log_normal(d_theta, 0.0, scales.table_theta)
    offset = CORNER_SIGNS * table_size[:2] / 2  # [c, 2]
    rotated = rotation(pose[2]) @ offset.T  # [2, c]
    centre_mean = board.leg_pose[:, None, :2] - rotated.T[None]  # [M, c, 2]
    log_xy = jnp.sum(_log_normal(pose[:2], centre_mean, scales.table_xy), -1)  # [M, c]
    log_data = jax.nn.logsumexp(log_p + log_theta + log_xy[:, :, None])
    mixed = jnp.logaddexp(jnp.log1p(-jnp.minimum(weight, 1 - 1e-12)) + log_data, jnp.log(weight) + _log_uniform(pose, domain))
    return jnp.where(jnp.any(orphan), mixed, _log_uniform(pose, domain))


# ------------------------------------------------------------------ random walks
def walk(key, pose, sigma_xy, sigma_theta, candidates=None):
    """Symmetric pose move: a Gaussian step, or a uniform jump among candidates."""
    if candidates is not None:
        return candidates[jax.random.randint(key, (), 0, candidates.shape[0])]
    step = jax.random.normal(key, (3,)) * jnp.array([sigma_xy, sigma_xy, sigma_theta])
    return _wrap_pose(pose + step)
