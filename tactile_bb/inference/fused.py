"""Reversible-jump sampling of the arena's board (``tactile_bb.models.arena``): the
blackboard's moves plus wall-piece births, deaths and walks, a swap of a lone leg for
a wall piece on its face (and back), and size moves, each touching only its Markov
blanket, under parallel tempering.

Cost. A leg or wall move reads the shapelets of the 3 x 3 grid cells around it (at
most 9 C for cell capacity C) and the board's columns (O(M + K + W)); a table move
reads no shapelet. No move reads all S shapelets, so a step's cost stays flat as
the trajectory grows; the cached cause sums are written back at the block's indices
only. After the record in which a multiple of ``refresh_every`` steps is passed the
caches are recomputed exactly from each object's block, O((M + W) 9 C + S) per chain
(the only O(S) part: one log per shapelet), and once at the start of every run
(against the run's data); a run's final states keep the caches its moves updated.

The proposals are the blackboard's (``tactile_bb.inference.proposals``) where they
read no shapelet; the shapelet-driven ones (orphan legs, wall pieces) use kernels of
bounded support, so that their densities, sums over the shapelets of one block
normalised by the global count, are exact. The chains target
``P_arena(board)^beta``; the table proposals are the blackboard's own, with their
densities in the acceptance, so the target is the model's.

Incremental use: ``init_fused`` takes a previous run's states, so the map after pose
k starts the chains of the map after pose k + 1 (the caches are recomputed against
the new data).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from tactile_bb.exported import exported_jit
from tactile_bb.geometry import wrap_angle
from tactile_bb.inference import blackboard as bb
from tactile_bb.inference import moves
from tactile_bb.inference import proposals as Q
from tactile_bb.inference import sizes
from tactile_bb.inference.sizes import class_prior_delta
from tactile_bb.inference.diagnostics import acceptance_rates
from tactile_bb.inference.tempering import rung_of_state, swap_rungs
from tactile_bb.models import Board, LegRow, TableRow, canonical_board, delta_leg_structure, leg_row, table_row
from tactile_bb.models.arena import (ArenaBoard, ArenaData, ArenaModel, BlockChange, arena_log_joint, block_shapelets,
                                     delta_leg_local, delta_swap_local,
                                     delta_wall_local, leg_links_local, local_cause_sums,
                                     table_wall_conflicts)

MOVES = ("leg_birth_death", "child_birth_death", "table_birth_death", "reparent", "leg_walk", "table_walk",
         "wall_birth_death", "wall_walk", "table_resize", "leg_resize", "leg_wall_swap")
NUM_MOVES = len(MOVES)
_TRUNC = 3.0  # shapelet-driven kernels end at three spreads: their densities stay local
_QUARTER = math.pi / 2


class FusedConfig(eqx.Module):
    """Static settings of the arena sampler: the blackboard's (``base``), the wall
    proposals' spreads and the leg-wall swap's (dm, rad): its piece lies within
    ``swap_along`` of the leg's face along it, a truncated normal ``swap_normal_xy``
    off it, and faces a side of the leg give or take ``swap_theta``."""

    base: bb.SamplerConfig = eqx.field(static=True, default=bb.SamplerConfig())
    move_probs: tuple[float, ...] = eqx.field(static=True,
                                              default=(0.15, 0.1, 0.13, 0.06, 0.13, 0.1, 0.13, 0.14, 0.07, 0.05, 0.04))
    wall_normal_xy: float = eqx.field(static=True, default=0.05)
    wall_theta: float = eqx.field(static=True, default=0.05)
    wall_walk_xy: float = eqx.field(static=True, default=0.05)
    wall_walk_theta: float = eqx.field(static=True, default=0.03)
    swap_along: float = eqx.field(static=True, default=0.3)
    swap_normal_xy: float = eqx.field(static=True, default=0.05)
    swap_theta: float = eqx.field(static=True, default=0.05)
    refresh_every: int = eqx.field(static=True, default=500)

    def __check_init__(self):
        if len(self.move_probs) != NUM_MOVES or min(self.move_probs) < 0 or sum(self.move_probs) <= 0:
            raise ValueError(f"move_probs must be {NUM_MOVES} non-negative weights, got {self.move_probs!r}")
        if self.refresh_every < 1:
            raise ValueError(f"refresh_every must be >= 1, got {self.refresh_every}")

    def for_model(self, model: ArenaModel) -> "FusedConfig":
        """The move weights with the wall moves off when the model has no walls, the
        size move off when its tables have one size, and the leg-width move when its
        legs have one width."""
        off = set() if model.walls else {6, 7, 10}
        classes = model.table_classes
        if classes is None or classes.num_classes < 2:
            off.add(8)
        if classes is None or classes.num_leg_widths < 2:
            off.add(9)
        if not off:
            return self
        probs = tuple(0.0 if i in off else p for i, p in enumerate(self.move_probs))
        return dataclasses.replace(self, move_probs=probs)


class FusedProblem(bb.BoardProblem):
    """The model and the data; ``params``/``domain`` let the blackboard's table moves
    read it as their problem."""

    model: ArenaModel
    data: ArenaData
    table_candidates = None
    leg_candidates = None

    @property
    def params(self):
        return self.model.params

    @property
    def domain(self):
        return self.data.domain

    @property
    def table_classes(self):
        return self.model.table_classes


class FusedState(bb.BoardChain):
    """One chain of the arena board, with its caches."""

    board: Board
    wall_pose: Float[Array, "*batch W 3"]
    wall_active: Bool[Array, "*batch W"]
    cause_sums: Float[Array, "*batch S"]
    leg_linked: Bool[Array, "*batch M"]
    log_joint: Float[Array, "*batch"]

    @property
    def arena_board(self) -> ArenaBoard:
        return ArenaBoard(self.board, self.wall_pose, self.wall_active)


class FusedVerdict(eqx.Module):
    """What one move writes: at most a leg row, a table row and a wall row (slot =
    capacity: no write), the leg-parent columns, the block's cause sums and caches."""

    leg_slot: Int[Array, ""]
    leg: LegRow
    table_slot: Int[Array, ""]
    table: TableRow
    leg_parent: Int[Array, " M"]
    leg_corner: Int[Array, " M"]
    wall_slot: Int[Array, ""]
    wall_pose: Float[Array, "3"]
    wall_active: Bool[Array, ""]
    change: BlockChange
    leg_linked: Bool[Array, " M"]
    log_joint: Float[Array, ""]


def _block_size(problem: FusedProblem) -> int:
    return 9 * problem.data.grid.cells.shape[2]


def _no_change(problem: FusedProblem, dtype) -> BlockChange:
    B = _block_size(problem)
    return BlockChange(jnp.full(B, -1, jnp.int32), jnp.zeros(B, dtype))


def apply_verdicts(states: FusedState, verdicts: FusedVerdict) -> FusedState:
    """A flat batch of chains ``[N]`` after their verdicts: row writes per chain, and
    one scatter of every chain's block into the flattened cause sums (a scatter
    batched over chains lowered to a loop over all N S sums: O(S) per step)."""
    def rows(state, verdict):
        inner = bb.ChainState(state.board, state.cause_sums, state.leg_linked, state.log_joint, state.board,
                              state.log_joint)
        as_bb = bb.Verdict(verdict.leg_slot, verdict.leg, verdict.table_slot, verdict.table, verdict.leg_parent,
                           verdict.leg_corner, state.cause_sums, verdict.leg_linked, verdict.log_joint)
        w = verdict.wall_slot
        return (bb.apply_verdict(inner, as_bb).board, state.wall_pose.at[w].set(verdict.wall_pose, mode="drop"),
                state.wall_active.at[w].set(verdict.wall_active, mode="drop"))

    board, wall_pose, wall_active = jax.vmap(rows)(states, verdicts)
    N, S = states.cause_sums.shape
    index = verdicts.change.index  # [N, B]
    flat = jnp.where(index >= 0, jnp.arange(N)[:, None] * S + index, N * S).reshape(-1)
    sums = states.cause_sums.reshape(-1).at[flat].set(verdicts.change.sums.reshape(-1), mode="drop").reshape(N, S)
    return FusedState(board, wall_pose, wall_active, sums, verdicts.leg_linked, verdicts.log_joint)


def _from_bb(problem, state: FusedState, verdict: bb.Verdict) -> FusedVerdict:
    """A table move's verdict (no shapelet or wall changes)."""
    W = state.wall_pose.shape[0]
    return FusedVerdict(verdict.leg_slot, verdict.leg, verdict.table_slot, verdict.table, verdict.leg_parent,
                        verdict.leg_corner, jnp.int32(W), state.wall_pose[0], jnp.asarray(False),
                        _no_change(problem, state.cause_sums.dtype), verdict.leg_linked, verdict.log_joint)


class FusedDraft(eqx.Module):
    """A blackboard draft with the wall piece a wall move writes in ``wall_slot`` (for
    a wall move also ``base.slot``; a leg-wall swap writes the leg in ``base.slot``)."""

    base: bb.Draft
    wall_slot: Int[Array, ""]
    wall_pose: Float[Array, "3"]
    wall_active: Bool[Array, ""]


def _no_wall(state: FusedState, draft: bb.Draft) -> FusedDraft:
    return FusedDraft(draft, jnp.int32(state.wall_pose.shape[0]), state.wall_pose[0], jnp.asarray(False))


def evaluate_leg(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A leg draft's verdict by the arena's local delta (the block around the leg)."""
    model, data, board, base, draft = problem.model, problem.data, state.board, config.base, fused.base
    j, new_row = draft.slot, draft.leg
    valid = draft.valid & (~new_row.active | Q.in_domain(new_row.pose, data.domain))
    d_local, change, covered = delta_leg_local(model, data, board, state.cause_sums, j, new_row, state.wall_pose,
                                               state.wall_active)
    delta = delta_leg_structure(model.params, board, j, new_row) + d_local + sizes.leg_prior_delta(problem, board, j,
                                                                                                  new_row)
    links, supported = bb.leg_move_support(base, board, state.leg_linked, j, new_row,
                                           leg_links_local(model, data, new_row, base.link_delta))
    valid = valid & covered & supported
    accept = bb._accept(key, draft.log_ratio_q, delta, beta, valid, base)
    W = state.wall_pose.shape[0]
    verdict = FusedVerdict(
        jnp.where(accept, j, board.max_legs), new_row, jnp.int32(board.max_tables), table_row(board, 0),
        board.leg_parent, board.leg_corner, jnp.int32(W), state.wall_pose[0], jnp.asarray(False),
        BlockChange(jnp.where(accept, change.index, -1), change.sums),
        jnp.where(accept, links, state.leg_linked), state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, bb.MoveInfo(draft.move, accept, valid, draft.overflow)


# ------------------------------------------------------------------ shapelet-driven draws
def _log_trunc_normal(x, sigma):
    """Log density of a normal of spread ``sigma`` truncated to ``|x| <= 3 sigma``."""
    mass = math.erf(_TRUNC / math.sqrt(2))
    inside = jnp.abs(x) <= _TRUNC * sigma
    return jnp.where(inside, -0.5 * (x / sigma) ** 2 - jnp.log(sigma) - 0.5 * math.log(2 * math.pi) - math.log(mass), -jnp.inf)


def _pick_shapelet(key, data: ArenaData):
    slot = Q.below(key, data.count, data.active_index.shape[0])
    return data.active_index[slot]


def _log_mixture(log_per, valid, count, weight, log_uniform):
    """``(1 - w) / count * sum(exp(log_per)) + w * uniform`` (uniform alone with no data)."""
    log_data = jax.nn.logsumexp(jnp.where(valid, log_per, -jnp.inf)) - jnp.log(jnp.maximum(count, 1))
    mixed = jnp.logaddexp(math.log1p(-weight) + log_data, math.log(weight) + log_uniform)
    return jnp.where(count > 0, mixed, log_uniform)


def sample_orphan_leg(key, problem: FusedProblem, scales: Q.ProposalScales, width=None):
    """A leg of ``width`` (the model's by default) behind a uniformly chosen shapelet,
    offset by truncated normals (or, with weight ``uniform_weight``, uniform over the
    domain and a quarter turn)."""
    data = problem.data
    width = problem.params.leg_width if width is None else width
    k_pick, k_noise, k_theta, k_mix, k_uniform = jax.random.split(key, 5)
    s = _pick_shapelet(k_pick, data)
    sh = data.shapelets
    normal = jnp.stack([jnp.cos(sh.theta[s]), jnp.sin(sh.theta[s])])
    centre = sh.xy[s] - 0.5 * width * normal
    dtype = sh.xy.dtype
    xy = centre + scales.birth_xy * jax.random.truncated_normal(k_noise, -_TRUNC, _TRUNC, (2,), dtype)
    theta = wrap_angle(sh.theta[s] + scales.birth_theta * jax.random.normal(k_theta, (), dtype), math.pi / 2)
    use_uniform = jax.random.bernoulli(k_mix, scales.uniform_weight) | (data.count == 0)
    return jnp.where(use_uniform, Q._sample_uniform(k_uniform, data.domain, math.pi / 2), jnp.concatenate([xy, theta[None]]))


def log_q_orphan_leg(pose, problem: FusedProblem, scales: Q.ProposalScales, width=None):
    """Log density of ``sample_orphan_leg`` at ``pose``: the shapelets of the block around it."""
    data = problem.data
    width = problem.params.leg_width if width is None else width
    _, safe, valid = block_shapelets(data, pose[:2])
    sh = data.shapelets
    theta = sh.theta[safe]
    cx = sh.xy[safe, 0] - 0.5 * width * jnp.cos(theta)
    cy = sh.xy[safe, 1] - 0.5 * width * jnp.sin(theta)
    per = (_log_trunc_normal(pose[0] - cx, scales.birth_xy) + _log_trunc_normal(pose[1] - cy, scales.birth_xy)
           + Q.log_wrapped_normal(pose[2] - theta, scales.birth_theta, math.pi / 2))
    return _log_mixture(per, valid, data.count, scales.uniform_weight, Q._log_uniform(pose, data.domain, math.pi / 2))


def _wall_half_span(model: ArenaModel) -> float:
    return 0.5 * model.wall_length - 0.1


def sample_wall(key, problem: FusedProblem, config: FusedConfig):
    """A wall piece through a uniformly chosen shapelet: facing its normal, its centre
    a truncated normal off the surface and uniform along it (or uniform, weight
    ``uniform_weight``)."""
    data, model = problem.data, problem.model
    k_pick, k_off, k_along, k_theta, k_mix, k_uniform = jax.random.split(key, 6)
    s = _pick_shapelet(k_pick, data)
    sh = data.shapelets
    dtype = sh.xy.dtype
    n = jnp.stack([jnp.cos(sh.theta[s]), jnp.sin(sh.theta[s])])
    t = jnp.stack([-n[1], n[0]])
    a = config.wall_normal_xy * jax.random.truncated_normal(k_off, -_TRUNC, _TRUNC, (), dtype)
    span = _wall_half_span(model)
    b = jax.random.uniform(k_along, (), dtype, -span, span)
    theta = wrap_angle(sh.theta[s] + config.wall_theta * jax.random.normal(k_theta, (), dtype))
    data_pose = jnp.concatenate([sh.xy[s] + a * n + b * t, theta[None]])
    weight = config.base.scales.uniform_weight
    use_uniform = jax.random.bernoulli(k_mix, weight) | (data.count == 0)
    return jnp.where(use_uniform, Q._sample_uniform(k_uniform, data.domain, 2 * math.pi), data_pose)


def log_q_wall(pose, problem: FusedProblem, config: FusedConfig):
    data, model = problem.data, problem.model
    _, safe, valid = block_shapelets(data, pose[:2])
    sh = data.shapelets
    theta = sh.theta[safe]
    nx, ny = jnp.cos(theta), jnp.sin(theta)
    dx, dy = pose[0] - sh.xy[safe, 0], pose[1] - sh.xy[safe, 1]
    a, b = nx * dx + ny * dy, nx * dy - ny * dx
    span = _wall_half_span(model)
    per = (_log_trunc_normal(a, config.wall_normal_xy) + jnp.where(jnp.abs(b) <= span, -math.log(2 * span), -jnp.inf)
           + Q.log_wrapped_normal(pose[2] - theta, config.wall_theta, 2 * math.pi))
    weight = config.base.scales.uniform_weight
    return _log_mixture(per, valid, data.count, weight, Q._log_uniform(pose, data.domain, 2 * math.pi))


def draw_leg_birth_death(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """An orphan leg born behind a shapelet, paired with an orphan's death."""
    k_dir, k_pose, k_pick = jax.random.split(key, 3)
    base, board, params = config.base, state.board, problem.params
    orphans = bb._orphans(board)
    birth = jax.random.bernoulli(k_dir)
    free, full = bb._first_free(board.leg_active)
    victim, count = Q.choose(k_pick, orphans)
    width, log_q_width = moves.leg_width_draw(jax.random.fold_in(k_dir, 1), problem, board, birth, victim)
    pose = jnp.where(birth, sample_orphan_leg(k_pose, problem, base.scales, width), board.leg_pose[victim])
    log_q = log_q_orphan_leg(pose, problem, base.scales, width) + log_q_width
    ratio = jnp.where(birth, -jnp.log(count + 1.0) - log_q, log_q + jnp.log(jnp.maximum(count, 1.0)))
    valid = jnp.where(birth, ~full, count > 0)
    row = moves._with_width(bb._new_leg(params, pose, -1, -1, birth), width)
    return _no_wall(state, bb.leg_draft(board, jnp.where(birth, free, victim), row, ratio, valid, 0,
                                        overflow=birth & full))


def evaluate_wall(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A wall draft's verdict by the local delta of the blocks around the piece."""
    model, data, base, draft = problem.model, problem.data, config.base, fused.base
    w, pose, active = draft.slot, fused.wall_pose, fused.wall_active
    valid = draft.valid & (~active | Q.in_domain(pose, data.domain))
    delta, change, covered, linked = delta_wall_local(model, data, state.arena_board, state.cause_sums, w, pose, active,
                                                      base.link_delta)
    valid = valid & covered & (~active | linked | (base.support == "full"))
    accept = bb._accept(key, draft.log_ratio_q, delta, beta, valid, base)
    board = state.board
    verdict = FusedVerdict(
        jnp.int32(board.max_legs), leg_row(board, 0), jnp.int32(board.max_tables), table_row(board, 0),
        board.leg_parent, board.leg_corner, jnp.where(accept, w, state.wall_pose.shape[0]), pose, active,
        BlockChange(jnp.where(accept, change.index, -1), change.sums), state.leg_linked,
        state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, bb.MoveInfo(draft.move, accept, valid, draft.overflow)


def _wall_draft(state: FusedState, w, pose, active, log_ratio_q, valid, move: int, overflow=False) -> FusedDraft:
    board = state.board
    base = bb.Draft(jnp.asarray(w, jnp.int32), leg_row(board, 0), table_row(board, 0), board.leg_parent,
                    board.leg_corner, jnp.asarray(log_ratio_q, board.leg_pose.dtype), jnp.asarray(valid),
                    jnp.int32(move), jnp.asarray(overflow))
    return FusedDraft(base, jnp.asarray(w, jnp.int32), pose, jnp.asarray(active))


def draw_wall_birth_death(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A wall piece born through a shapelet, paired with a piece's death."""
    k_dir, k_pose, k_pick = jax.random.split(key, 3)
    birth = jax.random.bernoulli(k_dir)
    free, full = bb._first_free(state.wall_active)
    victim, count = Q.choose(k_pick, state.wall_active)
    pose = jnp.where(birth, sample_wall(k_pose, problem, config), state.wall_pose[victim])
    log_q = log_q_wall(pose, problem, config)
    ratio = jnp.where(birth, -jnp.log(count + 1.0) - log_q, log_q + jnp.log(jnp.maximum(count, 1.0)))
    valid = jnp.where(birth, ~full, count > 0) & problem.model.walls
    return _wall_draft(state, jnp.where(birth, free, victim), pose, birth, ratio, valid, 6, overflow=birth & full)


def draw_wall_walk(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """Random walk of one wall piece (symmetric)."""
    k_wall, k_step = jax.random.split(key)
    w, count = Q.choose(k_wall, state.wall_active)
    pose = Q.walk(k_step, state.wall_pose[w], config.wall_walk_xy, config.wall_walk_theta)
    return _wall_draft(state, w, pose, True, jnp.zeros(()), count > 0, 7)


def _shared(draw):
    """A blackboard draw (it reads no shapelet) on the arena's board."""
    def run(key, state, problem, config: FusedConfig):
        return _no_wall(state, draw(key, state, problem, config.base))
    run.__name__ = draw.__name__
    return run


def _arena_table_delta(state: FusedState, problem: FusedProblem, k, new_row: TableRow, parent):
    """Change of the arena's own table factors when table slot ``k`` becomes
    ``new_row`` and the legs re-point to ``parent [M]``: the walls it crosses (O(W)),
    its class prior and its legs' width priors (O(M W))."""
    model, board = problem.model, state.board
    count = lambda pose, size, active: table_wall_conflicts(model, pose, size, active, state.wall_pose, state.wall_active)
    change = (count(new_row.pose, new_row.size, new_row.active)
              - count(board.table_pose[k], board.table_size[k], board.table_active[k]))
    return (change * jnp.log(model.params.eps_o) + class_prior_delta(problem, board, k, new_row)
            + sizes.table_prior_delta(problem, board, k, new_row, parent))


def evaluate_table(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A table draft's verdict: the blackboard's, plus the walls it crosses (no
    shapelet enters a table move)."""
    verdict, info = bb.evaluate_table(key, state, problem, beta, config.base, fused.base,
                                      extra_delta=_arena_table_delta)
    return _from_bb(problem, state, verdict), info


def draw_table_resize(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A table takes another size class (``tactile_bb.inference.sizes``)."""
    if problem.table_classes is None:  # the move's weight is zero then; its branch still compiles
        return _no_wall(state, bb.table_draft(state.board, jnp.int32(0), table_row(state.board, 0),
                                              state.board.leg_parent, state.board.leg_corner,
                                              jnp.zeros((), state.log_joint.dtype), jnp.asarray(False), 8))
    return _no_wall(state, sizes.draw_table_resize(key, state, problem, config.base, 8))


def draw_leg_resize(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A leg takes another leg width (``tactile_bb.inference.sizes``)."""
    if problem.table_classes is None:  # the move's weight is zero then; its branch still compiles
        return _no_wall(state, bb.leg_draft(state.board, jnp.int32(0), leg_row(state.board, 0),
                                            jnp.zeros((), state.log_joint.dtype), jnp.asarray(False), 9))
    return _no_wall(state, sizes.draw_leg_resize(key, state, problem, config.base, 9))


# ------------------------------------------------------------------ leg <-> wall piece
def swap_side_probabilities(problem: FusedProblem, leg: Float[Array, "3"], config: FusedConfig) -> Float[Array, "4"]:
    """How likely the swap puts the piece on each side ``k`` of a leg at ``leg``
    (normal ``h + k pi/2``): in proportion to ``0.1`` plus the reports within the cut
    radius whose normals lie within a few ``swap_theta`` of that side's (O(9 C))."""
    data = problem.data
    _, safe, valid = block_shapelets(data, leg[:2])
    sh = data.shapelets
    near = valid & (jnp.sum((sh.xy[safe] - leg[:2]) ** 2, -1) < problem.model.cut_radius**2)
    sides = leg[2] + _QUARTER * jnp.arange(4, dtype=leg.dtype)
    width = 3 * config.swap_theta + 0.1  # normals within about 3 spreads of noise, and a margin
    facing = jnp.abs(wrap_angle(sh.theta[safe][None] - sides[:, None])) < width  # [4, B]
    score = 0.1 + jnp.sum(facing & near[None], -1)
    return score / jnp.sum(score)


def log_swap_heading(problem: FusedProblem, leg, phi, config: FusedConfig) -> Float[Array, ""]:
    """Log density of the swap's piece heading ``phi`` given the leg ``leg``: a mixture
    over the leg's sides of normals of spread ``swap_theta``, wrapped to a turn."""
    sides = leg[2] + _QUARTER * jnp.arange(4, dtype=leg.dtype)
    per = jax.vmap(lambda side: Q.log_wrapped_normal(phi - side, config.swap_theta, 2 * math.pi))(sides)
    return jax.nn.logsumexp(jnp.log(swap_side_probabilities(problem, leg, config)) + per)


def draw_leg_wall_swap(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A lone leg traded for a wall piece on one of its faces, or a piece for a lone
    leg behind it: the jump between the two explanations of reports along a wall,
    which a death and a birth would make only through the board without either.

    Leg to piece: a uniformly chosen orphan leg; the piece faces one of the leg's four
    sides (``swap_side_probabilities``: the sides the leg's reports face), its heading
    off by a normal of spread ``swap_theta``, its centre
    at ``along ~ U(-swap_along, swap_along)`` and ``off`` (a truncated normal of
    spread ``swap_normal_xy``) from the middle of that face. Piece to leg: a uniformly
    chosen piece; a leg of a width drawn as a birth's, heading the piece's give or take
    the same normal (folded to a quarter turn), at the same offsets behind the piece.
    The offsets' densities agree both ways and cancel; the headings' are
    ``sum_k P(k | leg) N(phi - h - k pi/2)`` (wrapped) and ``WN_(pi/2)(h - phi)``. A
    trade of leg for piece has the log proposal ratio ``log n_orphans - log(n_pieces
    + 1) + log P(width) + WN_(pi/2)(h - phi) - log sum_k ...``, the trade back its
    negative."""
    k_dir, k_leg, k_wall, k_side, k_turn, k_along, k_off, k_width = jax.random.split(key, 8)
    board, params = state.board, problem.params
    dtype = board.leg_pose.dtype
    to_wall = jax.random.bernoulli(k_dir)
    j_old, num_orphans = Q.choose(k_leg, bb._orphans(board))
    w_old, num_walls = Q.choose(k_wall, state.wall_active)
    j_free, legs_full = bb._first_free(board.leg_active)
    w_free, walls_full = bb._first_free(state.wall_active)
    width, log_q_width = moves.leg_width_draw(k_width, problem, board, ~to_wall, j_old)
    along = jax.random.uniform(k_along, (), dtype, -config.swap_along, config.swap_along)
    off = config.swap_normal_xy * jax.random.truncated_normal(k_off, -_TRUNC, _TRUNC, (), dtype)
    turn = config.swap_theta * jax.random.normal(k_turn, (), dtype)

    def frame(phi):
        return jnp.stack([jnp.cos(phi), jnp.sin(phi)]), jnp.stack([-jnp.sin(phi), jnp.cos(phi)])

    leg = board.leg_pose[j_old]
    side_logits = jnp.log(swap_side_probabilities(problem, leg, config))
    phi = wrap_angle(leg[2] + _QUARTER * jax.random.categorical(k_side, side_logits) + turn)
    n, t = frame(phi)
    piece = jnp.concatenate([leg[:2] + (0.5 * width + off) * n + along * t, phi[None]])
    wall = state.wall_pose[w_old]
    n, t = frame(wall[2])
    born = jnp.concatenate([wall[:2] - (0.5 * width + off) * n - along * t,
                            wrap_angle(wall[2] + turn, _QUARTER)[None]])
    # The headings' log ratio: the leg's (folded) density given the piece over the
    # piece's given the leg, for the pair (leg, piece) of either direction.
    pair_leg, pair_phi = jnp.where(to_wall, leg, born), jnp.where(to_wall, phi, wall[2])
    headings = (Q.log_wrapped_normal(pair_leg[2] - pair_phi, config.swap_theta, _QUARTER)
                - log_swap_heading(problem, pair_leg, pair_phi, config))
    ratio = jnp.where(to_wall,
                      jnp.log(jnp.maximum(num_orphans, 1.0)) - jnp.log(num_walls + 1.0) + headings + log_q_width,
                      jnp.log(jnp.maximum(num_walls, 1.0)) - jnp.log(num_orphans + 1.0) - headings - log_q_width)
    valid = jnp.where(to_wall, (num_orphans > 0) & ~walls_full, (num_walls > 0) & ~legs_full) & problem.model.walls
    row = moves._with_width(bb._new_leg(params, jnp.where(to_wall, leg, born), -1, -1, ~to_wall), width)
    draft = bb.leg_draft(board, jnp.where(to_wall, j_old, j_free), row, ratio, valid, 10,
                         overflow=jnp.where(to_wall, walls_full, legs_full))
    return FusedDraft(draft, jnp.where(to_wall, w_free, w_old), jnp.where(to_wall, piece, wall), to_wall)


def evaluate_swap(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A leg-wall swap's verdict: the leg's structure terms and the two objects' local
    change over one block (``delta_swap_local``)."""
    model, data, board, base, draft = problem.model, problem.data, state.board, config.base, fused.base
    j, new_leg = draft.slot, draft.leg
    w, pose, active = fused.wall_slot, fused.wall_pose, fused.wall_active
    valid = draft.valid & jnp.where(active, Q.in_domain(pose, data.domain), Q.in_domain(new_leg.pose, data.domain))
    d_local, change, covered, wall_linked = delta_swap_local(model, data, state.arena_board, state.cause_sums, j, new_leg,
                                                             w, pose, active, base.link_delta)
    delta = (delta_leg_structure(model.params, board, j, new_leg) + d_local
             + sizes.leg_prior_delta(problem, board, j, new_leg))
    links, supported = bb.leg_move_support(base, board, state.leg_linked, j, new_leg,
                                           leg_links_local(model, data, new_leg, base.link_delta))
    valid = valid & covered & supported & (~active | wall_linked | (base.support == "full"))
    accept = bb._accept(key, draft.log_ratio_q, delta, beta, valid, base)
    verdict = FusedVerdict(
        jnp.where(accept, j, board.max_legs), new_leg, jnp.int32(board.max_tables), table_row(board, 0),
        board.leg_parent, board.leg_corner, jnp.where(accept, w, state.wall_pose.shape[0]), pose, active,
        BlockChange(jnp.where(accept, change.index, -1), change.sums),
        jnp.where(accept, links, state.leg_linked), state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, bb.MoveInfo(draft.move, accept, valid, draft.overflow)


DRAWS = (draw_leg_birth_death, _shared(moves.draw_child_birth_death), _shared(moves.draw_table_birth_death),
         _shared(moves.draw_reparent), _shared(moves.draw_leg_walk), _shared(moves.draw_table_walk),
         draw_wall_birth_death, draw_wall_walk, draw_table_resize, draw_leg_resize, draw_leg_wall_swap)
LEG, TABLE, WALL, SWAP = 0, 1, 2, 3
MOVE_KINDS = (LEG, LEG, TABLE, LEG, LEG, TABLE, WALL, WALL, TABLE, LEG, SWAP)
EVALUATIONS = (evaluate_leg, evaluate_table, evaluate_wall, evaluate_swap)  # indexed by kind


# ------------------------------------------------------------------ states
def refresh(problem: FusedProblem, state: FusedState, config: FusedConfig) -> FusedState:
    """Exact caches: cause sums, links and log-joint, from each object's block
    (O((M + W) 9 C + S))."""
    arena = state.arena_board
    sums = local_cause_sums(problem.model, arena, problem.data)
    links = jax.vmap(lambda j: leg_links_local(problem.model, problem.data, leg_row(state.board, j),
                                               config.base.link_delta))(jnp.arange(state.board.max_legs))
    lj = arena_log_joint(problem.model, arena, problem.data, sums)
    return eqx.tree_at(lambda s: (s.cause_sums, s.leg_linked, s.log_joint), state, (sums, links, lj))


def init_fused(problem: FusedProblem, arena: ArenaBoard, config: FusedConfig) -> FusedState:
    """A chain at ``arena`` (one board, or any batch of boards: then vmap this)."""
    board = canonical_board(arena.board)
    zeros = jnp.zeros(problem.data.shapelets.capacity, board.leg_pose.dtype)
    state = FusedState(board, arena.wall_pose, arena.wall_active, zeros, jnp.zeros(board.max_legs, bool),
                       jnp.zeros((), board.leg_pose.dtype))
    return refresh(problem, state, config)


class FusedStats(eqx.Module):
    """Move counts per type (summed over chains and steps), swap counts per rung pair,
    and capacity overflows."""

    proposed: Float[Array, " moves"]
    valid: Float[Array, " moves"]
    accepted: Float[Array, " moves"]
    overflow: Float[Array, ""]
    swap_accepts: Float[Array, " R1"]
    swap_attempts: Float[Array, " R1"]

    def acceptance(self) -> dict[str, float]:
        """Accepted / valid proposals per move name."""
        return acceptance_rates(self.accepted, self.valid, MOVES)

    def swap_rates(self) -> list[float]:
        acc, att = np.asarray(self.swap_accepts), np.asarray(self.swap_attempts)
        return [float(a / t) if t else float("nan") for a, t in zip(acc, att)]


class FusedSamples(eqx.Module):
    """Boards of the chains at beta = 1, every ``thin`` steps: ``[N, C, ...]`` (one
    record ``[C, ...]`` inside the run)."""

    table_pose: Float[Array, "*n C K 3"]
    table_active: Bool[Array, "*n C K"]
    table_size: Float[Array, "*n C K 3"]  # (width, breadth, leg width), dm
    leg_pose: Float[Array, "*n C M 3"]
    leg_width: Float[Array, "*n C M"]
    leg_parent: Int[Array, "*n C M"]
    leg_corner: Int[Array, "*n C M"]
    leg_active: Bool[Array, "*n C M"]
    log_joint: Float[Array, "*n R C"]  # every rung, rung order
    num_tables: Int[Array, "*n R C"]
    num_legs: Int[Array, "*n R C"]
    num_walls: Int[Array, "*n R C"]


class FusedRun(eqx.Module):
    states: FusedState  # [R, C] state rows; caches as the moves left them (the next run refreshes)
    state_of_rung: Int[Array, "R C"]
    samples: FusedSamples
    stats: FusedStats


def _step_draws(key, move_key, config: FusedConfig, num_chains: int, rows=None):
    """What one step draws before it moves: the move type (shared by every chain) and
    each chain's draw and acceptance keys ``[N, 2]``; with ``rows = (ids, total)`` the
    chains are rows ``ids`` of a batch of ``total``, and get what those rows get there."""
    probs = np.asarray(config.move_probs) / sum(config.move_probs)
    move = jax.random.choice(move_key, NUM_MOVES, p=jnp.asarray(probs))
    if rows is None:
        keys = jax.random.split(key, (num_chains, 2))
    else:
        keys = jax.random.split(key, (rows[1], 2))[rows[0]]
    return move, keys


def _step(move, keys, states: FusedState, problem, betas, config: FusedConfig):
    """One move of type ``move`` for a flat batch of chains, chain ``n`` drawing from
    ``keys[n, 0]`` and accepting with ``keys[n, 1]`` (``_step_draws``)."""
    draw_keys, accept_keys = keys[:, 0], keys[:, 1]

    def draw(fn):
        return lambda: jax.vmap(lambda k, s: fn(k, s, problem, config))(draw_keys, states)

    def evaluate(fn):
        return lambda drafts: jax.vmap(lambda k, s, b, d: fn(k, s, problem, b, config, d))(accept_keys, states, betas,
                                                                                            drafts)

    # The draws, then the evaluation of the move's kind: the leg evaluation, the
    # costliest, is compiled once for the five moves that share it.
    drafts = jax.lax.switch(move, [draw(fn) for fn in DRAWS])
    verdicts, info = jax.lax.switch(jnp.asarray(MOVE_KINDS)[move], [evaluate(fn) for fn in EVALUATIONS], drafts)
    return apply_verdicts(states, verdicts), info


def fused_step(key: PRNGKeyArray, states: FusedState, problem: FusedProblem, betas: Float[Array, " N"],
               config: FusedConfig = FusedConfig()) -> tuple[FusedState, bb.MoveInfo]:
    """One move of a flat batch of ``N`` chains, each at its own ``betas`` (the kernel
    the tempered driver scans; the caches are not refreshed here)."""
    k_step, k_move = jax.random.split(key)
    config = config.for_model(problem.model)
    return _step(*_step_draws(k_step, k_move, config, betas.shape[0]), states, problem, betas, config)


def _run(key, problem: FusedProblem, states: FusedState, ladder, num_samples: int, thin: int, swap_every: int,
         config: FusedConfig, first_ladder=None, num_ladders: int | None = None, group: int | None = None):
    R, C = ladder.shape[0], states.log_joint.shape[0] // ladder.shape[0]
    N = R * C
    labels = jnp.broadcast_to(jnp.arange(R)[:, None], (R, C)).astype(jnp.int32)
    # A block of a job's ladders draws what those ladders draw in a run of all of them.
    rows = columns = None
    if num_ladders is not None:
        global_rows = jnp.arange(R)[:, None] * num_ladders + first_ladder + jnp.arange(C)[None]
        rows, columns = (global_rows.reshape(N), R * num_ladders), (first_ladder, num_ladders)
    flat_refresh = jax.vmap(lambda s: refresh(problem, s, config))

    def step_draws(k):  # step t's draws from its key
        k_step, k_move, k_swap = jax.random.split(k, 3)
        return *_step_draws(k_step, k_move, config, N, rows), k_swap

    # The swaps come every swap_every steps: where those divide a record, a record's
    # steps run in groups that end with one, and the rungs' temperatures are read once
    # per group (the same numbers as a swap check after every step, with fewer small
    # kernels a step on a GPU); otherwise every step is a group of one (``group``
    # chooses, for the tests).
    group = (swap_every if thin % swap_every == 0 else 1) if group is None else group
    if thin % group or swap_every % group:
        raise ValueError(f"group: {group} steps must divide thin ({thin}) and swap_every ({swap_every})")

    def moves(carry, inputs):  # one step of a group: the chains' move, no swap
        states, stats, betas = carry
        states, info = _step(*inputs, states, problem, betas, config)
        one_hot = jax.nn.one_hot(info.move, NUM_MOVES)
        stats = FusedStats(stats.proposed + jnp.sum(one_hot, 0), stats.valid + jnp.sum(one_hot * info.valid[:, None], 0),
                           stats.accepted + jnp.sum(one_hot * info.accepted[:, None], 0),
                           stats.overflow + jnp.sum(info.overflow), stats.swap_accepts, stats.swap_attempts)
        return (states, stats, betas), None

    def inner(carry, inputs):  # a group of steps, then the swap check of its last step
        states, labels, stats, t = carry
        move, keys, k_swap = inputs
        betas = ladder[rung_of_state(labels)].reshape(N).astype(states.log_joint.dtype)
        (states, stats, _), _ = jax.lax.scan(moves, (states, stats, betas), (move, keys))
        last = t + group - 1
        due_swap = (last % swap_every) == swap_every - 1
        new_labels, acc, att = swap_rungs(k_swap[-1], states.log_joint.reshape(R, C), labels, ladder,
                                          (last // swap_every) % 2, columns)
        labels = jnp.where(due_swap, new_labels, labels)
        stats = eqx.tree_at(lambda z: (z.swap_accepts, z.swap_attempts), stats,
                            (stats.swap_accepts + jnp.where(due_swap, jnp.sum(acc, -1), 0),
                             stats.swap_attempts + jnp.where(due_swap, att * C, 0)))
        return (states, labels, stats, t + group), None

    # The exact refresh runs between records, where steps t - thin .. t - 1 crossed a
    # multiple of refresh_every: a cond inside every step would pass the caches, O(S)
    # per chain, through its outputs at each step.
    caches = lambda s: (s.cause_sums, s.leg_linked, s.log_joint)

    def outer(carry, k):
        # A record's steps draw their moves and keys at once, batched: on a GPU a step
        # is a chain of small kernels, and these are as many again (the same numbers).
        draws = jax.vmap(step_draws)(jax.random.split(k, thin))
        carry, _ = jax.lax.scan(inner, carry, jax.tree.map(lambda x: x.reshape((-1, group) + x.shape[1:]), draws))
        states, labels, stats, t = carry
        due = (t // config.refresh_every) > ((t - thin) // config.refresh_every)
        states = eqx.tree_at(caches, states, jax.lax.cond(due, lambda: caches(flat_refresh(states)),
                                                          lambda: caches(states)))
        carry = (states, labels, stats, t)
        rows = labels[0] * C + jnp.arange(C)  # the flat state rows at beta = 1, one per column
        pick = lambda x: x[rows]
        b = states.board
        in_rung = lambda x: x.reshape(R, C)[labels, jnp.arange(C)[None]]
        sample = FusedSamples(pick(b.table_pose), pick(b.table_active), pick(b.table_size), pick(b.leg_pose),
                              pick(b.leg_width), pick(b.leg_parent),
                              pick(b.leg_corner), pick(b.leg_active), in_rung(states.log_joint),
                              in_rung(jnp.sum(b.table_active, -1)), in_rung(jnp.sum(b.leg_active, -1)),
                              in_rung(jnp.sum(states.wall_active, -1)))
        return carry, sample

    zeros = jnp.zeros(NUM_MOVES)
    stats = FusedStats(zeros, zeros, zeros, jnp.zeros(()), jnp.zeros(max(R - 1, 0)), jnp.zeros(max(R - 1, 0)))
    # States from another run (or another round's data) are re-evaluated against this
    # run's data first. The final states are not: their caches carry the moves' exact
    # changes since this refresh (and the periodic ones), and the next run refreshes
    # them anyway (on a CPU a refresh of every shapelet costs a third of an
    # exploration update).
    carry = (flat_refresh(states), labels, stats, jnp.int32(0))
    carry, samples = jax.lax.scan(outer, carry, jax.random.split(key, num_samples))
    states, labels, stats, _ = carry
    return FusedRun(states, labels, samples, stats)


run_jit = exported_jit(_run, name="run_fused")


_init_fused_jit = exported_jit(init_fused)


def initial_states(problem: FusedProblem, arena: ArenaBoard, num_rungs: int, num_chains: int,
                   config: FusedConfig) -> FusedState:
    """``num_rungs * num_chains`` chains at ``arena`` (state rows rung-major)."""
    return _broadcast_states(_init_fused_jit(problem, arena, config), num_rungs * num_chains)


# The small steps between rounds compiled, one program each: op by op, each leaf's
# operation compiled on its own in every process (about 2 s of a second map's start).
_broadcast_states = jax.jit(lambda state, n: jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state),
                            static_argnums=1)


@jax.jit
def _rung_major(states: FusedState, state_of_rung) -> FusedState:
    C = state_of_rung.shape[1]
    rows = (state_of_rung * C + jnp.arange(C)[None]).reshape(-1)
    return jax.tree.map(lambda x: x[rows], states)


def rung_ordered_states(run: FusedRun) -> FusedState:
    """The run's final states with row ``r * C + c`` holding rung ``r`` of ladder ``c``:
    the order ``run_fused`` reads, so that a continued run keeps every state at its
    rung (restarting from ``run.states`` would reset the swaps' permutation). On the
    device, one program: no wait for the run to end."""
    return _rung_major(run.states, jnp.asarray(run.state_of_rung))


def concatenate_runs(first: FusedRun, second: FusedRun) -> FusedRun:
    """One run from ``first`` and its continuation ``second`` (started from
    ``rung_ordered_states(first)``): samples end to end, counts summed, as NumPy
    arrays (on the device every round's new length would compile a program anew)."""
    samples = jax.tree.map(lambda a, b: np.concatenate([np.asarray(a), np.asarray(b)], 0), first.samples,
                           second.samples)
    stats = jax.tree.map(lambda a, b: np.asarray(a) + np.asarray(b), first.stats, second.stats)
    return FusedRun(second.states, second.state_of_rung, samples, stats)


def run_fused(key: PRNGKeyArray, problem: FusedProblem, states: FusedState, ladder: Float[Array, " R"],
              num_samples: int, thin: int, swap_every: int = 10, config: FusedConfig = FusedConfig(),
              first_ladder: int = 0, num_ladders: int | None = None) -> FusedRun:
    """Parallel tempering of the arena board from ``states`` (``R * C`` rows, as
    ``initial_states`` or a previous run's ``states`` give): ``num_samples * thin``
    steps, recording the beta = 1 chains every ``thin`` steps. With ``num_ladders``
    the ``C`` ladders are ladders ``first_ladder ..`` of a run of ``num_ladders``, and
    each draws what it draws there: the processes of a job run blocks of one run's
    ladders (ladders never interact, and every step's move type is drawn from ``key``
    alone). The blocks take the same moves; their floats may differ from the whole
    run's in the last bits (another batch width, another order of summation)."""
    ladder = jnp.asarray(ladder)
    host = np.asarray(ladder)
    if host.ndim != 1 or host.shape[0] < 1 or not np.all((host > 0) & (host <= 1)):
        raise ValueError("ladder must be a non-empty 1-D array of inverse temperatures in (0, 1]")
    n = states.log_joint.shape[0]
    if n % ladder.shape[0]:
        raise ValueError(f"states: {n} rows do not split into {ladder.shape[0]} rungs")
    for name, value in (("num_samples", num_samples), ("thin", thin), ("swap_every", swap_every)):
        if isinstance(value, bool) or int(value) != value or int(value) < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if num_ladders is not None and not (isinstance(num_ladders, int) and 0 <= first_ladder
                                        and first_ladder + n // ladder.shape[0] <= num_ladders):
        raise ValueError(f"first_ladder {first_ladder} and num_ladders {num_ladders}: the states' "
                         f"{n // ladder.shape[0]} ladders must be a block of the run's")
    config = config.for_model(problem.model)
    block = {} if num_ladders is None else dict(first_ladder=jnp.int32(first_ladder), num_ladders=num_ladders)
    return run_jit(key, problem, states, ladder, int(num_samples), int(thin), int(swap_every), config, **block)
