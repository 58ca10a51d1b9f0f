"""The baselines' state, factors and the two local changes (a leg row, a table row).

Everything here is NumPy restricted to what Numba compiles; ``_jitable`` registers
each helper with Numba when it is installed and leaves it a plain function otherwise
(see ``tactile_bb.inference.reference``). ``@no_type_check`` keeps runtime
type-checking import hooks (the test suite's jaxtyping) from wrapping them: Numba
compiles the functions themselves, not wrappers. A chain is a ``Chain`` of arrays updated in
place; ``Params`` and ``Settings`` are the model's constants (logs taken once) and the
sampler's, as named tuples of floats and arrays, which Numba passes by value.
"""

from __future__ import annotations

import collections
import math
from typing import no_type_check

import numpy as np

from tactile_bb.geometry import CORNER_SIGNS
from tactile_bb.inference.proposals import _OFFSET_COEFFS, _OFFSET_USES

try:  # the compiled baseline is optional: a `bench` extra, not a runtime dependency
    import numba
    from numba.extending import register_jitable as _jitable
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None

    def _jitable(fn):
        return fn

_QUARTER = math.pi / 2
_LEG_PERIOD, _TABLE_PERIOD = math.pi / 2, math.pi
_CORNERS = np.ascontiguousarray(CORNER_SIGNS, dtype=np.float64)
_COEFFS = np.ascontiguousarray(_OFFSET_COEFFS, dtype=np.float64)  # [U, 2, 2]
_USES = np.ascontiguousarray(_OFFSET_USES, dtype=np.float64)  # [U, 16]
_FLIP = np.array([2, 3, 0, 1])  # corner (or quarter turn) c -> c + 2
_QUARTERS = np.arange(4) * (math.pi / 2)

Params = collections.namedtuple("Params", "log_c_T log_c_L log_c_S log_alpha log_alpha_S sigma_p sigma_theta sigma_r "
                                "sigma_w sigma_tau log_eps_a log_eps_o log_eps_c log_delta3 table_size leg_width")
Settings = collections.namedtuple("Settings", "rjmcmc linked adopt_radius link_delta refresh_every move_cdf beta "
                                  "birth_xy birth_theta child_xy child_theta table_xy table_theta walk_leg_xy "
                                  "walk_leg_theta walk_table_xy walk_table_theta uniform_weight child_uniform_weight "
                                  "table_broad_weight corner_boost corner_radius max_partners birth_images "
                                  "child_images table_images")
Data = collections.namedtuple("Data", "x y theta texture mask domain")
Chain = collections.namedtuple("Chain", "table_pose table_size table_texture table_active leg_pose leg_width "
                               "leg_texture leg_parent leg_corner leg_active cause_sums contrib leg_linked "
                               "leg_overlap log_joint")


# ------------------------------------------------------------------ small helpers
# Scalars go through `math`, arrays through NumPy: a NumPy call on a scalar costs
# microseconds, which a one-chain sampler pays at every line.
@no_type_check
@_jitable
def _wrap(a, period):
    shifted = a + period / 2
    return shifted - period * np.floor(shifted / period) - period / 2


@no_type_check
@_jitable
def _wrap1(a, period):
    shifted = a + period / 2
    return shifted - period * math.floor(shifted / period) - period / 2


@no_type_check
@_jitable
def _logaddexp(a, b):
    top = max(a, b)
    if top == -math.inf:
        return top
    return top + math.log(math.exp(a - top) + math.exp(b - top))


@no_type_check
@_jitable
def _logsumexp(x):
    top = x.max()
    if not math.isfinite(top):
        return top
    return top + math.log(np.exp(x - top).sum())


@no_type_check
@_jitable
def _log_normal1(x, mean, sigma):
    return -0.5 * ((x - mean) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)


@no_type_check
@_jitable
def _log_normal(x, mean, sigma):
    return -0.5 * ((x - mean) / sigma) ** 2 - (math.log(sigma) + 0.5 * math.log(2 * math.pi))


@no_type_check
@_jitable
def _log_wrapped_normal(d, sigma, period, images):
    """Like ``proposals.log_wrapped_normal`` for an array ``d``, ``images`` each side."""
    d = _wrap(d, period)
    if images == 0:
        return _log_normal(d, 0.0, sigma)
    terms = np.empty((2 * images + 1,) + d.shape)
    for i in range(2 * images + 1):
        terms[i] = _log_normal(d + (i - images) * period, 0.0, sigma)
    top = terms[0].copy()
    for i in range(1, 2 * images + 1):
        top = np.maximum(top, terms[i])
    total = np.zeros(d.shape)
    for i in range(2 * images + 1):
        total += np.exp(terms[i] - top)
    return top + np.log(total)


@no_type_check
@_jitable
def _log_wrapped_normal1(d, sigma, period, images):
    d = _wrap1(d, period)
    total = 0.0
    for i in range(-images, images + 1):
        total += math.exp(-0.5 * ((d + i * period) / sigma) ** 2)
    return math.log(total) - math.log(sigma) - 0.5 * math.log(2 * math.pi)


@no_type_check
@_jitable
def _choose(rng, mask):
    """Uniform index among ``mask``'s true entries (0 if none), and their count."""
    index = np.flatnonzero(mask)
    if index.size == 0:
        return 0, 0
    return index[rng.integers(0, index.size)], index.size


@no_type_check
@_jitable
def _categorical(rng, log_p):
    cdf = np.cumsum(np.exp(log_p - log_p.max()))
    u = rng.random() * cdf[-1]
    return min(int((cdf <= u).sum()), log_p.size - 1)


@no_type_check
@_jitable
def _corner(pose, width, breadth, corner):
    """World (x, y) of corner ``corner`` of a ``width`` x ``breadth`` rectangle at ``pose``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx, ly = _CORNERS[corner, 0] * width / 2, _CORNERS[corner, 1] * breadth / 2
    return pose[0] + c * lx - s * ly, pose[1] + s * lx + c * ly


@no_type_check
@_jitable
def _corners_xy(pose, width, breadth):
    """The four corners' x and y, ``[4]`` each."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lx, ly = _CORNERS[:, 0] * width / 2, _CORNERS[:, 1] * breadth / 2
    return pose[0] + c * lx - s * ly, pose[1] + s * lx + c * ly


@no_type_check
@_jitable
def _in_domain(pose, domain):
    return domain[0] <= pose[0] <= domain[1] and domain[2] <= pose[1] <= domain[3]


@no_type_check
@_jitable
def _log_uniform(pose, domain, period):
    if not _in_domain(pose, domain):
        return -math.inf
    return -math.log((domain[1] - domain[0]) * (domain[3] - domain[2]) * period)


# ------------------------------------------------------------------ factors
@no_type_check
@_jitable
def _leg_shapelet_terms(p, data, pose, width, texture, active):
    """``log alpha_S - Delta_LS`` per shapelet (eq. 12); -inf if the leg is inactive."""
    if not active:
        return np.full(data.x.size, -math.inf)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = data.x - pose[0], data.y - pose[1]
    px, py = c * dx + s * dy, c * dy - s * dx
    ex, ey = np.abs(px) - width / 2, np.abs(py) - width / 2
    worst = np.maximum(ex, ey)
    r = np.where(worst > 0, np.sqrt(np.maximum(ex, 0.0) ** 2 + np.maximum(ey, 0.0) ** 2), -worst)
    # The nearest side maximises the projection on its outward normal (first on ties).
    side = np.where(py > px, 1.0, 0.0)
    best = np.maximum(px, py)
    side = np.where(-px > best, 2.0, side)
    side = np.where(-py > np.maximum(best, -px), 3.0, side)
    angle = _wrap(data.theta - pose[2] - side * _QUARTER, 2 * math.pi)
    return p.log_alpha_S - ((r / p.sigma_r) ** 2 + (angle / p.sigma_theta) ** 2
                            + ((texture - data.texture) / p.sigma_tau) ** 2)


@no_type_check
@_jitable
def _links_of(st, data, p, terms):
    """Whether a leg with these shapelet terms explains one with ``Delta_LS < link_delta``."""
    return bool((((p.log_alpha_S - terms) < st.link_delta) & data.mask).any())


@no_type_check
@_jitable
def _leg_log_prior(p, ch, pose, width, texture, parent, corner, active):
    """``log delta3 + log p(L | pa(L))`` of a leg row on this board; 0 if inactive."""
    if not active:
        return 0.0
    k = min(max(parent, 0), ch.table_active.size - 1)
    if parent >= 0 and ch.table_active[k]:
        table = ch.table_pose[k]
        x, y = _corner(table, ch.table_size[k, 0], ch.table_size[k, 1], min(max(corner, 0), 3))
        delta = (((x - pose[0]) ** 2 + (y - pose[1]) ** 2) / p.sigma_p ** 2
                 + (_wrap1(table[2] - pose[2], _QUARTER) / p.sigma_theta) ** 2
                 + ((ch.table_size[k, 2] - width) / p.sigma_w) ** 2
                 + ((ch.table_texture[k] - texture) / p.sigma_tau) ** 2)
        return p.log_delta3 + _logaddexp(p.log_c_L, p.log_alpha - delta)
    return p.log_delta3 + p.log_c_L


@no_type_check
@_jitable
def _leg_hits(ch, pose, width, exclude):
    """``[M]``: which active legs other than slot ``exclude`` overlap this square."""
    cos_b, sin_b = np.cos(ch.leg_pose[:, 2]), np.sin(ch.leg_pose[:, 2])
    cos_a, sin_a = math.cos(pose[2]), math.sin(pose[2])
    half_a, half_b = width / 2, ch.leg_width / 2
    spread = np.abs(cos_a * cos_b + sin_a * sin_b) + np.abs(cos_a * sin_b - sin_a * cos_b)
    dx, dy = ch.leg_pose[:, 0] - pose[0], ch.leg_pose[:, 1] - pose[1]
    reach_a, reach_b = half_a + spread * half_b, half_b + spread * half_a
    hit = ((np.abs(cos_a * dx + sin_a * dy) < reach_a) & (np.abs(cos_a * dy - sin_a * dx) < reach_a)
           & (np.abs(cos_b * dx + sin_b * dy) < reach_b) & (np.abs(cos_b * dy - sin_b * dx) < reach_b))
    hit &= ch.leg_active
    hit[exclude] = False
    return hit


@no_type_check
@_jitable
def _table_overlaps(ch, pose, size, active, exclude):
    """How many active tables other than slot ``exclude`` overlap this table's footprint."""
    if not active:
        return 0
    ext_x, ext_y = size[0] + size[2], size[1] + size[2]
    ext_b_x, ext_b_y = ch.table_size[:, 0] + ch.table_size[:, 2], ch.table_size[:, 1] + ch.table_size[:, 2]
    cos_a, sin_a = math.cos(pose[2]), math.sin(pose[2])
    cos_b, sin_b = np.cos(ch.table_pose[:, 2]), np.sin(ch.table_pose[:, 2])
    acp, asp = np.abs(cos_a * cos_b + sin_a * sin_b), np.abs(cos_a * sin_b - sin_a * cos_b)
    cp, sp = cos_a * cos_b + sin_a * sin_b, cos_a * sin_b - sin_a * cos_b
    dx, dy = ch.table_pose[:, 0] - pose[0], ch.table_pose[:, 1] - pose[1]
    gx, gy = cos_a * dx + sin_a * dy, -sin_a * dx + cos_a * dy
    hx, hy = cp * gx + sp * gy, -sp * gx + cp * gy
    hit = ((np.abs(gx) < ext_x / 2 + acp * ext_b_x / 2 + asp * ext_b_y / 2)
           & (np.abs(gy) < ext_y / 2 + asp * ext_b_x / 2 + acp * ext_b_y / 2)
           & (np.abs(hx) < ext_b_x / 2 + acp * ext_x / 2 + asp * ext_y / 2)
           & (np.abs(hy) < ext_b_y / 2 + asp * ext_x / 2 + acp * ext_y / 2))
    hit &= ch.table_active
    hit[exclude] = False
    return int(hit.sum())


@no_type_check
@_jitable
def _table_terms(p, active, counts):
    if not active:
        return 0.0
    missing, clashes = 0, 0
    for c in range(4):
        missing += counts[c] == 0
        clashes += counts[c] * (counts[c] - 1) // 2
    return p.log_c_T + p.log_delta3 + missing * p.log_eps_a + clashes * p.log_eps_c


@no_type_check
@_jitable
def _corner_counts(leg_active, leg_parent, leg_corner, k):
    counts = np.zeros(4, np.int64)
    for j in np.flatnonzero(leg_active & (leg_parent == k)):
        counts[leg_corner[j]] += 1
    return counts


@no_type_check
@_jitable
def _refresh(p, st, data, ch):
    """Exact caches (per-leg shapelet contributions and their sums, links, the leg
    overlap matrix) and log-joint of the chain's board, written in place."""
    num_tables, num_legs = ch.table_active.size, ch.leg_active.size
    null = math.exp(p.log_c_S)
    total = 0.0
    for j in range(num_legs):
        terms = _leg_shapelet_terms(p, data, ch.leg_pose[j], ch.leg_width[j], ch.leg_texture[j], ch.leg_active[j])
        ch.contrib[j] = np.exp(terms)
        ch.leg_linked[j] = ch.leg_active[j] and _links_of(st, data, p, terms)
        ch.leg_overlap[j] = _leg_hits(ch, ch.leg_pose[j], ch.leg_width[j], j) & ch.leg_active[j]
        total += _leg_log_prior(p, ch, ch.leg_pose[j], ch.leg_width[j], ch.leg_texture[j], ch.leg_parent[j],
                                ch.leg_corner[j], ch.leg_active[j])
    for k in range(num_tables):
        if ch.table_active[k]:
            total += _table_terms(p, True, _corner_counts(ch.leg_active, ch.leg_parent, ch.leg_corner, k))
            total += 0.5 * _table_overlaps(ch, ch.table_pose[k], ch.table_size[k], True, k) * p.log_eps_o
    sums = null + ch.contrib.sum(axis=0)
    total += np.where(data.mask, np.log(sums), 0.0).sum() + 0.5 * ch.leg_overlap.sum() * p.log_eps_o
    ch.cause_sums[:] = np.where(data.mask, sums, null)
    ch.log_joint[0] = total


# ------------------------------------------------------------------ support
@no_type_check
@_jitable
def _leg_placed(st, ch, pose, parent, corner, active, linked):
    if not active:
        return True
    k = max(parent, 0)
    if parent >= 0 and ch.table_active[k]:
        x, y = _corner(ch.table_pose[k], ch.table_size[k, 0], ch.table_size[k, 1], min(max(corner, 0), 3))
        return math.hypot(x - pose[0], y - pose[1]) < st.adopt_radius
    return linked


@no_type_check
@_jitable
def _table_supported(table_active, leg_active, leg_parent, links, k):
    if k < 0 or not table_active[k]:
        return True
    return bool((leg_active & (leg_parent == k) & links).any())


@no_type_check
@_jitable
def _orphans(ch):
    parent_active = ch.table_active[np.maximum(ch.leg_parent, 0)]
    return ch.leg_active & ((ch.leg_parent < 0) | ~parent_active)


@no_type_check
@_jitable
def _accept(rng, st, log_ratio_q, delta, valid):
    log_u = math.log(rng.random())
    if not valid or not math.isfinite(delta):
        return False
    if st.rjmcmc:
        return log_u < st.beta * delta + log_ratio_q
    return log_u < -_logaddexp(0.0, -st.beta * delta)


# ------------------------------------------------------------------ the two local changes
@no_type_check
@_jitable
def _leg_move(rng, p, st, data, ch, j, pose, width, texture, parent, corner, active, log_ratio_q, valid):
    """Propose leg slot ``j`` := (pose, width, texture, parent, corner, active); accept or
    not. Returns (accepted, valid)."""
    valid = valid and (not active or _in_domain(pose, data.domain))
    old_pose, old_active = ch.leg_pose[j], ch.leg_active[j]
    new_terms = _leg_shapelet_terms(p, data, pose, width, texture, active)
    new_contrib = np.exp(new_terms)
    new_sums = np.maximum(ch.cause_sums - ch.contrib[j] + new_contrib, math.exp(p.log_c_S))
    delta = np.where(data.mask, np.log(new_sums / ch.cause_sums), 0.0).sum()
    delta += (_leg_log_prior(p, ch, pose, width, texture, parent, corner, active)
              - _leg_log_prior(p, ch, old_pose, ch.leg_width[j], ch.leg_texture[j], ch.leg_parent[j],
                               ch.leg_corner[j], old_active))
    if active:
        hits = _leg_hits(ch, pose, width, j)
    else:
        hits = np.zeros(ch.leg_active.size, np.bool_)
    delta += (int(hits.sum()) - int(ch.leg_overlap[j].sum())) * p.log_eps_o
    # Corner penalties: only the counts at the old and new corners change.
    num_tables = ch.table_active.size
    old_parent, old_corner = ch.leg_parent[j], ch.leg_corner[j]
    k_old = old_parent if old_active and old_parent >= 0 and ch.table_active[min(old_parent, num_tables - 1)] else -1
    k_new = parent if active and parent >= 0 and ch.table_active[min(parent, num_tables - 1)] else -1
    if k_old >= 0:
        n_old = int((ch.leg_active & (ch.leg_parent == k_old) & (ch.leg_corner == old_corner)).sum())
        delta += (p.log_eps_a if n_old == 1 else 0.0) - (n_old - 1) * p.log_eps_c
    if k_new >= 0:
        n_new = int((ch.leg_active & (ch.leg_parent == k_new) & (ch.leg_corner == corner)).sum())
        if k_new == k_old and corner == old_corner:
            n_new -= 1
        delta += (-p.log_eps_a if n_new == 0 else 0.0) + n_new * p.log_eps_c
    new_link = active and _links_of(st, data, p, new_terms)
    if st.linked and valid:
        links = ch.leg_linked.copy()
        links[j] = new_link
        after_active, after_parent = ch.leg_active.copy(), ch.leg_parent.copy()
        after_active[j], after_parent[j] = active, parent
        valid = (_leg_placed(st, ch, pose, parent, corner, active, new_link)
                 and _table_supported(ch.table_active, after_active, after_parent, links, old_parent)
                 and _table_supported(ch.table_active, after_active, after_parent, links, parent))
    if not _accept(rng, st, log_ratio_q, delta, valid):
        return False, valid
    ch.leg_pose[j] = pose
    ch.leg_width[j], ch.leg_texture[j] = width, texture
    ch.leg_parent[j], ch.leg_corner[j], ch.leg_active[j] = parent, corner, active
    ch.cause_sums[:] = new_sums
    ch.contrib[j] = new_contrib
    ch.leg_overlap[j] = hits
    ch.leg_overlap[:, j] = hits
    ch.leg_linked[j] = new_link
    ch.log_joint[0] += delta
    return True, True


@no_type_check
@_jitable
def _child_priors(p, ch, pose, size, texture, active, k, parent, corner, rows):
    """``log p(L | pa(L))`` of leg slots ``rows`` if table slot ``k`` were (pose, size, ...)."""
    xs, ys = _corners_xy(pose, size[0], size[1])
    index = np.minimum(np.maximum(corner[rows], 0), 3)
    legs = ch.leg_pose[rows]
    delta = (((xs[index] - legs[:, 0]) ** 2 + (ys[index] - legs[:, 1]) ** 2) / p.sigma_p ** 2
             + (_wrap(pose[2] - legs[:, 2], _QUARTER) / p.sigma_theta) ** 2
             + ((size[2] - ch.leg_width[rows]) / p.sigma_w) ** 2 + ((texture - ch.leg_texture[rows]) / p.sigma_tau) ** 2)
    with_parent = np.logaddexp(p.log_c_L, p.log_alpha - delta)
    return np.where((parent[rows] == k) & active, with_parent, p.log_c_L)


@no_type_check
@_jitable
def _table_move(rng, p, st, data, ch, k, pose, size, texture, active, parent, corner, log_ratio_q, valid):
    """Propose table slot ``k`` := (pose, size, texture, active) with the legs' parent and
    corner columns ``parent``, ``corner``; accept or not. Returns (accepted, valid)."""
    valid = valid and (not active or _in_domain(pose, data.domain))
    old_pose, old_size, old_active = ch.table_pose[k], ch.table_size[k], ch.table_active[k]
    delta = (_table_terms(p, active, _corner_counts(ch.leg_active, parent, corner, k))
             - _table_terms(p, old_active, _corner_counts(ch.leg_active, ch.leg_parent, ch.leg_corner, k)))
    delta += (_table_overlaps(ch, pose, size, active, k) - _table_overlaps(ch, old_pose, old_size, old_active, k)) * p.log_eps_o
    touched = ch.leg_active & ((ch.leg_parent == k) | (parent == k))
    rows = np.flatnonzero(touched)
    if rows.size:
        delta += (_child_priors(p, ch, pose, size, texture, active, k, parent, corner, rows)
                  - _child_priors(p, ch, old_pose, old_size, ch.table_texture[k], old_active, k, ch.leg_parent,
                                  ch.leg_corner, rows)).sum()
    if st.linked and valid:
        xs, ys = _corners_xy(pose, size[0], size[1])
        index = np.minimum(np.maximum(corner[rows], 0), 3)
        legs = ch.leg_pose[rows]
        near = (xs[index] - legs[:, 0]) ** 2 + (ys[index] - legs[:, 1]) ** 2 < st.adopt_radius ** 2
        placed = np.where((parent[rows] == k) & active, near, ch.leg_linked[rows])
        after_active = ch.table_active.copy()
        after_active[k] = active
        valid = bool(placed.all()) and _table_supported(after_active, ch.leg_active, parent, ch.leg_linked, k)
    if not _accept(rng, st, log_ratio_q, delta, valid):
        return False, valid
    ch.table_pose[k] = pose
    ch.table_size[k] = size
    ch.table_texture[k], ch.table_active[k] = texture, active
    ch.leg_parent[:] = parent
    ch.leg_corner[:] = corner
    ch.log_joint[0] += delta
    return True, True
