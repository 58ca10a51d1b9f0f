"""The sampler on the continuous target: structure frequencies against an independent
importance-sampling answer (``continuous_problem``), on the model's quotient of pose
space (a square leg's four headings and a table's two copies are one hypothesis).

Tolerance: every structure at every temperature must lie within ``Z`` combined
standard errors (the chains' Monte Carlo error from ArviZ's ESS over chains, and the
importance sampler's). ``Z`` is the Bonferroni bound for a family-wise false-failure
rate of 1e-3 over the 12 comparisons at the fixed seeds below.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import tactile_bb as tbb
from tactile_bb.inference import SamplerConfig, blackboard_step, init_states
from tactile_bb.inference import proposals as Q
from tactile_bb.models import LEG_HEADING_PERIOD, TABLE_HEADING_PERIOD

from continuous_problem import STRUCTURE_NAMES, STRUCTURES, ExactStructure, make_problem, structure_code, z_scores

BETAS = (1.0, 0.4)
FAMILY_FALSE_FAILURE = 1e-3
Z = float(stats.norm.isf(FAMILY_FALSE_FAILURE / (2 * len(BETAS) * len(STRUCTURES))))


def _structure_sampler(problem, config, num_chains, num_steps):
    """``sample(beta, seed)``: the structure code of every chain after every step,
    ``[chains, steps]``, from the empty board (one table slot, two leg slots). One
    compilation serves every temperature (the problem stays a constant of it: as an
    argument it compiles half as fast again)."""
    board = tbb.Board.empty(1, 2, problem.params)

    @jax.jit
    def run(key, beta):
        states = init_states(problem, board, (num_chains,), config)
        betas = jnp.full(num_chains, beta)

        def body(s, k):
            s, _ = blackboard_step(k, s, problem, betas, config)
            return s, structure_code(s.board).astype(jnp.int8)

        return jax.lax.scan(body, states, jax.random.split(key, num_steps))[1]

    return lambda beta, seed: np.asarray(run(jax.random.key(seed), beta)).T


def _check(num_chains, num_steps, burn_in, num_importance, seed):
    problem = make_problem()
    config = SamplerConfig()
    exact = ExactStructure(problem, config, LEG_HEADING_PERIOD, TABLE_HEADING_PERIOD)
    p, se = exact.probabilities(seed, num_importance, BETAS)
    failures = []
    sample = _structure_sampler(problem, config, num_chains, num_steps)
    for b, beta in enumerate(BETAS):
        codes = sample(beta, seed + b)[:, burn_in:]
        for name, (freq, mcse, z), want, want_se in zip(STRUCTURE_NAMES, z_scores(codes, p[b], se[b]), p[b], se[b]):
            print(f"beta={beta} {name:24s} sampler {freq:.4f} +- {mcse:.4f}  exact {want:.4f} +- {want_se:.4f}  z {z:+.2f}")
            if abs(z) > Z:
                failures.append((beta, name, round(z, 2)))
    assert not failures, f"|z| > {Z:.2f}: {failures}"
    return problem, p, se


def test_structure_frequencies_match_the_continuous_answer():
    _check(num_chains=500, num_steps=1500, burn_in=500, num_importance=200_000, seed=0)


@pytest.mark.slow
def test_structure_frequencies_match_the_continuous_answer_long():
    problem, p, se = _check(num_chains=2000, num_steps=12000, burn_in=2000, num_importance=2_000_000, seed=1)
    # The comparison has power: the paper's Gibbs rule, which ignores proposal
    # densities, is far from the same answer at beta = 1 (worst |z| 27 at 500 chains
    # of 1 500 steps).
    paper = _structure_sampler(problem, SamplerConfig(acceptance="paper"), 1000, 4000)(1.0, 10)[:, 1000:]
    worst = max(abs(z) for _, _, z in z_scores(paper, p[0], se[0]))
    assert worst > 3 * Z, worst


# Compiled once for the loops below (op by op, each compiled hundreds of small programs).
_canonical_board = jax.jit(tbb.models.canonical_board)
_log_joint = jax.jit(tbb.log_joint)
_table_corners = jax.jit(jax.vmap(lambda pose, size: tbb.geometry.rect_corners(pose, size[0], size[1])))


def test_canonical_board_keeps_the_log_joint_and_the_heading_ranges():
    # The quotient map: every heading into its fundamental domain, a half-turned
    # table's children relabelled, the log-joint unchanged.
    rng = np.random.default_rng(4)
    from tactile_bb.models.synthetic import random_scene

    turned_any = False
    for _ in range(5):
        board, shapelets = random_scene(rng, max_tables=4, max_legs=16, num_tables=3, num_shapelets=7)
        turned = board.table_pose.at[:, 2].add(jnp.asarray(rng.integers(-3, 4, 4) * math.pi))
        turned_legs = board.leg_pose.at[:, 2].add(jnp.asarray(rng.integers(-5, 6, 16) * math.pi / 2))
        board = board.__class__(
            turned, board.table_size, board.table_texture,
            board.table_active, turned_legs, board.leg_width, board.leg_texture, board.leg_parent,
            board.leg_corner, board.leg_active)
        canonical = _canonical_board(board)
        theta_t, theta_l = np.asarray(canonical.table_pose[:, 2]), np.asarray(canonical.leg_pose[:, 2])
        assert np.all((theta_t >= -math.pi / 2) & (theta_t < math.pi / 2))
        assert np.all((theta_l >= -math.pi / 4) & (theta_l < math.pi / 4))
        np.testing.assert_allclose(_log_joint(tbb.ModelParams.paper(), canonical, shapelets),
                                   _log_joint(tbb.ModelParams.paper(), board, shapelets), rtol=1e-9)
        # Every child stands as far from its named corner as before (a relabelling that
        # missed the half turn would put it across the table), and some did turn.
        def corner_gaps(b):
            corners = _table_corners(b.table_pose, b.table_size)
            named = corners[jnp.clip(b.leg_parent, 0), jnp.clip(b.leg_corner, 0)]
            return np.where(np.asarray(b.leg_parent) >= 0, np.linalg.norm(np.asarray(named - b.leg_pose[:, :2]), axis=-1), 0.0)

        np.testing.assert_allclose(corner_gaps(canonical), corner_gaps(board), atol=1e-9)
        turned_any = turned_any or bool(np.any(np.asarray(canonical.leg_corner) != np.asarray(board.leg_corner)))
    assert turned_any


@jax.jit
def _table_proposal_parts(board, size, scales):
    components = Q.table_components(board, board.leg_active, size, scales)
    legs = board.leg_pose[components.slots]
    return components, legs, Q.table_means(legs, size)


@jax.jit
def _table_proposal_densities(raw_pose, board, components, legs, size, scales, domain):
    """``log_q_table`` at the canonical copy of ``raw_pose``, and its definition."""
    pose, _ = Q.canonical_table_pose(raw_pose)
    quarter = jnp.arange(4) * (math.pi / 2)
    offset = jnp.asarray(tbb.geometry.CORNER_SIGNS) * size[:2] / 2

    def full_circle(theta):
        log_theta = Q.log_wrapped_normal(theta - legs[:, None, 2] - quarter, scales.table_theta, 2 * math.pi)
        rotated = tbb.geometry.rotation(theta) @ offset.T
        log_xy = (Q._log_normal(pose[0], legs[:, 0, None] - rotated[0], scales.table_xy)
                  + Q._log_normal(pose[1], legs[:, 1, None] - rotated[1], scales.table_xy))
        return jax.nn.logsumexp(components.log_p + log_theta[:, None, :] + log_xy[:, :, None])

    return (Q.log_q_table(pose, board, components, size, scales, domain),
            jnp.logaddexp(full_circle(pose[2]), full_circle(pose[2] + math.pi)))


def test_table_proposal_density_sums_both_half_turn_copies():
    # log_q_table's one pass over half-turn-symmetrised weights against its definition:
    # the full-circle mixture at the canonical heading plus at that heading + pi.
    from tactile_bb.models.synthetic import random_scene

    rng = np.random.default_rng(0)
    size = tbb.ModelParams.paper().table_size
    scales = Q.ProposalScales(table_broad_weight=0.0, uniform_weight=1e-300)
    domain = jnp.array([-50.0, 50.0, -50.0, 50.0])
    for _ in range(20):
        board, _ = random_scene(rng, max_tables=4, max_legs=16, num_tables=0, num_orphans=6)
        components, legs, means = _table_proposal_parts(board, size, scales)
        means = np.asarray(means)[rng.integers(0, 6)].reshape(-1, 3)
        raw_pose = jnp.asarray(means[rng.integers(0, 16)] + rng.normal(0, [0.1, 0.1, 0.03]))
        got, want = _table_proposal_densities(raw_pose, board, components, legs, size, scales, domain)
        assert np.isfinite(float(want))
        np.testing.assert_allclose(float(got), float(want), atol=1e-9)
