"""The blackboard's six moves as draws, and as kernels.

Each move is valid alone: a self-reverse move (random walks, re-parenting) or one
involutive pair of mutually reverse moves (birth/death of orphan legs, of child legs,
of tables with the legs they adopt) that draws a direction bit, which selects the
inputs of one proposal computation (a ``cond`` on a per-chain bit would run both sides
under ``vmap``), and pays one local delta.

A draw ``draw(key, state, problem, config) -> Draft`` proposes; the evaluation of its
kind (``MOVE_KINDS``: ``blackboard.evaluate_leg`` or ``evaluate_table``) weighs it.
Kernels ``kernel(key, state, problem, beta, config) -> (state, MoveInfo)`` compose
the two for one chain; the driver (``tactile_bb.inference.sampler``) vmaps the draws
over chains inside a ``lax.switch``, evaluates outside it and scans over steps.

The draws read only ``problem.params``, ``domain`` and the candidate sets, so the
arena's sampler shares every one that reads no shapelet.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from tactile_bb.geometry import rect_corners
from tactile_bb.inference import proposals as Q
from tactile_bb.inference.blackboard import (
    BoardChain, BoardProblem, ChainState, Draft, Problem, SamplerConfig, _first_free, _new_leg, _orphans,
    apply_verdict, evaluate_leg, evaluate_table, leg_draft, table_draft,
)
from tactile_bb.models import Board, LegRow, TableRow, leg_row, relabel_corner, table_row

LEG, TABLE = 0, 1  # the evaluation kinds


def draw_leg_birth_death(key, state: ChainState, problem: Problem, config: SamplerConfig) -> Draft:
    """Birth of an orphan leg from a shapelet, Q(pa(S)), paired with an orphan's death."""
    k_dir, k_pose, k_pick = jax.random.split(key, 3)
    board, params, sh = state.board, problem.params, problem.shapelets
    orphans = _orphans(board)
    birth = jax.random.bernoulli(k_dir)
    free, full = _first_free(board.leg_active)
    victim, count = Q.choose(k_pick, orphans)  # count: the orphans, before a birth or a death
    born = Q.sample_orphan_leg(k_pose, sh, params.leg_width, config.scales, problem.domain, problem.leg_candidates)
    pose = jnp.where(birth, born, board.leg_pose[victim])
    log_q = Q.log_q_orphan_leg(pose, sh, params.leg_width, config.scales, problem.domain, problem.leg_candidates)
    ratio = jnp.where(birth, -jnp.log(count + 1.0) - log_q, log_q + jnp.log(jnp.maximum(count, 1.0)))
    valid = jnp.where(birth, ~full, count > 0)
    return leg_draft(board, jnp.where(birth, free, victim), _new_leg(params, pose, -1, -1, birth), ratio, valid, 0,
                     overflow=birth & full)


def leg_width_draw(key, problem, board: Board, birth, victim):
    """The width of a leg born (drawn uniformly from the classes' leg widths) or dying
    (the victim's), and its log proposal probability: the model's one width (log 1)
    without rival leg widths."""
    classes = getattr(problem, "table_classes", None)
    dtype = board.leg_pose.dtype
    if classes is None:
        return jnp.asarray(problem.params.leg_width, dtype), jnp.zeros((), dtype)
    widths = classes.leg_widths.astype(dtype)
    if classes.num_leg_widths == 1:
        return widths[0], jnp.zeros((), dtype)
    born = widths[Q.below(key, classes.num_leg_widths, classes.num_leg_widths)]
    return jnp.where(birth, born, board.leg_width[victim]), -jnp.log(jnp.asarray(classes.num_leg_widths, dtype))


def _with_width(row: LegRow, width) -> LegRow:
    return LegRow(row.pose, jnp.asarray(width, row.width.dtype), row.texture, row.parent, row.corner, row.active)


def draw_child_birth_death(key, state: BoardChain, problem: BoardProblem, config: SamplerConfig) -> Draft:
    """A table proposes a leg at one of its corners, Q(ch(T) | T), paired with the death
    of a leg that has a parent."""
    k_dir, k_table, k_corner, k_pose, k_pick = jax.random.split(key, 5)
    board, params = state.board, problem.params
    discrete = problem.leg_candidates is not None
    parented = board.leg_active & ~_orphans(board)
    n_tables = jnp.sum(board.table_active)
    log_pick = -jnp.log(jnp.maximum(n_tables, 1.0)) - jnp.log(4.0)  # a table, then a corner
    birth = jax.random.bernoulli(k_dir)  # selects inputs, as in every birth/death pair
    free, full = _first_free(board.leg_active)
    born_parent, _ = Q.choose(k_table, board.table_active)
    born_corner = Q.below(k_corner, 4, 4)
    victim, count = Q.choose(k_pick, parented)  # count: the parented legs, before either side
    parent = jnp.where(birth, born_parent, board.leg_parent[victim])
    corner = jnp.where(birth, born_corner, board.leg_corner[victim])
    mean = Q.child_leg_mean(board.table_pose[jnp.clip(parent, 0)], board.table_size[jnp.clip(parent, 0)],
                            jnp.clip(corner, 0, 3))
    pose = jnp.where(birth, Q.sample_child_leg(k_pose, mean, config.scales, discrete, config.adopt_radius),
                     board.leg_pose[victim])
    width, log_q_width = leg_width_draw(jax.random.fold_in(k_dir, 1), problem, board, birth, victim)
    log_q = Q.log_q_child_leg(pose, mean, config.scales, discrete, config.adopt_radius) + log_q_width
    ratio = jnp.where(birth, -jnp.log(count + 1.0) - log_pick - log_q, log_pick + log_q + jnp.log(jnp.maximum(count, 1.0)))
    valid = jnp.where(birth, (n_tables > 0) & ~full, count > 0)
    return leg_draft(board, jnp.where(birth, free, victim), _with_width(_new_leg(params, pose, parent, corner, birth), width),
                     ratio, valid, 1, overflow=birth & full & (n_tables > 0))


def without_table(board: Board, k, remove=True):
    """The board with table ``k``'s children orphaned (where ``remove``), as rule A of a
    birth, a death or a resize reads it: ``(board, its orphans [M], the children [M])``."""
    children = remove & board.leg_active & (board.leg_parent == k)
    before = eqx.tree_at(lambda b: (b.leg_parent, b.leg_corner), board,
                         (jnp.where(children, -1, board.leg_parent), jnp.where(children, -1, board.leg_corner)))
    return before, _orphans(board) | children, children


def adoption(board: Board, table_pose, table_size, k, orphans, radius):
    """Deterministic rule A(T): every orphan leg within ``radius`` of a corner of the
    table joins it at its nearest corner. Returns the new (parent, corner) arrays."""
    # A rectangle's corner nearest a point is the one in the point's quadrant of the
    # table frame (ties to the lower index, as an argmin over the corners would), so
    # no [M, 4] distances are formed.
    c, s = jnp.cos(table_pose[2]), jnp.sin(table_pose[2])
    dx, dy = board.leg_pose[:, 0] - table_pose[0], board.leg_pose[:, 1] - table_pose[1]
    local_x, local_y = c * dx + s * dy, c * dy - s * dx
    dist2 = (jnp.abs(local_x) - table_size[0] / 2) ** 2 + (jnp.abs(local_y) - table_size[1] / 2) ** 2
    nearest = jnp.where(local_y >= 0, jnp.where(local_x >= 0, 0, 1), jnp.where(local_x >= 0, 3, 2)).astype(jnp.int32)
    adopt = orphans & (dist2 < radius**2)
    return jnp.where(adopt, k, board.leg_parent), jnp.where(adopt, nearest, board.leg_corner), adopt


def draw_table_birth_death(key, state: BoardChain, problem: BoardProblem, config: SamplerConfig) -> Draft:
    """An orphan leg proposes a table with itself at a corner, Q(pa(L) | L); the new
    table adopts nearby orphans by rule A. Paired with a table's death, which orphans
    its legs (and is impossible unless A would re-adopt exactly them). Where the
    problem has ``table_classes``, a birth draws the table's class uniformly first."""
    # Birth and death share one pass over the orphan pairs: under vmap a per-chain
    # `cond` runs both sides, and the pair weights are most of this move's cost. The
    # direction only selects the inputs (which orphans, which pose, which slot).
    k_dir, k_pose, k_pick = jax.random.split(key, 3)
    board, params = state.board, problem.params
    n_tables = jnp.sum(board.table_active)
    birth = jax.random.bernoulli(k_dir)
    free, full = _first_free(board.table_active)
    victim, count = Q.choose(k_pick, board.table_active)
    classes = getattr(problem, "table_classes", None)
    if classes is None:
        size, log_q_class = params.table_size.astype(board.table_pose.dtype), 0.0
    else:
        # Rival sizes: a birth draws its class uniformly (a death names its victim's),
        # the class's probability joining the proposal density.
        born_class = Q.below(jax.random.fold_in(k_dir, 1), classes.num_classes, classes.num_classes)
        size = classes.sizes.astype(board.table_pose.dtype)[
            jnp.where(birth, born_class, classes.class_of(board.table_size[victim]))]
        log_q_class = -jnp.log(float(classes.num_classes))
    # A death orphans the victim's children; the board before a birth is the board
    # after the death, so both sides weigh the same orphans by the same rule.
    before, before_orphans, children = without_table(board, victim, ~birth)
    before_parent, before_corner = before.leg_parent, before.leg_corner
    components = Q.table_components(before, before_orphans, size, config.scales)
    born = Q.sample_table(k_pose, before, components, size, config.scales, problem.domain, problem.table_candidates)
    slot = jnp.where(birth, free, victim)
    pose = jnp.where(birth, born, board.table_pose[victim])
    log_q = Q.log_q_table(pose, before, components, size, config.scales, problem.domain, problem.table_candidates)
    # Rule A from the board without the table: a birth's adoption, or the check that a
    # death is reversible (A takes exactly the victim's children back).
    parent, corner, _ = adoption(before, pose, size, slot, before_orphans, config.adopt_radius)
    # The reverse of a death is a birth, which makes tables of the model's sizes only.
    reversible = (jnp.all((parent == board.leg_parent) & jnp.where(children, corner == board.leg_corner, True))
                  & jnp.all(board.table_size[victim] == size))
    log_q = log_q + log_q_class
    ratio = jnp.where(birth, -jnp.log(n_tables + 1.0) - log_q, log_q + jnp.log(jnp.maximum(count, 1.0)))
    valid = jnp.where(birth, ~full, (count > 0) & reversible)
    row = TableRow(pose, jnp.where(birth, size, board.table_size[victim]), jnp.zeros((), pose.dtype), birth)
    return table_draft(board, slot, row, jnp.where(birth, parent, before_parent),
                       jnp.where(birth, corner, before_corner), ratio, valid, 2, overflow=birth & full)


def draw_reparent(key, state: BoardChain, problem: BoardProblem, config: SamplerConfig) -> Draft:
    """Change of parent: a leg picks uniformly among the null cause, every (table,
    corner) within ``adopt_radius`` and its current parent; the Hastings factor is the
    ratio of the two option counts (they differ when the current parent is far)."""
    k_leg, k_new = jax.random.split(key)
    board = state.board
    j, n_legs = Q.choose(k_leg, board.leg_active)
    corners = jax.vmap(lambda p, s: rect_corners(p, s[0], s[1]))(board.table_pose, board.table_size)  # [K, 4, 2]
    dist2 = (corners[..., 0] - board.leg_pose[j, 0]) ** 2 + (corners[..., 1] - board.leg_pose[j, 1]) ** 2
    near = (dist2 < config.adopt_radius**2) & board.table_active[:, None]
    near = jnp.concatenate([jnp.ones(1, bool), near.reshape(-1)])  # option 0 is the null cause
    old = leg_row(board, j)
    has_parent = (old.parent >= 0) & board.table_active[jnp.clip(old.parent, 0)]
    current = jnp.where(has_parent, 1 + old.parent * 4 + jnp.clip(old.corner, 0, 3), 0)
    option_ids = jnp.arange(near.size)
    options = near | (option_ids == current)
    pick, n_forward = Q.choose(k_new, options)
    n_reverse = jnp.sum(near | (option_ids == pick))
    parent = jnp.where(pick == 0, -1, (pick - 1) // 4).astype(jnp.int32)
    corner = jnp.where(pick == 0, -1, (pick - 1) % 4).astype(jnp.int32)
    new_row = LegRow(old.pose, old.width, old.texture, parent, corner, old.active)
    log_ratio_q = jnp.log(n_forward * 1.0) - jnp.log(n_reverse * 1.0)
    return leg_draft(board, j, new_row, log_ratio_q, n_legs > 0, 3)


def draw_leg_walk(key, state: BoardChain, problem: BoardProblem, config: SamplerConfig) -> Draft:
    """Random-walk move of one leg's pose (symmetric)."""
    k_leg, k_step = jax.random.split(key)
    j, n_legs = Q.choose(k_leg, state.board.leg_active)
    old = leg_row(state.board, j)
    pose = Q.walk_leg(k_step, old.pose, config.scales.walk_leg_xy, config.scales.walk_leg_theta, problem.leg_candidates)
    new_row = LegRow(pose, old.width, old.texture, old.parent, old.corner, old.active)
    return leg_draft(state.board, j, new_row, jnp.zeros(()), n_legs > 0, 4)


def draw_table_walk(key, state: BoardChain, problem: BoardProblem, config: SamplerConfig) -> Draft:
    """Random-walk move of one table's pose, its legs staying attached (symmetric). A
    step across the end of the heading range continues on the table's other copy, so
    its children's corner labels turn with it."""
    k_table, k_step = jax.random.split(key)
    board = state.board
    k, n_tables = Q.choose(k_table, board.table_active)
    old = table_row(board, k)
    pose = Q.walk(k_step, old.pose, config.scales.walk_table_xy, config.scales.walk_table_theta, problem.table_candidates)
    corner = board.leg_corner
    if problem.table_candidates is None:
        pose, flipped = Q.canonical_table_pose(pose)
        corner = relabel_corner(corner, flipped & (board.leg_parent == k))
    new_row = TableRow(pose, old.size, old.texture, old.active)
    return table_draft(board, k, new_row, board.leg_parent, corner, jnp.zeros(()), n_tables > 0, 5)


DRAWS = (draw_leg_birth_death, draw_child_birth_death, draw_table_birth_death, draw_reparent, draw_leg_walk,
         draw_table_walk)
MOVE_KINDS = (LEG, LEG, TABLE, LEG, LEG, TABLE)
EVALUATIONS = (evaluate_leg, evaluate_table)  # indexed by kind


def as_kernel(move: int):
    """Move ``move`` as a kernel ``(key, state, problem, beta, config) -> (state, MoveInfo)``."""
    draw, evaluate = DRAWS[move], EVALUATIONS[MOVE_KINDS[move]]

    def kernel(key, state: ChainState, problem: Problem, beta, config: SamplerConfig):
        k_draw, k_accept = jax.random.split(key)
        verdict, info = evaluate(k_accept, state, problem, beta, config, draw(k_draw, state, problem, config))
        return apply_verdict(state, verdict), info

    kernel.__name__ = kernel.__qualname__ = draw.__name__.removeprefix("draw_")
    kernel.__doc__ = draw.__doc__
    return kernel


KERNELS = tuple(as_kernel(m) for m in range(len(DRAWS)))
leg_birth_death, child_birth_death, table_birth_death, reparent, leg_walk, table_walk = KERNELS
