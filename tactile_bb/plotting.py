"""Figures: scenes, the collated map montage (paper Figs. 10-12), sweeps."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from tactile_bb.files import atomic_write  # noqa: E402
from tactile_bb.geometry import rect_corners  # noqa: E402


def _square(ax, pose, width, **kw):
    corners = np.asarray(rect_corners(np.asarray(pose, float), width, width))
    ax.add_patch(Polygon(corners, closed=True, **kw))


def draw_table(ax, pose, size, leg_width, color="k", alpha=1.0, lw=1.0, legs=True):
    """A table as its leg-centre rectangle plus four square legs."""
    corners = np.asarray(rect_corners(np.asarray(pose, float), size[0], size[1]))
    ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor=color, alpha=alpha, lw=lw))
    if legs:
        for c in corners:
            _square(ax, (c[0], c[1], pose[2]), leg_width, fill=True, facecolor=color, alpha=alpha, lw=0)


def draw_arena(ax, arena, color="0.2"):
    for x1, y1, x2, y2 in arena.walls:
        ax.plot([x1, x2], [y1, y2], color=color, lw=2)
    for t, size, leg in zip(arena.tables, arena.sizes(), arena.table_legs()):
        draw_table(ax, t, size, leg, color=color, lw=2)
    for c in arena.chairs:
        draw_table(ax, c, arena.chair_size, arena.chair_leg_width, color=color, lw=1)
    for p in getattr(arena, "posts", ()):
        _square(ax, p, arena.leg_width, fill=True, facecolor=color, lw=0)
    xmin, xmax, ymin, ymax = arena.bounds
    ax.set_xlim(xmin - 2, xmax + 2)
    ax.set_ylim(ymin - 2, ymax + 2)
    ax.set_aspect("equal")
    ax.set_xlabel(f"x ({arena.unit})")
    ax.set_ylabel(f"y ({arena.unit})")


def draw_board(ax, board, shapelets=None, color="tab:blue", alpha=0.8):
    """The active hypotheses of one board, and its shapelets as arrows."""
    for k in np.flatnonzero(np.asarray(board.table_active)):
        size = np.asarray(board.table_size[k])
        draw_table(ax, np.asarray(board.table_pose[k]), size[:2], size[2], color=color, alpha=alpha, legs=False)
    for j in np.flatnonzero(np.asarray(board.leg_active)):
        orphan = int(board.leg_parent[j]) < 0
        _square(ax, np.asarray(board.leg_pose[j]), float(board.leg_width[j]), fill=not orphan,
                facecolor=color, edgecolor=color, alpha=alpha, lw=1, ls="--" if orphan else "-")
    if shapelets is not None:
        draw_shapelets(ax, shapelets)


def draw_shapelets(ax, shapelets, color="tab:red"):
    xy = np.asarray(shapelets.xy)[np.asarray(shapelets.mask)]
    th = np.asarray(shapelets.theta)[np.asarray(shapelets.mask)]
    ax.quiver(xy[:, 0], xy[:, 1], np.cos(th), np.sin(th), color=color, scale=25, width=0.006)
    ax.plot(xy[:, 0], xy[:, 1], ".", color=color)


def montage(result, path=None, title=None):
    """Every per-pose MAP table over the ground truth (Figs. 10-12)."""
    fig, ax = plt.subplots(figsize=(7, 7))
    draw_arena(ax, result.arena)
    size, leg = result.arena.table_size, result.arena.leg_width
    for p, k in zip(*np.nonzero(result.tables_active)):
        draw_table(ax, result.tables[p, k], size, leg, color="tab:blue", alpha=0.15, lw=0.8, legs=False)
    ax.plot(result.poses[:, 0], result.poses[:, 1], "+", color="0.6", ms=4)
    m = result.metrics
    ax.set_title(title or f"{result.noise.name} noise: {m.get('map_tables', 0)} MAP tables, "
                 f"F1 {m.get('f1', float('nan')):.2f}, {m.get('phantoms', 0)} phantoms")
    if path is not None:
        save_figure(fig, path, bbox_inches="tight")
    return fig


def fused_map_figure(result, path=None, title=None):
    """The fused map: tables shaded by existence probability with 2-sigma ellipses of
    their centres, the wall pieces found, the trajectory and the true arena (muted)."""
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots(figsize=(7, 7))
    draw_arena(ax, result.arena, color="0.8")
    size, leg = result.arena.table_size, result.arena.leg_width
    cmap = plt.get_cmap("Blues")
    for table in result.tables:
        p = table["existence"]
        colour = cmap(0.35 + 0.65 * p)
        draw_table(ax, table["pose"], table.get("size", size), leg, color=colour, alpha=max(p, 0.15), lw=1.5, legs=True)
        cov = np.asarray(table["covariance"], float)[:2, :2]
        values, vectors = np.linalg.eigh(cov + 1e-9 * np.eye(2))
        angle = math.degrees(math.atan2(vectors[1, -1], vectors[0, -1]))
        ax.add_patch(Ellipse(table["pose"][:2], 4 * math.sqrt(values[-1]), 4 * math.sqrt(values[0]), angle=angle,
                             fill=False, edgecolor="tab:red", lw=1))
        # Above the centre, on a light patch: the ellipse sits on the centre itself.
        ax.annotate(f"{p:.2f}", table["pose"][:2], xytext=(0, 8), textcoords="offset points", ha="center",
                    va="bottom", fontsize=7, bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8))
    for post in getattr(result, "posts", []):  # lone legs, shaded by existence
        _square(ax, post["pose"], leg, fill=True, facecolor="tab:green", alpha=max(post["existence"], 0.15), lw=0)
    for x1, y1, x2, y2 in result.walls:
        ax.plot([x1, x2], [y1, y2], color="tab:orange", lw=2.5, solid_capstyle="butt")
    ax.plot(result.poses[:, 0], result.poses[:, 1], "-", color="0.85", lw=0.5, zorder=0)
    ax.plot(result.poses[:, 0], result.poses[:, 1], "+", color="0.6", ms=3)
    domain = np.asarray(result.arena.bounds)
    ax.set_xlim(domain[0] - 4, domain[1] + 4)
    ax.set_ylim(domain[2] - 4, domain[3] + 4)
    m = result.metrics
    ax.set_title(title or f"fused map, {result.noise.name} noise: {m.get('map_tables', 0)} tables "
                 f"(existence >= {result.settings.existence_threshold:g}), F1 {m.get('f1', float('nan')):.2f}, "
                 f"{len(result.walls)} wall pieces", fontsize=9)
    if path is not None:
        save_figure(fig, path, bbox_inches="tight")
    return fig


def save_figure(fig, path, **savefig_kw) -> None:
    """Write ``fig`` as a PNG atomically (a killed run leaves the old file, not an empty
    one) and close it."""
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120, **savefig_kw), binary=True)
    plt.close(fig)


def plot_sweep(rows, path=None, metrics=("precision", "recall", "f1")):
    """Mean and spread of metrics against noise level from sweep rows (dicts)."""
    noises = list(dict.fromkeys(r["noise"] for r in rows))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.2), squeeze=False)
    for ax, name in zip(axes[0], metrics):
        # Undefined scores come back from JSON as None.
        values = [[math.nan if r[name] is None else float(r[name]) for r in rows if r["noise"] == n] for n in noises]
        means = [np.nanmean(v) for v in values]
        stds = [np.nanstd(v) for v in values]
        ax.errorbar(range(len(noises)), means, yerr=stds, marker="o", capsize=4)
        ax.set_xticks(range(len(noises)), noises)
        ax.set_title(name)
        ax.set_ylim(0, 1.05 if name in ("precision", "recall", "f1") else None)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_ablation(rows, path=None, scores=("f1", "phantoms")):
    """Mean and spread of scores per mode (bars) at each noise level (groups)."""
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    noises = list(dict.fromkeys(r["noise"] for r in rows))
    fig, axes = plt.subplots(1, len(scores), figsize=(5 * len(scores), 3.4), squeeze=False)
    width = 0.8 / len(modes)
    for ax, score in zip(axes[0], scores):
        for i, mode in enumerate(modes):
            cells = [next(r for r in rows if r["mode"] == mode and r["noise"] == n)[score] for n in noises]
            means = [math.nan if c["mean"] is None else c["mean"] for c in cells]
            stds = [0.0 if c["std"] is None else c["std"] for c in cells]
            ax.bar(np.arange(len(noises)) + (i - (len(modes) - 1) / 2) * width, means, width, yerr=stds, capsize=3,
                   label=mode)
        ax.set_xticks(range(len(noises)), noises)
        ax.set_title(score)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_exploration(summary: dict, path=None):
    """The fused map's F1 against the number of poses visited, per policy (mean over
    arenas, the band one standard deviation), with random's final F1 marked."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for policy, entry in summary["policies"].items():
        mean, std = np.asarray(entry["mean_f1"]), np.asarray(entry["std_f1"])
        poses = np.arange(1, len(mean) + 1)
        ax.plot(poses, mean, label=f"{policy} ({entry['arenas']} arenas)")
        ax.fill_between(poses, mean - std, mean + std, alpha=0.15)
    if summary.get("random_final_f1") is not None:
        ax.axhline(summary["random_final_f1"], color="0.5", lw=0.8, ls="--", label="random's final F1")
    ax.set_xlabel("poses visited")
    ax.set_ylabel("fused-map F1")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig
