"""The blackboard sampler's state, support and move evaluation over a fixed-capacity
board.

A move is a draw (``tactile_bb.inference.moves``: which slot changes and to what,
with its proposal ratio, as a ``Draft``) followed by the evaluation of its kind,
``evaluate_leg`` or ``evaluate_table``: the log-joint change from the cached cause
sums, the support check and the acceptance, giving a ``Verdict`` (the rows it
writes) that ``apply_verdict`` writes into the chain. The driver switches over the
draws, then over the two evaluations, so each evaluation is compiled once however
many moves share it.

Acceptance rules:
  ``"rjmcmc"``  Metropolis-Hastings / reversible jump with every proposal density:
                the chain targets P^beta exactly (set-valued proposals, so no
                permutation factors: births fill the first free slot, deaths pick
                uniformly among the eligible hypotheses).
  ``"paper"``   eq. 29 as the paper does it: Gibbs/Barker acceptance
                sigma(beta * (logP_new - logP_old)) of the Markov-blanket conditional,
                ignoring proposal densities (exact only for the symmetric moves).

The arena's sampler (``tactile_bb.inference.fused``) shares the draws that read no
shapelet; it evaluates leg drafts by its local delta and table drafts by
``evaluate_table`` with its wall factors as ``extra_delta``.

Both rules move on the model's quotient of pose space (``tactile_bb.models.board``):
every proposal returns canonical headings and, for ``"rjmcmc"``, its density on the
quotient, so a square leg's four equivalent headings and a table's two are one
state, not copies the chains would have to find. The paper rule reads proposal
densities nowhere, so the quotient changes it only through the uniform components'
heading ranges.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from tactile_bb.geometry import rect_corners
from tactile_bb.inference import proposals as Q
from tactile_bb.models import (
    Board, LegRow, Shapelets, TableRow, delta_leg, delta_table, leg_row, log_joint, shapelet_cause_sums, table_row,
)
from tactile_bb.models.logjoint import leg_shapelet_log_terms, report_spreads
from tactile_bb.params import ModelParams

MOVES = ("leg_birth_death", "child_birth_death", "table_birth_death", "reparent", "leg_walk", "table_walk")
NUM_MOVES = len(MOVES)


def switched_moves(move, move_probs, draws, move_kinds, evaluations):
    """The two ``lax.switch``es of a step over the moves that can be drawn: ``(draw
    index, kind index, draws, evaluations)``, without the branches of weight 0 (which
    ``jax.random.choice`` never draws): a model without walls compiles no wall moves.
    The same draws are made and the same branch runs, so the results are the same
    bits."""
    drawn = [i for i, p in enumerate(move_probs) if p > 0]
    kinds = sorted({move_kinds[i] for i in drawn})
    draw_at = np.zeros(len(move_probs), np.int32)
    kind_at = np.zeros(len(move_probs), np.int32)
    for position, i in enumerate(drawn):
        draw_at[i], kind_at[i] = position, kinds.index(move_kinds[i])
    return (jnp.asarray(draw_at)[move], jnp.asarray(kind_at)[move], [draws[i] for i in drawn],
            [evaluations[k] for k in kinds])


class SamplerConfig(eqx.Module):
    """Static settings of the blackboard sampler."""

    acceptance: Literal["rjmcmc", "paper"] = eqx.field(static=True, default="rjmcmc")
    move_probs: tuple[float | int, ...] = eqx.field(static=True, default=(0.2, 0.15, 0.15, 0.1, 0.25, 0.15))
    adopt_radius: float = eqx.field(static=True, default=0.6)
    scales: Q.ProposalScales = eqx.field(static=True, default=Q.ProposalScales())
    # Steps between exact recomputations of the cached shapelet sums and log-joint
    # (with `prune`, the paper's pruning runs at the same period). In float32 the caches
    # drifted by at most 3e-4 nats in 4000 unrefreshed steps, so the refresh, a full
    # log-joint per chain, is rare.
    refresh_every: int = eqx.field(static=True, default=500)
    prune: bool = eqx.field(static=True, default=False)
    support: Literal["linked", "full"] = eqx.field(static=True, default="linked")
    link_delta: float = eqx.field(static=True, default=9.0)

    def __check_init__(self):
        if self.acceptance not in ("rjmcmc", "paper"):
            raise ValueError(f"acceptance must be 'rjmcmc' or 'paper', got {self.acceptance!r}")
        if len(self.move_probs) != NUM_MOVES or min(self.move_probs) < 0 or sum(self.move_probs) <= 0:
            raise ValueError(f"move_probs must be {NUM_MOVES} non-negative weights, got {self.move_probs!r}")
        if self.adopt_radius <= 0:
            raise ValueError(f"adopt_radius must be positive, got {self.adopt_radius}")
        if self.support not in ("linked", "full"):
            raise ValueError(f"support must be 'linked' or 'full', got {self.support!r}")
        if self.refresh_every < 1:
            raise ValueError(f"refresh_every must be >= 1, got {self.refresh_every}")

    @classmethod
    def paper(cls, r1: float = 0.25, r2: float = 0.5, r3: float = 0.75, **kw) -> "SamplerConfig":
        """Algorithm 1's per-hypothesis thresholds r1 < r2 < r3 (death, change of parent,
        child, parent proposals) with the paper's acceptance and pruning.

        Shapelet-driven leg births and pose moves keep their default weights; the four
        hypothesis moves share the rest in the thresholds' proportions."""
        if not 0 < r1 < r2 < r3 < 1:
            raise ValueError(f"thresholds must satisfy 0 < r1 < r2 < r3 < 1, got {(r1, r2, r3)}")
        death, reparent, child, parent = r1, r2 - r1, r3 - r2, 1 - r3
        hyp = 0.6  # share of the four hypothesis moves
        # Deaths live inside the birth/death pairs: split them over the three pairs.
        probs = (0.2 + hyp * death / 3, hyp * (child + death / 3), hyp * (parent + death / 3), hyp * reparent, 0.12, 0.08)
        total = sum(probs)
        kw.setdefault("refresh_every", 50)  # the pruning period
        return cls(acceptance="paper", move_probs=tuple(p / total for p in probs), prune=True, support="full", **kw)


class BoardProblem(eqx.Module):
    """Anything the shared moves condition on: it has ``params``, ``domain``,
    ``leg_candidates`` and ``table_candidates`` (one pose's problem, or the arena's)."""


class Problem(BoardProblem):
    """What the sampler conditions on: the model, the shapelet queue, the pose domain
    ``(xmin, xmax, ymin, ymax)`` in dm that bounds every hypothesis (it makes the flat
    priors proper), and (test mode) finite candidate poses for legs ``[Lc, 3]`` and
    tables ``[Tc, 3]``."""

    params: ModelParams
    shapelets: Shapelets
    domain: Float[Array, "4"]
    leg_candidates: Float[Array, "Lc 3"] | None = None
    table_candidates: Float[Array, "Tc 3"] | None = None

    @classmethod
    def around(cls, params: ModelParams, shapelets: Shapelets, margin: float = 8.0, **kw) -> "Problem":
        """A problem whose domain is the shapelets' bounding box grown by ``margin`` dm."""
        return cls(params, shapelets, domain_around(shapelets, margin), **kw)


def domain_around(shapelets: Shapelets, margin) -> Float[Array, "4"]:
    """Bounding box of the active shapelets grown by ``margin`` (a unit box if none)."""
    big = jnp.asarray(jnp.inf, shapelets.xy.dtype)
    lo = jnp.min(jnp.where(shapelets.mask[:, None], shapelets.xy, big), 0)
    hi = jnp.max(jnp.where(shapelets.mask[:, None], shapelets.xy, -big), 0)
    lo = jnp.where(jnp.any(shapelets.mask), lo, 0.0) - margin
    hi = jnp.where(jnp.any(shapelets.mask), hi, 0.0) + margin
    return jnp.stack([lo[0], hi[0], lo[1], hi[1]])


class BoardChain(eqx.Module):
    """Any chain the moves can read: it has ``board``, ``cause_sums``, ``leg_linked``
    and ``log_joint`` (a chain of one pose's board, or of the arena's)."""


class ChainState(BoardChain):
    """One chain: its board, the cached shapelet cause sums and log-joint, its MAP."""

    board: Board
    cause_sums: Float[Array, " S"]
    leg_linked: Bool[Array, " M"]
    log_joint: Float[Array, ""]
    map_board: Board
    map_log_joint: Float[Array, ""]


class MoveInfo(eqx.Module):
    """What one step did, per chain."""

    move: Int[Array, ""]
    accepted: Bool[Array, ""]
    valid: Bool[Array, ""]
    overflow: Bool[Array, ""]


# ------------------------------------------------------------------ support
# The "linked" support is the reversible counterpart of Algorithm 1's pruning: the
# target gives zero mass to boards where an orphan leg explains no shapelet, a table
# has no child that does, or a child stands further than ``adopt_radius`` from its
# corner. It keeps the flat priors from filling the domain with unobserved hypotheses.
def leg_links(problem: Problem, config: "SamplerConfig", leg: LegRow) -> Bool[Array, ""]:
    """Whether ``leg`` explains some shapelet within ``Delta_LS < link_delta``."""
    terms = leg_shapelet_log_terms(problem.params, problem.shapelets, leg)
    close = (report_spreads(problem.params, problem.shapelets.sigma)[2] - terms) < config.link_delta
    return leg.active & jnp.any(close & problem.shapelets.mask)


def all_leg_links(problem: Problem, config: "SamplerConfig", board: Board) -> Bool[Array, " M"]:
    return jax.vmap(lambda j: leg_links(problem, config, leg_row(board, j)))(jnp.arange(board.max_legs))


def _leg_placed(config, board: Board, leg: LegRow, linked):
    """``leg`` (of ``board``, which gives its parent) is inactive, a ``linked`` orphan,
    or a child near its corner."""
    k = jnp.clip(leg.parent, 0)
    has_parent = (leg.parent >= 0) & board.table_active[k]
    corner = rect_corners(board.table_pose[k], board.table_size[k, 0], board.table_size[k, 1])[jnp.clip(leg.corner, 0, 3)]
    near = jnp.linalg.norm(corner - leg.pose[:2]) < config.adopt_radius
    return ~leg.active | jnp.where(has_parent, near, linked)


def _table_supported(board: Board, links, k):
    """Table ``k`` is inactive (or no table) or has a linked child."""
    kk = jnp.clip(k, 0)
    children = board.leg_active & (board.leg_parent == k)
    return (k < 0) | ~board.table_active[kk] | jnp.any(children & links)


def support_ok(problem: Problem, config: "SamplerConfig", board: Board) -> Bool[Array, ""]:
    """Whether ``board`` lies in the sampler's support (always true for ``"full"``)."""
    if config.support == "full":
        return jnp.asarray(True)
    links = all_leg_links(problem, config, board)
    legs_ok = jax.vmap(lambda j: _leg_placed(config, board, leg_row(board, j), links[j]))(jnp.arange(board.max_legs))
    tables_ok = jax.vmap(lambda k: _table_supported(board, links, k))(jnp.arange(board.max_tables))
    return jnp.all(legs_ok) & jnp.all(tables_ok)


def init_state(problem: Problem, board: Board, config: "SamplerConfig") -> ChainState:
    """A chain started at ``board``."""
    lj = log_joint(problem.params, board, problem.shapelets)
    sums = shapelet_cause_sums(problem.params, board, problem.shapelets)
    return ChainState(board, sums, all_leg_links(problem, config, board), lj, board, lj)


def refresh(problem: Problem, state: ChainState) -> ChainState:
    """Recompute the cached sums and log-joint (float drift guard)."""
    sums = shapelet_cause_sums(problem.params, state.board, problem.shapelets)
    lj = log_joint(problem.params, state.board, problem.shapelets)
    return eqx.tree_at(lambda s: (s.cause_sums, s.log_joint), state, (sums, lj))


def _accept(key, log_ratio_q, delta, beta, valid, config: SamplerConfig):
    if config.acceptance == "rjmcmc":
        log_alpha = beta * delta + log_ratio_q
    else:
        log_alpha = jax.nn.log_sigmoid(beta * delta)
    log_u = jnp.log(jax.random.uniform(key))
    return valid & jnp.isfinite(delta) & (log_u < log_alpha)


class Verdict(eqx.Module):
    """What one move writes into its chain, decided but not yet applied: at most one
    leg row and one table row (slot = capacity: no write), the leg-parent columns and
    the updated caches. Moves return verdicts so that the driver applies them outside
    its ``lax.switch``, where the writes update the carried boards in place: a branch
    that returned whole boards would copy every board of every chain each step."""

    leg_slot: Int[Array, ""]
    leg: LegRow
    table_slot: Int[Array, ""]
    table: TableRow
    leg_parent: Int[Array, " M"]
    leg_corner: Int[Array, " M"]
    cause_sums: Float[Array, " S"]
    leg_linked: Bool[Array, " M"]
    log_joint: Float[Array, ""]


def apply_verdict(state: ChainState, verdict: Verdict) -> ChainState:
    """``state`` after ``verdict`` (one chain); the MAP is left to ``track_map``."""
    board = state.board
    j, row = verdict.leg_slot, verdict.leg
    # The parent columns arrive whole from the verdict, so the leg row goes into them
    # by select: scattering into the switch's output buffer would first copy it.
    slot_j = jnp.arange(board.max_legs) == j
    board = eqx.tree_at(
        lambda b: (b.leg_pose, b.leg_width, b.leg_texture, b.leg_parent, b.leg_corner, b.leg_active), board,
        tuple(column.at[j].set(value, mode="drop") for column, value in (
            (board.leg_pose, row.pose), (board.leg_width, row.width), (board.leg_texture, row.texture)))
        + (jnp.where(slot_j, row.parent, verdict.leg_parent), jnp.where(slot_j, row.corner, verdict.leg_corner),
           board.leg_active.at[j].set(row.active, mode="drop")))
    k, table = verdict.table_slot, verdict.table
    board = eqx.tree_at(
        lambda b: (b.table_pose, b.table_size, b.table_texture, b.table_active), board,
        tuple(column.at[k].set(value, mode="drop") for column, value in (
            (board.table_pose, table.pose), (board.table_size, table.size), (board.table_texture, table.texture),
            (board.table_active, table.active))))
    return ChainState(board, verdict.cause_sums, verdict.leg_linked, verdict.log_joint, state.map_board,
                      state.map_log_joint)


def track_map(states: ChainState) -> ChainState:
    """Record each chain's board as its MAP where its log-joint beats the MAP's, for a
    batch of chains of any shape: a scatter of the improved chains' boards only (the
    others get an out-of-range index and are dropped), in place on the carried MAPs."""
    better = states.log_joint > states.map_log_joint
    n = better.size
    index = jnp.where(better.reshape(-1), jnp.arange(n), n)

    def put(old, new):
        flat = lambda a: a.reshape((n,) + a.shape[better.ndim:])
        return flat(old).at[index].set(flat(new), mode="drop").reshape(old.shape)

    return eqx.tree_at(lambda s: (s.map_board, s.map_log_joint), states,
                       (jax.tree.map(put, states.map_board, states.board),
                        jnp.maximum(states.log_joint, states.map_log_joint)))


def leg_move_support(config: "SamplerConfig", board: Board, leg_linked, j, new_row: LegRow, new_link):
    """The links after leg slot ``j`` becomes ``new_row`` (which links iff ``new_link``)
    and whether the board stays in the sampler's support: the leg placed, its old and
    new parents still supported."""
    # The board after the move is only read, so its changed columns are selects that
    # fuse into their readers: a scatter would first copy the columns of every chain.
    slot_j = jnp.arange(board.max_legs) == j
    links = jnp.where(slot_j, new_link, leg_linked)
    if config.support != "linked":
        return links, jnp.asarray(True)
    new_board = eqx.tree_at(lambda b: (b.leg_active, b.leg_parent), board,
                            (jnp.where(slot_j, new_row.active, board.leg_active),
                             jnp.where(slot_j, new_row.parent, board.leg_parent)))
    ok = (_leg_placed(config, board, new_row, new_link) & _table_supported(new_board, links, board.leg_parent[j])
          & _table_supported(new_board, links, new_row.parent))
    return links, ok


class Draft(eqx.Module):
    """A proposed change, drawn but not yet weighed: the slot it writes (a leg's, a
    table's or, on the arena's board, a wall piece's), the new leg or table row, the
    leg-parent columns after it (table moves), its log proposal ratio and whether it
    is possible. One type for every move, so that the driver's ``lax.switch`` over the
    draws returns one pytree and each kind of evaluation is compiled once (a move's
    evaluation, its log-joint change and support, is most of its program)."""

    slot: Int[Array, ""]
    leg: LegRow
    table: TableRow
    leg_parent: Int[Array, " M"]
    leg_corner: Int[Array, " M"]
    log_ratio_q: Float[Array, ""]
    valid: Bool[Array, ""]
    move: Int[Array, ""]
    overflow: Bool[Array, ""]


def leg_draft(board: Board, j, new_row: LegRow, log_ratio_q, valid, move: int, overflow=False) -> Draft:
    """Leg slot ``j`` becomes ``new_row`` (the table fields unused)."""
    return Draft(jnp.asarray(j, jnp.int32), new_row, table_row(board, 0), board.leg_parent, board.leg_corner,
                 jnp.asarray(log_ratio_q, board.leg_pose.dtype), jnp.asarray(valid), jnp.int32(move),
                 jnp.asarray(overflow))


def table_draft(board: Board, k, new_row: TableRow, parent, corner, log_ratio_q, valid, move: int,
                overflow=False) -> Draft:
    """Table slot ``k`` becomes ``new_row``, the legs' parents ``parent`` and corners
    ``corner`` (the leg fields unused)."""
    return Draft(jnp.asarray(k, jnp.int32), leg_row(board, 0), new_row, parent, corner,
                 jnp.asarray(log_ratio_q, board.table_pose.dtype), jnp.asarray(valid), jnp.int32(move),
                 jnp.asarray(overflow))


def evaluate_leg(key, state: ChainState, problem: Problem, beta, config: SamplerConfig, draft: Draft):
    """A leg draft's verdict: its log-joint change from the cached cause sums, the
    support check and the acceptance."""
    j, new_row = draft.slot, draft.leg
    valid = draft.valid & (~new_row.active | Q.in_domain(new_row.pose, problem.domain))
    delta, sums = delta_leg(problem.params, state.board, problem.shapelets, state.cause_sums, j, new_row)
    board = state.board
    links, supported = leg_move_support(config, board, state.leg_linked, j, new_row, leg_links(problem, config, new_row))
    valid = valid & supported
    accept = _accept(key, draft.log_ratio_q, delta, beta, valid, config)
    verdict = Verdict(
        jnp.where(accept, j, board.max_legs), new_row, jnp.int32(board.max_tables), table_row(board, 0),
        board.leg_parent, board.leg_corner, jnp.where(accept, sums, state.cause_sums),
        jnp.where(accept, links, state.leg_linked), state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, MoveInfo(draft.move, accept, valid, draft.overflow)


TABLE_REACH = 8  # leg slots a table move may reach: a table has four corners


def table_reach(board: Board, k, parent, corner, links, capacity: int = TABLE_REACH):
    """The legs a move of table slot ``k`` reaches (its children before or after,
    the parents ``parent [M]`` after), gathered into a board of ``capacity`` leg slots
    (unfilled slots inactive): ``(sub_board, parent [C], corner [C], links [C],
    overflow)``, ``overflow`` where more legs are reached than fit.

    Every factor of a table move (its corner counts, its children's priors, their
    placement) reads only these legs, so the move costs O(C) instead of O(M) in
    them; finding the slots costs a cumulative sum over the parent columns and
    C x M integer compares."""
    reached = board.leg_active & ((board.leg_parent == k) | (parent == k))
    rank = jnp.where(reached, jnp.cumsum(reached) - 1, -1)
    # Each row of hits has at most one slot: its index by a sum. Not `jnp.nonzero`
    # (a scatter-add: the CPU table walk 1.5-2.1 ms a step at 1 024 chains against
    # 1.0-1.4) nor an argmax (a variadic reduction the CPU backend does not vectorise).
    hits = rank[None, :] == jnp.arange(capacity)[:, None]  # [C, M]
    slots = jnp.sum(jnp.where(hits, jnp.arange(board.max_legs), 0), 1)
    count = jnp.sum(reached)
    filled = jnp.arange(capacity) < count
    sub = eqx.tree_at(
        lambda b: (b.leg_pose, b.leg_width, b.leg_texture, b.leg_parent, b.leg_corner, b.leg_active), board,
        (board.leg_pose[slots], board.leg_width[slots], board.leg_texture[slots], board.leg_parent[slots],
         board.leg_corner[slots], filled))
    return sub, parent[slots], corner[slots], links[slots], count > capacity


def evaluate_table(key, state: BoardChain, problem: BoardProblem, beta, config: SamplerConfig, draft: Draft,
                   extra_delta=None):
    """A table draft's verdict; ``extra_delta(state, problem, k, new_row, parent)`` adds
    factors of a larger board (the arena's walls and classes) to the change, ``parent``
    the legs' parents after the move.

    A move that reaches more than ``TABLE_REACH`` legs is rejected and counted as an
    overflow. The reached set is the same from either end of the move (the children
    of ``k`` before or after), so the rejection is symmetric and the target is
    unchanged; a table with more than four legs has at least one corner clash."""
    k, new_row, parent, corner = draft.slot, draft.table, draft.leg_parent, draft.leg_corner
    board = state.board
    sub, sub_parent, sub_corner, sub_links, overflow = table_reach(board, k, parent, corner, state.leg_linked)
    valid = draft.valid & ~overflow & (~new_row.active | Q.in_domain(new_row.pose, problem.domain))
    delta = delta_table(problem.params, sub, k, new_row, sub_parent, sub_corner)
    if extra_delta is not None:
        delta = delta + extra_delta(state, problem, k, new_row, parent)
    if config.support == "linked":
        # As in `evaluate_leg`, the board after the move is selects over the columns it changes.
        new_sub = eqx.tree_at(lambda b: (b.table_active, b.leg_parent), sub,
                              (jnp.where(jnp.arange(sub.max_tables) == k, new_row.active, sub.table_active), sub_parent))
        # Only legs of slot k (before or after) can change placement: `_leg_placed`
        # over the reached legs, with the new table's corners computed once.
        corners = rect_corners(new_row.pose, new_row.size[0], new_row.size[1])[jnp.clip(sub_corner, 0, 3)]  # [C, 2]
        near = ((corners[:, 0] - sub.leg_pose[:, 0]) ** 2 + (corners[:, 1] - sub.leg_pose[:, 1]) ** 2
                < config.adopt_radius**2)
        placed = jnp.where((sub_parent == k) & new_row.active, near, sub_links)
        valid = valid & jnp.all(placed | ~sub.leg_active) & _table_supported(new_sub, sub_links, k)
    accept = _accept(key, draft.log_ratio_q, delta, beta, valid, config)
    verdict = Verdict(
        jnp.int32(board.max_legs), leg_row(board, 0), jnp.where(accept, k, board.max_tables), new_row,
        jnp.where(accept, parent, board.leg_parent), jnp.where(accept, corner, board.leg_corner),
        state.cause_sums, state.leg_linked, state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, MoveInfo(draft.move, accept, valid, draft.overflow | overflow)


def _first_free(active):
    return jnp.argmin(active).astype(jnp.int32), jnp.all(active)


def _orphans(board: Board):
    return board.leg_active & ((board.leg_parent < 0) | ~board.table_active[jnp.clip(board.leg_parent, 0)])


def _new_leg(params, pose, parent, corner, active=True):
    return LegRow(pose, jnp.asarray(params.leg_width, pose.dtype), jnp.zeros((), pose.dtype),
                  jnp.asarray(parent, jnp.int32), jnp.asarray(corner, jnp.int32), jnp.asarray(active))


def prune(problem: Problem, state: ChainState) -> ChainState:
    """Algorithm 1's pruning: drop every hypothesis not linked to a shapelet directly
    or through a common ancestor (a leg explains a shapelet better than the null
    cause; a table is linked through such a child). Not a valid MCMC move."""
    board, params, sh = state.board, problem.params, problem.shapelets
    legs = jax.vmap(lambda j: leg_row(board, j))(jnp.arange(board.max_legs))
    terms = jax.vmap(lambda leg: leg_shapelet_log_terms(params, sh, leg))(legs)  # [M, S]
    direct = jnp.any((terms > jnp.log(params.c_S)) & sh.mask[None], -1) & board.leg_active
    parent = jnp.clip(board.leg_parent, 0)
    table_linked = jnp.zeros(board.max_tables, bool).at[parent].max(direct & (board.leg_parent >= 0))
    keep_leg = direct | ((board.leg_parent >= 0) & table_linked[parent] & board.leg_active)
    keep_table = table_linked & board.table_active
    orphaned = (board.leg_parent >= 0) & ~keep_table[parent]
    pruned = eqx.tree_at(
        lambda b: (b.table_active, b.leg_active, b.leg_parent, b.leg_corner), board,
        (keep_table, keep_leg, jnp.where(orphaned, -1, board.leg_parent), jnp.where(orphaned, -1, board.leg_corner)),
    )
    return refresh(problem, eqx.tree_at(lambda s: s.board, state, pruned))


def prune_and_refresh(problem: Problem, state: ChainState, config: "SamplerConfig") -> ChainState:
    """Periodic maintenance: the paper's pruning if configured, else an exact refresh."""
    if config.prune:
        state = prune(problem, state)
        return eqx.tree_at(lambda s: s.leg_linked, state, all_leg_links(problem, config, state.board))
    return refresh(problem, state)
