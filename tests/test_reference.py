"""The CPU baselines (``tactile_bb.inference.reference``) as oracles of the JAX sampler.

Their chains must target what the JAX sampler targets: the structure frequencies of
the continuous scene of ``continuous_problem`` against its independent
importance-sampling answer, with the tolerance of ``test_continuous_exact`` (``Z``
combined standard errors, a Bonferroni bound for a family-wise false-failure rate of
1e-3 over the structures compared, fixed seeds). The NumPy chains of the quick test
are short: a structure rarer than 2 % is visited in a few sojourns there, too few
for its MCSE to be estimated, so that test compares the three common structures and
the long Numba test all six. Their local changes must add up to the
exact log-joint, and the Numba build must be the NumPy chain, draw for draw.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import tactile_bb as tbb
from tactile_bb.inference import SamplerConfig
from tactile_bb.inference.reference import reference_chains
from tactile_bb.models import LEG_HEADING_PERIOD, TABLE_HEADING_PERIOD
from tactile_bb.models.synthetic import random_scene

from continuous_problem import STRUCTURE_NAMES, ExactStructure, make_problem, structure_codes_from_counts, z_scores

FAMILY_FALSE_FAILURE = 1e-3


def _check_structures(backend, num_chains, num_steps, burn_in, num_importance, seed, min_probability=0.0):
    problem, config = make_problem(), SamplerConfig()
    p, se = ExactStructure(problem, config, LEG_HEADING_PERIOD, TABLE_HEADING_PERIOD).probabilities(
        seed, num_importance, (1.0,))
    run = reference_chains(seed, problem, tbb.Board.empty(1, 2, problem.params), config, num_steps, num_chains,
                           backend=backend)
    trace = run.trace[:, burn_in:]
    codes = structure_codes_from_counts(trace[..., 1], trace[..., 2], trace[..., 3])
    compared = p[0] >= min_probability
    Z = float(stats.norm.isf(FAMILY_FALSE_FAILURE / (2 * compared.sum())))
    failures = []
    for i, (name, (freq, mcse, z), want, want_se) in enumerate(zip(STRUCTURE_NAMES, z_scores(codes, p[0], se[0]), p[0], se[0])):
        print(f"{backend} {name:24s} baseline {freq:.4f} +- {mcse:.4f}  exact {want:.4f} +- {want_se:.4f}  z {z:+.2f}"
              + ("" if compared[i] else "  (not compared)"))
        if compared[i] and abs(z) > Z:
            failures.append((name, round(z, 2)))
    assert not failures, f"|z| > {Z:.2f}: {failures}"


def test_numpy_baseline_matches_the_continuous_answer():
    _check_structures("numpy", num_chains=8, num_steps=3_000, burn_in=500, num_importance=100_000, seed=3,
                      min_probability=0.02)


@pytest.mark.slow
def test_numpy_baseline_matches_the_continuous_answer_long():
    _check_structures("numpy", num_chains=16, num_steps=6_000, burn_in=1_000, num_importance=200_000, seed=3,
                      min_probability=0.02)


def test_numpy_baseline_cached_log_joint_is_the_exact_one():
    """Every move type on a crowded board: the chain's running log-joint (a sum of
    local changes, refreshed only every 500 steps) equals the JAX log-joint of the
    final board; and the chain moved (tables and legs were born and died)."""
    board, shapelets = random_scene(np.random.default_rng(1), num_tables=3, num_orphans=2, max_tables=16, max_legs=64)
    problem = tbb.inference.Problem.around(tbb.ModelParams.paper(), shapelets)
    config = SamplerConfig(refresh_every=10**6)  # no refresh: the deltas alone
    run = reference_chains(0, problem, board, config, 1500, 2)
    for c in range(2):
        final = tbb.Board(**{name: jnp.asarray(value[c]) for name, value in run.boards.items()})
        exact = float(tbb.log_joint(problem.params, final, problem.shapelets))
        assert math.isclose(run.log_joint[c, -1], exact, abs_tol=1e-3), (run.log_joint[c, -1], exact)
    accepted = run.counts[:, 2].sum(0)
    assert np.all(accepted > 0), accepted  # every move type was accepted at least once


def test_baseline_rejects_what_it_cannot_run():
    problem, config = make_problem(), SamplerConfig()
    board = tbb.Board.empty(1, 2, problem.params)
    with pytest.raises(ValueError, match="backend"):
        reference_chains(0, problem, board, config, 10, backend="c")
    with pytest.raises(ValueError, match="num_steps"):
        reference_chains(0, problem, board, config, 0)
    with pytest.raises(ValueError, match="beta"):
        reference_chains(0, problem, board, config, 10, beta=float("nan"))
    with pytest.raises(ValueError, match="prune"):
        reference_chains(0, problem, board, SamplerConfig.paper(), 10)




@pytest.mark.slow
def test_numba_baseline_is_the_numpy_chain():
    pytest.importorskip("numba")
    board, shapelets = random_scene(np.random.default_rng(2), num_tables=3, num_orphans=2, max_tables=16, max_legs=64)
    problem = tbb.inference.Problem.around(tbb.ModelParams.paper(), shapelets)
    numpy_run = reference_chains(5, problem, board, SamplerConfig(), 3000, 2, backend="numpy")
    numba_run = reference_chains(5, problem, board, SamplerConfig(), 3000, 2, backend="numba")
    np.testing.assert_array_equal(numba_run.counts, numpy_run.counts)
    np.testing.assert_allclose(numba_run.trace, numpy_run.trace, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_numba_baseline_matches_the_continuous_answer():
    pytest.importorskip("numba")
    _check_structures("numba", num_chains=512, num_steps=10_000, burn_in=2_000, num_importance=2_000_000, seed=4)
