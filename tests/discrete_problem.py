"""A tiny discretised scene whose posterior over hypothesis sets can be enumerated."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

import tactile_bb as tbb
from tactile_bb.inference import Problem, SamplerConfig, support_ok

MAX_TABLES, MAX_LEGS = 2, 3


def make_problem(params=None):
    params = tbb.ModelParams.paper() if params is None else params
    tables = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2]])
    corners = [np.asarray(tbb.geometry.rect_corners(jnp.asarray(t), 6.0, 4.0)) for t in tables]
    legs = np.array([[*c, t[2]] for t, cs in zip(tables, corners) for c in cs])
    # Three shapelets on three legs of the first candidate table, on their outer sides.
    half = 0.25
    shapelets = [(legs[0, 0] + half, legs[0, 1], 0.0), (legs[1, 0], legs[1, 1] + half, math.pi / 2),
                 (legs[2, 0] - half, legs[2, 1], math.pi)]
    sh = tbb.Shapelets.from_list(shapelets)
    problem = Problem(params, sh, jnp.array([-6.0, 6.0, -6.0, 6.0]), jnp.asarray(legs), jnp.asarray(tables))
    return problem


def board_arrays(table_idx, legs, problem):
    """Board from table candidate indices and legs (pose_idx, parent_slot, corner)."""
    tc, lc = np.asarray(problem.table_candidates), np.asarray(problem.leg_candidates)
    tp = np.zeros((MAX_TABLES, 3)); ta = np.zeros(MAX_TABLES, bool)
    lp = np.zeros((MAX_LEGS, 3)); la = np.zeros(MAX_LEGS, bool)
    par = np.full(MAX_LEGS, -1, np.int32); cor = np.full(MAX_LEGS, -1, np.int32)
    for s, t in enumerate(table_idx):
        tp[s], ta[s] = tc[t], True
    for j, (p, k, c) in enumerate(legs):
        lp[j], la[j], par[j], cor[j] = lc[p], True, k, c
    return tp, ta, lp, la, par, cor


def canonical(table_idx, legs):
    """Hashable key of a board up to slot permutations."""
    tables = []
    for s, t in enumerate(table_idx):
        children = tuple(sorted((p, c) for p, k, c in legs if k == s))
        tables.append((t, children))
    orphans = tuple(sorted(p for p, k, c in legs if k < 0))
    return (tuple(sorted(tables)), orphans)


def enumerate_posterior(problem, config: SamplerConfig, beta: float):
    """Exact P^beta over canonical boards (restricted to the sampler's support)."""
    n_tc, n_lc = problem.table_candidates.shape[0], problem.leg_candidates.shape[0]
    tc, lc = np.asarray(problem.table_candidates), np.asarray(problem.leg_candidates)
    xy = np.asarray(problem.shapelets.xy)[np.asarray(problem.shapelets.mask)]
    # Supersets of the support, to keep the enumeration small: orphans near a
    # shapelet, children near their corner (the exact test is support_ok below).
    orphan_ok = [p for p in range(n_lc) if np.min(np.linalg.norm(xy - lc[p, :2], axis=1)) < 1.5]
    corners = [np.asarray(tbb.geometry.rect_corners(jnp.asarray(t), 6.0, 4.0)) for t in tc]
    records, arrays = [], []
    for n_t in range(MAX_TABLES + 1):
        for table_idx in itertools.product(range(n_tc), repeat=n_t):
            options = [(p, -1, -1) for p in orphan_ok] + [
                (p, k, c) for p in range(n_lc) for k in range(n_t) for c in range(4)
                if np.linalg.norm(corners[table_idx[k]][c] - lc[p, :2]) < config.adopt_radius + 0.5]
            for n_l in range(MAX_LEGS + 1):
                for legs in itertools.product(options, repeat=n_l):
                    records.append((table_idx, legs, math.factorial(n_t) * math.factorial(n_l)))
                    arrays.append(board_arrays(table_idx, legs, problem))
    stacked = [np.stack(x) for x in zip(*arrays)]
    template = tbb.Board.empty(MAX_TABLES, MAX_LEGS, problem.params)
    size = jnp.broadcast_to(template.table_size, (len(records),) + template.table_size.shape)
    width = jnp.broadcast_to(template.leg_width, (len(records),) + template.leg_width.shape)
    boards = tbb.Board(
        jnp.asarray(stacked[0]), size, jnp.zeros((len(records), MAX_TABLES)), jnp.asarray(stacked[1]),
        jnp.asarray(stacked[2]), width, jnp.zeros((len(records), MAX_LEGS)), jnp.asarray(stacked[4]),
        jnp.asarray(stacked[5]), jnp.asarray(stacked[3]),
    )

    @jax.jit
    def score(b):
        lj = tbb.log_joint(problem.params, b, problem.shapelets)
        ok = support_ok(problem, config, b)
        return jnp.where(ok, beta * lj, -jnp.inf)

    log_w = np.asarray(jax.lax.map(score, boards, batch_size=4096))
    posterior: dict = {}
    top = np.max(log_w)
    for (table_idx, legs, perms), lw in zip(records, log_w):
        if np.isfinite(lw):
            key = canonical(table_idx, legs)
            posterior[key] = posterior.get(key, 0.0) + math.exp(lw - top) / perms
    total = sum(posterior.values())
    return {k: v / total for k, v in posterior.items()}


def canonical_from_board(board, problem):
    """Canonical key of a sampled board (poses matched to candidates)."""
    tc, lc = np.asarray(problem.table_candidates), np.asarray(problem.leg_candidates)

    def match(pose, cands):
        gap = np.abs(cands[:, :2] - pose[:2]).max(-1) + np.abs((cands[:, 2] - pose[2] + np.pi) % (2 * np.pi) - np.pi)
        i = int(np.argmin(gap))
        assert gap[i] < 1e-6, f"pose {pose} is not a candidate"
        return i

    ta = np.asarray(board.table_active); slots = list(np.flatnonzero(ta))
    table_idx = [match(np.asarray(board.table_pose[s]), tc) for s in slots]
    legs = []
    for j in np.flatnonzero(np.asarray(board.leg_active)):
        k = int(board.leg_parent[j])
        k = slots.index(k) if k >= 0 and ta[k] else -1
        legs.append((match(np.asarray(board.leg_pose[j]), lc), k, int(board.leg_corner[j]) if k >= 0 else -1))
    return canonical(table_idx, legs)
