"""Arenas: walls plus tables, in decimetres.

JSON format (``load_arena`` / ``save_arena``)::

    {"unit": "dm",
     "tables": [{"x": 8.0, "y": 7.5, "theta": 0.3},
                {"x": 20.0, "y": 9.0, "theta": 0.0, "size": [8.0, 5.0], "leg_width": 0.6}, ...],
     "table_size": [6.0, 4.0],        # width, breadth of the leg-centre rectangle: a
                                      # table's own "size" overrides it
     "leg_width": 0.5,                # a table's own "leg_width" overrides it
     "chairs": [{"x": 25.0, "y": 24.0, "theta": 0.5}, ...], # four legs on a small square frame
     "chair_size": [4.0, 4.0], "chair_leg_width": 0.3,      # (optional; these defaults)
     "posts": [{"x": 15.0, "y": 25.0, "theta": 0.2}, ...],  # lone legs of leg_width (optional)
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
CHAIR_SIZE = (4.0, 4.0)  # dm: a chair's leg-centre square
CHAIR_LEG_WIDTH = 0.3  # dm


def box_walls(width: float | int, height: float | int) -> list[list[float]]:
    """The four walls of a ``width`` x ``height`` box with a corner at the origin."""
    w, h = float(width), float(height)
    return [[0.0, 0.0, w, 0.0], [w, 0.0, w, h], [w, h, 0.0, h], [0.0, h, 0.0, 0.0]]


@dataclass(frozen=True)
class Arena:
    """Tables ``[(x, y, theta)]`` (dm, rad), their size (shared ``table_size``, or each
    its own in ``table_sizes``), leg width (shared ``leg_width``, or each table's own in
    ``table_leg_widths``), walls, ``posts`` ``[(x, y, theta)]``:
    lone legs of ``leg_width`` that no table holds, and ``chairs`` ``[(x, y, theta)]``:
    four legs of ``chair_leg_width`` at the corners of a ``chair_size`` frame."""

    tables: tuple[tuple[float, float, float], ...]
    table_size: tuple[float, float] = (6.0, 4.0)
    leg_width: float = 0.5
    walls: tuple[tuple[float, float, float, float], ...] = field(default_factory=lambda: tuple(map(tuple, box_walls(30, 30))))
    unit: str = UNIT
    table_sizes: tuple[tuple[float, float], ...] | None = None  # per table (width, breadth); None: table_size
    posts: tuple[tuple[float, float, float], ...] = ()
    chairs: tuple[tuple[float, float, float], ...] = ()
    chair_size: tuple[float, float] = CHAIR_SIZE
    chair_leg_width: float = CHAIR_LEG_WIDTH
    table_leg_widths: tuple[float, ...] | None = None  # per table; None: leg_width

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
        for name in ("posts", "chairs"):
            for i, t in enumerate(getattr(self, name)):
                if len(t) != 3 or not all(_is_number(v) and math.isfinite(v) for v in t):
                    raise ValueError(f"{name}[{i}] must be finite (x, y, theta), got {t!r}")
        if len(self.chair_size) != 2 or not all(_is_number(v) and math.isfinite(v) and v > 0 for v in self.chair_size):
            raise ValueError(f"chair_size must be [width, breadth], finite and > 0, got {self.chair_size!r}")
        if not (_is_number(self.chair_leg_width) and math.isfinite(self.chair_leg_width) and self.chair_leg_width > 0):
            raise ValueError(f"chair_leg_width must be a finite number > 0, got {self.chair_leg_width!r}")
        positive = lambda v: _is_number(v) and math.isfinite(v) and v > 0
        for name, field_name, ok, want in (
                ("table_sizes", "size", lambda z: len(z) == 2 and all(map(positive, z)), "[width, breadth], finite and > 0"),
                ("table_leg_widths", "leg_width", positive, "a finite number > 0")):
            values = getattr(self, name)
            if values is None:
                continue
            if len(values) != len(self.tables):
                raise ValueError(f"{name} must give one value per table ({len(self.tables)}), got {len(values)}")
            for i, value in enumerate(values):
                if not ok(value):
                    raise ValueError(f"tables[{i}].{field_name} must be {want}, got {value!r}")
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

    def sizes(self) -> np.ndarray:
        """``[num_tables, 2]`` each table's width and breadth (dm)."""
        if self.table_sizes is None:
            return np.tile(np.asarray(self.table_size, float), (len(self.tables), 1))
        return np.asarray(self.table_sizes, float).reshape(-1, 2)

    def leg_poses(self) -> np.ndarray:
        """``[4 num_tables + 4 num_chairs + num_posts, 3]`` leg centres and headings: the
        tables' legs, table-major in corner order, the chairs' likewise, then the posts."""
        out = []
        frames = list(zip(self.tables, self.sizes())) + [(c, self.chair_size) for c in self.chairs]
        for t, size in frames:
            corners = np.asarray(rect_corners(np.asarray(t), *size))
            out += [(c[0], c[1], t[2]) for c in corners]
        out += [tuple(p) for p in self.posts]
        return np.asarray(out, float).reshape(-1, 3)

    def table_legs(self) -> np.ndarray:
        """``[num_tables]`` each table's leg width (dm)."""
        if self.table_leg_widths is None:
            return np.full(len(self.tables), float(self.leg_width))
        return np.asarray(self.table_leg_widths, float).reshape(-1)

    def leg_widths(self) -> np.ndarray:
        """``[L]`` each leg's width (dm), in ``leg_poses``' order."""
        return np.concatenate([np.repeat(self.table_legs(), 4),
                               np.full(4 * len(self.chairs), self.chair_leg_width),
                               np.full(len(self.posts), self.leg_width)])

    def to_json(self) -> dict:
        tables = [{"x": x, "y": y, "theta": th} for x, y, th in self.tables]
        if self.table_sizes is not None:
            for t, size in zip(tables, self.table_sizes):
                t["size"] = list(size)
        if self.table_leg_widths is not None:
            for t, width in zip(tables, self.table_leg_widths):
                t["leg_width"] = width
        out = {"unit": self.unit, "tables": tables, "table_size": list(self.table_size), "leg_width": self.leg_width,
               "walls": [list(w) for w in self.walls]}
        if self.posts:
            out["posts"] = [{"x": x, "y": y, "theta": th} for x, y, th in self.posts]
        if self.chairs:
            out["chairs"] = [{"x": x, "y": y, "theta": th} for x, y, th in self.chairs]
            out["chair_size"], out["chair_leg_width"] = list(self.chair_size), self.chair_leg_width
        return out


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
    # Footprints: leg-centre rectangle + a leg (a post: its square).
    objects = ([("tables", i, t, e) for i, (t, e) in enumerate(zip(arena.tables, arena.sizes() + arena.table_legs()[:, None]))]
               + [("chairs", i, c, np.asarray(arena.chair_size) + arena.chair_leg_width) for i, c in enumerate(arena.chairs)]
               + [("posts", i, p, np.full(2, arena.leg_width)) for i, p in enumerate(arena.posts)])
    for kind, i, t, extent in objects:
        corners = np.asarray(rect_corners(np.asarray(t, float), *extent))
        if not np.all(_ray_hits(corners, _RAYS, walls)):
            raise ValueError(f"{kind}[{i}] at ({t[0]:g}, {t[1]:g}) lies outside the walls")
        crossing = _segments_cross(corners, np.roll(corners, -1, 0), walls)
        if np.any(crossing):
            raise ValueError(f"{kind}[{i}] at ({t[0]:g}, {t[1]:g}) crosses walls[{int(np.nonzero(crossing)[1][0])}]")
    for a, (kind_a, i, t, extent_a) in enumerate(objects):
        for kind_b, j, u, extent_b in objects[a + 1:]:
            if _overlap(t, extent_a, u, extent_b):
                raise ValueError(f"{kind_a}[{i}] and {kind_b}[{j}] overlap")


def _field(data, name, kind):
    if name not in data:
        raise ValueError(f"arena JSON: missing field {name!r}")
    value = data[name]
    if isinstance(value, bool) or not isinstance(value, kind):
        want = "number" if kind == (int, float) else kind.__name__
        raise ValueError(f"arena JSON: field {name!r} must be a {want}, got {type(value).__name__}")
    return value


def _poses_of(data: dict, name: str) -> list[tuple[float, float, float]]:
    """The optional list ``name`` of ``{"x", "y", "theta"}`` objects; errors name its index."""
    raw = data.get(name, [])
    if not isinstance(raw, list):
        raise ValueError(f"arena JSON: field {name!r} must be a list of objects with x, y, theta")
    poses = []
    for i, t in enumerate(raw):
        if not isinstance(t, dict) or any(k not in t for k in ("x", "y", "theta")):
            raise ValueError(f"arena JSON: field '{name}[{i}]' must be an object with x, y and theta")
        if not all(_is_number(t[k]) for k in ("x", "y", "theta")):
            raise ValueError(f"arena JSON: field '{name}[{i}]' must hold numbers for x, y and theta")
        poses.append((float(t["x"]), float(t["y"]), float(t["theta"])))
    return poses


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
        if "size" in t:
            own = t["size"]
            if not isinstance(own, list) or len(own) != 2 or not all(_is_number(v) for v in own):
                raise ValueError(f"arena JSON: field 'tables[{i}].size' must be [width, breadth] (numbers)")
        if "leg_width" in t and not _is_number(t["leg_width"]):
            raise ValueError(f"arena JSON: field 'tables[{i}].leg_width' must be a number")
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
    posts, chairs = _poses_of(data, "posts"), _poses_of(data, "chairs")
    chair_size = data.get("chair_size", list(CHAIR_SIZE))
    if not isinstance(chair_size, list) or len(chair_size) != 2 or not all(_is_number(v) for v in chair_size):
        raise ValueError("arena JSON: field 'chair_size' must be [width, breadth] (numbers)")
    chair_leg = data.get("chair_leg_width", CHAIR_LEG_WIDTH)
    if not _is_number(chair_leg):
        raise ValueError("arena JSON: field 'chair_leg_width' must be a number")
    unit = data.get("unit", UNIT)
    own_sizes = own_legs = None
    if any("size" in t for t in data["tables"]):
        own_sizes = tuple(tuple(map(float, t.get("size", size))) for t in data["tables"])
    if any("leg_width" in t for t in data["tables"]):
        own_legs = tuple(float(t.get("leg_width", leg)) for t in data["tables"])
    try:
        return Arena(tuple(tables), (float(size[0]), float(size[1])), float(leg), tuple(tuple(map(float, w)) for w in walls),
                     unit, own_sizes, tuple(posts), tuple(chairs), (float(chair_size[0]), float(chair_size[1])),
                     float(chair_leg), own_legs)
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


def _overlap(pose_a, extent_a, pose_b, extent_b) -> bool:
    """Whether two rectangles of their own extents (width, breadth) overlap."""
    return _overlaps_any_of(pose_a, extent_a, [pose_b], [extent_b])


def _overlaps_any_of(pose, extent, placed, extents) -> bool:
    """Whether a rectangle overlaps any of ``placed [N, 3]``, each of its own extent
    ``extents [N, 2]``: one vectorised separating-axes test."""
    if len(placed) == 0:
        return False
    b, size_b = np.asarray(placed, float).T, np.asarray(extents, float).T  # [3, N], [2, N]
    return bool(np.any(rects_overlap_trig(np.asarray(pose, float), np.asarray(extent, float), math.cos(pose[2]),
                                          math.sin(pose[2]), b, size_b, np.cos(b[2]), np.sin(b[2]))))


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
                 table_size=(6.0, 4.0), leg_width: float = 0.5, gap: float = 1.0, margin: float = 2.0,
                 sizes=None, num_chairs: int = 0, num_posts: int = 0) -> Arena:
    """Non-overlapping random tables (``gap`` dm apart, ``margin`` from the walls), of
    ``table_size``, or each of a size drawn uniformly from ``sizes`` ``[(width, breadth[,
    leg width]), ...]`` (``leg_width`` where a size gives none);
    then ``num_chairs`` chairs (``CHAIR_SIZE``, ``CHAIR_LEG_WIDTH``) and ``num_posts``
    lone legs, as far from everything placed before them."""
    if num_tables < 0:
        raise ValueError(f"num_tables must be >= 0, got {num_tables}")
    for name, count in (("num_chairs", num_chairs), ("num_posts", num_posts)):
        if count < 0:
            raise ValueError(f"{name} must be >= 0, got {count}")
    rng = np.random.default_rng(seed)
    choices = [tuple(map(float, table_size))] if sizes is None else [tuple(map(float, z)) for z in sizes]
    if not choices or any(len(z) not in (2, 3) or not all(math.isfinite(v) and v > 0 for v in z) for z in choices):
        raise ValueError(f"sizes must be a non-empty list of (width, breadth[, leg width]) > 0, got {sizes!r}")
    own_legs = any(len(z) == 3 for z in choices)
    choices = [z if len(z) == 3 else (*z, float(leg_width)) for z in choices]

    def reach_of(size):  # how far a table's centre must stay from the walls
        return math.hypot(*size[:2]) / 2 + size[2] + margin

    def extents_of(table_sizes):
        return [(w + leg + gap, b + leg + gap) for w, b, leg in table_sizes]

    def room_for(table_sizes):
        # Disjoint extents, each within its centre's box grown by its half-diagonal: more
        # area than that box holds is impossible, said at once (rejection took 20 s to say it).
        extents = extents_of(table_sizes)
        grow = math.hypot(*(max(extents, key=lambda e: math.hypot(*e)) if extents else (0.0, 0.0)))
        reach = min(map(reach_of, table_sizes)) if table_sizes else 0.0
        room = max(width - 2 * reach + grow, 0.0) * max(height - 2 * reach + grow, 0.0)
        return sum(e[0] * e[1] for e in extents) <= room

    smallest = min(choices, key=lambda z: z[0] * z[1])
    if not room_for([smallest] * num_tables):
        raise ValueError(f"could not place {num_tables} tables in a {width} x {height} arena: their extents "
                         f"(gaps included) need more area than it has")
    chair_extent = (CHAIR_SIZE[0] + CHAIR_LEG_WIDTH + gap, CHAIR_SIZE[1] + CHAIR_LEG_WIDTH + gap)
    chair_reach = math.hypot(*CHAIR_SIZE) / 2 + CHAIR_LEG_WIDTH + margin
    post_extent = (leg_width + gap, leg_width + gap)
    # Sequential rejection can paint itself into a corner: start afresh a few times
    # (with sizes to mix, each fresh start draws the tables' sizes anew).
    own = None
    for _attempt in range(50):
        if sizes is not None:
            own = [choices[int(i)] for i in rng.integers(0, len(choices), num_tables)]
        table_sizes = own or [choices[0]] * num_tables
        if not room_for(table_sizes):
            continue
        extents, reaches = extents_of(table_sizes), [reach_of(z) for z in table_sizes]
        tables: list[tuple[float, float, float]] = []
        for _ in range(2000):
            if len(tables) == num_tables:
                break
            i = len(tables)
            t = (float(rng.uniform(reaches[i], width - reaches[i])), float(rng.uniform(reaches[i], height - reaches[i])),
                 float(rng.uniform(-math.pi / 2, math.pi / 2)))
            if sizes is None:
                clash = overlaps_any(t, tables, extents[i]) if tables else False
            else:
                clash = _overlaps_any_of(t, extents[i], tables, extents[:len(tables)])
            if not clash:
                tables.append(t)
        if len(tables) < num_tables:
            continue
        # Then the chairs and the posts, clear of everything placed before them (a fresh
        # start where they do not fit).
        placed = list(zip(tables, extents))
        chairs = _scatter(rng, num_chairs, chair_extent, chair_reach, placed, width, height)
        posts = None if chairs is None else _scatter(rng, num_posts, post_extent, leg_width + margin, placed, width,
                                                     height)
        if posts is not None:
            break
    else:
        raise ValueError(f"could not place {num_tables} tables, {num_chairs} chairs and {num_posts} posts in a "
                         f"{width} x {height} arena")
    return Arena(tuple(tables), tuple(table_size) if own is None else own[0][:2], leg_width,
                 tuple(map(tuple, box_walls(width, height))), UNIT, None if own is None else tuple(z[:2] for z in own),
                 tuple(posts), tuple(chairs),
                 table_leg_widths=tuple(z[2] for z in own) if own is not None and own_legs else None)


def _scatter(rng, count, extent, reach, placed, width, height):
    """``count`` objects of ``extent`` (gap included) at random, clear of ``placed``
    (which they join), their centres ``reach`` from the walls; None where they did not fit."""
    found = []
    for _ in range(2000 * count):
        if len(found) == count:
            break
        p = (float(rng.uniform(reach, width - reach)), float(rng.uniform(reach, height - reach)),
             float(rng.uniform(-math.pi / 4, math.pi / 4)))
        if not _overlaps_any_of(p, extent, [q for q, _ in placed], [e for _, e in placed]):
            found.append(p)
            placed.append((p, extent))
    return found if len(found) == count else None


def pose_grid(arena: Arena, num_x: int = 10, num_y: int = 10, headings: int = 4, margin: float | int = 2.0) -> np.ndarray:
    """The paper's pose grid: ``num_x`` x ``num_y`` positions x ``headings`` compass
    headings, ``[num_x * num_y * headings, 3]``, in visiting order (row by row)."""
    xmin, xmax, ymin, ymax = arena.bounds
    xs = np.linspace(xmin + margin, xmax - margin, num_x)
    ys = np.linspace(ymin + margin, ymax - margin, num_y)
    out = [(x, y, h * math.pi / 2) for y in ys for x in xs for h in range(headings)]
    return np.asarray(out, float)
