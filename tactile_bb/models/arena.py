"""The arena's blackboard: one board for the whole trajectory, with wall pieces as a
second object class and free space as negative evidence (MODEL.md section 8's
future work: a persistent map, null shapelets, other object classes).

The hierarchy is the paper's (tables -> legs -> shapelets, the same potentials), and
two factors join it:

* **Wall pieces** ``(x, y, phi)``: a straight stretch of wall of length
  ``wall_length`` centred at ``(x, y)`` whose outward normal (the side a whisker
  touches) is at ``phi``. A piece is a rival cause of a shapelet in the noisy-OR of
  eq. 16: ``alpha_S exp(-Delta_WS)`` with ``Delta_WS`` the squared perpendicular
  distance over ``sigma_r`` plus the squared normal error over ``sigma_theta``, for a
  shapelet whose foot lies on the piece. A piece has the prior ``c_W delta3`` of an
  orphan leg; two pieces that cover the same stretch pay ``eps_o``, and so does
  every conflict of a piece with a table (the piece crosses the table's footprint,
  or the table's centre stands behind it) or with a leg (standing behind it).
* **Free space**: every whisker that swept without touching, and the robot's own
  body, mark a raster of free cells (``FreeSpace``). A leg pays ``free_weight`` nats
  times the fraction of sample points of its interior that lie in free cells; a
  wall piece likewise for points just behind its surface.

Locality. A leg-shapelet or wall-shapelet factor is exactly 1 (no contribution)
beyond ``cut_radius`` of the object's centre: the truncated model is the model, and
every move then touches only the shapelets of the 3 x 3 grid cells around it
(``ShapeletGrid``, cells of side ``cut_radius + reach`` with ``reach`` the largest
displacement a local move may make). A move's cost is O(9 C + M + K + W) for cell
capacity C, independent of the total number of shapelets S; the full log-joint
(``arena_log_joint``, O((M + W) S)) serves the periodic refresh and the tests. The
grid and the free-space raster are built in ``arena_data``.

The literal side rule of eq. 12 (the side nearest the shapelet) is kept for the
paper's mode; ``side_rule="soft"`` weighs the four sides by distance and angle
together, ``-log sum_m exp(-Delta_m)``, so that a report that noise moved past a
corner is not scored against the wrong side's normal.
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from tactile_bb.arrays import device_full
from tactile_bb.geometry import rects_overlap_trig, wrap_angle
# The data's types and builders, named here too: ``arena`` is the model's public module.
from tactile_bb.models.arena_data import ArenaData, FreeSpace, ShapeletGrid, arena_data, build_grid, rasterise_free_space
from tactile_bb.models.board import Board, LegRow, Shapelets, leg_row
from tactile_bb.models.classes import TableClasses
from tactile_bb.models.logjoint import delta_leg_shapelet, log_joint_terms, report_spreads
from tactile_bb.params import ModelParams

_QUARTER = math.pi / 2


class ArenaModel(eqx.Module):
    """The model constants of the arena board: the paper's ``params`` and the new
    factors' (lengths in dm, weights in nats). With ``table_classes`` a table's size
    is one of the classes' (its prior joins the log-joint); without, every table has
    the size of ``params``."""

    params: ModelParams
    table_classes: TableClasses | None = None
    walls: bool = eqx.field(static=True, default=True)
    free_space: bool = eqx.field(static=True, default=True)
    side_rule: Literal["nearest", "soft"] = eqx.field(static=True, default="soft")
    wall_length: float = eqx.field(static=True, default=1.2)
    wall_reach: float = eqx.field(static=True, default=0.5)  # perpendicular cut of a wall factor
    c_W: float = eqx.field(static=True, default=0.1)
    free_weight: float = eqx.field(static=True, default=10.0)
    cut_radius: float = eqx.field(static=True, default=0.85)
    reach: float = eqx.field(static=True, default=0.3)  # a local move's largest displacement

    def __check_init__(self):
        if self.side_rule not in ("nearest", "soft"):
            raise ValueError(f"side_rule must be 'nearest' or 'soft', got {self.side_rule!r}")
        for name in ("wall_length", "wall_reach", "c_W", "cut_radius", "reach"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ArenaModel.{name} must be positive, got {getattr(self, name)}")
        if self.free_weight < 0:
            raise ValueError(f"ArenaModel.free_weight must be >= 0, got {self.free_weight}")
        if math.hypot(self.wall_length / 2, self.wall_reach) > self.cut_radius:
            raise ValueError("ArenaModel: a wall piece's factor must end within cut_radius of its centre")

    @property
    def cell(self) -> float:
        """Side of a grid cell (dm): a 3 x 3 block around a move's centre then holds
        every shapelet within ``cut_radius`` of its old and its new pose."""
        return self.cut_radius + self.reach


class ArenaBoard(eqx.Module):
    """The paper's board (tables, legs) and ``W`` wall-piece slots."""

    board: Board
    wall_pose: Float[Array, "*batch W 3"]
    wall_active: Bool[Array, "*batch W"]

    @property
    def max_walls(self) -> int:
        return self.wall_pose.shape[-2]

    @classmethod
    def empty(cls, max_tables: int, max_legs: int, max_walls: int, params: ModelParams | None = None) -> "ArenaBoard":
        if int(max_walls) < 1:
            raise ValueError(f"max_walls must be >= 1, got {max_walls}")
        board = Board.empty(max_tables, max_legs, params)
        return cls(board, device_full((max_walls, 3), 0.0, board.leg_pose.dtype), device_full(max_walls, False, bool))


# --------------------------------------------------------------------------- factors
_LEG_SAMPLES = np.array([(u, v) for u in (-0.6, 0.0, 0.6) for v in (-0.6, 0.0, 0.6)])  # x half-width
_WALL_SAMPLES = np.linspace(-0.45, 0.45, 7)  # x wall length, along the piece
_WALL_DEPTH = 0.15  # dm behind the surface


def leg_free_log_factor(model: ArenaModel, free: FreeSpace, pose: Float[Array, "3"], width, active) -> Float[Array, ""]:
    """``-free_weight`` times the fraction of the leg's interior sample points in free space."""
    if not model.free_space:
        return jnp.zeros((), pose.dtype)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    local = jnp.asarray(_LEG_SAMPLES, pose.dtype) * (width / 2)
    x = pose[0] + c * local[:, 0] - s * local[:, 1]
    y = pose[1] + s * local[:, 0] + c * local[:, 1]
    fraction = jnp.mean(free.lookup(x, y).astype(pose.dtype))
    return jnp.where(active, -model.free_weight * fraction, 0.0)


def wall_free_log_factor(model: ArenaModel, free: FreeSpace, pose: Float[Array, "3"], active) -> Float[Array, ""]:
    """``-free_weight`` times the fraction of points just behind the piece that are free."""
    if not model.free_space:
        return jnp.zeros((), pose.dtype)
    nx, ny = jnp.cos(pose[2]), jnp.sin(pose[2])
    along = jnp.asarray(_WALL_SAMPLES, pose.dtype) * model.wall_length
    x = pose[0] - _WALL_DEPTH * nx - along * ny
    y = pose[1] - _WALL_DEPTH * ny + along * nx
    fraction = jnp.mean(free.lookup(x, y).astype(pose.dtype))
    return jnp.where(active, -model.free_weight * fraction, 0.0)


def _rows(values, index):
    """``values[index]``, or ``None`` for reports without their own spreads."""
    return None if values is None else values[index]


def leg_shapelet_delta(model: ArenaModel, leg: LegRow, xy, theta, texture, sigma=None) -> Float[Array, "*n"]:
    """Delta_LS of eq. 12 under the model's side rule, for many shapelets (over the
    reports' own spreads ``sigma [*n, 2]`` where given)."""
    params = model.params
    if model.side_rule == "nearest":
        return delta_leg_shapelet(params, leg, xy, theta, texture, sigma)
    sigma_r, sigma_theta, _ = report_spreads(params, sigma)
    c, s = jnp.cos(leg.pose[2]), jnp.sin(leg.pose[2])
    dx, dy = xy[..., 0] - leg.pose[0], xy[..., 1] - leg.pose[1]
    px, py = c * dx + s * dy, c * dy - s * dx
    half = leg.width / 2
    terms = []
    for m, (u, v) in enumerate(((px, py), (py, -px), (-px, -py), (-py, px))):  # side m's normal and tangent
        r2 = (u - half) ** 2 + jnp.maximum(jnp.abs(v) - half, 0.0) ** 2
        angle = wrap_angle(theta - leg.pose[2] - m * _QUARTER)
        terms.append(r2 / sigma_r**2 + (angle / sigma_theta) ** 2)
    return -jax.nn.logsumexp(-jnp.stack(terms), 0) + ((leg.texture - texture) / params.sigma_tau) ** 2


def leg_shapelet_log_terms(model: ArenaModel, leg: LegRow, xy, theta, texture, mask, sigma=None) -> Float[Array, "*n"]:
    """``log(alpha_S) - Delta_LS`` per shapelet; -inf where the leg is inactive, the
    shapelet masked, or beyond ``cut_radius`` of the leg's centre."""
    delta = leg_shapelet_delta(model, leg, xy, theta, texture, sigma)
    near = (xy[..., 0] - leg.pose[0]) ** 2 + (xy[..., 1] - leg.pose[1]) ** 2 < model.cut_radius**2
    return jnp.where(leg.active & mask & near, report_spreads(model.params, sigma)[2] - delta, -jnp.inf)


def wall_shapelet_log_terms(model: ArenaModel, pose, active, xy, theta, mask, sigma=None) -> Float[Array, "*n"]:
    """``log(alpha_S) - Delta_WS`` per shapelet whose foot lies on the piece (and
    within ``wall_reach`` of it); -inf otherwise."""
    params = model.params
    nx, ny = jnp.cos(pose[2]), jnp.sin(pose[2])
    dx, dy = xy[..., 0] - pose[0], xy[..., 1] - pose[1]
    normal, along = nx * dx + ny * dy, nx * dy - ny * dx
    on = (jnp.abs(along) <= model.wall_length / 2) & (jnp.abs(normal) <= model.wall_reach)
    sigma_r, sigma_theta, log_alpha = report_spreads(params, sigma)
    delta = (normal / sigma_r) ** 2 + (wrap_angle(theta - pose[2]) / sigma_theta) ** 2
    return jnp.where(active & mask & on & model.walls, log_alpha - delta, -jnp.inf)


def wall_overlap_counts(model: ArenaModel, wall_pose, wall_active, pose, active, exclude) -> Int[Array, ""]:
    """How many active pieces other than slot ``exclude`` cover the same stretch as a
    piece at ``pose`` (more than half of it): facing within an eighth of a turn, each
    centre within half a length along the other piece and a reach across it."""
    # Measured in both pieces' frames: in one frame alone the relation is not
    # symmetric, and the full log-joint's pair count (half the sum of these counts)
    # would then disagree with a move's change of one piece's count.
    def within(x, y, theta, px, py):  # (px, py) near the piece at (x, y, theta)?
        nx, ny = jnp.cos(theta), jnp.sin(theta)
        dx, dy = px - x, py - y
        return (jnp.abs(nx * dy - ny * dx) < model.wall_length / 2) & (jnp.abs(nx * dx + ny * dy) < model.wall_reach)

    facing = jnp.cos(wall_pose[:, 2] - pose[2]) > math.cos(_QUARTER / 2)
    hit = (facing & within(pose[0], pose[1], pose[2], wall_pose[:, 0], wall_pose[:, 1])
           & within(wall_pose[:, 0], wall_pose[:, 1], wall_pose[:, 2], pose[0], pose[1]))
    others = wall_active & (jnp.arange(wall_pose.shape[0]) != exclude)
    return jnp.where(active, jnp.sum(hit & others), 0)


def table_wall_crossings(model: ArenaModel, table_pose, table_size, table_active, wall_pose, wall_active) -> Int[Array, "..."]:
    """How many active wall pieces cross the footprint of a table (its leg-centre
    rectangle grown by a leg): a table does not stand through a wall. ``wall_pose``
    may hold many pieces along its leading axis."""
    if not model.walls:
        return jnp.zeros((), jnp.int32)
    extent = table_size[:2] + table_size[2]
    along = wall_pose[..., 2] + _QUARTER  # the segment's direction
    hits = rects_overlap_trig(table_pose, extent, jnp.cos(table_pose[2]), jnp.sin(table_pose[2]),
                              jnp.stack([wall_pose[..., 0], wall_pose[..., 1], along]),
                              jnp.asarray([model.wall_length, 1e-3], table_pose.dtype), jnp.cos(along), jnp.sin(along))
    return jnp.where(table_active, jnp.sum(hits & wall_active), 0)


def behind_walls(model: ArenaModel, point, depth, active, wall_pose, wall_active) -> Int[Array, ""]:
    """How many active wall pieces ``point`` lies behind, by less than ``depth``
    (within the piece's length along it): a leg or table there would stand inside or
    beyond the wall that the piece's reports came from."""
    if not model.walls:
        return jnp.zeros((), jnp.int32)
    nx, ny = jnp.cos(wall_pose[..., 2]), jnp.sin(wall_pose[..., 2])
    dx, dy = point[0] - wall_pose[..., 0], point[1] - wall_pose[..., 1]
    normal, along = nx * dx + ny * dy, nx * dy - ny * dx
    hit = (normal < 0) & (normal > -depth) & (jnp.abs(along) <= model.wall_length / 2)
    return jnp.where(active, jnp.sum(hit & wall_active), 0)


def table_wall_conflicts(model: ArenaModel, table_pose, table_size, table_active, wall_pose, wall_active):
    """Pieces a table's footprint crosses plus pieces its centre stands behind (by up
    to half the footprint's diagonal)."""
    extent = table_size[:2] + table_size[2]
    depth = 0.5 * jnp.sqrt(jnp.sum(extent**2))
    return (table_wall_crossings(model, table_pose, table_size, table_active, wall_pose, wall_active)
            + behind_walls(model, table_pose, depth, table_active, wall_pose, wall_active))


def leg_wall_conflicts(model: ArenaModel, leg_pose, leg_width, leg_active, wall_pose, wall_active):
    """Pieces a leg's centre stands behind (by up to two leg widths)."""
    return behind_walls(model, leg_pose, 2 * leg_width, leg_active, wall_pose, wall_active)


def wall_log_prior(model: ArenaModel, active) -> Float[Array, ""]:
    return jnp.where(active, math.log(model.c_W) + jnp.log(model.params.delta3), 0.0)


# --------------------------------------------------------------------------- full
class ArenaTerms(eqx.Module):
    """The arena log-joint by factor group (nats)."""

    structure: Float[Array, ""]  # tables, leg priors, overlaps (the paper's factors), table classes
    shapelets: Float[Array, ""]
    walls: Float[Array, ""]  # priors and overlaps of the wall pieces, tables crossing them
    free: Float[Array, ""]

    @property
    def total(self) -> Float[Array, ""]:
        return self.structure + self.shapelets + self.walls + self.free


def _all_terms(model: ArenaModel, arena: ArenaBoard, shapelets: Shapelets) -> Float[Array, "N S"]:
    board = arena.board
    legs = jax.vmap(lambda j: leg_row(board, j))(jnp.arange(board.max_legs))
    sh = shapelets
    leg_terms = jax.vmap(lambda leg: leg_shapelet_log_terms(model, leg, sh.xy, sh.theta, sh.texture, sh.mask, sh.sigma))(legs)
    wall_terms = jax.vmap(lambda p, a: wall_shapelet_log_terms(model, p, a, sh.xy, sh.theta, sh.mask, sh.sigma))(
        arena.wall_pose, arena.wall_active)
    return jnp.concatenate([leg_terms, wall_terms], 0)


def shapelet_cause_sums(model: ArenaModel, arena: ArenaBoard, shapelets: Shapelets) -> Float[Array, " S"]:
    """``c_S + sum over legs and walls of alpha_S exp(-Delta)`` per shapelet (c_S where masked)."""
    terms = _all_terms(model, arena, shapelets)
    return model.params.c_S + jnp.sum(jnp.exp(terms), 0)


def local_cause_sums(model: ArenaModel, arena: ArenaBoard, data: ArenaData) -> Float[Array, " S"]:
    """``shapelet_cause_sums`` from each object's block alone, O((M + W) 9 C + S): an
    object's factor ends within ``cut_radius`` of it, and its block holds every
    shapelet that near (the same sums as the full pass, summed in another order)."""
    board, sh = arena.board, data.shapelets

    def block_of(point):
        index, safe, valid = block_shapelets(data, point)
        return jnp.where(valid, index, sh.capacity), safe, valid

    def leg_part(j):
        leg = leg_row(board, j)
        index, safe, valid = block_of(leg.pose[:2])
        return index, jnp.exp(leg_shapelet_log_terms(model, leg, sh.xy[safe], sh.theta[safe], sh.texture[safe], valid,
                                                     _rows(sh.sigma, safe)))

    def wall_part(pose, active):
        index, safe, valid = block_of(pose[:2])
        return index, jnp.exp(wall_shapelet_log_terms(model, pose, active, sh.xy[safe], sh.theta[safe], valid,
                                                      _rows(sh.sigma, safe)))

    leg_index, leg_value = jax.vmap(leg_part)(jnp.arange(board.max_legs))
    wall_index, wall_value = jax.vmap(wall_part)(arena.wall_pose, arena.wall_active)
    index = jnp.concatenate([leg_index.reshape(-1), wall_index.reshape(-1)])
    value = jnp.concatenate([leg_value.reshape(-1), wall_value.reshape(-1)])
    return model.params.c_S + jnp.zeros(sh.capacity, value.dtype).at[index].add(value, mode="drop")


def arena_log_joint_terms(model: ArenaModel, arena: ArenaBoard, data: ArenaData, cause_sums=None) -> ArenaTerms:
    """Every factor of the arena log-joint, grouped (pure). With ``cause_sums`` (from
    ``local_cause_sums``) the shapelets' part costs O(S); without, the reference
    pass over every object and shapelet, O((M + W) S)."""
    board, params, sh = arena.board, model.params, data.shapelets
    empty = Shapelets(sh.xy[:0], sh.theta[:0], sh.texture[:0], sh.mask[:0])
    paper = log_joint_terms(params, board, empty)
    if cause_sums is None:
        terms = _all_terms(model, arena, sh)
        null = jnp.broadcast_to(jnp.log(params.c_S), (1, sh.capacity))
        shapelet_part = jnp.sum(jnp.where(sh.mask, jax.nn.logsumexp(jnp.concatenate([null, terms], 0), 0), 0.0))
    else:
        shapelet_part = jnp.sum(jnp.where(sh.mask, jnp.log(cause_sums), 0.0))
    W = arena.max_walls
    wall_prior = jnp.sum(jax.vmap(lambda a: wall_log_prior(model, a))(arena.wall_active))
    wall_pairs = jnp.sum(jax.vmap(lambda p, a, w: wall_overlap_counts(model, arena.wall_pose, arena.wall_active, p, a, w))(
        arena.wall_pose, arena.wall_active, jnp.arange(W))) // 2
    free = (jnp.sum(jax.vmap(lambda p, w, a: leg_free_log_factor(model, data.free, p, w, a))(
        board.leg_pose, board.leg_width, board.leg_active))
        + jnp.sum(jax.vmap(lambda p, a: wall_free_log_factor(model, data.free, p, a))(arena.wall_pose, arena.wall_active)))
    crossings = (jnp.sum(jax.vmap(lambda p, z, a: table_wall_conflicts(model, p, z, a, arena.wall_pose, arena.wall_active))(
        board.table_pose, board.table_size, board.table_active))
        + jnp.sum(jax.vmap(lambda p, w, a: leg_wall_conflicts(model, p, w, a, arena.wall_pose, arena.wall_active))(
            board.leg_pose, board.leg_width, board.leg_active)))
    walls = wall_prior + (wall_pairs + crossings) * jnp.log(params.eps_o)
    structure = paper.total
    if model.table_classes is not None:
        classes = model.table_classes
        structure = (structure + classes.log_prior_sum(board.table_size, board.table_active)
                     + jnp.sum(classes.leg_width_log_priors(params.sigma_w, board.leg_active, board.leg_parent,
                                                            board.table_active, board.table_size)))
    return ArenaTerms(structure, shapelet_part, walls, free)


def arena_log_joint(model: ArenaModel, arena: ArenaBoard, data: ArenaData, cause_sums=None) -> Float[Array, ""]:
    """The log of the unnormalised joint of the arena board (nats); see
    ``arena_log_joint_terms`` for ``cause_sums``."""
    return arena_log_joint_terms(model, arena, data, cause_sums).total


# --------------------------------------------------------------------------- local
class BlockChange(eqx.Module):
    """A move's effect on the cached cause sums: the block's shapelet ``index [B]``
    (-1 for none) and their new sums."""

    index: Int[Array, " B"]
    sums: Float[Array, " B"]


def block_shapelets(data: ArenaData, point: Float[Array, "2"]):
    """The shapelets of the 3 x 3 cells around ``point``: their ``index [B]`` (-1 for
    an empty place), gather-safe indices and whether each is an active shapelet."""
    index = data.grid.block(point)
    safe = jnp.clip(index, 0)
    return index, safe, (index >= 0) & data.shapelets.mask[safe]


def block_centre(old_pose, old_active, new_pose, new_active):
    """The point a move's block is centred on, and whether the block covers both poses
    (their positions at most ``2 reach`` apart when both are active)."""
    both = old_active & new_active
    mid = jnp.where(both, (old_pose[:2] + new_pose[:2]) / 2, jnp.where(new_active, new_pose[:2], old_pose[:2]))
    gap2 = jnp.where(both, jnp.sum((old_pose[:2] - new_pose[:2]) ** 2), 0.0)
    return mid, gap2


def delta_shapelets(params: ModelParams, cause_sums, index, valid, old_terms, new_terms) -> tuple[Float[Array, ""], Float[Array, " B"]]:
    """Change of the shapelet log-likelihood over one block and the block's new sums."""
    old_sums = cause_sums[jnp.clip(index, 0)]
    # Clamp at the null floor: subtracting cached contributions may drift below it.
    new_sums = jnp.maximum(old_sums - jnp.exp(old_terms) + jnp.exp(new_terms), params.c_S)
    delta = jnp.sum(jnp.where(valid, jnp.log(new_sums / old_sums), 0.0))
    return delta, new_sums


def delta_leg_local(model: ArenaModel, data: ArenaData, board: Board, cause_sums, j, new: LegRow,
                    wall_pose=None, wall_active=None):
    """Shapelet and free-space change when leg slot ``j`` becomes ``new``, over the
    block around the move (O(9 C)), and the change of its conflicts with the wall
    pieces ``wall_pose [W, 3]`` where given (O(W)). Returns ``(delta, BlockChange, covered)``:
    ``covered`` is false when the move went further than the block reaches (the
    caller rejects it, a rule symmetric in the two poses)."""
    old = leg_row(board, j)
    centre, gap2 = block_centre(old.pose, old.active, new.pose, new.active)
    index, safe, valid = block_shapelets(data, centre)
    sh = data.shapelets
    xy, theta, texture, sigma = sh.xy[safe], sh.theta[safe], sh.texture[safe], _rows(sh.sigma, safe)
    old_terms = leg_shapelet_log_terms(model, old, xy, theta, texture, valid, sigma)
    new_terms = leg_shapelet_log_terms(model, new, xy, theta, texture, valid, sigma)
    d_sh, sums = delta_shapelets(model.params, cause_sums, index, valid, old_terms, new_terms)
    d_free = (leg_free_log_factor(model, data.free, new.pose, new.width, new.active)
              - leg_free_log_factor(model, data.free, old.pose, old.width, old.active))
    if wall_pose is not None:
        d_free = d_free + jnp.log(model.params.eps_o) * (
            leg_wall_conflicts(model, new.pose, new.width, new.active, wall_pose, wall_active)
            - leg_wall_conflicts(model, old.pose, old.width, old.active, wall_pose, wall_active))
    covered = gap2 <= (2 * model.reach) ** 2
    return d_sh + d_free, BlockChange(jnp.where(valid, index, -1), sums), covered


def leg_links_local(model: ArenaModel, data: ArenaData, leg: LegRow, link_delta: float) -> Bool[Array, ""]:
    """Whether ``leg`` explains some shapelet within ``Delta_LS < link_delta``."""
    _, safe, valid = block_shapelets(data, leg.pose[:2])
    sh = data.shapelets
    sigma = _rows(sh.sigma, safe)
    terms = leg_shapelet_log_terms(model, leg, sh.xy[safe], sh.theta[safe], sh.texture[safe], valid, sigma)
    return leg.active & jnp.any((report_spreads(model.params, sigma)[2] - terms) < link_delta)


def piece_conflicts(model: ArenaModel, board: Board, pose, active, legs_active) -> Int[Array, ""]:
    """Conflicts of one wall piece with the board's tables and with the legs where
    ``legs_active [M]`` (O(K + M))."""
    tables = jax.vmap(lambda p, z, a: table_wall_conflicts(model, p, z, a, pose[None], active[None]))(
        board.table_pose, board.table_size, board.table_active)
    legs = jax.vmap(lambda p, z, a: leg_wall_conflicts(model, p, z, a, pose[None], active[None]))(
        board.leg_pose, board.leg_width, legs_active)
    return jnp.sum(tables) + jnp.sum(legs)


def delta_wall_local(model: ArenaModel, data: ArenaData, arena: ArenaBoard, cause_sums, w, new_pose, new_active,
                     link_delta: float):
    """Change of the log-joint when wall slot ``w`` becomes ``(new_pose, new_active)``:
    prior, overlaps (O(W)), tables it crosses (O(K)), shapelets over the block,
    free space. Returns ``(delta,
    BlockChange, covered, linked)``, ``linked`` whether the new piece explains a
    shapelet within ``link_delta``."""
    params = model.params
    old_pose, old_active = arena.wall_pose[w], arena.wall_active[w]
    centre, gap2 = block_centre(old_pose, old_active, new_pose, new_active)
    index, safe, valid = block_shapelets(data, centre)
    xy, theta, sigma = data.shapelets.xy[safe], data.shapelets.theta[safe], _rows(data.shapelets.sigma, safe)
    old_terms = wall_shapelet_log_terms(model, old_pose, old_active, xy, theta, valid, sigma)
    new_terms = wall_shapelet_log_terms(model, new_pose, new_active, xy, theta, valid, sigma)
    d_sh, sums = delta_shapelets(params, cause_sums, index, valid, old_terms, new_terms)
    d_prior = wall_log_prior(model, new_active) - wall_log_prior(model, old_active)
    d_overlap = (wall_overlap_counts(model, arena.wall_pose, arena.wall_active, new_pose, new_active, w)
                 - wall_overlap_counts(model, arena.wall_pose, arena.wall_active, old_pose, old_active, w)) * jnp.log(params.eps_o)
    d_free = (wall_free_log_factor(model, data.free, new_pose, new_active)
              - wall_free_log_factor(model, data.free, old_pose, old_active))
    board = arena.board
    crossing = lambda pose, active: piece_conflicts(model, board, pose, active, board.leg_active)
    d_overlap = d_overlap + (crossing(new_pose, new_active) - crossing(old_pose, old_active)) * jnp.log(params.eps_o)
    linked = new_active & jnp.any((report_spreads(params, sigma)[2] - new_terms) < link_delta)
    covered = gap2 <= (2 * model.reach) ** 2
    return d_sh + d_prior + d_overlap + d_free, BlockChange(jnp.where(valid, index, -1), sums), covered, linked


def delta_swap_local(model: ArenaModel, data: ArenaData, arena: ArenaBoard, cause_sums, j, new_leg: LegRow, w,
                     new_pose, new_active, link_delta: float):
    """Change of the log-joint when a leg and a wall piece trade places: leg slot ``j``
    becomes ``new_leg`` and wall slot ``w`` becomes ``(new_pose, new_active)``, one of
    the two active before and the other after. Everything but the leg's structure
    terms (``delta_leg_structure``, the width prior): shapelets over one block centred
    between the two, free space, the piece's prior and overlaps, and every leg, table
    and piece conflict that either enters (O(9 C + M + K + W)). Returns ``(delta,
    BlockChange, covered, linked)`` as ``delta_wall_local``: ``covered`` false when
    the two lie further apart than the block reaches."""
    params, board = model.params, arena.board
    old_leg = leg_row(board, j)
    old_pose, old_active = arena.wall_pose[w], arena.wall_active[w]
    leg_at = jnp.where(old_leg.active, old_leg.pose, new_leg.pose)
    wall_at = jnp.where(old_active, old_pose, new_pose)
    centre, gap2 = block_centre(leg_at, True, wall_at, True)
    index, safe, valid = block_shapelets(data, centre)
    sh = data.shapelets
    xy, theta, texture, sigma = sh.xy[safe], sh.theta[safe], sh.texture[safe], _rows(sh.sigma, safe)
    leg_terms = lambda leg: leg_shapelet_log_terms(model, leg, xy, theta, texture, valid, sigma)
    wall_terms = lambda pose, active: wall_shapelet_log_terms(model, pose, active, xy, theta, valid, sigma)
    new_wall_terms = wall_terms(new_pose, new_active)
    d_sh, sums = delta_shapelets(params, cause_sums, index, valid,
                                 jnp.logaddexp(leg_terms(old_leg), wall_terms(old_pose, old_active)),
                                 jnp.logaddexp(leg_terms(new_leg), new_wall_terms))
    d_free = (leg_free_log_factor(model, data.free, new_leg.pose, new_leg.width, new_leg.active)
              - leg_free_log_factor(model, data.free, old_leg.pose, old_leg.width, old_leg.active)
              + wall_free_log_factor(model, data.free, new_pose, new_active)
              - wall_free_log_factor(model, data.free, old_pose, old_active))
    d_prior = wall_log_prior(model, new_active) - wall_log_prior(model, old_active)
    slot_w = jnp.arange(arena.max_walls) == w
    new_walls = jnp.where(slot_w[:, None], new_pose, arena.wall_pose), jnp.where(slot_w, new_active, arena.wall_active)
    pairs = (wall_overlap_counts(model, arena.wall_pose, arena.wall_active, new_pose, new_active, w)
             - wall_overlap_counts(model, arena.wall_pose, arena.wall_active, old_pose, old_active, w))
    # Leg j against every piece before and after; the other legs and the tables against piece w.
    own = (leg_wall_conflicts(model, new_leg.pose, new_leg.width, new_leg.active, *new_walls)
           - leg_wall_conflicts(model, old_leg.pose, old_leg.width, old_leg.active, arena.wall_pose, arena.wall_active))
    others = board.leg_active & (jnp.arange(board.max_legs) != j)
    crossing = lambda pose, active: piece_conflicts(model, board, pose, active, others)
    conflicts = pairs + own + crossing(new_pose, new_active) - crossing(old_pose, old_active)
    linked = new_active & jnp.any((report_spreads(params, sigma)[2] - new_wall_terms) < link_delta)
    covered = gap2 <= (2 * model.reach) ** 2
    return (d_sh + d_free + d_prior + conflicts * jnp.log(params.eps_o), BlockChange(jnp.where(valid, index, -1), sums),
            covered, linked)


__all__ = [
    "ArenaBoard", "ArenaData", "ArenaModel", "ArenaTerms", "BlockChange", "block_shapelets", "FreeSpace", "ShapeletGrid",
    "arena_data", "arena_log_joint", "arena_log_joint_terms", "build_grid", "delta_leg_local", "delta_swap_local",
    "delta_wall_local", "local_cause_sums",
    "leg_free_log_factor", "leg_links_local", "leg_shapelet_delta", "leg_shapelet_log_terms",
    "rasterise_free_space", "shapelet_cause_sums", "table_wall_conflicts", "leg_wall_conflicts", "wall_free_log_factor", "wall_shapelet_log_terms",
]
