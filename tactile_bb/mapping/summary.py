"""The fused map read from its posterior samples: tables clustered across draws
(each with its existence probability, mean pose, covariance, size and legs), lone
legs as posts, and the wall pieces of the best chain. Host work on NumPy arrays:
the clustering is at most quadratic in the distinct sampled poses
(``_leader_clusters``)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import numpy as np

from tactile_bb.geometry import wrap_angle
from tactile_bb.inference.fused import FusedRun
from tactile_bb.models.arena import ArenaModel

if TYPE_CHECKING:
    from tactile_bb.mapping.fused import FusedSettings


def _circular_mean_pi(theta: np.ndarray, order: int = 2) -> float:
    """Mean heading modulo a half turn (a table's symmetry), or modulo ``2 pi / order``."""
    return float(wrap_angle(np.angle(np.mean(np.exp(1j * order * theta))) / order, 2 * math.pi / order))


# The least existence of a table or post the map lists (fewer draws are noise).
MIN_EXISTENCE = 0.05
# The longest run of a mapped wall's line, in wall pieces, that a lone leg behind the
# line is taken to fill: wall pieces of fixed length tile a wall with gaps, and a leg
# fills one at the prior cost of a piece.
WALL_GAP_PIECES = 2


def map_tables(samples, settings: FusedSettings) -> tuple[list[dict], int]:
    """``mapping.fused.summarise``'s tables of NumPy samples (every record; burn-in
    is dropped here), and the number of draws after burn-in."""
    start = int(settings.burn_in * samples.table_active.shape[0])
    samples = _one_copy_of_squares(jax.tree.map(lambda x: x[start:], samples))
    active = samples.table_active  # [N, C, K]
    draws = active.shape[0] * active.shape[1]
    rows = np.argwhere(active)  # (n, c, k) of every sampled table
    points = samples.table_pose[active]
    sizes = samples.table_size[active][:, :2]  # [n, 2] width, breadth
    square = np.abs(sizes[:, 0] - sizes[:, 1]) < 1e-6
    draw_of = rows[:, 0] * active.shape[1] + rows[:, 1]
    tables = []
    for members, existence in _listed_clusters(points, draw_of, draws, settings.match_distance, settings.match_angle,
                                               square):
        order = 4 if square[members].mean() > 0.5 else 2  # a square's headings repeat every quarter turn
        theta0 = _circular_mean_pi(points[members, 2], order)
        unwrapped = np.column_stack([points[members, :2],
                                     theta0 + wrap_angle(points[members, 2] - theta0, 2 * math.pi / order)])
        # Members on the far side of the heading range's end describe the same table turned
        # by a half (a quarter, for a square) turn: their corners are relabelled with it.
        turns = np.round((unwrapped[:, 2] - points[members, 2]) / (math.pi / 2)).astype(np.int64)
        cov = np.cov(unwrapped.T) if len(members) > 1 else np.zeros((3, 3))
        tables.append({"existence": existence,
                       "pose": [float(v) for v in unwrapped.mean(0)],
                       "covariance": np.asarray(cov, float).tolist(),
                       **_cluster_size(sizes[members], settings),
                       "legs": _cluster_legs(samples, rows[members], turns), "samples": int(len(members))})
    return sorted(tables, key=lambda t: -t["existence"]), draws


def _one_copy_of_squares(samples):
    """Samples (NumPy) with every square table (a chair) turned by whole quarter turns to
    a heading on ``[-pi/4, pi/4]``, its legs' corners relabelled with it: the board holds
    a square twice (``tactile_bb.models.classes``), the map once."""
    square = np.abs(samples.table_size[..., 0] - samples.table_size[..., 1]) < 1e-6  # [N, C, K]
    if not square.any():
        return samples
    theta = samples.table_pose[..., 2]
    turns = np.where(square, np.round(theta / (math.pi / 2)), 0).astype(np.int64)  # [N, C, K]
    pose = samples.table_pose.copy()
    pose[..., 2] = theta - turns * (math.pi / 2)
    parent = samples.leg_parent
    turn_of_leg = np.where(parent >= 0, np.take_along_axis(turns, np.clip(parent, 0, None), -1), 0)
    corner = np.where(parent >= 0, (samples.leg_corner + turn_of_leg) % 4, samples.leg_corner)
    return eqx.tree_at(lambda s: (s.table_pose, s.leg_corner), samples, (pose, corner.astype(samples.leg_corner.dtype)))


def summarise_posts(run: FusedRun, settings: FusedSettings, model: ArenaModel | None = None) -> list[dict]:
    """Lone legs (no active parent) of the posterior samples after burn-in, clustered
    across samples (centres within ``match_distance``): each cluster's existence (the
    fraction of draws holding one), mean pose and sample count, most probable first;
    clusters of existence >= ``MIN_EXISTENCE``. A lone leg whose centre lies within a
    leg width of a table's leg in the same draw is that leg counted twice (the model's
    soft overlap penalty lets a well-felt leg carry a copy), not a post. With the arena
    ``model`` a cluster that continues a mapped wall (``_continues_a_wall``: its
    centre behind the line of one of the map's pieces, in a gap of the wall or beyond
    its end) explains that wall's reports: it is wall, not a post."""
    samples = jax.tree.map(np.asarray, run.samples)
    start = int(settings.burn_in * samples.leg_active.shape[0])
    samples = jax.tree.map(lambda x: x[start:], samples)
    parent = samples.leg_parent
    held = np.take_along_axis(samples.table_active, np.clip(parent, 0, None), -1) & (parent >= 0)
    lone = samples.leg_active & ~held  # [N, C, M]
    draws = lone.shape[0] * lone.shape[1]
    rows = np.argwhere(lone)
    held_legs = samples.leg_active & held
    # Each draw's held legs, packed into H <= M slots: a lone leg is compared with those
    # only (on the paper arena's default map at most 41 of the 80 slots).
    per_draw = held_legs.sum(-1)  # [N, C]
    n, c, m = np.nonzero(held_legs)
    slot = np.arange(len(n)) - np.repeat(np.cumsum(per_draw).reshape(-1) - per_draw.reshape(-1), per_draw.reshape(-1))
    most = int(per_draw.max()) if per_draw.size else 0
    held_xy = np.zeros(per_draw.shape + (most, 2), samples.leg_pose.dtype)  # [N, C, H, 2]
    held_width = np.zeros(per_draw.shape + (most,), samples.leg_width.dtype)
    held_slot = np.zeros(per_draw.shape + (most,), bool)
    held_xy[n, c, slot] = samples.leg_pose[n, c, m, :2]
    held_width[n, c, slot] = samples.leg_width[n, c, m]
    held_slot[n, c, slot] = True

    def copies(r):  # [L] whether lone leg r[l] lies on a held leg of its draw
        d = held_xy[r[:, 0], r[:, 1]] - samples.leg_pose[r[:, 0], r[:, 1], r[:, 2], None, :2]  # [L, H, 2]
        reach = 0.5 * (samples.leg_width[r[:, 0], r[:, 1], r[:, 2]][:, None] + held_width[r[:, 0], r[:, 1]])
        distance = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)  # as np.linalg.norm sums two squares
        return np.any((distance < reach) & held_slot[r[:, 0], r[:, 1]], -1)

    copy = np.concatenate([copies(rows[i:i + 4096]) for i in range(0, len(rows), 4096)] or [np.zeros(0, bool)])
    rows = rows[~copy]
    points = samples.leg_pose[rows[:, 0], rows[:, 1], rows[:, 2]]
    draw_of = rows[:, 0] * lone.shape[1] + rows[:, 1]
    posts = []
    for members, existence in _listed_clusters(points, draw_of, draws, settings.match_distance, math.pi):  # any heading
        heading = wrap_angle(np.angle(np.mean(np.exp(4j * points[members, 2]))) / 4, math.pi / 2)
        posts.append({"existence": existence,
                      "pose": [float(points[members, 0].mean()), float(points[members, 1].mean()), float(heading)],
                      "samples": int(len(members))})
    if model is not None and model.walls:
        pieces = _best_walls(run)
        width = float(np.max(samples.leg_width)) if samples.leg_width.size else 0.0
        posts = [p for p in posts if not _continues_a_wall(np.asarray(p["pose"][:2]), pieces, model, width)]
    return sorted(posts, key=lambda p: -p["existence"])


def _continues_a_wall(point: np.ndarray, pieces: np.ndarray, model: ArenaModel, width: float) -> bool:
    """Whether ``point`` stands less than ``2 width`` behind the line of one of
    ``pieces [N, 3]``, within ``WALL_GAP_PIECES`` pieces of that piece's end along the
    line: in a gap of the wall, or where a piece at its end would stand. A post
    against a wall has its centre half a width in front of the line."""
    n = np.stack([np.cos(pieces[:, 2]), np.sin(pieces[:, 2])], -1)
    d = point[None] - pieces[:, :2]
    normal, along = np.sum(d * n, -1), n[:, 0] * d[:, 1] - n[:, 1] * d[:, 0]
    behind = (normal < 0) & (normal > -2 * width)
    return bool(np.any(behind & (np.abs(along) <= (0.5 + WALL_GAP_PIECES) * model.wall_length)))


def _cluster_size(sizes: np.ndarray, settings: FusedSettings) -> dict:
    """A cluster's size ``sizes [n, 2]`` (width, breadth of its sampled tables): mean
    and spread, and the probability of each rival size (with the most probable)."""
    out = {"size": [float(v) for v in sizes.mean(0)], "size_sd": [float(v) for v in sizes.std(0)]}
    if settings.table_sizes is not None:
        rival = np.asarray([z[:2] for z in settings.table_sizes], float)
        which = np.argmin(np.sum((sizes[:, None] - rival[None]) ** 2, -1), 1)
        probability = np.bincount(which, minlength=len(rival)) / len(which)
        names = [f"{z[0]:g}x{z[1]:g}" for z in settings.table_sizes]
        out["class"] = names[int(np.argmax(probability))]
        out["class_probability"] = {n: float(q) for n, q in zip(names, probability)}
    return out


def _listed_clusters(points: np.ndarray, draw_of: np.ndarray, draws: int, max_distance: float, max_angle: float,
                     square: np.ndarray | None = None):
    """``(members, existence)`` of each ``_leader_clusters`` cluster of ``points [n, 3]``
    that the map lists: held in at least ``MIN_EXISTENCE`` of the ``draws`` (point
    ``i`` drawn in ``draw_of[i]``). A cluster is no more probable than its size
    allows, so the clustering stops at the first one too small."""
    share = lambda n: n / max(draws, 1)  # noqa: E731
    for members in _leader_clusters(points, max_distance, max_angle, square=square,
                                    keep=lambda n: share(n) >= MIN_EXISTENCE):
        existence = share(len(np.unique(draw_of[members])))
        if existence >= MIN_EXISTENCE:
            yield members, existence


def _leader_clusters(points: np.ndarray, max_distance: float, max_angle: float, block: int = 512,
                     square: np.ndarray | None = None, keep=None) -> list[np.ndarray]:
    """Greedy clusters of table poses ``points [n, 3]``: the remaining pose with the
    most remaining neighbours (centre within ``max_distance``, heading within
    ``max_angle`` modulo a half turn, or a quarter turn between two squares where
    ``square [n]`` says so) leads a cluster of all of them, until none is
    left. Neighbour counts are computed once, in blocks of poses within one strip of x
    (``max_distance`` wide), sorted by y (a block meets only the poses of its bounding
    box grown by ``max_distance``), and lowered as clusters are removed: at most
    O(u^2) time and O(block u) memory for u distinct poses, where recounting every
    round cost O(k n^2) for k clusters and an n x n matrix.

    A chain that kept a table from one record to the next repeats its pose exactly (on
    the paper arena's default run, 6 325 sampled tables held 1 206 distinct poses):
    the copies have the same neighbours, so the counting runs over distinct poses, each
    weighted by its copies, and gives the clusters of counting every copy.

    With ``keep`` (a test of a cluster's size, copies counted) the clustering stops at
    the first leader whose cluster fails it: the leaders' counts never grow, so every
    later cluster would fail too (a map lists none of them)."""
    square = np.zeros(len(points), bool) if square is None else np.asarray(square, bool)
    if len(points) == 0:
        return []
    _, first, of_point, copies = np.unique(np.column_stack([points, square]), axis=0, return_index=True,
                                                  return_inverse=True, return_counts=True)
    of_point = of_point.reshape(-1)
    points, square = points[first], square[first]
    xy = points[:, :2]
    # |theta_a - theta_b| < max_angle modulo pi  <=>  cos 2(theta_a - theta_b) > cos 2 max_angle
    c2, s2 = np.cos(2 * points[:, 2]), np.sin(2 * points[:, 2])
    cos_max = math.cos(2 * max_angle) if max_angle <= math.pi / 2 else -np.inf
    c4, s4 = np.cos(4 * points[:, 2]), np.sin(4 * points[:, 2])
    cos_max4 = math.cos(4 * max_angle) if max_angle <= math.pi / 4 else -np.inf

    squares = bool(square.any())

    def close(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # [len(a), len(b)]
        d = xy[a, None] - xy[None, b]
        near = d[..., 0] ** 2 + d[..., 1] ** 2 < max_distance ** 2
        # The heading tests are left out where they pass whatever the headings (a leg's
        # heading: any) and where no pose is a square's.
        if cos_max == -np.inf:
            return near
        half_turn = c2[a, None] * c2[None, b] + s2[a, None] * s2[None, b] > cos_max
        if not squares:
            return near & half_turn
        quarter_turn = c4[a, None] * c4[None, b] + s4[a, None] * s4[None, b] > cos_max4
        return near & np.where(square[a, None] & square[None, b], quarter_turn, half_turn)

    strip = max_distance if max_distance > 0 else 1.0

    def count(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:  # neighbours of cols among rows' copies
        out = np.zeros(len(cols), np.int64)
        if len(rows) == 0 or len(cols) == 0:
            return out
        # The legs along a wall share an x range but not a y range.
        column = np.floor(xy[rows, 0] / strip)
        order = np.lexsort((xy[rows, 1], column))
        rows, column = rows[order], column[order]
        edges = np.flatnonzero(np.r_[True, column[1:] != column[:-1], True])
        for begin, end in zip(edges[:-1], edges[1:]):
            for i in range(begin, end, block):
                chunk = rows[i:min(i + block, end)]
                x, y = xy[chunk, 0], xy[chunk, 1]
                reach = np.flatnonzero((xy[cols, 0] > x.min() - max_distance) & (xy[cols, 0] < x.max() + max_distance)
                                       & (xy[cols, 1] > y[0] - max_distance) & (xy[cols, 1] < y[-1] + max_distance))
                out[reach] += copies[chunk] @ close(chunk, cols[reach])
        return out

    everyone = np.arange(len(points))
    counts = count(everyone, everyone)
    remaining = np.ones(len(points), bool)
    clusters = []
    while remaining.any():
        idx = np.flatnonzero(remaining)
        most = counts[idx].max()
        if keep is not None and not keep(most):
            break
        # The first pose of equals, in the order the poses were given.
        tied = idx[counts[idx] == most]
        leader = tied[np.argmin(first[tied])]
        members = idx[close(np.array([leader]), idx)[0]]
        remaining[members] = False
        rest = np.flatnonzero(remaining)
        if rest.size:
            counts[rest] -= count(members, rest)
        clusters.append(np.flatnonzero(np.isin(of_point, members)))
    return clusters


def _cluster_legs(samples, rows, turns=None) -> list[dict]:
    """Per corner: the fraction of a cluster's sampled tables ``rows [n, (n, c, k)]``
    with a leg there, and the legs' mean pose; a table whose heading the cluster reads
    ``turns [n]`` quarter turns further has its corners relabelled to match."""
    n, chain, k = rows.T
    parent, corner = samples.leg_parent[n, chain], samples.leg_corner[n, chain]  # [T, M]
    if turns is not None:
        corner = (corner - np.asarray(turns)[:, None]) % 4
    mine = samples.leg_active[n, chain] & (parent == k[:, None])
    legs = []
    for c in range(4):
        hit = mine & (corner == c)
        has = hit.any(1)
        if has.any():
            found = samples.leg_pose[n, chain][np.arange(len(n)), np.argmax(hit, 1)][has]
            heading = wrap_angle(np.angle(np.mean(np.exp(4j * found[:, 2]))) / 4, math.pi / 2)
            legs.append({"corner": c, "existence": float(has.mean()),
                         "pose": [float(found[:, 0].mean()), float(found[:, 1].mean()), float(heading)]})
    return legs


def _best_walls(run: FusedRun) -> np.ndarray:
    """The wall pieces ``[N, 3]`` of the best chain at beta = 1 (the map's walls)."""
    states = jax.tree.map(np.asarray, run.states)
    labels = np.asarray(run.state_of_rung)
    C = labels.shape[1]
    rows = labels[0] * C + np.arange(C)
    best = rows[int(np.argmax(states.log_joint[rows]))]
    return states.wall_pose[best][states.wall_active[best]]


def wall_segments(run: FusedRun, model: ArenaModel) -> np.ndarray:
    """The wall pieces of the best chain at beta = 1, as segment ends ``[N, 4]``."""
    pose = _best_walls(run)
    t = np.stack([-np.sin(pose[:, 2]), np.cos(pose[:, 2])], -1) * model.wall_length / 2
    return np.concatenate([pose[:, :2] - t, pose[:, :2] + t], -1).reshape(-1, 4)
