"""Scores of a mapping run: per-pose precision / recall / F1, collated-map counts,
pose errors and shapelets per inferred table (MODEL.md section 6); the fused map's
scores over the arena's tables, chairs and posts (``score_fused``)."""

from __future__ import annotations

import dataclasses
import math

from typing import TYPE_CHECKING

import numpy as np

from tactile_bb.geometry import wrap_angle

if TYPE_CHECKING:
    from tactile_bb.mapping.fused import FusedResult


def heading_error(a, b) -> np.ndarray:
    """Heading difference modulo a table's half-turn symmetry (rad, in [0, pi/2])."""
    return np.abs(wrap_angle(np.asarray(a, float) - np.asarray(b, float), math.pi))


def match_tables(predicted, truth, max_distance: float, max_angle: float) -> np.ndarray:
    """Index of the true table each predicted ``(x, y, theta)`` matches, or -1.

    A match needs the centre within ``max_distance`` and the heading within
    ``max_angle`` (mod pi); the nearest qualifying true table wins."""
    predicted, truth = np.asarray(predicted, float).reshape(-1, 3), np.asarray(truth, float).reshape(-1, 3)
    if len(truth) == 0 or len(predicted) == 0:
        return np.full(len(predicted), -1)
    dist = np.linalg.norm(predicted[:, None, :2] - truth[None, :, :2], axis=-1)
    ok = (dist < max_distance) & (heading_error(predicted[:, None, 2], truth[None, :, 2]) < max_angle)
    dist = np.where(ok, dist, np.inf)
    best = np.argmin(dist, 1)
    return np.where(np.isfinite(dist[np.arange(len(predicted)), best]), best, -1)


def distance_to_walls(points, walls) -> np.ndarray:
    """Shortest distance from each point to any wall segment (dm)."""
    points = np.asarray(points, float).reshape(-1, 2)
    walls = np.asarray(walls, float).reshape(-1, 4)
    a, b = walls[None, :, :2], walls[None, :, 2:]
    ab = b - a
    t = np.clip(np.sum((points[:, None] - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
    closest = a + t[..., None] * ab
    return np.min(np.linalg.norm(points[:, None] - closest, axis=-1), 1) if len(walls) else np.full(len(points), np.inf)


def inside_walls(points, walls) -> np.ndarray:
    """Whether each point lies inside the region the walls enclose (even-odd rule
    along a ray in +x)."""
    points = np.asarray(points, float).reshape(-1, 2)
    walls = np.asarray(walls, float).reshape(-1, 4)
    x1, y1, x2, y2 = (walls[None, :, i] for i in range(4))
    px, py = points[:, :1], points[:, 1:]
    straddle = (y1 > py) != (y2 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross_x = x1 + (py - y1) * (x2 - x1) / (y2 - y1)
    return np.sum(straddle & (cross_x > px), 1) % 2 == 1


def per_pose_scores(predicted_per_pose, touched_per_pose, truth, max_distance, max_angle):
    """Precision over poses with predictions, recall over poses that touched a table."""
    precisions, recalls = [], []
    for predicted, touched in zip(predicted_per_pose, touched_per_pose):
        matches = match_tables(predicted, truth, max_distance, max_angle)
        if len(predicted):
            precisions.append(np.mean(matches >= 0))
        if len(touched):
            recalls.append(np.mean([t in set(matches.tolist()) for t in touched]))
    precision = float(np.mean(precisions)) if precisions else float("nan")
    recall = float(np.mean(recalls)) if recalls else float("nan")
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f1


def score_mapping(result, params) -> dict:
    """All metrics of a ``MappingResult`` (plain floats and lists, JSON-ready)."""
    s = result.settings
    truth = np.asarray(result.arena.tables, float).reshape(-1, 3)
    predicted = [result.tables[p][result.tables_active[p]] for p in range(len(result.poses))]
    touched = []
    for p in range(len(result.poses)):
        obj = result.shapelet_obj[p][result.shapelet_mask[p]]
        touched.append(sorted({int(o) // 4 for o in obj if 0 <= o < 4 * len(truth)}))  # posts come after the tables' legs
    precision, recall, f1 = per_pose_scores(predicted, touched, truth, s.match_distance, s.match_angle)

    all_pred = np.concatenate([p for p in predicted if len(p)] or [np.zeros((0, 3))])
    matches = match_tables(all_pred, truth, s.match_distance, s.match_angle)
    phantoms = all_pred[matches < 0]
    near_walls = distance_to_walls(phantoms[:, :2], result.arena.walls) < s.wall_distance if len(phantoms) else np.zeros(0, bool)
    matched = all_pred[matches >= 0]
    pos_err = np.linalg.norm(matched[:, :2] - truth[matches[matches >= 0], :2], axis=1) if len(matched) else np.zeros(0)
    ang_err = heading_error(matched[:, 2], truth[matches[matches >= 0], 2]) if len(matched) else np.zeros(0)
    raw_all = np.concatenate([result.raw_tables[p][result.tables_active[p]] for p in range(len(result.poses))] or [np.zeros((0, 3))])
    raw_matched = raw_all[matches >= 0]
    raw_err = np.linalg.norm(raw_matched[:, :2] - truth[matches[matches >= 0], :2], axis=1) if len(raw_matched) else np.zeros(0)

    # Shapelets per inferred table: queue reports that lie on one of its four legs' sides.
    per_table = []
    # Read once: a parameter read on an accelerator is a device-to-host copy.
    width, breadth = float(params.table_width), float(params.table_breadth)
    reach = float(params.leg_width) / 2 * math.sqrt(2) + 3 * float(params.sigma_r)
    for p, tables in enumerate(predicted):
        xy = result.shapelet_xy[p][result.shapelet_mask[p]]
        for t in tables:
            corners = _corners(t, width, breadth)
            d = np.min(np.linalg.norm(xy[:, None] - corners[None], axis=-1), 1) if len(xy) else np.zeros(0)
            per_table.append(int(np.sum(d < reach)))
    per_table = np.asarray(per_table)
    metrics = {
        "precision": precision, "recall": recall, "f1": f1,
        "pose_error": float(pos_err.mean()) if len(pos_err) else float("nan"),
        "pose_error_unpolished": float(raw_err.mean()) if len(raw_err) else float("nan"),
        "heading_error": float(ang_err.mean()) if len(ang_err) else float("nan"),
        "map_tables": int(len(all_pred)),
        "matches_per_table": [int(np.sum(matches == t)) for t in range(len(truth))],
        "tables_found": int(sum(np.sum(matches == t) > 0 for t in range(len(truth)))),
        "phantoms": int(len(phantoms)), "phantoms_near_walls": int(np.sum(near_walls)),
        "shapelets_per_table_mean": float(per_table.mean()) if len(per_table) else float("nan"),
        "shapelets_per_table_std": float(per_table.std()) if len(per_table) else float("nan"),
        "poses": int(len(result.poses)), "poses_with_shapelets": int(np.sum(result.shapelet_mask.any(1))),
        "capacity_overflow": int(result.overflow),
        "runtime_s": float(result.runtime_s),
        "settings": settings_dict(result),
    }
    # Scores that are undefined stay NaN here (sweeps average them with nanmean) and
    # are written as null (strict JSON), each with the reason it has no value.
    reasons = {"precision": "no pose made a prediction", "recall": "no pose touched a table",
               "pose_error": "no predicted table matched a true one",
               "pose_error_unpolished": "no predicted table matched a true one",
               "heading_error": "no predicted table matched a true one",
               "shapelets_per_table_mean": "no table was predicted", "shapelets_per_table_std": "no table was predicted"}
    metrics["undefined"] = {k: why for k, why in reasons.items() if math.isnan(metrics[k])}
    return metrics


def settings_dict(result) -> dict:
    """The settings of a run, for metrics files."""
    return {"noise": result.noise.name, "sigma_r": result.noise.sigma_r, "sigma_theta": result.noise.sigma_theta,
            "seed": result.seed, "unit": result.arena.unit, **dataclasses.asdict(result.settings)}


def _corners(pose, width, breadth):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [width / 2, breadth / 2]
    return pose[:2] + local @ np.array([[c, s], [-s, c]])


def score_fused(result: FusedResult) -> dict:
    """Precision, recall and F1 of the confident four-legged objects over the arena's
    tables and chairs (a match needs the right kind); centre, heading and size errors
    of the matched ones; phantoms, those within a table's breadth of a wall, tables
    outside the walls; the kinds confused; posts and all objects pooled (JSON-ready;
    undefined scores null)."""
    s, arena = result.settings, result.arena
    # Four-legged objects: the tables, then the chairs; a match needs the right kind
    # (a square frame is a chair's), a chair's heading counted modulo a quarter turn.
    truth = np.asarray(list(arena.tables) + list(arena.chairs), float).reshape(-1, 3)
    true_chair = np.arange(len(truth)) >= len(arena.tables)
    true_sizes = np.concatenate([arena.sizes(), np.tile(np.asarray(arena.chair_size, float), (len(arena.chairs), 1))])
    predicted = result.confident_tables()
    confident = [t for t in result.tables if t["existence"] >= s.existence_threshold]
    found_sizes = np.asarray([t.get("size", arena.table_size) for t in confident], float).reshape(-1, 2)
    found_chair = np.abs(found_sizes[:, 0] - found_sizes[:, 1]) < 0.5  # a square frame: a chair
    matches = np.full(len(predicted), -1)
    for chair in (False, True):
        mine, theirs = np.flatnonzero(found_chair == chair), np.flatnonzero(true_chair == chair)
        if len(mine) == 0 or len(theirs) == 0:
            continue
        if chair:  # headings modulo a quarter turn: compare them doubled, modulo a half
            twice = lambda x: np.column_stack([x[:, :2], 2 * x[:, 2]])
            sub = match_tables(twice(predicted[mine]), twice(truth[theirs]), s.match_distance, 2 * s.match_angle)
        else:
            sub = match_tables(predicted[mine], truth[theirs], s.match_distance, s.match_angle)
        matches[mine] = np.where(sub >= 0, theirs[np.clip(sub, 0, None)], -1)
    # A true object of one kind with a confident object of the other kind on it (centre
    # within the match distance) and none of its own kind.
    confused = 0
    for i in range(len(truth)):
        near = np.linalg.norm(predicted[:, :2] - truth[i, :2], axis=1).reshape(-1) < s.match_distance
        if np.any(near & (found_chair != true_chair[i])) and not np.any(matches == i):
            confused += 1
    # One true table matched twice counts once: the second is a phantom.
    first = np.zeros(len(matches), bool)
    seen = set()
    for i, m in enumerate(matches):
        if m >= 0 and m not in seen:
            first[i] = True
            seen.add(int(m))
    tp = int(first.sum())
    precision = tp / len(predicted) if len(predicted) else float("nan")
    recall = tp / len(truth) if len(truth) else float("nan")
    if len(predicted) == 0 and len(truth) == 0:
        f1 = 1.0
    elif math.isnan(precision) or math.isnan(recall) or precision + recall == 0:
        f1 = 0.0
    else:
        f1 = 2 * precision * recall / (precision + recall)
    phantoms = predicted[~first]
    breadth = float(min(result.arena.table_size))
    near = distance_to_walls(phantoms[:, :2], result.arena.walls) < breadth if len(phantoms) else np.zeros(0, bool)
    outside = ~inside_walls(predicted[:, :2], result.arena.walls) if len(predicted) else np.zeros(0, bool)
    matched = predicted[first]
    centre = np.linalg.norm(matched[:, :2] - truth[matches[first], :2], axis=1) if tp else np.zeros(0)
    quarter = true_chair[matches[first]] if tp else np.zeros(0, bool)
    heading = (np.where(quarter, heading_error(2 * matched[:, 2], 2 * truth[matches[first], 2]) / 2,
                        heading_error(matched[:, 2], truth[matches[first], 2])) if tp else np.zeros(0))
    # Sizes of the matched tables against the truth: the mean absolute error of width
    # and breadth, and the fraction whose most probable rival size is the true one.
    found_size = found_sizes[first]
    true_size = true_sizes[matches[first]] if tp else np.zeros((0, 2))
    size_error = np.abs(found_size - true_size).mean(1) if tp else np.zeros(0)
    if s.table_sizes is None:  # told: every table is the size the model was given
        chosen = np.tile(np.asarray(result.arena.table_size, float), (tp, 1))
    else:
        chosen = np.asarray([[float(v) for v in t["class"].split("x")] for t, f in zip(confident, first) if f],
                            float).reshape(-1, 2)
    size_right = np.all(np.abs(chosen - true_size) < 1e-6, 1)
    # Posts: confident lone legs within half a match distance of a true post (the
    # nearest), each true post matched once; objects: tables and posts pooled, a match
    # needing the right kind.
    true_posts = np.asarray(result.arena.posts, float).reshape(-1, 3)
    found_posts = result.confident_posts()
    post_tp = 0
    if len(true_posts) and len(found_posts):
        gap = np.linalg.norm(found_posts[:, None, :2] - true_posts[None, :, :2], axis=-1)
        taken = set()
        for i in np.argsort(gap.min(1)):
            j = int(np.argmin(np.where(np.isin(np.arange(len(true_posts)), list(taken)), np.inf, gap[i])))
            if gap[i, j] < s.match_distance / 2 and j not in taken:
                taken.add(j)
        post_tp = len(taken)

    def f1_of(found, predicted_count, true_count):
        if predicted_count == 0 and true_count == 0:
            return 1.0
        return 2 * found / (predicted_count + true_count)

    metrics = {
        "precision": precision, "recall": recall, "f1": f1,
        "posts": int(len(true_posts)), "map_posts": int(len(found_posts)), "posts_found": int(post_tp),
        "post_f1": f1_of(post_tp, len(found_posts), len(true_posts)),
        "chairs": int(true_chair.sum()), "chairs_found": int(np.sum(true_chair[matches[first]])) if tp else 0,
        "class_confusion": confused / len(truth) if len(truth) else float("nan"),
        "object_f1": f1_of(tp + post_tp, len(predicted) + len(found_posts), len(truth) + len(true_posts)),
        "centre_error": float(centre.mean()) if tp else float("nan"),
        "heading_error": float(heading.mean()) if tp else float("nan"),
        "size_error": float(size_error.mean()) if tp else float("nan"),
        "size_accuracy": float(size_right.mean()) if tp else float("nan"),
        "map_tables": int(len(predicted)), "tables": int(len(truth)), "tables_found": tp,
        "phantoms": int(len(phantoms)), "phantoms_near_walls": int(near.sum()), "tables_outside_walls": int(outside.sum()),
        "wall_pieces": int(len(result.walls)), "reports": int(len(result.reports_theta)),
        "runtime_s": float(result.runtime_s), **{k: v for k, v in result.diagnostics.items()},
        "settings": {"noise": result.noise.name, "sigma_r": result.noise.sigma_r, "sigma_theta": result.noise.sigma_theta,
                     "seed": result.seed, **dataclasses.asdict(result.settings)},
    }
    reasons = {"precision": "no table passed the existence threshold", "recall": "the arena has no table",
               "centre_error": "no table matched", "heading_error": "no table matched",
               "size_error": "no table matched", "size_accuracy": "no table matched",
               "class_confusion": "the arena has no table or chair"}
    metrics["undefined"] = {k: why for k, why in reasons.items() if isinstance(metrics[k], float) and math.isnan(metrics[k])}
    return metrics
