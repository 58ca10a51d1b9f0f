"""The blackboard: a fixed-capacity set of table and leg hypotheses, and shapelets.

A board is a *set* stored in slots: slot order carries no meaning, inactive slots
contribute nothing, and a leg names its parent by table slot (-1 for the null
cause) and the corner it stands at (0..3, see ``tactile_bb.geometry``). A leg whose
parent slot is inactive is treated as caused by the null prior alone.

Headings are quotiented by the objects' symmetries: a square leg at ``theta`` and at
``theta + k pi/2`` is one object, and so is a table at ``theta`` and at ``theta + pi``
with its corners relabelled ``c -> (c + 2) % 4``. The model's parameter space holds
one copy of each: leg headings on ``[-pi/4, pi/4)``, table headings on
``[-pi/2, pi/2)`` (``LEG_HEADING_PERIOD``, ``TABLE_HEADING_PERIOD``). The log-joint
is invariant under both maps, so it needs no change; what the quotient fixes is the
*measure*: flat priors integrate over one copy, and every proposal density is a
density on the quotient. ``canonical_board`` maps any board to its copy.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from tactile_bb.geometry import wrap_angle
from tactile_bb.params import ModelParams

QUEUE_LENGTH = 7  # the paper's working memory of the most recent shapelets
LEG_HEADING_PERIOD = math.pi / 2  # a square leg repeats every quarter turn
TABLE_HEADING_PERIOD = math.pi  # a rectangle every half turn (its corners relabelled)


class Board(eqx.Module):
    """Table hypotheses ``[K, ...]`` and leg hypotheses ``[M, ...]``.

    Poses are ``(x, y, theta)`` in dm / rad; ``table_size`` is ``(width, breadth,
    leg_width)`` in dm; textures are dimensionless.
    """

    table_pose: Float[Array, "*batch K 3"]
    table_size: Float[Array, "*batch K 3"]
    table_texture: Float[Array, "*batch K"]
    table_active: Bool[Array, "*batch K"]
    leg_pose: Float[Array, "*batch M 3"]
    leg_width: Float[Array, "*batch M"]
    leg_texture: Float[Array, "*batch M"]
    leg_parent: Int[Array, "*batch M"]
    leg_corner: Int[Array, "*batch M"]
    leg_active: Bool[Array, "*batch M"]

    @property
    def max_tables(self) -> int:
        return self.table_pose.shape[-2]

    @property
    def max_legs(self) -> int:
        return self.leg_pose.shape[-2]

    @property
    def num_tables(self) -> Int[Array, "..."]:
        return jnp.sum(self.table_active, -1)

    @property
    def num_legs(self) -> Int[Array, "..."]:
        return jnp.sum(self.leg_active, -1)

    @classmethod
    def empty(cls, max_tables: int, max_legs: int, params: ModelParams | None = None) -> "Board":
        """An empty board with the given capacities; sizes default to ``params``."""
        if int(max_tables) < 1:
            raise ValueError(f"max_tables must be >= 1, got {max_tables}")
        if int(max_legs) < 1:
            raise ValueError(f"max_legs must be >= 1, got {max_legs}")
        params = ModelParams.paper() if params is None else params
        return _empty_board(cls, int(max_tables), int(max_legs), params.table_width, params.table_breadth,
                            params.leg_width)

    @classmethod
    def from_lists(
        cls,
        tables: Sequence[Sequence] = (),
        legs: Sequence[Sequence] = (),
        *,
        max_tables: int = 16,
        max_legs: int = 64,
        params: ModelParams | None = None,
    ) -> "Board":
        """Build a board from plain lists.

        ``tables``: rows ``(x, y, theta)``. ``legs``: rows ``(x, y, theta)`` or
        ``(x, y, theta, parent, corner)`` with ``parent`` an index into ``tables`` or -1.
        """
        tables = [tuple(t) for t in tables]
        legs = [tuple(leg) for leg in legs]
        if len(tables) > max_tables:
            raise ValueError(f"tables: {len(tables)} given but max_tables is {max_tables}")
        if len(legs) > max_legs:
            raise ValueError(f"legs: {len(legs)} given but max_legs is {max_legs}")
        board = cls.empty(max_tables, max_legs, params)
        tp = np.zeros((max_tables, 3))
        lp = np.zeros((max_legs, 3))
        parent = np.full(max_legs, -1, np.int32)
        corner = np.full(max_legs, -1, np.int32)
        for i, t in enumerate(tables):
            if len(t) != 3:
                raise ValueError(f"tables[{i}] must be (x, y, theta), got {t!r}")
            tp[i] = t
        for j, leg in enumerate(legs):
            if len(leg) not in (3, 5):
                raise ValueError(f"legs[{j}] must be (x, y, theta[, parent, corner]), got {leg!r}")
            lp[j] = leg[:3]
            if len(leg) == 5:
                parent[j], corner[j] = int(leg[3]), int(leg[4])
        board = eqx.tree_at(
            lambda b: (b.table_pose, b.table_active, b.leg_pose, b.leg_parent, b.leg_corner, b.leg_active),
            board,
            (
                jnp.asarray(tp, board.table_pose.dtype),
                jnp.arange(max_tables) < len(tables),
                jnp.asarray(lp, board.leg_pose.dtype),
                jnp.asarray(parent),
                jnp.asarray(corner),
                jnp.arange(max_legs) < len(legs),
            ),
        )
        validate_board(board)
        return board

    def summary(self) -> str:
        """A readable listing of the active hypotheses."""
        lines = [f"Board: {int(self.num_tables)}/{self.max_tables} tables, {int(self.num_legs)}/{self.max_legs} legs"]
        for k in np.flatnonzero(np.asarray(self.table_active)):
            x, y, th = np.asarray(self.table_pose[k])
            lines.append(f"  table[{k}] x={x:.3f} y={y:.3f} theta={th:.3f}")
        for j in np.flatnonzero(np.asarray(self.leg_active)):
            x, y, th = np.asarray(self.leg_pose[j])
            p, c = int(self.leg_parent[j]), int(self.leg_corner[j])
            parent = f"table[{p}] corner {c}" if p >= 0 else "null cause"
            lines.append(f"  leg[{j}] x={x:.3f} y={y:.3f} theta={th:.3f} <- {parent}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        if self.table_pose.ndim != 2 or isinstance(self.table_pose, jax.core.Tracer):
            return f"Board(batch shape {self.table_pose.shape[:-2]}, K={self.max_tables}, M={self.max_legs})"
        return self.summary()


class Shapelets(eqx.Module):
    """A masked queue of allocentric contact reports.

    ``xy`` in dm, ``theta`` the outward normal of the touched surface (rad, world frame),
    ``texture`` dimensionless. ``sigma`` (optional): each report's own spreads
    ``(sigma_r dm, sigma_theta rad)``, which then replace the model's in its
    likelihood; without it every report has the model's.
    """

    xy: Float[Array, "*batch S 2"]
    theta: Float[Array, "*batch S"]
    texture: Float[Array, "*batch S"]
    mask: Bool[Array, "*batch S"]
    sigma: Float[Array, "*batch S 2"] | None = None

    @property
    def capacity(self) -> int:
        return self.xy.shape[-2]

    @classmethod
    def from_list(cls, rows: Sequence[Sequence], capacity: int = QUEUE_LENGTH) -> "Shapelets":
        """From rows ``(x, y, theta)`` or ``(x, y, theta, texture)``."""
        rows = [tuple(r) for r in rows]
        if len(rows) > capacity:
            raise ValueError(f"shapelets: {len(rows)} given but the queue holds {capacity}")
        data = np.zeros((capacity, 4))
        for i, r in enumerate(rows):
            if len(r) not in (3, 4):
                raise ValueError(f"shapelets[{i}] must be (x, y, theta[, texture]), got {r!r}")
            data[i, : len(r)] = r
        return cls.from_arrays(data[:, :2], data[:, 2], data[:, 3], np.arange(capacity) < len(rows))

    @classmethod
    def from_arrays(cls, xy, theta, texture=None, mask=None, sigma=None) -> "Shapelets":
        """From arrays ``xy [S, 2]``, ``theta [S]`` (and optional ``texture``, ``mask``,
        per-report spreads ``sigma [S, 2]``)."""
        xy = np.asarray(xy, dtype=float)
        theta = np.asarray(theta, dtype=float)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"shapelets xy must have shape [S, 2], got {xy.shape}")
        if theta.shape != xy.shape[:1]:
            raise ValueError(f"shapelets theta must have shape [{xy.shape[0]}], got {theta.shape}")
        texture = np.zeros_like(theta) if texture is None else np.asarray(texture, dtype=float)
        mask = np.ones(theta.shape, bool) if mask is None else np.asarray(mask, dtype=bool)
        if texture.shape != theta.shape:
            raise ValueError(f"shapelets texture must have shape {theta.shape}, got {texture.shape}")
        if mask.shape != theta.shape:
            raise ValueError(f"shapelets mask must have shape {theta.shape}, got {mask.shape}")
        if sigma is not None:
            sigma = np.asarray(sigma, dtype=float)
            if sigma.shape != theta.shape + (2,):
                raise ValueError(f"shapelets sigma must have shape {theta.shape + (2,)}, got {sigma.shape}")
        # Checked in the precision the arrays will have: 1e300 is finite in float64 and
        # infinite in float32.
        dtype = jnp.zeros(()).dtype
        with np.errstate(over="ignore"):
            xy, theta, texture = (np.asarray(a, dtype) for a in (xy, theta, texture))
        for name, values in (("xy", xy), ("theta", theta), ("texture", texture)):
            bad = ~np.isfinite(values[mask])
            if np.any(bad):
                index = int(np.flatnonzero(mask)[np.flatnonzero(bad.reshape(bad.shape[0], -1).any(-1))[0]])
                raise ValueError(f"shapelets[{index}].{name} must be finite in {dtype} (NaN, inf or too large)")
        if sigma is not None:
            sigma = np.asarray(sigma, dtype)
            bad = ~(np.isfinite(sigma) & (sigma > 0)).all(-1) & mask
            if np.any(bad):
                raise ValueError(f"shapelets[{int(np.flatnonzero(bad)[0])}].sigma must be finite and positive, "
                                 f"got {sigma[np.flatnonzero(bad)[0]].tolist()}")
            sigma = jnp.asarray(sigma)
        return cls(jnp.asarray(xy), jnp.asarray(theta), jnp.asarray(texture), jnp.asarray(mask), sigma)


def validate_board(board: Board) -> None:
    """Raise ``ValueError`` naming the field if a concrete board is malformed."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(board)):
        return
    K, M = board.max_tables, board.max_legs
    shapes = {
        "table_pose": (K, 3), "table_size": (K, 3), "table_texture": (K,), "table_active": (K,),
        "leg_pose": (M, 3), "leg_width": (M,), "leg_texture": (M,), "leg_parent": (M,),
        "leg_corner": (M,), "leg_active": (M,),
    }
    for name, shape in shapes.items():
        got = getattr(board, name).shape
        if got[-len(shape):] != shape:
            raise ValueError(f"board.{name} must have shape [..., {', '.join(map(str, shape))}], got {got}")
    for name in ("table_pose", "table_size", "table_texture", "leg_pose", "leg_width", "leg_texture"):
        if not np.all(np.isfinite(np.asarray(getattr(board, name)))):
            raise ValueError(f"board.{name} must be finite")
    parent = np.asarray(board.leg_parent)
    corner = np.asarray(board.leg_corner)
    active = np.asarray(board.leg_active)
    if np.any((parent < -1) | (parent >= K)):
        raise ValueError(f"board.leg_parent must lie in [-1, {K - 1}] (max_tables={K}), got {parent[(parent < -1) | (parent >= K)]}")
    bad_corner = active & (parent >= 0) & ((corner < 0) | (corner > 3))
    if np.any(bad_corner):
        raise ValueError("board.leg_corner must lie in [0, 3] for every leg with a parent")
    if np.any(np.asarray(board.table_size) <= 0) or np.any(np.asarray(board.leg_width) <= 0):
        raise ValueError("board.table_size and board.leg_width must be positive")


def validate_shapelets(shapelets: Shapelets) -> None:
    """Raise ``ValueError`` if concrete shapelets are malformed."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(shapelets)):
        return
    xy, th = np.asarray(shapelets.xy), np.asarray(shapelets.theta)
    if xy.shape[-1] != 2 or th.shape != xy.shape[:-1]:
        raise ValueError(f"shapelets xy/theta shapes disagree: {xy.shape} vs {th.shape}")
    live = np.asarray(shapelets.mask)
    if not (np.all(np.isfinite(xy[live])) and np.all(np.isfinite(th[live]))):
        raise ValueError("shapelets coordinates must be finite (NaN or inf found)")
    if shapelets.sigma is not None:
        sigma = np.asarray(shapelets.sigma)
        if sigma.shape != th.shape + (2,):
            raise ValueError(f"shapelets sigma must have shape {th.shape + (2,)}, got {sigma.shape}")
        if not np.all((np.isfinite(sigma) & (sigma > 0))[live]):
            raise ValueError("shapelets sigma must be finite and positive where the mask is set")


class LegRow(eqx.Module):
    """One leg slot's fields (scalars)."""

    pose: Float[Array, "3"]
    width: Float[Array, ""]
    texture: Float[Array, ""]
    parent: Int[Array, ""]
    corner: Int[Array, ""]
    active: Bool[Array, ""]


class TableRow(eqx.Module):
    """One table slot's fields (scalars)."""

    pose: Float[Array, "3"]
    size: Float[Array, "3"]
    texture: Float[Array, ""]
    active: Bool[Array, ""]


def leg_row(board: Board, j) -> LegRow:
    """The fields of leg slot ``j``."""
    return LegRow(board.leg_pose[j], board.leg_width[j], board.leg_texture[j],
                  board.leg_parent[j], board.leg_corner[j], board.leg_active[j])


def table_row(board: Board, k) -> TableRow:
    """The fields of table slot ``k``."""
    return TableRow(board.table_pose[k], board.table_size[k], board.table_texture[k], board.table_active[k])


@jax.custom_vjp
def _take_row(x: Array, k) -> Array:
    return x[k]


def _take_row_fwd(x, k):
    return x[k], (x, k)


def _take_row_bwd(residuals, cotangent):
    # The row's cotangent written into a zero array by a select: where many children
    # read one row, their cotangents are then summed by a reduction over them, not
    # added into the row one child at a time (on a GPU an atomic add, in an order
    # that changes from run to run).
    x, k = residuals
    at_k = (jnp.arange(x.shape[0]) == k).reshape((-1,) + (1,) * (x.ndim - 1))
    return jnp.where(at_k, cotangent, jnp.zeros_like(x)), None


_take_row.defvjp(_take_row_fwd, _take_row_bwd)


def parent_row(board: Board, k) -> TableRow:
    """``table_row(board, k)`` for a leg's parent slot ``k``: the same values, and a
    gradient the same from run to run on any device however many legs share the
    parent (the per-pose map's polish differentiates through it: on one H100 its
    poses had differed by up to 0.003 between two runs of one seed)."""
    return TableRow(_take_row(board.table_pose, k), _take_row(board.table_size, k),
                    _take_row(board.table_texture, k), board.table_active[k])


def set_leg(board: Board, j, row: LegRow) -> Board:
    """``board`` with leg slot ``j`` replaced by ``row``."""
    return eqx.tree_at(
        lambda b: (b.leg_pose, b.leg_width, b.leg_texture, b.leg_parent, b.leg_corner, b.leg_active),
        board,
        (board.leg_pose.at[j].set(row.pose), board.leg_width.at[j].set(row.width),
         board.leg_texture.at[j].set(row.texture), board.leg_parent.at[j].set(row.parent),
         board.leg_corner.at[j].set(row.corner), board.leg_active.at[j].set(row.active)),
    )


def set_table(board: Board, k, row: TableRow) -> Board:
    """``board`` with table slot ``k`` replaced by ``row``."""
    return eqx.tree_at(
        lambda b: (b.table_pose, b.table_size, b.table_texture, b.table_active),
        board,
        (board.table_pose.at[k].set(row.pose), board.table_size.at[k].set(row.size),
         board.table_texture.at[k].set(row.texture), board.table_active.at[k].set(row.active)),
    )


def canonical_table_heading(theta: Float[Array, "*n"]) -> tuple[Float[Array, "*n"], Bool[Array, "*n"]]:
    """A table heading on ``[-pi/2, pi/2)`` and whether reaching it took an odd number
    of half turns (then the table's corners are relabelled ``c -> (c + 2) % 4``)."""
    canonical = wrap_angle(theta, TABLE_HEADING_PERIOD)
    turns = jnp.round((theta - canonical) / TABLE_HEADING_PERIOD).astype(jnp.int32)
    return canonical, (turns % 2) == 1


def relabel_corner(corner: Int[Array, "*n"], flipped: Bool[Array, "*n"]) -> Int[Array, "*n"]:
    """A corner index after its table turned by half a turn where ``flipped`` (the
    corners ``(+,+), (-,+), (-,-), (+,-)`` trade places with their opposites)."""
    return jnp.where(flipped & (corner >= 0), (corner + 2) % 4, corner)


def canonical_board(board: Board) -> Board:
    """The same board with every heading in its fundamental domain: leg headings on
    ``[-pi/4, pi/4)``, table headings on ``[-pi/2, pi/2)`` and the children of a table
    that turned by half a turn relabelled (any batch shape; the log-joint is unchanged)."""
    theta, flipped = canonical_table_heading(board.table_pose[..., 2])
    parent = jnp.clip(board.leg_parent, 0)
    child_flipped = (board.leg_parent >= 0) & jnp.take_along_axis(flipped, parent, -1)
    return eqx.tree_at(
        lambda b: (b.table_pose, b.leg_pose, b.leg_corner), board,
        (board.table_pose.at[..., 2].set(theta),
         board.leg_pose.at[..., 2].set(wrap_angle(board.leg_pose[..., 2], LEG_HEADING_PERIOD)),
         relabel_corner(board.leg_corner, child_flipped)))


# One program for every field (op by op, each field's fill compiled on its own in
# every process); inside another trace it is inlined.
@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _empty_board(cls, max_tables: int, max_legs: int, table_width, table_breadth, leg_width) -> Board:
    size = jnp.broadcast_to(jnp.stack([jnp.asarray(table_width), jnp.asarray(table_breadth), jnp.asarray(leg_width)]),
                            (max_tables, 3))
    return cls(
        table_pose=jnp.zeros((max_tables, 3)),
        table_size=jnp.asarray(size, dtype=jnp.zeros(()).dtype),
        table_texture=jnp.zeros(max_tables),
        table_active=jnp.zeros(max_tables, bool),
        leg_pose=jnp.zeros((max_legs, 3)),
        leg_width=jnp.full(max_legs, leg_width, dtype=jnp.zeros(()).dtype),
        leg_texture=jnp.zeros(max_legs),
        leg_parent=jnp.full(max_legs, -1, jnp.int32),
        leg_corner=jnp.full(max_legs, -1, jnp.int32),
        leg_active=jnp.zeros(max_legs, bool),
    )

