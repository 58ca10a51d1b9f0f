"""The arena sampler's pieces of state (``tactile_bb.inference.fused``): its settings,
its problem (model and data), a chain with its caches, a move's draft and verdict,
how a batch of verdicts is written, and the exact refresh of the caches."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from tactile_bb.inference import blackboard as bb
from tactile_bb.models import Board, LegRow, TableRow, canonical_board, leg_row
from tactile_bb.models.arena import (ArenaBoard, ArenaData, ArenaModel, BlockChange, arena_log_joint, leg_links_local,
                                     local_cause_sums)


MOVES = ("leg_birth_death", "child_birth_death", "table_birth_death", "reparent", "leg_walk", "table_walk",
         "wall_birth_death", "wall_walk", "table_resize", "leg_resize", "leg_wall_swap")
NUM_MOVES = len(MOVES)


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


def verdict_of_table_move(problem, state: FusedState, verdict: bb.Verdict) -> FusedVerdict:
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


def draft_without_wall(state: FusedState, draft: bb.Draft) -> FusedDraft:
    """A blackboard draft that writes no wall piece (slot = capacity)."""
    return FusedDraft(draft, jnp.int32(state.wall_pose.shape[0]), state.wall_pose[0], jnp.asarray(False))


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
