"""The fused sampler on a tiny arena board (one table, one leg, one wall-piece slot;
a swept region), every move on (the leg-wall swap too), under tempering: structure frequencies at both rungs
against an independent importance-sampling answer (``arena_problem``).

Tolerance: every structure at every rung must lie within ``Z`` combined standard
errors (the chains' Monte Carlo error from ArviZ's ESS over chains, and the importance
sampler's); ``Z`` is the Bonferroni bound for a family-wise false-failure rate of 1e-3
over the 12 comparisons at the fixed seeds below.
"""

import math

import jax.numpy as jnp
import jax
import numpy as np
import pytest
from scipy import stats

from tactile_bb.inference import fused as F
from tactile_bb.inference.diagnostics import ess
from tactile_bb.models.arena import ArenaBoard, ArenaModel

from arena_problem import STRUCTURE_NAMES, STRUCTURES, ArenaExact, make_problem, structure_code

BETAS = (1.0, 0.4)
FAMILY_FALSE_FAILURE = 1e-3
Z = float(stats.norm.isf(FAMILY_FALSE_FAILURE / (2 * len(BETAS) * len(STRUCTURES))))


def _structure_codes(problem, config, num_chains, num_steps, seed):
    """``[rungs, chains, steps]`` structure codes of a tempered run from the empty board."""
    states = F.initial_states(problem, ArenaBoard.empty(1, 1, 1, problem.params), len(BETAS), num_chains, config)
    run = F.run_fused(jax.random.key(seed), problem, states, jnp.asarray(BETAS), num_steps, 1, 10, config)
    s = run.samples
    codes = structure_code(np.asarray(s.num_tables), np.asarray(s.num_legs), np.asarray(s.num_walls))
    return np.transpose(codes, (1, 2, 0)), run.stats


@pytest.mark.slow
def test_fused_structure_frequencies_match_the_arena_answer():
    problem = make_problem()
    config = F.FusedConfig()
    exact = ArenaExact(problem, config.base)
    p, se = exact.probabilities(0, 1_000_000, BETAS)
    codes, run_stats = _structure_codes(problem, config, num_chains=1000, num_steps=4000, seed=1)
    assert np.all(codes >= 0), "a chain visited a structure outside the six of this scene"
    # Every new move ran and was accepted: wall births, deaths and walks, the leg-wall
    # swap, and rung swaps.
    acceptance = run_stats.acceptance()
    assert min(acceptance[m] for m in ("wall_birth_death", "wall_walk", "leg_wall_swap")) > 0.01, acceptance
    assert run_stats.swap_rates()[0] > 0.01
    failures = []
    for r, beta in enumerate(BETAS):
        c = codes[r][:, 1000:]
        for i, name in enumerate(STRUCTURE_NAMES):
            indicator = (c == i).astype(float)
            freq = indicator.mean()
            mcse = math.sqrt(freq * (1 - freq) / ess(indicator)) if 0 < freq < 1 else 0.0
            z = (freq - p[r, i]) / math.hypot(mcse, se[r, i])
            print(f"beta={beta} {name:28s} sampler {freq:.4f} +- {mcse:.4f}  exact {p[r, i]:.4f} +- {se[r, i]:.4f}  z {z:+.2f}")
            if abs(z) > Z:
                failures.append((beta, name, round(z, 2)))
    assert not failures, f"|z| > {Z:.2f}: {failures}"


@pytest.mark.slow
def test_the_swept_region_and_the_wall_pieces_move_the_answer():
    # The comparison has power over the new factors: without free space, or without
    # wall pieces, the exact answer moves by many of the test's standard errors.
    problem = make_problem()
    config = F.FusedConfig()
    p, se = ArenaExact(problem, config.base).probabilities(2, 200_000, BETAS)
    for off in (dict(free_space=False), dict(walls=False)):
        other = F.FusedProblem(ArenaModel(problem.params, **off), problem.data)
        q, qse = ArenaExact(other, config.base).probabilities(3, 200_000, BETAS)
        z = np.abs(p - q) / np.hypot(se, qse)
        assert np.max(z) > 3 * Z, (off, np.round(z, 1))
