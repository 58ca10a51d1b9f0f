"""The baselines' proposals, their six moves and the chain driver (``_run_chain``).

The proposals are those of ``tactile_bb.inference.proposals`` on the continuous
target, one draw at a time; the moves those of ``tactile_bb.inference.blackboard``,
each scoring its proposal with one local change of ``local``.
"""

from __future__ import annotations

import math
from typing import no_type_check

import numpy as np

from tactile_bb.inference.reference.local import (
    _COEFFS,
    _CORNERS,
    _FLIP,
    _LEG_PERIOD,
    _QUARTER,
    _QUARTERS,
    _TABLE_PERIOD,
    _USES,
    _categorical,
    _choose,
    _corner,
    _corners_xy,
    _jitable,
    _leg_move,
    _log_normal,
    _log_normal1,
    _log_uniform,
    _log_wrapped_normal,
    _log_wrapped_normal1,
    _logaddexp,
    _logsumexp,
    _orphans,
    _refresh,
    _table_move,
    _wrap,
    _wrap1,
    numba,
)


# ------------------------------------------------------------------ proposals
@no_type_check
@_jitable
def _orphan_log_q(st, data, pose, leg_width):
    """Log density of an orphan birth's pose (``proposals.log_q_orphan_leg``)."""
    log_uniform = _log_uniform(pose, data.domain, _LEG_PERIOD)
    count = int(data.mask.sum())
    if count == 0:
        return log_uniform
    mean_x, mean_y = data.x - 0.5 * leg_width * np.cos(data.theta), data.y - 0.5 * leg_width * np.sin(data.theta)
    per = (_log_normal(pose[0], mean_x, st.birth_xy) + _log_normal(pose[1], mean_y, st.birth_xy)
           + _log_wrapped_normal(pose[2] - _wrap(data.theta, 2 * np.pi), st.birth_theta, _LEG_PERIOD, st.birth_images))
    log_data = _logsumexp(np.where(data.mask, per, -math.inf)) - math.log(count)
    w = st.uniform_weight
    return _logaddexp(math.log1p(-min(w, 1 - 1e-12)) + log_data, math.log(w) + log_uniform)


@no_type_check
@_jitable
def _uniform_pose(rng, domain, period):
    u0, u1, u2 = rng.random(), rng.random(), rng.random()
    return np.array([domain[0] + u0 * (domain[1] - domain[0]), domain[2] + u1 * (domain[3] - domain[2]),
                     (u2 - 0.5) * period])


@no_type_check
@_jitable
def _sample_orphan(rng, st, data, leg_width):
    if rng.random() < st.uniform_weight or not data.mask.any():
        return _uniform_pose(rng, data.domain, _LEG_PERIOD)
    s, _ = _choose(rng, data.mask)
    theta = data.theta[s]
    return np.array([data.x[s] - 0.5 * leg_width * math.cos(theta) + st.birth_xy * rng.standard_normal(),
                     data.y[s] - 0.5 * leg_width * math.sin(theta) + st.birth_xy * rng.standard_normal(),
                     _wrap1(_wrap1(theta, 2 * math.pi) + st.birth_theta * rng.standard_normal(), _LEG_PERIOD)])


@no_type_check
@_jitable
def _child_log_q(st, pose, mean):
    log_near = (_log_normal1(pose[0], mean[0], st.child_xy) + _log_normal1(pose[1], mean[1], st.child_xy)
                + _log_wrapped_normal1(pose[2] - mean[2], st.child_theta, _LEG_PERIOD, st.child_images))
    w = st.child_uniform_weight
    if w == 0:
        return log_near
    inside = (pose[0] - mean[0]) ** 2 + (pose[1] - mean[1]) ** 2 < st.adopt_radius ** 2
    log_disc = -math.log(math.pi * st.adopt_radius ** 2 * _LEG_PERIOD) if inside else -math.inf
    return _logaddexp(math.log1p(-min(w, 1 - 1e-12)) + log_near, math.log(w) + log_disc)


@no_type_check
@_jitable
def _sample_child(rng, st, mean):
    if rng.random() < st.child_uniform_weight:
        r, angle = st.adopt_radius * math.sqrt(rng.random()), 2 * math.pi * rng.random()
        return np.array([mean[0] + r * math.cos(angle), mean[1] + r * math.sin(angle), (rng.random() - 0.5) * _LEG_PERIOD])
    return np.array([mean[0] + st.child_xy * rng.standard_normal(), mean[1] + st.child_xy * rng.standard_normal(),
                     _wrap1(mean[2] + st.child_theta * rng.standard_normal(), _LEG_PERIOD)])


@no_type_check
@_jitable
def _table_components(st, leg_pose, orphan, size):
    """Slots ``[P]`` (the orphans), log-probabilities ``[P, 16]`` (corner c, quarter q as
    4 c + q) and usability of the data-driven table proposal (``proposals.table_components``
    over the orphans alone: the JAX version pads them to ``max_partners`` with weight 0)."""
    slots = np.flatnonzero(orphan)
    n = slots.size
    if n == 0 or n > st.max_partners:
        return slots, np.zeros((n, 16)), False
    pose = leg_pose[slots]
    dx, dy = pose[:, 0][None, :] - pose[:, 0][:, None], pose[:, 1][None, :] - pose[:, 1][:, None]  # [j, i]
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    local_x, local_y = c * dx + s * dy, c * dy - s * dx
    other = ~np.eye(n, dtype=np.bool_)
    # Every pair against the 16 distinct corner offsets at once: [j, i, U].
    off_x = _COEFFS[:, 0, 0] * size[0] + _COEFFS[:, 0, 1] * size[1]
    off_y = _COEFFS[:, 1, 0] * size[0] + _COEFFS[:, 1, 1] * size[1]
    gap = (local_x[:, :, None] - off_x[None, None, :]) ** 2 + (local_y[:, :, None] - off_y[None, None, :]) ** 2
    hit = np.where(((gap < st.corner_radius ** 2) & other[:, :, None]).sum(axis=1) > 0, 1.0, 0.0)  # [j, U]
    filled = (hit[:, :, None] * _USES[None, :, :]).sum(axis=1)  # [j, 16]
    log_w = st.corner_boost * filled
    return slots, log_w - _logsumexp(log_w.ravel()), True


@no_type_check
@_jitable
def _table_mean(leg, size, corner, quarter):
    theta = _wrap1(leg[2] + quarter * _QUARTER, 2 * math.pi)
    ox, oy = _CORNERS[corner, 0] * size[0] / 2, _CORNERS[corner, 1] * size[1] / 2
    c, s = math.cos(theta), math.sin(theta)
    return leg[0] - (c * ox - s * oy), leg[1] - (s * ox + c * oy), theta


@no_type_check
@_jitable
def _sample_table(rng, st, data, leg_pose, slots, log_p, usable, size):
    part = rng.random()
    if part < st.uniform_weight or not usable:
        return _uniform_pose(rng, data.domain, _TABLE_PERIOD)
    rows = np.empty(slots.size)
    for j in range(slots.size):
        rows[j] = _logsumexp(log_p[j])
    row = _categorical(rng, rows)
    flat = _categorical(rng, log_p[row])
    leg = leg_pose[slots[row]]
    if part < st.uniform_weight + (1 - st.uniform_weight) * st.table_broad_weight:
        theta = (rng.random() - 0.5) * _TABLE_PERIOD
        corner = min(int(4 * rng.random()), 3)
        r, angle = st.corner_radius * math.sqrt(rng.random()), 2 * math.pi * rng.random()
        px, py = leg[0] + r * math.cos(angle), leg[1] + r * math.sin(angle)
    else:
        corner = flat // 4
        theta = _wrap1(_table_mean(leg, size, corner, flat % 4)[2] + st.table_theta * rng.standard_normal(), 2 * math.pi)
        px, py = leg[0] + st.table_xy * rng.standard_normal(), leg[1] + st.table_xy * rng.standard_normal()
    ox, oy = _CORNERS[corner, 0] * size[0] / 2, _CORNERS[corner, 1] * size[1] / 2
    c, s = math.cos(theta), math.sin(theta)
    # The centre does not depend on which of the table's two copies is kept.
    return np.array([px - (c * ox - s * oy), py - (s * ox + c * oy), _wrap1(theta, _TABLE_PERIOD)])


@no_type_check
@_jitable
def _table_log_q(st, data, pose, leg_pose, slots, log_p, usable, size):
    """Log density of ``_sample_table`` at the canonical ``pose`` (``proposals.log_q_table``)."""
    log_uniform = _log_uniform(pose, data.domain, _TABLE_PERIOD)
    if not usable:
        return log_uniform
    legs = leg_pose[slots]
    n = slots.size
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot_x = c * _CORNERS[:, 0] * size[0] / 2 - s * _CORNERS[:, 1] * size[1] / 2  # [c]
    rot_y = s * _CORNERS[:, 0] * size[0] / 2 + c * _CORNERS[:, 1] * size[1] / 2
    log_theta = _log_wrapped_normal(pose[2] - legs[:, 2][:, None] - _QUARTERS[None, :], st.table_theta,
                                    2 * math.pi, st.table_images)  # [j, q]
    log_xy = (_log_normal(pose[0], legs[:, 0][:, None] - rot_x[None, :], st.table_xy)
              + _log_normal(pose[1], legs[:, 1][:, None] - rot_y[None, :], st.table_xy))  # [j, c]
    # Both half-turn copies of the table reach the canonical pose: corner c + 2 and
    # quarter q + 2 of the other copy are corner c and quarter q of this one.
    prob = np.exp(log_p).reshape(n, 4, 4)
    sym = prob + prob[:, _FLIP][:, :, _FLIP]
    top_theta = np.maximum(np.maximum(log_theta[:, 0], log_theta[:, 1]), np.maximum(log_theta[:, 2], log_theta[:, 3]))
    top_xy = np.maximum(np.maximum(log_xy[:, 0], log_xy[:, 1]), np.maximum(log_xy[:, 2], log_xy[:, 3]))
    e_theta, e_xy = np.exp(log_theta - top_theta[:, None]), np.exp(log_xy - top_xy[:, None])
    inner = (sym * e_theta[:, None, :] * e_xy[:, :, None]).sum(axis=2).sum(axis=1)
    log_aligned = _logsumexp(np.log(inner) + top_theta + top_xy)
    near = (pose[0] + rot_x[None, :] - legs[:, 0][:, None]) ** 2 + (pose[1] + rot_y[None, :] - legs[:, 1][:, None]) ** 2 \
        < st.corner_radius ** 2
    row_p = prob.reshape(n, 16).sum(axis=1)
    broad = (row_p[:, None] * near).sum() / (4 * _TABLE_PERIOD * math.pi * st.corner_radius ** 2)
    b = st.table_broad_weight
    if b > 0:
        log_broad = math.log(broad) if broad > 0 else -math.inf
        log_aligned = _logaddexp(math.log1p(-min(b, 1 - 1e-12)) + log_aligned, math.log(b) + log_broad)
    w = st.uniform_weight
    return _logaddexp(math.log1p(-min(w, 1 - 1e-12)) + log_aligned, math.log(w) + log_uniform)


@no_type_check
@_jitable
def _adoption(st, leg_pose, leg_parent, leg_corner, orphans, pose, size, k):
    """Rule A: orphans within ``adopt_radius`` of a corner join table slot ``k`` there."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = leg_pose[:, 0] - pose[0], leg_pose[:, 1] - pose[1]
    local_x, local_y = c * dx + s * dy, c * dy - s * dx
    dist2 = (np.abs(local_x) - size[0] / 2) ** 2 + (np.abs(local_y) - size[1] / 2) ** 2
    nearest = np.where(local_y >= 0, np.where(local_x >= 0, 0, 1), np.where(local_x >= 0, 3, 2))
    adopt = orphans & (dist2 < st.adopt_radius ** 2)
    return np.where(adopt, k, leg_parent), np.where(adopt, nearest, leg_corner)


# ------------------------------------------------------------------ moves
@no_type_check
@_jitable
def _leg_birth_death(rng, p, st, data, ch):
    orphans = _orphans(ch)
    birth = rng.random() < 0.5
    victim, count = _choose(rng, orphans)
    if birth:
        free = np.argmin(ch.leg_active)
        if ch.leg_active[free]:
            return False, False, True
        pose = _sample_orphan(rng, st, data, p.leg_width)
        log_q = _orphan_log_q(st, data, pose, p.leg_width)
        return _leg_move(rng, p, st, data, ch, free, pose, p.leg_width, 0.0, -1, -1, True,
                         -math.log(count + 1.0) - log_q, True) + (False,)
    if count == 0:
        return False, False, False
    pose = ch.leg_pose[victim].copy()
    log_q = _orphan_log_q(st, data, pose, p.leg_width)
    return _leg_move(rng, p, st, data, ch, victim, pose, p.leg_width, 0.0, -1, -1, False,
                     log_q + math.log(count), True) + (False,)


@no_type_check
@_jitable
def _child_birth_death(rng, p, st, data, ch):
    parented = ch.leg_active & ~_orphans(ch)
    n_tables = int(ch.table_active.sum())
    log_pick = -math.log(max(n_tables, 1.0)) - math.log(4.0)
    birth = rng.random() < 0.5
    victim, count = _choose(rng, parented)
    if birth:
        free = np.argmin(ch.leg_active)
        if n_tables == 0:
            return False, False, False
        if ch.leg_active[free]:
            return False, False, True
        parent, _ = _choose(rng, ch.table_active)
        corner = rng.integers(0, 4)
    else:
        if count == 0:
            return False, False, False
        parent, corner = ch.leg_parent[victim], ch.leg_corner[victim]
    x, y = _corner(ch.table_pose[parent], ch.table_size[parent, 0], ch.table_size[parent, 1], corner)
    mean = np.array([x, y, ch.table_pose[parent, 2]])
    if birth:
        pose = _sample_child(rng, st, mean)
        ratio = -math.log(count + 1.0) - log_pick - _child_log_q(st, pose, mean)
        return _leg_move(rng, p, st, data, ch, free, pose, p.leg_width, 0.0, parent, corner, True, ratio, True) + (False,)
    pose = ch.leg_pose[victim].copy()
    ratio = log_pick + _child_log_q(st, pose, mean) + np.log(count)
    return _leg_move(rng, p, st, data, ch, victim, pose, p.leg_width, 0.0, parent, corner, False, ratio, True) + (False,)


@no_type_check
@_jitable
def _table_birth_death(rng, p, st, data, ch):
    size = p.table_size
    orphans = _orphans(ch)
    n_tables = int(ch.table_active.sum())
    birth = rng.random() < 0.5
    victim, count = _choose(rng, ch.table_active)
    if birth:
        slot = np.argmin(ch.table_active)
        if ch.table_active[slot]:
            return False, False, True
        before_parent, before_corner, before_orphans = ch.leg_parent, ch.leg_corner, orphans
    else:
        if count == 0:
            return False, False, False
        slot = victim
        # A death orphans the victim's children: the board before a birth is the board after the death.
        children = ch.leg_active & (ch.leg_parent == victim)
        before_parent = np.where(children, -1, ch.leg_parent)
        before_corner = np.where(children, -1, ch.leg_corner)
        before_orphans = orphans | children
    slots, log_p, usable = _table_components(st, ch.leg_pose, before_orphans, size)
    if birth:
        pose = _sample_table(rng, st, data, ch.leg_pose, slots, log_p, usable, size)
    else:
        pose = ch.table_pose[victim].copy()
    log_q = _table_log_q(st, data, pose, ch.leg_pose, slots, log_p, usable, size)
    parent, corner = _adoption(st, ch.leg_pose, before_parent, before_corner, before_orphans, pose, size, slot)
    if birth:
        return _table_move(rng, p, st, data, ch, slot, pose, size.copy(), 0.0, True, parent, corner,
                           -math.log(n_tables + 1.0) - log_q, True) + (False,)
    # The reverse birth must re-adopt exactly the victim's children, at their corners,
    # and it makes tables of the model's size only.
    reversible = bool((parent == ch.leg_parent).all() and (~children | (corner == ch.leg_corner)).all()
                      and (ch.table_size[victim] == size).all())
    return _table_move(rng, p, st, data, ch, slot, pose, ch.table_size[victim].copy(), 0.0, False, before_parent,
                       before_corner, log_q + math.log(count), reversible) + (False,)


@no_type_check
@_jitable
def _reparent(rng, p, st, data, ch):
    j, n_legs = _choose(rng, ch.leg_active)
    if n_legs == 0:
        return False, False, False
    num_tables = ch.table_active.size
    near = np.zeros(1 + 4 * num_tables, np.bool_)
    near[0] = True  # the null cause
    for k in range(num_tables):
        if ch.table_active[k]:
            xs, ys = _corners_xy(ch.table_pose[k], ch.table_size[k, 0], ch.table_size[k, 1])
            near[1 + 4 * k:5 + 4 * k] = (xs - ch.leg_pose[j, 0]) ** 2 + (ys - ch.leg_pose[j, 1]) ** 2 < st.adopt_radius ** 2
    parent = ch.leg_parent[j]
    has_parent = parent >= 0 and ch.table_active[parent]
    current = 1 + parent * 4 + min(max(ch.leg_corner[j], 0), 3) if has_parent else 0
    options = near.copy()
    options[current] = True
    pick, n_forward = _choose(rng, options)
    reverse = near.copy()
    reverse[pick] = True
    new_parent, new_corner = (-1, -1) if pick == 0 else ((pick - 1) // 4, (pick - 1) % 4)
    return _leg_move(rng, p, st, data, ch, j, ch.leg_pose[j].copy(), ch.leg_width[j], ch.leg_texture[j], new_parent,
                     new_corner, True, math.log(n_forward) - math.log(reverse.sum()), True) + (False,)


@no_type_check
@_jitable
def _leg_walk(rng, p, st, data, ch):
    j, n_legs = _choose(rng, ch.leg_active)
    if n_legs == 0:
        return False, False, False
    old = ch.leg_pose[j]
    pose = np.array([old[0] + st.walk_leg_xy * rng.standard_normal(), old[1] + st.walk_leg_xy * rng.standard_normal(),
                     _wrap1(_wrap1(old[2] + st.walk_leg_theta * rng.standard_normal(), 2 * math.pi), _LEG_PERIOD)])
    return _leg_move(rng, p, st, data, ch, j, pose, ch.leg_width[j], ch.leg_texture[j], ch.leg_parent[j],
                     ch.leg_corner[j], True, 0.0, True) + (False,)


@no_type_check
@_jitable
def _table_walk(rng, p, st, data, ch):
    k, n_tables = _choose(rng, ch.table_active)
    if n_tables == 0:
        return False, False, False
    old = ch.table_pose[k]
    theta = _wrap1(old[2] + st.walk_table_theta * rng.standard_normal(), 2 * math.pi)
    pose = np.array([old[0] + st.walk_table_xy * rng.standard_normal(), old[1] + st.walk_table_xy * rng.standard_normal(),
                     _wrap1(theta, _TABLE_PERIOD)])
    # A step across the end of the heading range continues on the table's other copy.
    flipped = int(round((theta - pose[2]) / _TABLE_PERIOD)) % 2 == 1
    corner = ch.leg_corner
    if flipped:
        corner = np.where((ch.leg_parent == k) & (ch.leg_corner >= 0), (ch.leg_corner + 2) % 4, ch.leg_corner)
    return _table_move(rng, p, st, data, ch, k, pose, ch.table_size[k].copy(), ch.table_texture[k], True,
                       ch.leg_parent.copy(), corner.copy(), 0.0, True) + (False,)


@no_type_check
@_jitable
def _step(rng, p, st, data, ch, move):
    """One proposal of move type ``move``: (accepted, valid, overflow)."""
    if move == 0:
        return _leg_birth_death(rng, p, st, data, ch)
    if move == 1:
        return _child_birth_death(rng, p, st, data, ch)
    if move == 2:
        return _table_birth_death(rng, p, st, data, ch)
    if move == 3:
        return _reparent(rng, p, st, data, ch)
    if move == 4:
        return _leg_walk(rng, p, st, data, ch)
    return _table_walk(rng, p, st, data, ch)


@no_type_check
def _run_chain(rng, p, st, data, ch, num_steps, thin, trace, counts):
    """``num_steps`` proposals on ``ch`` (in place). Every ``thin`` steps one row of
    ``trace`` ``[T, 4]``: log-joint, tables, legs, orphan legs. ``counts`` ``[4, 6]``
    accumulates, per move type, proposals, valid proposals, acceptances and
    capacity overflows."""
    for t in range(num_steps):
        move = int(np.searchsorted(st.move_cdf, rng.random(), side="right"))
        move = min(move, 5)
        accepted, valid, overflow = _step(rng, p, st, data, ch, move)
        counts[0, move] += 1
        counts[1, move] += valid
        counts[2, move] += accepted
        counts[3, move] += overflow
        if (t + 1) % st.refresh_every == 0:
            _refresh(p, st, data, ch)
        if (t + 1) % thin == 0:
            row = (t + 1) // thin - 1
            trace[row, 0] = ch.log_joint[0]
            trace[row, 1] = ch.table_active.sum()
            trace[row, 2] = ch.leg_active.sum()
            trace[row, 3] = _orphans(ch).sum()


_COMPILED = {}


def _driver(backend):
    if backend == "numpy":
        return _run_chain
    if numba is None:
        raise ValueError("backend='numba' needs the numba package (pip install -e '.[bench]')")
    if "run" not in _COMPILED:
        _COMPILED["run"] = numba.njit(nogil=True)(_run_chain)
        _COMPILED["refresh"] = numba.njit(nogil=True)(_refresh)
    return _COMPILED["run"]
