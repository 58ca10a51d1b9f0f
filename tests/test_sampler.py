import math

import emcee
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import tactile_bb as tbb
from tactile_bb.inference import (
    TRACE_COUNTS, Problem, SamplerConfig, anneal, anneal_many, geometric_ladder, paper_schedule,
    run_tempered, support_ok,
)

from tactile_bb.inference.diagnostics import ess

from discrete_problem import MAX_LEGS, MAX_TABLES, canonical_from_board, enumerate_posterior, make_problem

P = tbb.ModelParams.paper()
FALSE_FAILURE = 1e-3  # per statistical test, at the fixed seeds below


def _visit_counts(result, problem):
    counts = {}
    boards = jax.tree.map(np.asarray, result.states.board)  # sliced per chain: not op by op
    for i in range(boards.table_pose.shape[0]):
        key = canonical_from_board(jax.tree.map(lambda x: x[i], boards), problem)
        counts[key] = counts.get(key, 0) + 1
    return counts


def _chi_square(counts, posterior, n):
    keys = sorted(posterior, key=posterior.get, reverse=True)
    expected = np.array([posterior[k] * n for k in keys])
    observed = np.array([counts.get(k, 0) for k in keys])
    assert sum(observed) == n, "the sampler visited a state outside the enumerated support"
    big = expected >= 5  # pool the sparse tail into one bin
    exp = np.append(expected[big], expected[~big].sum())
    obs = np.append(observed[big], observed[~big].sum())
    statistic = np.sum((obs - exp) ** 2 / exp)
    return stats.chi2.sf(statistic, len(exp) - 1), len(exp)


def _tv(counts, posterior, n):
    return 0.5 * sum(abs(counts.get(k, 0) / n - posterior.get(k, 0.0)) for k in set(counts) | set(posterior))


def _check_enumerated_posterior(num_chains, num_steps, paper_contrast):
    """Independent final states of ``num_chains`` chains against the exact P^0.5 over
    every board of <= 2 tables and <= 3 legs on a discretised pose set."""
    beta = 0.5
    problem = make_problem()
    config = SamplerConfig(refresh_every=100)
    posterior = enumerate_posterior(problem, config, beta)
    empty = tbb.Board.empty(MAX_TABLES, MAX_LEGS)
    schedule = jnp.full(num_steps, beta)
    exact = anneal(jax.random.key(0), problem, empty, schedule, num_chains, config)
    counts = _visit_counts(exact, problem)
    p_value, bins = _chi_square(counts, posterior, num_chains)
    assert bins >= 10
    assert p_value > FALSE_FAILURE, f"chi-square p={p_value:.2e} over {bins} bins"
    if not paper_contrast:
        return
    paper = anneal(jax.random.key(0), problem, empty, schedule, num_chains, SamplerConfig(acceptance="paper", refresh_every=100))
    tv_exact, tv_paper = _tv(counts, posterior, num_chains), _tv(_visit_counts(paper, problem), posterior, num_chains)
    print(f"total variation from the exact posterior: rjmcmc {tv_exact:.3f}, paper rule {tv_paper:.3f}")
    # The paper's Gibbs rule ignores proposal densities; it lands far from P^beta.
    assert tv_paper > 3 * tv_exact


def test_rjmcmc_matches_enumerated_posterior():
    # 500 steps from the empty board: 3 of 3 seeds at 400 steps gave p > 0.4 (18 bins).
    _check_enumerated_posterior(num_chains=1000, num_steps=500, paper_contrast=False)


@pytest.mark.slow
def test_rjmcmc_matches_enumerated_posterior_and_paper_rule_does_not():
    _check_enumerated_posterior(num_chains=2000, num_steps=3000, paper_contrast=True)


def test_same_key_same_result_and_compiles_once_for_any_schedule_length():
    problem = make_problem()
    empty = tbb.Board.empty(MAX_TABLES, MAX_LEGS)
    config = SamplerConfig(refresh_every=7)
    schedule = paper_schedule(5)
    before = TRACE_COUNTS["anneal"]
    a = anneal(jax.random.key(3), problem, empty, schedule, 8, config)
    b = anneal(jax.random.key(3), problem, empty, schedule, 8, config)
    shifted = eqx.tree_at(lambda p: p.shapelets.xy, problem, problem.shapelets.xy + 0.01)
    c = anneal(jax.random.key(4), shifted, empty, schedule, 8, config)
    # Another length pads to the same bucket: no new compilation, and the padding
    # changes nothing (step t's keys do not depend on the length).
    shorter = anneal(jax.random.key(3), problem, empty, schedule[:3], 8, config)
    assert TRACE_COUNTS["anneal"] - before == 1
    assert shorter.log_joint_trace.shape[0] == 3 and a.log_joint_trace.shape[0] == schedule.shape[0]
    np.testing.assert_array_equal(shorter.log_joint_trace, a.log_joint_trace[:3])
    assert float(shorter.stats.proposed.sum()) == 3 * 8
    np.testing.assert_array_equal(a.log_joint_trace, b.log_joint_trace)
    assert not np.array_equal(np.asarray(a.log_joint_trace), np.asarray(c.log_joint_trace))


def test_cached_log_joint_does_not_drift():
    rng = np.random.default_rng(0)
    from tactile_bb.models.synthetic import random_scene
    board, shapelets = random_scene(rng, max_tables=4, max_legs=16, num_tables=1, num_shapelets=7)
    problem = Problem.around(P, shapelets)
    config = SamplerConfig(refresh_every=10**6, support="full")  # never refreshed inside the run
    # 3000 incrementally updated steps, compared with a full recomputation.
    raw = jax.jit(lambda k: jax.lax.scan(
        lambda s, kk: (tbb.inference.blackboard_step(kk, s, problem, jnp.ones(4), config)[0], None),
        tbb.inference.init_states(problem, tbb.Board.empty(4, 16), (4,), config), jax.random.split(k, 3000))[0])(jax.random.key(1))
    # Compiled: op by op, the recomputation compiled hundreds of small programs.
    full = jax.jit(jax.vmap(lambda b: tbb.log_joint(P, b, shapelets)))(raw.board)
    np.testing.assert_allclose(raw.log_joint, full, rtol=1e-9, atol=1e-9)
    sums = jax.jit(jax.vmap(lambda b: tbb.shapelet_cause_sums(P, b, shapelets)))(raw.board)
    np.testing.assert_allclose(raw.cause_sums, sums, rtol=1e-9)
    assert np.all(np.asarray(raw.board.num_legs) > 0)  # the run did change the boards


def test_caches_drift_little_in_float32_between_refreshes():
    # The default refresh period rests on this: in float32 (as GPU runs go), the
    # incrementally updated caches stay within 1e-3 nats of a full recomputation over
    # twice that period. An error of 1e-3 in a log acceptance ratio moves an acceptance
    # probability by at most 0.1% of itself, far below what any sampler test resolves.
    from precision import as_float32 as f32
    from tactile_bb.models.synthetic import random_scene
    board, shapelets = random_scene(np.random.default_rng(1), max_tables=4, max_legs=16, num_tables=1, num_shapelets=7)
    params, board, shapelets = f32(P), f32(board), f32(shapelets)
    problem = f32(Problem.around(params, shapelets))
    config = SamplerConfig(refresh_every=10**6)
    num_chains, num_steps = 16, 2 * SamplerConfig().refresh_every
    # Compiled: op by op, the start's full log-joint compiled some 200 small programs.
    states = jax.jit(lambda p, b: tbb.inference.init_states(p, b, (num_chains,), config))(problem, board)
    betas = jnp.ones(num_chains, jnp.float32)
    run = jax.jit(lambda s, k: jax.lax.scan(
        lambda s, kk: (tbb.inference.blackboard_step(kk, s, problem, betas, config)[0], None), s,
        jax.random.split(k, num_steps))[0])
    final = run(states, jax.random.key(2))
    assert final.log_joint.dtype == jnp.float32
    exact = jax.jit(jax.vmap(lambda b: tbb.log_joint(params, b, shapelets)))(final.board)
    sums = jax.jit(jax.vmap(lambda b: tbb.shapelet_cause_sums(params, b, shapelets)))(final.board)
    assert np.all(np.isfinite(np.asarray(exact)))
    assert np.abs(np.asarray(final.log_joint) - np.asarray(exact)).max() < 1e-3
    assert np.abs(np.log(np.asarray(final.cause_sums) / np.asarray(sums))).max() < 1e-3
    assert not np.array_equal(np.asarray(final.board.leg_pose), np.asarray(states.board.leg_pose))


def test_each_tempering_rung_targets_its_tempered_density():
    """1-D bimodal target: the mass right of zero on each rung matches the exact
    tempered value within 4 Monte Carlo standard errors (ESS from ArviZ)."""
    def log_density(x):
        return jnp.logaddexp(jnp.log(0.8) - 0.5 * ((x - 2) / 0.5) ** 2, jnp.log(0.2) - 0.5 * ((x + 2) / 0.5) ** 2)

    ladder = geometric_ladder(4, 0.2)
    num_chains, num_steps = 64, 6000

    def step(key, x, betas):
        k1, k2 = jax.random.split(key)
        proposal = x + 0.8 * jax.random.normal(k1, x.shape)
        log_alpha = betas * (log_density(proposal) - log_density(x))
        accept = jnp.log(jax.random.uniform(k2, x.shape)) < log_alpha
        return jnp.where(accept, proposal, x), accept

    x0 = jnp.zeros((4, num_chains))
    run = jax.jit(lambda k: run_tempered(k, step, log_density, x0, ladder, num_steps, swap_every=5, record=lambda x: x))
    _, _, _, trace = run(jax.random.key(7))
    samples = np.asarray(trace.recorded)[1000:]  # [T, R, C] in rung order
    grid = np.linspace(-8, 8, 20001)
    for r, beta in enumerate(np.asarray(ladder)):
        dens = np.exp(beta * np.asarray(log_density(grid)))
        exact = dens[grid > 0].sum() / dens.sum()
        right = (samples[:, r, :] > 0).astype(float)  # [T, C]
        ess_right = ess(right.T)
        mcse = math.sqrt(exact * (1 - exact) / ess_right)
        assert abs(right.mean() - exact) < 4 * mcse, (r, right.mean(), exact, ess_right)
    assert np.all(np.asarray(trace.swap_accepts) > 0)


def _fixed_structure_scene():
    """One table, its four legs, two shapelets on each of three legs."""
    table = np.array([0.0, 0.0, 0.2])
    corners = np.asarray(tbb.geometry.rect_corners(jnp.asarray(table), 6.0, 4.0))
    legs = [(*c, 0.2, 0, i) for i, c in enumerate(corners)]
    rows = []
    for c in corners[:3]:
        for m in (0, 1):
            n = 0.2 + m * math.pi / 2 + (math.pi if c[0] < 0 else 0.0)
            rows.append((c[0] + 0.25 * math.cos(n), c[1] + 0.25 * math.sin(n), n))
    board = tbb.Board.from_lists([tuple(table)], legs, max_tables=2, max_legs=6)
    return board, tbb.Shapelets.from_list(rows[:6])


@pytest.mark.slow
def test_table_pose_marginal_matches_emcee():
    """Structure fixed (pose moves only): our walk moves and emcee sample the same
    15-dimensional density; table-pose means agree within 4 combined MCSEs."""
    board, shapelets = _fixed_structure_scene()
    problem = Problem.around(P, shapelets)
    walk_only = SamplerConfig(move_probs=(0, 0, 0, 0, 0.8, 0.2), refresh_every=500)
    num_chains, num_steps = 32, 20000

    @jax.jit
    def record(key):
        states = tbb.inference.init_states(problem, board, (num_chains,), walk_only)

        def body(s, k):
            s, _ = tbb.inference.blackboard_step(k, s, problem, jnp.ones(num_chains), walk_only)
            return s, s.board.table_pose[:, 0]

        return jax.lax.scan(body, states, jax.random.split(key, num_steps))[1]

    ours = np.asarray(record(jax.random.key(11)))[4000::4]  # [T, C, 3]
    active = np.flatnonzero(np.asarray(board.leg_active))

    @jax.jit
    def log_prob(theta):
        def one(t):
            b = eqx.tree_at(lambda b: (b.table_pose, b.leg_pose), board,
                            (board.table_pose.at[0].set(t[:3]), board.leg_pose.at[active].set(t[3:].reshape(-1, 3))))
            return jnp.where(support_ok(problem, walk_only, b), tbb.log_joint(P, b, shapelets), -jnp.inf)
        return jax.vmap(one)(theta)

    start = np.concatenate([np.asarray(board.table_pose[0]), np.asarray(board.leg_pose[active]).ravel()])
    rng = np.random.default_rng(5)
    walkers = 64
    p0 = start + 1e-3 * rng.normal(size=(walkers, start.size))
    sampler = emcee.EnsembleSampler(walkers, start.size, lambda x: np.asarray(log_prob(jnp.asarray(x))), vectorize=True)
    sampler.random_state = np.random.RandomState(5).get_state()
    sampler.run_mcmc(p0, 6000, progress=False)
    theirs = sampler.get_chain(discard=2000)[:, :, :3]  # [T, W, 3]
    for d in range(3):
        a, b = ours[:, :, d], theirs[:, :, d]
        mcse_a = a.std() / math.sqrt(ess(a.T))
        # emcee's walkers are not independent chains: the MCSE of the overall mean is that
        # of the walker-mean series, with emcee's own integrated autocorrelation time.
        series = b.mean(1)
        tau = float(emcee.autocorr.integrated_time(series, quiet=True)[0])
        mcse_b = series.std() / math.sqrt(series.size / tau)
        assert abs(a.mean() - b.mean()) < 4 * math.hypot(mcse_a, mcse_b), (d, a.mean(), b.mean(), mcse_a, mcse_b)


@pytest.mark.slow
def test_map_recovers_clean_table_in_95_of_100_seeds():
    """Noiseless shapelets from three legs: the best of 16 annealed chains finds the
    table within sigma_p and 0.05 rad (modulo its half-turn symmetry)."""
    board, shapelets = _fixed_structure_scene()
    problem = Problem.around(P, shapelets)
    schedule = jnp.concatenate([paper_schedule(40), 1.0 / jnp.geomspace(1.0, 0.05, 800)])
    seeds = 100
    batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (seeds,) + jnp.shape(x)), (problem.shapelets, problem.domain))
    result = anneal_many(jax.random.split(jax.random.key(0), seeds), P, *batched, tbb.Board.empty(4, 16), schedule, 16)
    best = np.argmax(np.asarray(result.states.map_log_joint), -1)
    hits = 0
    for s in range(seeds):
        b = jax.tree.map(lambda x: x[s, best[s]], result.states.map_board)
        for pose in np.asarray(b.table_pose)[np.asarray(b.table_active)]:
            err_xy = math.hypot(pose[0], pose[1])
            err_theta = abs((pose[2] - 0.2 + math.pi / 2) % math.pi - math.pi / 2)
            if err_xy < float(P.sigma_p) and err_theta < 0.05:
                hits += 1
                break
    assert hits >= 95, hits


@pytest.mark.parametrize("table_size", [(6.0, 4.0, 0.5), (3.0, 1.5, 0.5), (2.0, 4.5, 0.5), (1.0, 0.9, 0.5)])
def test_table_proposal_corner_hits_match_the_geometry(table_size):
    # The bit-packed count of the table proposal against its definition: for each
    # orphan j and each table with corner c at j turned by q quarter turns, how many of
    # that table's other corners have a usable orphan within the radius. Orphans at,
    # near and between corners; the last size puts offsets within two radii.
    from tactile_bb.geometry import rect_corners
    from tactile_bb.inference.proposals import filled_by_offsets, table_means

    rng = np.random.default_rng(0)
    size = jnp.asarray(table_size)
    radius = 0.6
    corners_of = jax.jit(jax.vmap(lambda p: rect_corners(p, table_size[0], table_size[1])))
    for trial in range(20):
        pose = np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        corners = np.asarray(rect_corners(jnp.asarray(pose), table_size[0], table_size[1]))
        near = corners[rng.integers(0, 4, 10)] + rng.normal(0, 0.4, (10, 2))  # some inside the radius, some not
        points = np.concatenate([near, rng.uniform(-6, 6, (6, 2))])
        heading = pose[2] + rng.integers(0, 4, 16) * math.pi / 2 + rng.normal(0, 0.05, 16)
        dx, dy = points[None, :, 0] - points[:, None, 0], points[None, :, 1] - points[:, None, 1]
        c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
        local_x, local_y = jnp.asarray(c * dx + s * dy), jnp.asarray(c * dy - s * dx)
        usable = (rng.uniform(size=(16, 16)) < 0.9) & ~np.eye(16, dtype=bool)
        legs = jnp.asarray(np.concatenate([points, heading[:, None]], -1))
        tables = np.asarray(corners_of(table_means(legs, size).reshape(-1, 3))).reshape(16, 4, 4, 4, 2)  # [j, c, q, c', 2]
        expected = np.zeros((16, 4, 4))
        for j in range(16):
            for corner in range(4):
                for quarter in range(4):
                    others = tables[j, corner, quarter]
                    gaps = np.linalg.norm(points[None, :, :] - others[:, None, :], axis=-1) < radius  # [c', i]
                    expected[j, corner, quarter] = sum(np.any(gaps[c2] & usable[j]) for c2 in range(4) if c2 != corner)
        assert expected.sum() > 0
        np.testing.assert_array_equal(np.asarray(filled_by_offsets(local_x, local_y, jnp.asarray(usable), size, radius)),
                                      expected)


def test_adoption_takes_orphans_near_a_corner_at_their_nearest_corner():
    # Rule A, computed in the table's frame by quadrant, against per-corner distances.
    from tactile_bb.geometry import rect_corners
    from tactile_bb.inference.moves import adoption
    from tactile_bb.models.synthetic import random_scene

    rng = np.random.default_rng(3)
    board, _ = random_scene(rng, num_tables=0, num_orphans=0, max_tables=4, max_legs=32)
    radius, k = 0.6, 2
    for table_size in [(6.0, 4.0), (1.0, 0.9), (2.0, 4.5)]:
        for trial in range(10):
            pose = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
            corners = np.asarray(rect_corners(jnp.asarray(pose), *table_size))
            points = np.concatenate([corners[rng.integers(0, 4, 24)] + rng.normal(0, 0.5, (24, 2)),
                                     rng.uniform(-8, 8, (8, 2))])
            gaps = np.linalg.norm(points[:, None] - corners[None], axis=-1)  # [M, 4]
            clear = np.abs(np.sort(gaps, -1)[:, 1] - gaps.min(-1)) > 1e-3  # no near-tie of corners
            clear &= np.abs(gaps.min(-1) - radius) > 1e-3
            orphans = rng.uniform(size=32) < 0.8
            parent = np.where(orphans, -1, 0).astype(np.int32)
            trial_board = eqx.tree_at(
                lambda b: (b.leg_pose, b.leg_active, b.leg_parent, b.leg_corner), board,
                (jnp.asarray(np.concatenate([points, np.zeros((32, 1))], -1), board.leg_pose.dtype),
                 jnp.ones(32, bool), jnp.asarray(parent), jnp.asarray(np.where(orphans, -1, 1).astype(np.int32))))
            new_parent, new_corner, adopt = adoption(trial_board, jnp.asarray(pose, board.leg_pose.dtype),
                                                     jnp.asarray(table_size + (0.5,), board.leg_pose.dtype), k,
                                                     jnp.asarray(orphans), radius)
            expected = orphans & (gaps.min(-1) < radius)
            assert expected[clear].any() and (~expected[clear]).any()
            np.testing.assert_array_equal(np.asarray(adopt)[clear], expected[clear])
            np.testing.assert_array_equal(np.asarray(new_parent)[clear], np.where(expected, k, parent)[clear])
            np.testing.assert_array_equal(np.asarray(new_corner)[clear],
                                          np.where(expected, gaps.argmin(-1), np.where(orphans, -1, 1))[clear])


def test_below_is_the_multiply_shift_draw_of_one_word():
    """``below(key, n)`` is ``floor(bits * n / 2^32)`` of the key's one 32-bit word,
    computed exactly here in 64 bits, for counts up to its limit; a count under one
    gives 0; over the limit it is ``jax.random.randint``'s draw."""
    from tactile_bb.inference.proposals import BELOW_MAX, below

    keys = jax.random.split(jax.random.key(11), 4096)
    words = np.asarray(jax.vmap(lambda k: jax.random.bits(k, (), jnp.uint32))(keys)).astype(np.uint64)
    for n in (1, 2, 3, 4, 7, 1000, 40_961, BELOW_MAX):
        drawn = np.asarray(jax.jit(jax.vmap(lambda k, n=n: below(k, n, BELOW_MAX)))(keys))
        np.testing.assert_array_equal(drawn, (words * np.uint64(n)) >> np.uint64(32), err_msg=str(n))
    assert int(below(keys[0], 0, 4)) == 0 and int(below(keys[0], -3, 4)) == 0
    big = np.asarray(jax.vmap(lambda k: below(k, 100_000, 100_000))(keys[:8]))
    np.testing.assert_array_equal(big, np.asarray(jax.vmap(lambda k: jax.random.randint(k, (), 0, 100_000))(keys[:8])))


def test_a_table_move_weighs_the_legs_it_reaches_and_rejects_one_reaching_more_than_fit():
    """``table_reach``'s sub-board gives a table move the full board's log-joint change
    (re-pointed children, adopted orphans, a birth, a death); a move reaching more than
    ``TABLE_REACH`` legs is rejected and counted as an overflow, one reaching exactly
    that many is weighed."""
    from tactile_bb.inference.blackboard import TABLE_REACH, evaluate_table, init_state, table_draft, table_reach
    from tactile_bb.models import TableRow, delta_table, table_row
    from tactile_bb.models.synthetic import random_scene

    rng = np.random.default_rng(5)
    board, shapelets = random_scene(rng, num_tables=5, num_orphans=6, max_tables=8, max_legs=32, extent=8.0)
    num_moves, M = 64, board.max_legs
    slots = jnp.asarray(rng.integers(0, board.max_tables, num_moves), jnp.int32)  # active and free slots
    poses = jnp.asarray(np.c_[rng.uniform(-8, 8, (num_moves, 2)), rng.uniform(-math.pi, math.pi, num_moves)],
                        board.table_pose.dtype)
    active = jnp.asarray(rng.uniform(size=num_moves) < 0.8)
    # Each leg keeps its parent, becomes an orphan or joins the moving slot (rarely
    # enough that some moves reach at most TABLE_REACH legs and some more).
    choice = rng.choice(3, (num_moves, M), p=[0.7, 0.1, 0.2])
    joined = np.broadcast_to(np.asarray(slots)[:, None], (num_moves, M))
    parent = jnp.asarray(np.select([choice == 0, choice == 1], [np.asarray(board.leg_parent), -1], joined), jnp.int32)
    corner = jnp.asarray(np.select([choice == 0, choice == 1], [np.asarray(board.leg_corner), -1],
                                   rng.integers(0, 4, (num_moves, M))), jnp.int32)

    @jax.jit
    def deltas(k, pose, on, parent, corner):
        row = eqx.tree_at(lambda t: (t.pose, t.active), table_row(board, k), (pose, on))
        links = jnp.ones(M, bool)
        sub, sub_parent, sub_corner, _, overflow = table_reach(board, k, parent, corner, links)
        full = delta_table(P, board, k, row, parent, corner)
        return full, delta_table(P, sub, k, row, sub_parent, sub_corner), overflow, jnp.sum(sub.leg_active)

    full, reached, overflow, count = jax.vmap(deltas)(slots, poses, active, parent, corner)
    expected_count = np.sum(np.asarray(board.leg_active) & ((np.asarray(board.leg_parent) == np.asarray(slots)[:, None])
                                                            | (np.asarray(parent) == np.asarray(slots)[:, None])), -1)
    fits = expected_count <= TABLE_REACH
    np.testing.assert_array_equal(np.asarray(count), np.minimum(expected_count, TABLE_REACH))
    np.testing.assert_array_equal(np.asarray(overflow), ~fits)
    assert fits.sum() > num_moves // 2 and (~fits).any() and expected_count.min() < 4
    finite = np.isfinite(np.asarray(full)) & fits
    assert finite.sum() > num_moves // 4
    np.testing.assert_array_equal(np.isfinite(np.asarray(reached))[fits], finite[fits])
    # The same terms summed in another order: a few float32 roundings of changes of
    # tens of nats (equal here to the last bit, but no order is promised).
    np.testing.assert_allclose(np.asarray(reached)[finite], np.asarray(full)[finite], rtol=1e-5, atol=1e-3)

    # A table with TABLE_REACH and with TABLE_REACH + 1 legs, walked a little.
    problem = Problem.around(P, shapelets)
    config = SamplerConfig(support="full")

    @jax.jit
    def walk(num_children):
        legs_at = jnp.arange(M) < num_children
        crowded = eqx.tree_at(lambda b: (b.leg_parent, b.leg_corner, b.leg_active), board,
                              (jnp.where(legs_at, 0, -1), jnp.where(legs_at, jnp.arange(M) % 4, -1), legs_at))
        crowded = eqx.tree_at(lambda b: (b.leg_pose, b.table_active), crowded,
                              (crowded.leg_pose.at[:, :2].set(crowded.table_pose[0, :2]),
                               crowded.table_active.at[0].set(True)))
        state = init_state(problem, crowded, config)
        row = table_row(crowded, 0)
        moved = TableRow(row.pose + jnp.array([0.01, 0.0, 0.0], row.pose.dtype), row.size, row.texture, row.active)
        draft = table_draft(crowded, 0, moved, crowded.leg_parent, crowded.leg_corner, jnp.zeros(()), True, 5)
        _, info = evaluate_table(jax.random.key(0), state, problem, 1.0, config, draft)
        return info.valid, info.overflow

    for num_children, fits in ((TABLE_REACH, True), (TABLE_REACH + 1, False)):
        valid, overflow = walk(num_children)
        assert bool(valid) == fits and bool(overflow) != fits, num_children


def test_moves_of_weight_zero_are_not_compiled():
    """A step's switches hold only the moves it can draw (``jax.random.choice`` never
    draws a weight of 0), and each move drawn reaches its own draw and its kind's
    evaluation: the same branch runs as with every move's branch, so the same bits."""
    from tactile_bb.inference import blackboard as bb
    from tactile_bb.inference import fused_moves

    for probs, kinds, draws, evaluations in (
            ((0.5, 0, 0, 0, 0.5, 0), tbb.inference.moves.MOVE_KINDS, tbb.inference.moves.DRAWS,
             tbb.inference.moves.EVALUATIONS),
            ((0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0, 0, 0.1, 0, 0), fused_moves.MOVE_KINDS, fused_moves.DRAWS,
             fused_moves.EVALUATIONS)):  # the fused sampler without walls, one leg width
        for move in range(len(probs)):
            at_draw, at_kind, kept_draws, kept_evaluations = bb.switched_moves(jnp.int32(move), probs, draws, kinds,
                                                                               evaluations)
            assert len(kept_draws) == sum(p > 0 for p in probs)
            assert len(kept_evaluations) == len({kinds[i] for i, p in enumerate(probs) if p > 0})
            if probs[move] > 0:
                assert kept_draws[int(at_draw)] is draws[move]
                assert kept_evaluations[int(at_kind)] is evaluations[kinds[move]]

    # Traced, the per-pose step of leg moves alone switches over two draws, and its one
    # kind (legs) needs no switch.
    rng = np.random.default_rng(4)
    from tactile_bb.models.synthetic import random_scene
    _, shapelets = random_scene(rng, max_tables=2, max_legs=8, num_tables=1, num_shapelets=6)
    problem = Problem.around(P, shapelets)
    legs_only = SamplerConfig(move_probs=(0.5, 0, 0, 0, 0.5, 0))
    states = jax.eval_shape(lambda: tbb.inference.init_states(problem, tbb.Board.empty(2, 8), (4,), legs_only))
    jaxpr = jax.make_jaxpr(lambda k, s: tbb.inference.blackboard_step(k, s, problem, jnp.ones(4), legs_only))(
        jax.random.key(0), states)
    sizes = []

    def walk(j):
        for eqn in j.eqns:
            if eqn.primitive.name == "cond":
                sizes.append(len(eqn.params["branches"]))
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    if hasattr(sub, "eqns") or hasattr(sub, "jaxpr"):
                        walk(getattr(sub, "jaxpr", sub))

    walk(jaxpr.jaxpr)
    assert sizes == [2], sizes
