"""Plain NumPy/Python reference of the log-joint, written straight from the equations.

Loops over objects and recomputes everything; it shares no code with the JAX model
(geometry included), so the tests can use it as an oracle and the benchmarks as a
baseline.
"""

from __future__ import annotations

import math

import numpy as np


def _wrap(a: float, period: float = 2 * math.pi) -> float:
    return (a + period / 2) % period - period / 2


def _corners(x, y, th, w, b):
    out = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        lx, ly = sx * w / 2, sy * b / 2
        out.append((x + math.cos(th) * lx - math.sin(th) * ly, y + math.sin(th) * lx + math.cos(th) * ly))
    return out


def _local(px, py, x, y, th):
    dx, dy = px - x, py - y
    return math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy


def perimeter_distance(px, py, x, y, th, side):
    """Distance from (px, py) to the perimeter of a square, and its nearest side."""
    lx, ly = _local(px, py, x, y, th)
    h = side / 2
    ex, ey = abs(lx) - h, abs(ly) - h
    if max(ex, ey) > 0:
        dist = math.hypot(max(ex, 0.0), max(ey, 0.0))
    else:
        dist = -max(ex, ey)
    proj = [lx, ly, -lx, -ly]
    return dist, int(np.argmax(proj))


def overlap(pa, sa, pb, sb) -> bool:
    """Separating-axis test of two oriented rectangles (pose, (w, b))."""
    axes = []
    for th in (pa[2], pb[2]):
        axes.append((math.cos(th), math.sin(th)))
        axes.append((-math.sin(th), math.cos(th)))

    def radius(p, s, ax):
        u = (math.cos(p[2]), math.sin(p[2]))
        v = (-math.sin(p[2]), math.cos(p[2]))
        return abs(ax[0] * u[0] + ax[1] * u[1]) * s[0] / 2 + abs(ax[0] * v[0] + ax[1] * v[1]) * s[1] / 2

    for ax in axes:
        gap = abs((pb[0] - pa[0]) * ax[0] + (pb[1] - pa[1]) * ax[1])
        if gap >= radius(pa, sa, ax) + radius(pb, sb, ax):
            return False
    return True


def reference_log_joint(params, board, shapelets) -> float:
    """log P of one board (see ``tactile_bb.models.logjoint`` for the formula)."""
    p = {name: float(getattr(params, name)) for name in params.__dataclass_fields__}
    tp, ts, tt, ta = (np.asarray(board.table_pose, float), np.asarray(board.table_size, float),
                      np.asarray(board.table_texture, float), np.asarray(board.table_active, bool))
    lp, lw, lt = np.asarray(board.leg_pose, float), np.asarray(board.leg_width, float), np.asarray(board.leg_texture, float)
    par, cor, la = np.asarray(board.leg_parent), np.asarray(board.leg_corner), np.asarray(board.leg_active, bool)
    sxy, sth, stau, smask = (np.asarray(shapelets.xy, float), np.asarray(shapelets.theta, float),
                             np.asarray(shapelets.texture, float), np.asarray(shapelets.mask, bool))
    if shapelets.sigma is None:
        spread = np.broadcast_to([p["sigma_r"], p["sigma_theta"]], sth.shape + (2,))
    else:
        spread = np.asarray(shapelets.sigma, float)
    tables = [k for k in range(len(ta)) if ta[k]]
    legs = [j for j in range(len(la)) if la[j]]
    total = 0.0

    for k in tables:
        counts = [0, 0, 0, 0]
        for j in legs:
            if par[j] == k:
                counts[cor[j]] += 1
        missing = sum(1 for c in counts if c == 0)
        clashes = sum(c * (c - 1) // 2 for c in counts)
        total += math.log(p["c_T"]) + math.log(p["delta3"])
        total += missing * math.log(p["eps_a"]) + clashes * math.log(p["eps_c"])

    for j in legs:
        density = p["c_L"]
        k = par[j]
        if k >= 0 and ta[k]:
            cx, cy = _corners(*tp[k], ts[k, 0], ts[k, 1])[cor[j]]
            delta = ((cx - lp[j, 0]) ** 2 + (cy - lp[j, 1]) ** 2) / p["sigma_p"] ** 2
            delta += (_wrap(tp[k, 2] - lp[j, 2], math.pi / 2) / p["sigma_theta"]) ** 2
            delta += ((ts[k, 2] - lw[j]) / p["sigma_w"]) ** 2
            delta += ((tt[k] - lt[j]) / p["sigma_tau"]) ** 2
            density += p["alpha"] * math.exp(-delta)
        total += math.log(p["delta3"]) + math.log(density)

    for s in range(len(smask)):
        if not smask[s]:
            continue
        density = p["c_S"]
        sigma_r, sigma_theta = spread[s]
        # A report's normaliser scales as 1 / (sigma_r sigma_theta), as its Gaussian's.
        alpha_s = p["alpha_S"] * p["sigma_r"] * p["sigma_theta"] / (sigma_r * sigma_theta)
        for j in legs:
            r, m = perimeter_distance(sxy[s, 0], sxy[s, 1], *lp[j], lw[j])
            delta = (r / sigma_r) ** 2
            delta += (_wrap(sth[s] - (lp[j, 2] + m * math.pi / 2)) / sigma_theta) ** 2
            delta += ((lt[j] - stau[s]) / p["sigma_tau"]) ** 2
            density += alpha_s * math.exp(-delta)
        total += math.log(density)

    pairs = 0
    for a_i, a in enumerate(tables):
        for b in tables[a_i + 1:]:
            ext_a = (ts[a, 0] + ts[a, 2], ts[a, 1] + ts[a, 2])
            ext_b = (ts[b, 0] + ts[b, 2], ts[b, 1] + ts[b, 2])
            pairs += overlap(tp[a], ext_a, tp[b], ext_b)
    for a_i, a in enumerate(legs):
        for b in legs[a_i + 1:]:
            pairs += overlap(lp[a], (lw[a], lw[a]), lp[b], (lw[b], lw[b]))
    total += pairs * math.log(p["eps_o"])
    return total
