"""The size moves of tables of unknown size and legs of unknown width
(``tactile_bb.models.classes``).

``draw_table_resize`` gives one table another class. The table keeps its heading
and one corner (the anchor, drawn uniformly): the centre moves so that the anchor
stays where it was, and the other corners land where the new size puts them. Leg
poses never move (no shapelet enters the move). The table's legs are re-assigned by
the adoption rule A of the table birth, from the board without the table: legs near
the new corners join it, the others become orphans.

Exactness. For a fixed (old class, new class, anchor) the pose map is a translation
(Jacobian 1), and the reverse move (the same anchor, the old class back) undoes it;
the class step is uniform over the ``C - 1`` other classes both ways, the table and
the anchor uniform, so the proposal ratio is 1. The move is valid only where rule A
applied to the old table gives back exactly its present children (as the table
death's check): then the reverse move re-creates the present parents, and the kernel
is an involution on the states where it is valid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tactile_bb.geometry import CORNER_SIGNS
from tactile_bb.inference import proposals as Q
from tactile_bb.inference.blackboard import BoardChain, BoardProblem, Draft, SamplerConfig, leg_draft, table_draft
from tactile_bb.inference.moves import adoption, without_table
from tactile_bb.models import LegRow, TableRow, leg_row, table_row


def _corner_offset(theta, size, anchor):
    """World offset of corner ``anchor`` from the centre of a table of ``size``."""
    local = jnp.asarray(CORNER_SIGNS, size.dtype)[anchor] * size[:2] / 2
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * local[0] - s * local[1], s * local[0] + c * local[1]])


def resized_pose(pose, old_size, new_size, anchor):
    """The pose of a table resized from ``old_size`` to ``new_size`` about corner ``anchor``."""
    centre = pose[:2] + _corner_offset(pose[2], old_size, anchor) - _corner_offset(pose[2], new_size, anchor)
    return jnp.concatenate([centre, pose[2:]])


def draw_table_resize(key, state: BoardChain, problem: BoardProblem, config: SamplerConfig, move: int) -> Draft:
    """One table takes another class about a uniformly drawn corner (symmetric)."""
    k_table, k_class, k_anchor = jax.random.split(key, 3)
    board, classes = state.board, problem.table_classes
    dtype = board.table_pose.dtype
    k, n_tables = Q.choose(k_table, board.table_active)
    old = table_row(board, k)
    num_classes = classes.num_classes
    step = 1 + Q.below(k_class, num_classes - 1, max(num_classes - 1, 1))  # any other class
    new_size = classes.sizes.astype(dtype)[(classes.class_of(old.size) + step) % num_classes]
    anchor = Q.below(k_anchor, 4, 4)
    pose = resized_pose(old.pose, old.size, new_size, anchor)
    # The board without the table: its children orphaned, as both sides' rule A reads it.
    before, before_orphans, children = without_table(board, k)
    parent, corner, _ = adoption(before, pose, new_size, k, before_orphans, config.adopt_radius)
    back_parent, back_corner, _ = adoption(before, old.pose, old.size, k, before_orphans, config.adopt_radius)
    reversible = jnp.all((back_parent == board.leg_parent) & jnp.where(children, back_corner == board.leg_corner, True))
    valid = (n_tables > 0) & reversible & (num_classes > 1) & jnp.all(old.size == classes.sizes.astype(dtype)[
        classes.class_of(old.size)])
    row = TableRow(pose, new_size, old.texture, old.active)
    return table_draft(board, k, row, parent, corner, jnp.zeros((), dtype), valid, move)


def class_prior_delta(problem: BoardProblem, board, k, new_row: TableRow):
    """Change of ``sum_k log pi(class_k)`` when table slot ``k`` becomes ``new_row`` (zero without classes)."""
    classes = problem.table_classes
    if classes is None:
        return jnp.zeros((), board.table_pose.dtype)
    new = jnp.where(new_row.active, classes.log_prior_of(new_row.size), 0.0)
    old = jnp.where(board.table_active[k], classes.log_prior_of(board.table_size[k]), 0.0)
    return new - old


def draw_leg_resize(key, state: BoardChain, problem: BoardProblem, config: SamplerConfig, move: int) -> Draft:
    """One leg takes another of the classes' leg widths, uniformly among the others
    (symmetric); its pose, parent and corner stay."""
    k_leg, k_width = jax.random.split(key)
    board, classes = state.board, problem.table_classes
    j, n_legs = Q.choose(k_leg, board.leg_active)
    old = leg_row(board, j)
    widths = classes.leg_widths.astype(board.leg_pose.dtype)
    count = classes.num_leg_widths
    now = jnp.argmin(jnp.abs(widths - old.width))
    width = widths[(now + 1 + Q.below(k_width, count - 1, max(count - 1, 1))) % count]
    row = LegRow(old.pose, width, old.texture, old.parent, old.corner, old.active)
    valid = (n_legs > 0) & (count > 1) & jnp.any(widths == old.width)
    return leg_draft(board, j, row, jnp.zeros((), board.leg_pose.dtype), valid, move)


def width_prior_delta(problem: BoardProblem, board, leg_parent, leg_active, table_active, table_size):
    """Change of the legs' width priors (``TableClasses.leg_width_log_priors``) from
    ``board`` to the board with these columns (O(M W); zero without rival leg widths)."""
    classes = getattr(problem, "table_classes", None)
    if classes is None or classes.num_leg_widths == 1:
        return jnp.zeros((), board.leg_pose.dtype)
    sigma_w = problem.params.sigma_w
    new = classes.leg_width_log_priors(sigma_w, leg_active, leg_parent, table_active, table_size)
    old = classes.leg_width_log_priors(sigma_w, board.leg_active, board.leg_parent, board.table_active, board.table_size)
    return jnp.sum(new - old)


def leg_prior_delta(problem: BoardProblem, board, j, new_row: LegRow):
    """``width_prior_delta`` when leg slot ``j`` becomes ``new_row``."""
    at = jnp.arange(board.max_legs) == j
    return width_prior_delta(problem, board, jnp.where(at, new_row.parent, board.leg_parent),
                             jnp.where(at, new_row.active, board.leg_active), board.table_active, board.table_size)


def table_prior_delta(problem: BoardProblem, board, k, new_row: TableRow, leg_parent):
    """``width_prior_delta`` when table slot ``k`` becomes ``new_row`` and the legs
    re-point to ``leg_parent``."""
    at = jnp.arange(board.max_tables) == k
    return width_prior_delta(problem, board, leg_parent, board.leg_active,
                             jnp.where(at, new_row.active, board.table_active),
                             jnp.where(at[:, None], new_row.size, board.table_size))
