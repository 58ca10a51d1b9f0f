"""Random scenes for tests, benchmarks and demos (explicit NumPy generators only)."""

from __future__ import annotations

import jax
import numpy as np

from tactile_bb.geometry import rect_corners
from tactile_bb.models.board import Board, Shapelets
from tactile_bb.params import ModelParams

# Compiled once: op by op, each table's corners cost hundreds of dispatches.
_rect_corners = jax.jit(rect_corners)


def random_scene(
    rng: np.random.Generator,
    *,
    max_tables: int = 16,
    max_legs: int = 64,
    num_tables: int | None = None,
    num_orphans: int | None = None,
    num_shapelets: int = 7,
    capacity: int = 7,
    extent: float = 20.0,
    params: ModelParams | None = None,
) -> tuple[Board, Shapelets]:
    """A plausible random board: tables with jittered legs at random corners, a few
    orphan legs, and shapelets near leg sides. Lengths in dm."""
    params = ModelParams.paper() if params is None else params
    num_tables = int(rng.integers(0, max_tables + 1)) if num_tables is None else num_tables
    tables, legs = [], []
    width, breadth, half = float(params.table_width), float(params.table_breadth), float(params.leg_width) / 2
    for k in range(num_tables):
        pose = (rng.uniform(-extent, extent), rng.uniform(-extent, extent), rng.uniform(-np.pi, np.pi))
        tables.append(pose)
        corners = np.asarray(_rect_corners(np.asarray(pose), width, breadth))
        for c in range(4):
            if len(legs) < max_legs and rng.uniform() < 0.7:
                jitter = rng.normal(0, 0.15, 2)
                legs.append((*(corners[c] + jitter), pose[2] + rng.normal(0, 0.05), k, c))
    num_orphans = int(rng.integers(0, 6)) if num_orphans is None else num_orphans
    for _ in range(min(num_orphans, max_legs - len(legs))):
        legs.append((rng.uniform(-extent, extent), rng.uniform(-extent, extent), rng.uniform(-np.pi, np.pi)))
    shapelets = []
    for _ in range(num_shapelets):
        if legs and rng.uniform() < 0.8:
            x, y, th = legs[int(rng.integers(len(legs)))][:3]
            m = int(rng.integers(4))
            normal = th + m * np.pi / 2
            along = rng.uniform(-half, half)
            px = x + half * np.cos(normal) - along * np.sin(normal) + rng.normal(0, 0.1)
            py = y + half * np.sin(normal) + along * np.cos(normal) + rng.normal(0, 0.1)
            shapelets.append((px, py, normal + rng.normal(0, 0.1)))
        else:
            shapelets.append((rng.uniform(-extent, extent), rng.uniform(-extent, extent), rng.uniform(-np.pi, np.pi)))
    board = Board.from_lists(tables, legs, max_tables=max_tables, max_legs=max_legs, params=params)
    return board, Shapelets.from_list(shapelets, capacity=capacity)
