"""The arena board's data (``tactile_bb.models.arena``): every report of a trajectory
binned in a grid of square cells (``ShapeletGrid``; a move reads the 3 x 3 cells
around it), and the free space its whiskers swept, as a raster (``FreeSpace``),
built on the host once per trajectory (or per update of an incremental map)."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from tactile_bb.arrays import device_array, float_dtype
from tactile_bb.models.board import Shapelets


class ShapeletGrid(eqx.Module):
    """Shapelet indices binned in square cells: ``cells [Gx, Gy, C]`` (-1 empty), the
    grid's ``origin`` (dm) and the cell side (static)."""

    cells: Int[Array, "Gx Gy C"]
    origin: Float[Array, "2"]
    cell: float = eqx.field(static=True)

    def block(self, point: Float[Array, "2"]) -> Int[Array, " B"]:
        """The shapelet indices of the 3 x 3 cells around ``point`` (-1 for none);
        every index appears at most once."""
        gx, gy = self.cells.shape[:2]
        ij = jnp.floor((point - self.origin) / self.cell).astype(jnp.int32)
        i = jnp.clip(ij[0], 1, gx - 2)
        j = jnp.clip(ij[1], 1, gy - 2)
        block = jax.lax.dynamic_slice(self.cells, (i - 1, j - 1, jnp.int32(0)), (3, 3, self.cells.shape[2]))
        return block.reshape(-1)


def build_grid(xy: np.ndarray, mask: np.ndarray, domain, cell: float, capacity: int | None = None) -> tuple[ShapeletGrid, int]:
    """Bin the active shapelets ``xy [S, 2]`` over ``domain`` (xmin, xmax, ymin, ymax),
    padded by a cell each side. ``capacity`` per cell defaults to the fullest cell
    rounded up to a power of two, at least 32: a shape most arenas share, so that one
    compiled run serves them. Returns the grid and how many
    shapelets did not fit (overflow: they are left out of the model)."""
    cells, origin, overflow = _grid_cells(xy, mask, domain, cell, capacity)
    return ShapeletGrid(jnp.asarray(cells), jnp.asarray(origin, jnp.zeros(()).dtype), float(cell)), overflow


def _grid_cells(xy, mask, domain, cell: float, capacity: int | None):
    """``build_grid`` on the host: the cells ``[gx, gy, capacity]``, the origin and the overflow."""
    xy, mask = np.asarray(xy, float), np.asarray(mask, bool)
    xmin, xmax, ymin, ymax = (float(v) for v in np.asarray(domain))
    origin = np.array([xmin - cell, ymin - cell])
    gx = int(math.ceil((xmax - xmin) / cell)) + 3
    gy = int(math.ceil((ymax - ymin) / cell)) + 3
    ij = np.floor((xy - origin) / cell).astype(int)
    inside = mask & (ij[:, 0] >= 0) & (ij[:, 0] < gx) & (ij[:, 1] >= 0) & (ij[:, 1] < gy)
    flat = ij[:, 0] * gy + ij[:, 1]
    counts = np.bincount(flat[inside], minlength=gx * gy)
    fullest = int(counts.max()) if inside.any() else 0
    if capacity is None:
        capacity = max(32, 1 << max(fullest - 1, 0).bit_length())
    cells = np.full((gx * gy, capacity), -1, np.int32)
    # Each cell holds its shapelets in index order, the first ``capacity`` of them: a
    # shapelet's rank is its place in the stable sort by cell less its cell's start.
    members = np.flatnonzero(inside)
    by_cell = members[np.argsort(flat[members], kind="stable")]
    cell_of = flat[by_cell]
    rank = np.arange(len(by_cell)) - np.searchsorted(cell_of, cell_of)
    fits = rank < capacity
    cells[cell_of[fits], rank[fits]] = by_cell[fits]
    overflow = int(np.sum(mask & ~inside)) + int(np.sum(~fits))
    return cells.reshape(gx, gy, capacity), origin, overflow


class FreeSpace(eqx.Module):
    """A raster of cells known to be empty: ``free [Hx, Hy]`` over ``origin`` (dm) with
    cells of side ``resolution`` (static)."""

    free: Bool[Array, "Hx Hy"]
    origin: Float[Array, "2"]
    resolution: float = eqx.field(static=True)

    def lookup(self, x: Float[Array, "*n"], y: Float[Array, "*n"]) -> Bool[Array, "*n"]:
        """Whether each point lies in a free cell (points off the raster are not)."""
        hx, hy = self.free.shape
        i = jnp.floor((x - self.origin[0]) / self.resolution).astype(jnp.int32)
        j = jnp.floor((y - self.origin[1]) / self.resolution).astype(jnp.int32)
        inside = (i >= 0) & (i < hx) & (j >= 0) & (j < hy)
        return inside & self.free[jnp.clip(i, 0, hx - 1), jnp.clip(j, 0, hy - 1)]


def rasterise_free_space(segments_start: np.ndarray, segments_end: np.ndarray, domain,
                         resolution: float = 0.05, into: np.ndarray | None = None) -> FreeSpace:
    """Free cells of every swept segment ``start [N, 2] -> end [N, 2]`` over ``domain``;
    with ``into`` (a host raster of this domain and resolution) they are marked there
    as well, so that a raster grown sweep by sweep is sent to the device once.

    A cell is free when a point of a segment (sampled at a quarter cell) falls in it; a free cell may thus reach up to one cell diagonal into an object
    that a whisker touched, which the interior sample points below keep clear of."""
    xmin, xmax, ymin, ymax = (float(v) for v in np.asarray(domain))
    origin = np.array([xmin, ymin])
    hx, hy = int(math.ceil((xmax - xmin) / resolution)), int(math.ceil((ymax - ymin) / resolution))
    if into is not None and into.shape != (hx, hy):
        raise ValueError(f"into: a raster of shape {(hx, hy)} for this domain, got {into.shape}")
    free = np.zeros((hx, hy), bool) if into is None else into
    start, end = np.asarray(segments_start, float).reshape(-1, 2), np.asarray(segments_end, float).reshape(-1, 2)
    length = np.linalg.norm(end - start, axis=-1)
    steps = int(math.ceil(max(float(length.max()) if len(length) else 0.0, resolution) / (resolution / 4))) + 1
    t = np.linspace(0.0, 1.0, steps)
    # Blocks of segments small enough to stay in cache; each coordinate on its own.
    for chunk in range(0, len(start), 1024):
        a, b = start[chunk:chunk + 1024], end[chunk:chunk + 1024]
        i = np.floor((a[:, None, 0] + t * (b - a)[:, None, 0] - origin[0]) / resolution)
        j = np.floor((a[:, None, 1] + t * (b - a)[:, None, 1] - origin[1]) / resolution)
        ok = (i >= 0) & (i < hx) & (j >= 0) & (j < hy)
        flat = i * hy + j
        # About four points fall in each cell: mark a cell once per run of them.
        ok[:, 1:] &= ~(ok[:, :-1] & (flat[:, 1:] == flat[:, :-1]))
        np.put(free, flat[ok].astype(np.intp), True)  # in place, whatever ``into``'s layout
    # A copy of ``into``: on a CPU the device array may alias host memory marked later.
    return FreeSpace(device_array(free if into is None else free.copy()), device_array(origin, float_dtype()),
                     float(resolution))


class ArenaData(eqx.Module):
    """Everything the arena board conditions on: every report of the trajectory
    (``shapelets [S]``), their grid, the free space and the pose domain (dm)."""

    shapelets: Shapelets
    grid: ShapeletGrid
    free: FreeSpace
    domain: Float[Array, "4"]
    active_index: Int[Array, " S"]  # the active shapelets' indices first: births pick one in O(1)
    count: Int[Array, ""]


def arena_data(xy, theta, mask, free: FreeSpace, domain, cell: float, capacity: int | None = None,
               texture=None, sigma=None, base: Shapelets | None = None) -> tuple[ArenaData, int]:
    """Every report of a trajectory as the arena board's data: shapelets ``xy [S, 2]``,
    ``theta [S]`` (``mask`` marks those seen so far; ``sigma [S, 2]`` the reports'
    own spreads, if they have them), binned over ``domain``. A shapelet
    that finds no room in its cell is masked out and counted. ``base``: the same
    reports' shapelets from an earlier call, whose device arrays are kept (only the
    mask is new; ``texture`` and ``sigma`` are then ``base``'s). Returns the data and
    that overflow count."""
    xy, theta, mask = np.asarray(xy, float), np.asarray(theta, float), np.asarray(mask, bool)
    cells, origin, overflow = _grid_cells(xy, mask, domain, cell, capacity)
    binned = np.zeros(mask.shape, bool)
    listed = cells.reshape(-1)
    binned[listed[listed >= 0]] = True
    dtype = jnp.zeros(()).dtype
    order = np.concatenate([np.flatnonzero(binned), np.flatnonzero(~binned)]).astype(np.int32)
    # Sent to the device in one transfer: each array's own costs a wait on a GPU.
    host = (cells, origin.astype(dtype), binned, np.asarray(domain, float).astype(dtype), order, np.int32(binned.sum()))
    if base is None:
        texture = np.zeros_like(theta) if texture is None else np.asarray(texture, float)
        host += (xy.astype(dtype), theta.astype(dtype), texture.astype(dtype),
                 None if sigma is None else np.asarray(sigma, float).reshape(-1, 2).astype(dtype))
    elif base.xy.shape != xy.shape:
        raise ValueError(f"base: shapelets of shape {base.xy.shape}, the reports are {xy.shape}")
    cells, origin, binned, domain, order, count, *own = jax.device_put(host)
    shapelets = eqx.tree_at(lambda q: q.mask, base, binned) if base is not None else Shapelets(*own[:3], binned, own[3])
    return ArenaData(shapelets, ShapeletGrid(cells, origin, float(cell)), free, domain, order, count), overflow
