"""Arenas: walls plus tables of one shared size, in decimetres.

JSON format (``load_arena`` / ``save_arena``)::

    {"unit": "dm",
     "tables": [{"x": 8.0, "y": 7.5, "theta": 0.3}, ...],
     "table_size": [6.0, 4.0],        # width, breadth: the leg-centre rectangle
     "leg_width": 0.5,
     "walls": [[x1, y1, x2, y2], ...]} # segments; a rectangle by default
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tactile_bb.files import write_json
from tactile_bb.geometry import rect_corners, rects_overlap_trig

UNIT = "dm"


def box_walls(width: float | int, height: float | int) -> list[list[float]]:
    """The four walls of a ``width`` x ``height`` box with a corner at the origin."""
    w, h = float(width), float(height)
    return [[0.0, 0.0, w, 0.0], [w, 0.0, w, h], [w, h, 0.0, h], [0.0, h, 0.0, 0.0]]


@dataclass(frozen=True)
class Arena:
    """Tables ``[(x, y, theta)]`` (dm, rad), their shared size, leg width and walls."""

    tables: tuple[tuple[float, float, float], ...]
    table_size: tuple[float, float] = (6.0, 4.0)
    leg_width: float = 0.5
    walls: tuple[tuple[float, float, float, float], ...] = field(default_factory=lambda: tuple(map(tuple, box_walls(30, 30))))
    unit: str = UNIT

    def __post_init__(self):
        if self.unit != UNIT:
            raise ValueError(f"unit must be {UNIT!r} (decimetres), got {self.unit!r}")
        if len(self.table_size) != 2 or not all(_is_number(v) and math.isfinite(v) and v > 0 for v in self.table_size):
            raise ValueError(f"table_size must be [width, breadth], finite and > 0, got {self.table_size!r}")
        if not (_is_number(self.leg_width) and math.isfinite(self.leg_width) and self.leg_width > 0):
            raise ValueError(f"leg_width must be a finite number > 0, got {self.leg_width!r}")
        for i, t in enumerate(self.tables):
            if len(t) != 3 or not all(_is_number(v) and math.isfinite(v) for v in t):
                raise ValueError(f"tables[{i}] must be finite (x, y, theta), got {t!r}")
        for i, w in enumerate(self.walls):
            if len(w) != 4 or not all(_is_number(v) and math.isfinite(v) for v in w):
                raise ValueError(f"walls[{i}] must be finite [x1, y1, x2, y2], got {w!r}")
            if math.hypot(w[2] - w[0], w[3] - w[1]) <= 0:
                raise ValueError(f"walls[{i}] has zero length: {list(w)}")
        _check_layout(self)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the walls."""
        w = np.asarray(self.walls, float).reshape(-1, 2)
        return float(w[:, 0].min()), float(w[:, 0].max()), float(w[:, 1].min()), float(w[:, 1].max())

    def leg_poses(self) -> np.ndarray:
        """``[num_tables * 4, 3]`` leg centres and headings, table-major, corner order."""
        out = []
        for t in self.tables:
            corners = np.asarray(rect_corners(np.asarray(t), *self.table_size))
            out += [(c[0], c[1], t[2]) for c in corners]
        return np.asarray(out, float).reshape(-1, 3)

    def to_json(self) -> dict:
        return {"unit": self.unit, "tables": [{"x": x, "y": y, "theta": th} for x, y, th in self.tables],
                "table_size": list(self.table_size), "leg_width": self.leg_width, "walls": [list(w) for w in self.walls]}


def _is_number(value) -> bool:
    """A real number, not a boolean (JSON's true would otherwise read as 1)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _ray_hits(points, directions, walls) -> np.ndarray:
    """``[P, D]``: whether the ray from each point along each direction meets a wall."""
    a, b = walls[:, :2], walls[:, 2:]
    e = b - a  # [W, 2]
    p = points[:, None, None, :]  # [P, 1, 1, 2]
    d = directions[None, :, None, :]  # [1, D, 1, 2]
    denom = d[..., 0] * e[:, 1] - d[..., 1] * e[:, 0]  # [1, D, W]
    ap = a - p  # [P, 1, W, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ap[..., 0] * e[:, 1] - ap[..., 1] * e[:, 0]) / denom
        u = (ap[..., 0] * d[..., 1] - ap[..., 1] * d[..., 0]) / denom
    return np.any((np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1), -1)


def _segments_cross(p1, p2, walls) -> np.ndarray:
    """``[S, W]``: whether segment ``p1[s] -> p2[s]`` properly crosses wall ``w``."""
    a, b = walls[None, :, :2], walls[None, :, 2:]
    p1, p2 = p1[:, None], p2[:, None]

    def side(o, x, y):
        return np.sign((x[..., 0] - o[..., 0]) * (y[..., 1] - o[..., 1]) - (x[..., 1] - o[..., 1]) * (y[..., 0] - o[..., 0]))

    return (side(p1, p2, a) * side(p1, p2, b) < 0) & (side(a, b, p1) * side(a, b, p2) < 0)


_RAYS = np.stack([np.cos(np.arange(16) * np.pi / 8 + 0.1), np.sin(np.arange(16) * np.pi / 8 + 0.1)], -1)


def _check_layout(arena: "Arena") -> None:
    """Walls that enclose a region, tables inside it that cross no wall and overlap no
    other table: ``ValueError`` naming the indices otherwise."""
    walls = np.asarray(arena.walls, float).reshape(-1, 4)
    if len(walls) == 0:
        raise ValueError("walls: none given; the walls must enclose the arena")
    xmin, xmax, ymin, ymax = arena.bounds
    if not (xmax - xmin > 0 and ymax - ymin > 0):
        raise ValueError(f"walls must enclose a region of positive area; they span {xmax - xmin:g} x {ymax - ymin:g} dm")
    centre = np.array([[(xmin + xmax) / 2, (ymin + ymax) / 2]])
    if not np.all(_ray_hits(centre, _RAYS, walls)):
        raise ValueError("walls do not enclose the arena: rays from its centre escape between them")
    extent = np.asarray(arena.table_size, float) + arena.leg_width  # footprint: leg-centre rectangle + a leg
    for i, t in enumerate(arena.tables):
        corners = np.asarray(rect_corners(np.asarray(t, float), *extent))
        if not np.all(_ray_hits(corners, _RAYS, walls)):
            raise ValueError(f"tables[{i}] at ({t[0]:g}, {t[1]:g}) lies outside the walls")
        crossing = _segments_cross(corners, np.roll(corners, -1, 0), walls)
        if np.any(crossing):
            raise ValueError(f"tables[{i}] at ({t[0]:g}, {t[1]:g}) crosses walls[{int(np.nonzero(crossing)[1][0])}]")
    for i, t in enumerate(arena.tables):
        for j in range(i + 1, len(arena.tables)):
            if overlaps_any(t, [arena.tables[j]], extent):
                raise ValueError(f"tables[{i}] and tables[{j}] overlap")


def _field(data, name, kind):
    if name not in data:
        raise ValueError(f"arena JSON: missing field {name!r}")
    value = data[name]
    if isinstance(value, bool) or not isinstance(value, kind):
        want = "number" if kind == (int, float) else kind.__name__
        raise ValueError(f"arena JSON: field {name!r} must be a {want}, got {type(value).__name__}")
    return value


def arena_from_json(data: dict) -> Arena:
    """Parse and validate an arena dict; errors name the bad field."""
    if not isinstance(data, dict):
        raise ValueError("arena JSON: the top level must be an object")
    tables = []
    for i, t in enumerate(_field(data, "tables", list)):
        if not isinstance(t, dict):
            raise ValueError(f"arena JSON: field 'tables[{i}]' must be an object with x, y, theta")
        missing = [k for k in ("x", "y", "theta") if k not in t]
        if missing:
            raise ValueError(f"arena JSON: field 'tables[{i}]' lacks {missing[0]!r}")
        if not all(_is_number(t[k]) for k in ("x", "y", "theta")):
            raise ValueError(f"arena JSON: field 'tables[{i}]' must hold numbers for x, y and theta")
        tables.append((float(t["x"]), float(t["y"]), float(t["theta"])))
    size = _field(data, "table_size", list)
    if len(size) != 2 or not all(_is_number(v) for v in size):
        raise ValueError("arena JSON: field 'table_size' must be [width, breadth] (numbers)")
    leg = _field(data, "leg_width", (int, float))
    walls = data.get("walls", box_walls(30, 30))
    if not isinstance(walls, list) or any(not isinstance(w, list) or len(w) != 4 for w in walls):
        raise ValueError("arena JSON: field 'walls' must be a list of [x1, y1, x2, y2]")
    for i, w in enumerate(walls):
        if not all(_is_number(v) for v in w):
            raise ValueError(f"arena JSON: field 'walls[{i}]' must hold numbers")
    unit = data.get("unit", UNIT)
    try:
        return Arena(tuple(tables), (float(size[0]), float(size[1])), float(leg), tuple(tuple(map(float, w)) for w in walls), unit)
    except ValueError as e:
        raise ValueError(f"arena JSON: {e}") from None


def load_arena(path: str | Path) -> Arena:
    """Read an arena from a JSON file."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"arena JSON: {path} is a folder, not a file")
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"arena JSON: no such file {path}") from None
    except OSError as e:
        raise ValueError(f"arena JSON: cannot read {path} ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"arena JSON: {path} is not valid JSON ({e})") from None
    return arena_from_json(data)


def save_arena(arena: Arena, path: str | Path) -> None:
    write_json(path, arena.to_json())


def paper_arena() -> Arena:
    """Six identical four-legged tables in a 3 m x 3 m walled arena (after Fig. 6)."""
    tables = ((7.0, 7.5, 0.0), (15.5, 6.5, 0.4), (23.5, 8.0, -0.2),
              (7.5, 20.0, 1.2), (15.0, 15.5, 0.9), (22.5, 22.0, 0.1))
    return Arena(tables)


def overlaps_any(pose, placed, extent) -> bool:
    """Whether a rectangle at ``pose`` overlaps any of the rectangles at ``placed``
    ``[N, 3]``, all of size ``extent`` (width, breadth): one vectorised separating-axes
    test (one call per pair cost minutes once an arena filled up)."""
    if len(placed) == 0:
        return False
    placed, extent = np.asarray(placed, float), np.asarray(extent, float)
    hits = rects_overlap_trig(np.asarray(pose, float), extent, math.cos(pose[2]), math.sin(pose[2]),
                              placed.T, extent, np.cos(placed[:, 2]), np.sin(placed[:, 2]))
    return bool(np.any(hits))


def random_arena(seed: int, num_tables: int = 6, width: float | int = 30.0, height: float | int = 30.0,
                 table_size=(6.0, 4.0), leg_width: float = 0.5, gap: float = 1.0, margin: float = 2.0) -> Arena:
    """Non-overlapping random tables (``gap`` dm apart, ``margin`` from the walls)."""
    if num_tables < 0:
        raise ValueError(f"num_tables must be >= 0, got {num_tables}")
    rng = np.random.default_rng(seed)
    reach = math.hypot(*table_size) / 2 + leg_width + margin
    extent = (table_size[0] + leg_width + gap, table_size[1] + leg_width + gap)
    # Disjoint extents, each within its centre's box grown by its half-diagonal: more
    # area than that box holds is impossible, said at once (rejection took 20 s to say it).
    grow = math.hypot(*extent)
    room = max(width - 2 * reach + grow, 0.0) * max(height - 2 * reach + grow, 0.0)
    if num_tables * extent[0] * extent[1] > room:
        raise ValueError(f"could not place {num_tables} tables in a {width} x {height} arena: their extents "
                         f"({extent[0]:g} x {extent[1]:g} dm each, gaps included) need more area than it has")
    # Sequential rejection can paint itself into a corner: start afresh a few times.
    for _attempt in range(50):
        tables: list[tuple[float, float, float]] = []
        for _ in range(2000):
            if len(tables) == num_tables:
                break
            t = (float(rng.uniform(reach, width - reach)), float(rng.uniform(reach, height - reach)),
                 float(rng.uniform(-math.pi / 2, math.pi / 2)))
            if not overlaps_any(t, tables, extent):
                tables.append(t)
        if len(tables) == num_tables:
            break
    else:
        raise ValueError(f"could not place {num_tables} tables in a {width} x {height} arena")
    return Arena(tuple(tables), tuple(table_size), leg_width, tuple(map(tuple, box_walls(width, height))))


def pose_grid(arena: Arena, num_x: int = 10, num_y: int = 10, headings: int = 4, margin: float | int = 2.0) -> np.ndarray:
    """The paper's pose grid: ``num_x`` x ``num_y`` positions x ``headings`` compass
    headings, ``[num_x * num_y * headings, 3]``, in visiting order (row by row)."""
    xmin, xmax, ymin, ymax = arena.bounds
    xs = np.linspace(xmin + margin, xmax - margin, num_x)
    ys = np.linspace(ymin + margin, ymax - margin, num_y)
    out = [(x, y, h * math.pi / 2) for y in ys for x in xs for h in range(headings)]
    return np.asarray(out, float)
