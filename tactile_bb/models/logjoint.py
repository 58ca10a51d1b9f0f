"""Factor potentials and the log-joint of a blackboard (paper eqs. 7-29).

    log P = sum_T [log c_T + log delta3 + m_T log eps_a + clash_T log eps_c]
          + sum_L [log delta3 + log(c_L + [parent] alpha exp(-Delta_TL))]
          + sum_S log(c_S + sum_L alpha_S exp(-Delta_LS))
          + (#overlapping table pairs + #overlapping leg pairs) log eps_o

The per-hypothesis ``log delta3`` turns each pose density into a probability of a
small pose box (eq. 28). ``m_T`` counts the corners of table T with no leg,
``clash_T`` the pairs of legs of T at the same corner (eqs. 24-26). A leg's corner is
part of its identity (the sampler chooses it), so ``Delta_TL`` of eq. 10 is taken at
that corner; the paper's minimum over corners is the best such choice.

The target is a density over the quotient of pose space by the objects' symmetries
(``tactile_bb.models.board``): a leg heading and that heading plus a quarter turn, or
a table heading and that heading plus a half turn with its corners relabelled, are
one hypothesis, and every factor here is invariant under both maps (eq. 10 compares
headings modulo a quarter turn; eq. 12 takes the nearest side). A flat prior such as
``c_L delta3`` thus gives a leg a mass over ``[-pi/4, pi/4)``, one copy, not four.

Everything here is pure and traceable; ``evaluate_log_joint`` is the checked, jitted
entry point that batches over leading axes.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from tactile_bb.geometry import rect_corners, rects_overlap, square_perimeter_distances, wrap_angle
from tactile_bb.models.board import (Board, LegRow, Shapelets, TableRow, leg_row, parent_row, table_row, validate_board,
                                     validate_shapelets)
from tactile_bb.parallel import shard_batch
from tactile_bb.params import ModelParams

_QUARTER = jnp.pi / 2


# --------------------------------------------------------------------------- factors
def delta_table_leg(params: ModelParams, table: TableRow, leg: LegRow) -> Float[Array, ""]:
    """Delta_TL of eq. 10 at the leg's own corner (dimensionless)."""
    corner = rect_corners(table.pose, table.size[0], table.size[1])[jnp.clip(leg.corner, 0, 3)]
    return (
        ((corner[0] - leg.pose[0]) ** 2 + (corner[1] - leg.pose[1]) ** 2) / params.sigma_p**2
        + (wrap_angle(table.pose[2] - leg.pose[2], _QUARTER) / params.sigma_theta) ** 2
        + ((table.size[2] - leg.width) / params.sigma_w) ** 2
        + ((table.texture - leg.texture) / params.sigma_tau) ** 2
    )


def report_spreads(params: ModelParams, sigma: Float[Array, "*n 2"] | None):
    """``(sigma_r, sigma_theta, log alpha_S)`` of shapelets whose own spreads are
    ``sigma`` (the model's where ``None``). A report's normaliser alpha_S scales as
    1 / (sigma_r sigma_theta), as the Gaussian's it stands for: a vaguer report is a
    wider, lower bump, and weighs a leg's pose less."""
    if sigma is None:
        return params.sigma_r, params.sigma_theta, jnp.log(params.alpha_S)
    sigma_r, sigma_theta = sigma[..., 0], sigma[..., 1]
    log_alpha = jnp.log(params.alpha_S) + jnp.log(params.sigma_r * params.sigma_theta) - jnp.log(sigma_r * sigma_theta)
    return sigma_r, sigma_theta, log_alpha


def delta_leg_shapelet(
    params: ModelParams, leg: LegRow, xy: Float[Array, "*n 2"], theta: Float[Array, "*n"], texture: Float[Array, "*n"],
    sigma: Float[Array, "*n 2"] | None = None,
) -> Float[Array, "*n"]:
    """Delta_LS of eq. 12 for one or many shapelets: perimeter distance, nearest-side
    normal angle, texture; over the reports' own spreads ``sigma`` where given."""
    sigma_r, sigma_theta, _ = report_spreads(params, sigma)
    r, side = square_perimeter_distances(xy[..., 0], xy[..., 1], leg.pose, leg.width)
    angle_error = wrap_angle(theta - leg.pose[2] - side * _QUARTER)
    return (r / sigma_r) ** 2 + (angle_error / sigma_theta) ** 2 + ((leg.texture - texture) / params.sigma_tau) ** 2


def leg_log_prior(params: ModelParams, board: Board, leg: LegRow) -> Float[Array, ""]:
    """``log delta3 + log p(L | pa(L))`` of an active leg (eqs. 8-9, 13, 16); 0 if inactive."""
    k = jnp.clip(leg.parent, 0, board.max_tables - 1)
    has_parent = (leg.parent >= 0) & board.table_active[k]
    log_cause = jnp.log(params.alpha) - delta_table_leg(params, parent_row(board, k), leg)
    log_p = jnp.where(has_parent, jnp.logaddexp(jnp.log(params.c_L), log_cause), jnp.log(params.c_L))
    return jnp.where(leg.active, jnp.log(params.delta3) + log_p, 0.0)


def leg_shapelet_log_terms(params: ModelParams, shapelets: Shapelets, leg: LegRow) -> Float[Array, " S"]:
    """``log(alpha_S) - Delta_LS`` for every shapelet; -inf where the leg is inactive."""
    delta = delta_leg_shapelet(params, leg, shapelets.xy, shapelets.theta, shapelets.texture, shapelets.sigma)
    return jnp.where(leg.active, report_spreads(params, shapelets.sigma)[2] - delta, -jnp.inf)


def table_log_terms(params: ModelParams, table: TableRow, corner_counts: Int[Array, "4"]) -> Float[Array, ""]:
    """``log c_T + log delta3`` plus missing-leg and corner-clash penalties; 0 if inactive."""
    missing = jnp.sum(corner_counts == 0)
    clashes = jnp.sum(corner_counts * (corner_counts - 1) // 2)
    value = (
        jnp.log(params.c_T) + jnp.log(params.delta3)
        + missing * jnp.log(params.eps_a) + clashes * jnp.log(params.eps_c)
    )
    return jnp.where(table.active, value, 0.0)


def leg_corner_contribution(leg: LegRow, k) -> Int[Array, "4"]:
    """One-hot of the corner this leg occupies at table slot ``k`` (zeros otherwise)."""
    mine = leg.active & (leg.parent == k)
    return jnp.where(mine, jax.nn.one_hot(jnp.clip(leg.corner, 0, 3), 4, dtype=jnp.int32), 0)


def corner_counts(board: Board, k) -> Int[Array, "4"]:
    """Number of active legs of table slot ``k`` at each of its four corners."""
    mine = board.leg_active & (board.leg_parent == k)
    return jnp.sum(jnp.where(mine[:, None], jax.nn.one_hot(jnp.clip(board.leg_corner, 0, 3), 4, dtype=jnp.int32), 0), 0)


def table_extent(size: Float[Array, "3"]) -> Float[Array, "2"]:
    """Footprint of a table: its leg-centre rectangle grown by one leg width."""
    return size[:2] + size[2]


def leg_overlap_counts(board: Board, legs: LegRow, exclude) -> Int[Array, " N"]:
    """For each of ``N`` stacked legs, how many active legs other than slot ``exclude`` overlap it.

    Separating axes specialised to squares, written over the board's columns: the
    board's headings become cosines once, shared by all ``N`` queries, because
    trigonometry and gathers dominate the cost of a local change.
    """
    x, y, heading = board.leg_pose[:, 0], board.leg_pose[:, 1], board.leg_pose[:, 2]
    cos_b, sin_b = jnp.cos(heading), jnp.sin(heading)
    half_b = board.leg_width / 2

    def count(leg, skip):
        cos_a, sin_a = jnp.cos(leg.pose[2]), jnp.sin(leg.pose[2])
        half_a = leg.width / 2
        # A square's projection radius on any axis at relative angle phi is
        # half * (|cos phi| + |sin phi|).
        spread = jnp.abs(cos_a * cos_b + sin_a * sin_b) + jnp.abs(cos_a * sin_b - sin_a * cos_b)
        dx, dy = x - leg.pose[0], y - leg.pose[1]
        reach_a, reach_b = half_a + spread * half_b, half_b + spread * half_a
        hit = ((jnp.abs(cos_a * dx + sin_a * dy) < reach_a) & (jnp.abs(cos_a * dy - sin_a * dx) < reach_a)
               & (jnp.abs(cos_b * dx + sin_b * dy) < reach_b) & (jnp.abs(cos_b * dy - sin_b * dx) < reach_b))
        others = board.leg_active & (jnp.arange(board.max_legs) != skip)
        return jnp.where(leg.active, jnp.sum(hit & others), 0)

    return jax.vmap(count)(legs, jnp.broadcast_to(exclude, legs.active.shape))


def leg_overlap_count(board: Board, leg: LegRow, exclude) -> Int[Array, ""]:
    """How many active legs other than slot ``exclude`` overlap ``leg``."""
    return leg_overlap_counts(board, jax.tree.map(lambda x: x[None], leg), exclude)[0]


def table_overlap_count(board: Board, table: TableRow, exclude) -> Int[Array, ""]:
    """How many active tables other than slot ``exclude`` overlap ``table``."""
    hits = jax.vmap(lambda p, s: rects_overlap(table.pose, table_extent(table.size), p, table_extent(s)))(
        board.table_pose, board.table_size
    )
    others = board.table_active & (jnp.arange(board.max_tables) != exclude)
    return jnp.where(table.active, jnp.sum(hits & others), 0)


# --------------------------------------------------------------------------- full
class LogJointTerms(eqx.Module):
    """The log-joint split by factor group (all scalars, nats)."""

    tables: Float[Array, ""]
    legs: Float[Array, ""]
    shapelets: Float[Array, ""]
    overlaps: Float[Array, ""]

    @property
    def total(self) -> Float[Array, ""]:
        return self.tables + self.legs + self.shapelets + self.overlaps


def shapelet_log_likelihood(params: ModelParams, board: Board, shapelets: Shapelets) -> Float[Array, " S"]:
    """``log(c_S + sum_L alpha_S exp(-Delta_LS))`` per shapelet (noisy-OR, eqs. 16-21)."""
    legs = jax.vmap(lambda j: leg_row(board, j))(jnp.arange(board.max_legs))
    terms = jax.vmap(lambda leg: leg_shapelet_log_terms(params, shapelets, leg))(legs)  # [M, S]
    null = jnp.broadcast_to(jnp.log(params.c_S), (1, shapelets.capacity))
    return jnp.where(shapelets.mask, jax.nn.logsumexp(jnp.concatenate([null, terms], 0), axis=0), 0.0)


def log_joint_terms(params: ModelParams, board: Board, shapelets: Shapelets) -> LogJointTerms:
    """Every factor of the log-joint, grouped (pure, vmappable)."""
    K, M = board.max_tables, board.max_legs
    tables = jax.vmap(lambda k: table_row(board, k))(jnp.arange(K))
    legs = jax.vmap(lambda j: leg_row(board, j))(jnp.arange(M))
    counts = jax.vmap(lambda k: corner_counts(board, k))(jnp.arange(K))
    table_part = jnp.sum(jax.vmap(lambda t, c: table_log_terms(params, t, c))(tables, counts))
    leg_part = jnp.sum(jax.vmap(lambda leg: leg_log_prior(params, board, leg))(legs))
    shapelet_part = jnp.sum(shapelet_log_likelihood(params, board, shapelets))
    # Each overlapping pair is seen from both ends.
    table_pairs = jnp.sum(jax.vmap(lambda t, k: table_overlap_count(board, t, k))(tables, jnp.arange(K))) // 2
    leg_pairs = jnp.sum(leg_overlap_counts(board, legs, jnp.arange(M))) // 2
    overlaps = (table_pairs + leg_pairs) * jnp.log(params.eps_o)
    return LogJointTerms(table_part, leg_part, shapelet_part, overlaps)


def log_joint(params: ModelParams, board: Board, shapelets: Shapelets) -> Float[Array, ""]:
    """The log of the unnormalised joint P({x}) of eq. 26 (pure, vmappable; nats)."""
    return log_joint_terms(params, board, shapelets).total


@jax.jit
def _log_joint_batched(params, board, shapelets):
    batch_ndim = board.table_pose.ndim - 2
    fn = log_joint
    for _ in range(batch_ndim):
        fn = jax.vmap(fn, in_axes=(None, 0, 0))
    return fn(params, board, shapelets)


def evaluate_log_joint(params: ModelParams, board: Board, shapelets: Shapelets) -> Float[Array, "..."]:
    """Checked, jitted log-joint of one board or a batch ``[..., K]`` of boards.

    ``shapelets`` must carry the same leading batch shape as ``board``.
    """
    validate_board(board)
    validate_shapelets(shapelets)
    batch = board.table_pose.shape[:-2]
    if shapelets.xy.shape[:-2] != batch:
        raise ValueError(f"shapelets batch shape {shapelets.xy.shape[:-2]} does not match board batch shape {batch}")
    if batch:
        board, shapelets = shard_batch((board, shapelets))
    return _log_joint_batched(params, board, shapelets)


# --------------------------------------------------------------------------- local
def shapelet_cause_sums(params: ModelParams, board: Board, shapelets: Shapelets) -> Float[Array, " S"]:
    """Cache of ``c_S + sum_L alpha_S exp(-Delta_LS)`` per shapelet (linear scale)."""
    return jnp.exp(shapelet_log_likelihood(params, board, shapelets)) * shapelets.mask + (~shapelets.mask) * params.c_S


def delta_leg(
    params: ModelParams,
    board: Board,
    shapelets: Shapelets,
    cause_sums: Float[Array, " S"],
    j,
    new: LegRow,
) -> tuple[Float[Array, ""], Float[Array, " S"]]:
    """Change in log-joint when leg slot ``j`` becomes ``new`` (birth, death, move, re-parent).

    Only the leg's Markov blanket is visited: its prior, its parents' corner
    penalties, its overlaps and the cached shapelet sums, O(S + M). Returns the delta
    and the updated ``cause_sums``.
    """
    old = leg_row(board, j)
    old_terms = leg_shapelet_log_terms(params, shapelets, old)
    new_terms = leg_shapelet_log_terms(params, shapelets, new)
    # Clamp at the null floor: subtracting cached contributions may drift below it.
    new_sums = jnp.maximum(cause_sums - jnp.exp(old_terms) + jnp.exp(new_terms), params.c_S)
    d_shapelets = jnp.sum(jnp.where(shapelets.mask, jnp.log(new_sums / cause_sums), 0.0))  # one log per shapelet
    return delta_leg_structure(params, board, j, new) + d_shapelets, new_sums


def delta_leg_structure(params: ModelParams, board: Board, j, new: LegRow) -> Float[Array, ""]:
    """The part of `delta_leg` that no shapelet enters: the leg's prior, its overlaps
    and its parents' corner penalties (O(M))."""
    old = leg_row(board, j)
    d_prior = leg_log_prior(params, board, new) - leg_log_prior(params, board, old)
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), new, old)
    new_hits, old_hits = leg_overlap_counts(board, both, j)
    d_overlap = (new_hits - old_hits) * jnp.log(params.eps_o)

    # Only the counts at the leg's old and new corners change: a removal from a corner
    # holding n legs frees it when n == 1 and ends n - 1 clashes; an addition to a
    # corner holding n fills it when n == 0 and starts n clashes.
    def corner_count(k, c):
        return jnp.sum(board.leg_active & (board.leg_parent == k) & (board.leg_corner == c))

    def parent_table(leg):
        k = jnp.clip(leg.parent, 0, board.max_tables - 1)
        return jnp.where(leg.active & (leg.parent >= 0) & board.table_active[k], leg.parent, -1)

    k_old, k_new = parent_table(old), parent_table(new)
    n_old = corner_count(k_old, old.corner)
    n_new = corner_count(k_new, new.corner) - ((k_new == k_old) & (new.corner == old.corner) & (k_old >= 0))
    log_eps_a, log_eps_c = jnp.log(params.eps_a), jnp.log(params.eps_c)
    removal = jnp.where(k_old >= 0, jnp.where(n_old == 1, log_eps_a, 0.0) - (n_old - 1) * log_eps_c, 0.0)
    addition = jnp.where(k_new >= 0, jnp.where(n_new == 0, -log_eps_a, 0.0) + n_new * log_eps_c, 0.0)
    d_tables = removal + addition
    return d_prior + d_overlap + d_tables


def _child_log_priors(params: ModelParams, board: Board, table: TableRow, k, parent, corner) -> Float[Array, " M"]:
    """``log p(L | pa(L))`` of every leg whose parent is slot ``k`` (holding ``table``) or
    none: `leg_log_prior` over the board's columns, the table's corners computed once
    (a vmap of `leg_log_prior` with the table unbatched measured 2.7x slower)."""
    corners = rect_corners(table.pose, table.size[0], table.size[1])  # [4, 2]
    index = jnp.clip(corner, 0, 3)
    x, y, heading = board.leg_pose[:, 0], board.leg_pose[:, 1], board.leg_pose[:, 2]
    delta = (
        ((corners[index, 0] - x) ** 2 + (corners[index, 1] - y) ** 2) / params.sigma_p**2
        + (wrap_angle(table.pose[2] - heading, _QUARTER) / params.sigma_theta) ** 2
        + ((table.size[2] - board.leg_width) / params.sigma_w) ** 2
        + ((table.texture - board.leg_texture) / params.sigma_tau) ** 2
    )
    has_parent = (parent == k) & table.active
    log_cause = jnp.log(params.alpha) - delta
    return jnp.where(has_parent, jnp.logaddexp(jnp.log(params.c_L), log_cause), jnp.log(params.c_L))


def delta_table(
    params: ModelParams,
    board: Board,
    k,
    new: TableRow,
    new_leg_parent: Int[Array, " M"],
    new_leg_corner: Int[Array, " M"],
) -> Float[Array, ""]:
    """Change in log-joint when table slot ``k`` becomes ``new`` and legs re-point.

    Legs may only re-point between the null cause (-1) and ``k`` (a table born with
    its legs, a table dying and orphaning them, or a table moving with them); leg
    poses and shapelets are untouched, so the cost is O(K + M).
    """
    old = table_row(board, k)
    repointed = eqx.tree_at(lambda b: (b.leg_parent, b.leg_corner), board, (new_leg_parent, new_leg_corner))
    new_counts = corner_counts(repointed, k)
    d_self = table_log_terms(params, new, new_counts) - table_log_terms(params, old, corner_counts(board, k))
    d_overlap = (table_overlap_count(board, new, k) - table_overlap_count(board, old, k)) * jnp.log(params.eps_o)
    touched = board.leg_active & ((board.leg_parent == k) | (new_leg_parent == k))
    d_legs = jnp.sum(jnp.where(touched, _child_log_priors(params, board, new, k, new_leg_parent, new_leg_corner)
                               - _child_log_priors(params, board, old, k, board.leg_parent, board.leg_corner), 0.0))
    return d_self + d_overlap + d_legs
