"""The fused map: local deltas against the full arena log-joint, hand-made scenes
(walls, free space), the map's summary and scores, and (slow) whole arenas."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactile_bb.files import write_json
from tactile_bb.inference import fused as F
from tactile_bb.inference import fused_moves
from tactile_bb.inference import geometric_ladder
from tactile_bb.mapping.fused import ACCELERATOR_RUNGS, FusedSettings, fused_config, run_fused_mapping, summarise
from tactile_bb.mapping.scoring import heading_error, score_fused
from tactile_bb.mapping.stopping import map_held_still, stop_reason
from tactile_bb.mapping.summary import WALL_GAP_PIECES, _continues_a_wall, _leader_clusters, summarise_posts
from tactile_bb.models import LegRow, TableRow, delta_leg_structure, delta_table, set_leg, set_table
from tactile_bb.models.arena import (ArenaBoard, ArenaModel, arena_data, arena_log_joint, delta_leg_local,
                                     delta_swap_local, delta_wall_local, local_cause_sums, rasterise_free_space,
                                     shapelet_cause_sums)
from tactile_bb.inference.sizes import leg_prior_delta
from tactile_bb.models.classes import tables_and_chairs
from tactile_bb.params import ModelParams
from tactile_bb.sim.arena import Arena, paper_arena, random_arena

PARAMS = ModelParams.paper()
DOMAIN = np.array([-3.0, 9.0, -3.0, 9.0])


def _scene(free_segments=(), spreads=False, classes=None):
    """A wall at y = 0 felt at sixteen points over 4.5 dm, and two reports on one side of
    a leg at (5, 5). With ``spreads`` each report carries its own (sigma_r, sigma_theta)
    and the model weighs a leg's four sides softly."""
    wall_x = np.linspace(-1.5, 3.0, 16)
    xy = np.concatenate([np.stack([wall_x, np.zeros(16)], -1), [[4.95, 5.25], [5.1, 5.25]]])
    theta = np.concatenate([np.full(16, math.pi / 2), [math.pi / 2, math.pi / 2]])
    start = np.asarray([s[0] for s in free_segments], float).reshape(-1, 2)
    end = np.asarray([s[1] for s in free_segments], float).reshape(-1, 2)
    free = rasterise_free_space(start, end, DOMAIN)
    model = ArenaModel(PARAMS, side_rule="soft") if spreads else ArenaModel(PARAMS, table_classes=classes)
    sigma = np.stack([np.linspace(0.1, 0.4, len(theta)), np.linspace(0.3, 0.05, len(theta))], -1) if spreads else None
    data, overflow = arena_data(xy, theta, np.ones(len(theta), bool), free, DOMAIN, model.cell, sigma=sigma)
    assert overflow == 0
    return model, data


# Sweeps straight through the leg's square at (5, 5): as if whiskers had found nothing there.
SWEPT = [((3.6, y), (6.4, y)) for y in np.linspace(4.7, 5.3, 49)]


# Each branch of a move, and the full recomputations it is checked against, compiled
# once: run op by op, this test compiled some 1 700 small programs.
@jax.jit
def _leg_move(model, data, arena, sums, j, new):
    d_local, change, covered = delta_leg_local(model, data, arena.board, sums, j, new, arena.wall_pose,
                                               arena.wall_active)
    after = ArenaBoard(set_leg(arena.board, j, new), arena.wall_pose, arena.wall_active)
    widths = leg_prior_delta(F.FusedProblem(model, data), arena.board, j, new)  # the leg-width priors, with classes
    return delta_leg_structure(model.params, arena.board, j, new) + d_local + widths, change, covered, after


@jax.jit
def _wall_move(model, data, arena, sums, w, pose):
    delta, change, covered, _ = delta_wall_local(model, data, arena, sums, w, pose, jnp.asarray(True), 9.0)
    return delta, change, covered, ArenaBoard(arena.board, arena.wall_pose.at[w].set(pose),
                                              arena.wall_active.at[w].set(True))


@jax.jit
def _swap_move(model, data, arena, sums, j, new, w, pose, active):
    d_local, change, covered, _ = delta_swap_local(model, data, arena, sums, j, new, w, pose, active, 9.0)
    after = ArenaBoard(set_leg(arena.board, j, new), arena.wall_pose.at[w].set(pose), arena.wall_active.at[w].set(active))
    widths = leg_prior_delta(F.FusedProblem(model, data), arena.board, j, new)
    return delta_leg_structure(model.params, arena.board, j, new) + d_local + widths, change, covered, after


@jax.jit
def _table_move(model, data, arena, sums, lj, row):
    state = F.FusedState(arena.board, arena.wall_pose, arena.wall_active, sums, jnp.zeros(8, bool), lj)
    delta = (delta_table(model.params, arena.board, 0, row, arena.board.leg_parent, arena.board.leg_corner)
             + fused_moves._arena_table_delta(state, F.FusedProblem(model, data), 0, row, arena.board.leg_parent))
    return delta, ArenaBoard(set_table(arena.board, 0, row), arena.wall_pose, arena.wall_active)


@jax.jit
def _recomputed(model, data, after, sums, change):
    """The full log-joint and cause sums of ``after``, their local counterparts, and
    ``sums`` updated at the move's block only."""
    full_sums = shapelet_cause_sums(model, after, data.shapelets)
    local_sums = local_cause_sums(model, after, data)
    updated = None if change is None else sums.at[jnp.where(change.index >= 0, change.index, sums.shape[0])].set(
        change.sums, mode="drop")
    return (arena_log_joint(model, after, data), arena_log_joint(model, after, data, local_sums), full_sums,
            local_sums, updated)


@pytest.mark.parametrize("spreads, classes", [(False, None), (True, None), (False, tables_and_chairs())],
                         ids=["model_spreads", "report_spreads", "table_classes"])
def test_local_deltas_match_the_full_log_joint(spreads, classes):
    model, data = _scene(SWEPT[:6], spreads, classes)
    rng = np.random.default_rng(0)
    arena = ArenaBoard.empty(4, 8, 8, PARAMS)
    board = set_table(arena.board, 0, TableRow(jnp.array([4.0, 3.0, 0.1]), PARAMS.table_size, jnp.zeros(()), jnp.asarray(True)))
    arena = ArenaBoard(board, arena.wall_pose.at[0].set(jnp.array([1.0, 0.02, 1.55])), arena.wall_active.at[0].set(True))
    # The compiled full pass (the table moves' signature), not op by op.
    lj, _, sums, _, _ = _recomputed(model, data, arena, jnp.zeros(data.shapelets.capacity), None)
    checked = 0
    # Leg, wall, table and leg-wall swap steps in turn; the swaps trade leg 0 for piece
    # 5 and back, leg 2 for piece 6, and the first piece for a leg in slot 4.
    swaps = ((0, 5, True), (0, 5, False), (2, 6, True), (4, 0, False))
    for step in range(16):
        if step % 4 == 0:  # a leg: birth near a report, or a move
            j = step // 4 % 4
            pose = jnp.asarray([5.0, 5.0, 0.0] + rng.normal(0, [0.1, 0.1, 0.05]))
            width = 0.3 if classes is not None and step % 2 else float(PARAMS.leg_width)  # the leg-width priors
            new = LegRow(pose, jnp.asarray(width), jnp.zeros(()), jnp.int32(0 if j == 1 else -1),
                         jnp.int32(2 if j == 1 else -1), jnp.asarray(True))
            delta, change, covered, after = _leg_move(model, data, arena, sums, j, new)
        elif step % 4 == 1:  # a wall piece: birth or move along the wall
            w = step // 4 % 3
            pose = jnp.asarray([1.0 + 0.5 * w, 0.0, math.pi / 2] + rng.normal(0, [0.05, 0.05, 0.03]))
            delta, change, covered, after = _wall_move(model, data, arena, sums, w, pose)
        elif step % 4 == 2:  # the table moves: the paper's delta plus its conflicts with the walls (and its class prior)
            size = PARAMS.table_size if classes is None else classes.sizes[step // 4 % 3]
            row = TableRow(jnp.asarray([4.0, 3.0, 0.1] + rng.normal(0, [0.5, 0.5, 0.1])), size,
                           jnp.zeros(()), jnp.asarray(True))
            (delta, after), change, covered = _table_move(model, data, arena, sums, lj, row), None, True
        else:  # a leg traded for a piece on its face, or a piece for a leg behind it
            j, w, to_wall = swaps[step // 4]
            if to_wall:
                leg = arena.board.leg_pose[j]
                phi = float(leg[2]) + math.pi / 2 + rng.normal(0, 0.05)
                face = np.asarray(leg[:2]) + (0.27 * np.array([math.cos(phi), math.sin(phi)]))
                pose, new = jnp.asarray([*face, phi]), LegRow(leg, arena.board.leg_width[j], jnp.zeros(()),
                                                               jnp.int32(-1), jnp.int32(-1), jnp.asarray(False))
            else:
                wall = np.asarray(arena.wall_pose[w])
                behind = wall[:2] - 0.25 * np.array([math.cos(wall[2]), math.sin(wall[2])])
                pose = arena.wall_pose[w]
                new = LegRow(jnp.asarray([*behind, rng.normal(0, 0.05)]), jnp.asarray(float(PARAMS.leg_width)),
                             jnp.zeros(()), jnp.int32(-1), jnp.int32(-1), jnp.asarray(True))
            delta, change, covered, after = _swap_move(model, data, arena, sums, j, new, w, pose, jnp.asarray(to_wall))
        assert bool(covered)
        full_lj, local_lj, full_sums, local_sums, updated = _recomputed(model, data, after, sums, change)
        # In float64 (the suite enables x64) a difference of two log-joints of about
        # 1e2 nats carries round-off near 1e-13: 1e-9 would catch any missed factor.
        np.testing.assert_allclose(float(delta), float(full_lj - lj), rtol=1e-9, atol=1e-9)
        # The refresh's sums, from each object's block, are the full pass's.
        np.testing.assert_allclose(np.asarray(local_sums), np.asarray(full_sums), rtol=1e-12)
        np.testing.assert_allclose(float(local_lj), float(full_lj), rtol=1e-12)
        if change is not None:  # the cached sums, updated at the block only, are the exact sums
            index = np.asarray(change.index)
            sums = updated
            np.testing.assert_allclose(np.asarray(sums), np.asarray(full_sums), rtol=1e-9)
            assert np.all(index[index >= 0] < data.shapelets.capacity)
        arena, lj = after, full_lj
        checked += 1
    assert checked == 16


def test_a_wall_pieces_overlap_is_counted_alike_by_the_move_and_the_full_joint():
    # Piece B lies within the stretch of piece A, measured in A's frame, but A lies
    # outside B's. A born beside B: the overlap must count in both frames or in
    # neither, or the birth's delta and the full log-joint's pair count disagree by
    # log(eps_o) (they once did, by 2.30).
    model, data = _scene()
    arena = ArenaBoard.empty(2, 8, 8, PARAMS)
    a, b = np.array([1.0, 0.0, math.pi / 2]), np.array([0.45, 0.3, math.pi / 2 + 0.7])
    arena = ArenaBoard(arena.board, arena.wall_pose.at[0].set(jnp.asarray(b)), arena.wall_active.at[0].set(True))
    after = ArenaBoard(arena.board, arena.wall_pose.at[1].set(jnp.asarray(a)), arena.wall_active.at[1].set(True))
    sums = shapelet_cause_sums(model, arena, data.shapelets)
    delta, _, covered, _ = jax.jit(lambda: delta_wall_local(model, data, arena, sums, 1, jnp.asarray(a), jnp.asarray(True),
                                                            9.0))()
    full = jax.jit(lambda x: arena_log_joint(model, x, data))
    assert bool(covered)
    np.testing.assert_allclose(float(delta), float(full(after) - full(arena)), atol=1e-9)


@pytest.fixture(scope="module")
def scene_runs():
    """The scene sampled twice with one compiled run: unswept, and with the leg's
    square swept free."""
    settings = FusedSettings(max_tables=2, max_legs=8, max_walls=12, num_rungs=2, num_chains=2, num_samples=60, thin=20)
    config = fused_config(settings)
    ladder = geometric_ladder(settings.num_rungs, 0.5)
    runs = {}
    for name, swept in (("unswept", ()), ("swept", SWEPT)):
        model, data = _scene(swept)
        problem = F.FusedProblem(model, data)
        empty = ArenaBoard.empty(settings.max_tables, settings.max_legs, settings.max_walls, PARAMS)
        states = F.initial_states(problem, empty, settings.num_rungs, settings.num_chains, config)
        runs[name] = F.run_fused(jax.random.key(1), problem, states, ladder, settings.num_samples, settings.thin,
                                 config=config)
    return runs


def test_a_continued_run_keeps_every_state_at_its_rung(scene_runs):
    # Rows r * C + c of the ordered states hold rung r of ladder c: the final record's
    # per-rung log-joints (taken through the swap labels inside the run) come back in
    # that order, and a continuation from them reuses the compiled run and adds up.
    # Each run is continued at least once (the continuation's check) and up to four
    # times until some ladder ends permuted (one compiled program). With a few accepted
    # swaps per segment a 2-rung ladder ends at its first rung's state about half the
    # time, so all 2 ladders x 5 segments x 2 scenes end unpermuted with probability
    # about 2**-20.
    settings = FusedSettings(max_tables=2, max_legs=8, max_walls=12, num_rungs=2, num_chains=2, num_samples=60, thin=20)
    permuted = 0
    for name, swept in (("unswept", ()), ("swept", SWEPT)):
        run = scene_runs[name]
        problem = F.FusedProblem(*_scene(swept))
        R, C = run.state_of_rung.shape
        for continuation in range(5):
            ordered = F.rung_ordered_states(run)
            np.testing.assert_allclose(np.asarray(ordered.log_joint).reshape(R, C),
                                       np.asarray(run.samples.log_joint[-1]), atol=1e-6)
            identity = np.broadcast_to(np.arange(R)[:, None], (R, C))
            permuted += int((np.asarray(run.state_of_rung) != identity).any(0).sum())
            if (continuation >= 1 and permuted) or continuation == 4:
                break
            more = F.run_fused(jax.random.key(2 + continuation), problem, ordered, geometric_ladder(R, 0.5), 60, 20,
                               config=fused_config(settings))
            both = F.concatenate_runs(run, more)
            assert both.samples.table_active.shape[0] == run.samples.table_active.shape[0] + 60
            np.testing.assert_array_equal(np.asarray(both.stats.proposed),
                                          np.asarray(run.stats.proposed + more.stats.proposed))
            run = more
    assert permuted, "the swaps left every state at its first rung in every run: the check would not see a wrong order"


# The driver's tests (groups of steps between swaps, blocks of ladders) check what
# happens around the moves, which draw from the same keys whichever moves may be drawn:
# the leg and wall moves alone make a program that compiles in half the time of all
# eleven (7.7-9.5 s against 18.4 s for the scene's run, a fresh process each). Four
# wall pieces are fewer than the reports along the wall ask for: births find the board
# full at both rungs, and those at beta = 1 are counted apart.
DRIVER_MOVES = tuple(0.3 if name in ("leg_birth_death", "leg_walk") else 0.2 if name.startswith("wall_") else 0.0
                     for name in F.MOVES)


@pytest.fixture(scope="module")
def driver_run():
    """The unswept scene under the driver's moves: (problem, config, empty board, ladder, run)."""
    settings = FusedSettings(max_tables=2, max_legs=8, max_walls=4, num_rungs=2, num_chains=2, num_samples=60, thin=20)
    model, data = _scene()
    problem = F.FusedProblem(model, data)
    config = dataclasses.replace(fused_config(settings), move_probs=DRIVER_MOVES)
    empty = ArenaBoard.empty(settings.max_tables, settings.max_legs, settings.max_walls, PARAMS)
    states = F.initial_states(problem, empty, settings.num_rungs, settings.num_chains, config)
    ladder = geometric_ladder(settings.num_rungs, 0.5)
    run = F.run_fused(jax.random.key(1), problem, states, ladder, settings.num_samples, settings.thin, config=config)
    return problem, config, empty, ladder, run


def test_steps_grouped_between_swaps_are_the_steps_one_by_one(driver_run):
    # Where the swaps divide a record (20 steps, a swap check every 10), the run moves
    # in groups of 10 steps that end with the swap check: the numbers of a run that
    # checks after every step, bit for bit.
    problem, config, empty, ladder, grouped = driver_run
    states = F.initial_states(problem, empty, 2, 2, config)
    one_by_one = F.run_jit(jax.random.key(1), problem, states, jnp.asarray(ladder), 60, 20, 10,
                           config.for_model(problem.model), group=1)
    assert float(np.sum(grouped.stats.swap_attempts)) > 0 and float(np.sum(grouped.stats.swap_accepts)) > 0
    accepted = np.asarray(grouped.stats.accepted)
    assert all(accepted[F.MOVES.index(name)] > 0 for name in ("leg_birth_death", "leg_walk", "wall_birth_death",
                                                               "wall_walk")), accepted
    # Refused births are counted, and those of the chains at beta = 1 apart (here some of each).
    assert 0 < float(grouped.stats.overflow_beta1) < float(grouped.stats.overflow)
    for a, b in zip(jax.tree.leaves(grouped), jax.tree.leaves(one_by_one), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="group"):
        F.run_jit(jax.random.key(1), problem, states, jnp.asarray(ladder), 2, 20, 10, config, group=3)


def test_the_swap_puts_a_piece_on_the_side_a_legs_reports_face():
    # The swap's side probabilities follow the reports: a leg at the wall's reports
    # (normals +y) puts its piece on its +y side; a leg far from any report, uniformly.
    model, data = _scene()
    problem, config = F.FusedProblem(model, data), F.FusedConfig()
    # Compiled, each once: op by op they compiled some 100 small programs.
    sides = jax.jit(lambda leg: fused_moves.swap_side_probabilities(problem, leg, config))
    at_wall = np.asarray(sides(jnp.array([1.0, -0.25, 0.0])))
    assert np.argmax(at_wall) == 1 and at_wall[1] > 0.95, at_wall
    nowhere = np.asarray(sides(jnp.array([8.0, -2.0, 0.3])))
    np.testing.assert_allclose(nowhere, 0.25)
    # The heading density given the leg is normalised over a turn.
    phi = np.linspace(-math.pi, math.pi, 20001)[:-1]
    log_heading = jax.jit(jax.vmap(lambda p: fused_moves.log_swap_heading(problem, jnp.array([1.0, -0.25, 0.0]), p, config)))
    density = np.exp(np.asarray(log_heading(phi)))
    np.testing.assert_allclose(float(np.sum(density) * (2 * math.pi / 20000)), 1.0, rtol=1e-6)


def test_the_leg_wall_swap_runs_in_the_scene(scene_runs):
    swaps = [run.stats.acceptance()["leg_wall_swap"] for run in scene_runs.values()]
    assert max(swaps) > 0, swaps


def test_proposal_spreads_follow_the_models_noise():
    settings = FusedSettings()
    paper = fused_config(settings, ModelParams.paper())
    noisy = fused_config(settings, ModelParams.paper(sigma_r=0.5, sigma_theta=math.pi / 8))
    assert paper == fused_config(settings)  # the paper's spreads: the tuned proposals
    np.testing.assert_allclose(noisy.base.scales.walk_leg_xy, 2.5 * paper.base.scales.walk_leg_xy)
    np.testing.assert_allclose(noisy.base.scales.birth_theta, 4 * paper.base.scales.birth_theta)
    np.testing.assert_allclose(noisy.wall_walk_xy, 2.5 * paper.wall_walk_xy)


def _legs_near(run, point, radius=0.5):
    s = jax.tree.map(np.asarray, run.samples)
    near = s.leg_active & (np.linalg.norm(s.leg_pose[..., :2] - np.asarray(point), axis=-1) < radius)
    return near[s.leg_active.shape[0] // 2:].any(-1)  # [N, C] after burn-in


def _cold_states(run):
    """The run's final beta = 1 states ``[C, ...]`` (NumPy): rung 0 of the rung-ordered states."""
    return jax.tree.map(lambda x: np.asarray(x)[:run.state_of_rung.shape[1]], F.rung_ordered_states(run))


def _legs_near_final(run, point, radius=0.5):
    board = _cold_states(run).board
    return (board.leg_active & (np.linalg.norm(board.leg_pose[..., :2] - np.asarray(point), axis=-1) < radius)).any(-1)


def _walls_near(run, point, radius=0.8):
    states = _cold_states(run)
    return (states.wall_active & (np.linalg.norm(states.wall_pose[..., :2] - np.asarray(point), axis=-1) < radius)).any(-1)


def test_a_wall_contact_is_explained_by_a_wall_not_a_table(scene_runs):
    # Sixteen reports along 4.5 dm of wall: the chains hold wall pieces there and almost
    # never a table with a leg on them (orphan legs and wall pieces remain rival
    # explanations of short stretches; a table may stand on the lone leg at (5, 5)).
    run = scene_runs["unswept"]
    s = jax.tree.map(lambda x: np.asarray(x)[np.asarray(x).shape[0] // 2:], run.samples)
    wall_reports = np.stack([np.linspace(-1.5, 3.0, 16), np.zeros(16)], -1)
    on_wall = np.linalg.norm(s.leg_pose[..., None, :2] - wall_reports, axis=-1).min(-1) < 0.5  # [N, C, M]
    parent = np.clip(s.leg_parent, 0, None)
    child = s.leg_active & (s.leg_parent >= 0) & np.take_along_axis(s.table_active, parent, -1)
    assert (child & on_wall).any(-1).mean() < 0.1
    assert _walls_near(run, (0.75, 0.0), 2.5).all()


def _explained(run, shapelets=slice(16, 18)):
    """How much more than the null cause explains the leg's two reports, in the final
    beta = 1 states: ``cause sum / c_S`` per state and report."""
    return _cold_states(run).cause_sums[:, shapelets] / PARAMS.c_S


def test_swept_free_space_removes_a_leg_hypothesis(scene_runs):
    # Unswept, the two reports at (5, 5.25) are explained by a leg (or a wall piece);
    # swept through, a leg there pays 10 nats and the reports are left to the null
    # cause (a piece may float half a dm off them, explaining them weakly).
    # In every final beta = 1 state a leg or a wall piece stands at the reports: the
    # per-state check, not a fraction over a short run's draws, which would move with
    # the random stream.
    unswept = scene_runs["unswept"]
    assert (_legs_near_final(unswept, (5.0, 5.0), 0.8) | _walls_near(unswept, (5.0, 5.25))).all()
    assert np.all(_explained(unswept) > 10)
    assert _legs_near(scene_runs["swept"], (5.0, 5.0)).mean() < 0.1
    assert np.all(_explained(scene_runs["swept"]) < 2)


def test_summary_of_the_scene_run(scene_runs):
    settings = FusedSettings(max_tables=2, max_legs=8, max_walls=12, num_rungs=2, num_chains=2)
    _, diagnostics = summarise(scene_runs["unswept"], settings)
    assert set(diagnostics) >= {"rhat_num_tables", "swap_rates", "acceptance", "capacity_overflow", "draws"}
    stats = scene_runs["unswept"].stats
    assert (diagnostics["capacity_overflow"], diagnostics["capacity_overflow_beta1"]) == (stats.overflow,
                                                                                        stats.overflow_beta1)
    assert diagnostics["draws"] == 30 * 2  # the second half of 60 records, two ladders
    assert len(diagnostics["swap_rates"]) == 1 and 0 <= diagnostics["swap_rates"][0] <= 1


def test_summary_clusters_tables_across_samples(scene_runs):
    # Eight draws (4 records x 2 chains after burn-in). Table A is in every draw, in
    # either slot and at either half-turn copy of its heading; table B in three.
    N, C, K, M = 8, 2, 3, 4
    table_pose = np.zeros((N, C, K, 3))
    table_active = np.zeros((N, C, K), bool)
    leg_pose = np.zeros((N, C, M, 3))
    leg_parent = np.full((N, C, M), -1, np.int32)
    leg_corner = np.full((N, C, M), -1, np.int32)
    leg_active = np.zeros((N, C, M), bool)
    wobble = np.array([-0.02, 0.02])
    for n in range(4, N):
        for c in range(C):
            slot = (n + c) % 2
            heading = 0.3 + wobble[c] + (math.pi if n % 2 else 0.0)  # the other copy: wrapped by the summary
            table_pose[n, c, slot] = [10.0 + wobble[c], 5.0, wrap(heading)]
            table_active[n, c, slot] = True
            leg_pose[n, c, 0] = [12.0, 7.0, 0.3]
            # One leg, at corner 1 of the first copy: corner 3 of the copy turned by a half turn.
            leg_parent[n, c, 0], leg_corner[n, c, 0], leg_active[n, c, 0] = slot, 3 if n % 2 else 1, True
            if (n, c) in ((4, 0), (5, 1), (6, 0)):
                table_pose[n, c, 2] = [20.0, 20.0, 0.0]
                table_active[n, c, 2] = True
                leg_pose[n, c, 1] = [22.0, 21.0, 0.0]  # table B's leg, at corner 0
                leg_parent[n, c, 1], leg_corner[n, c, 1], leg_active[n, c, 1] = 2, 0, True
    # Lone legs: on table A's leg in two draws (copies of it, not posts); at table B's
    # leg in a draw that holds B (a copy) and in two that do not (a post there); and
    # alone in three draws (a post).
    for n, c, x, y in ((4, 0, 12.05, 7.0), (7, 1, 12.0, 6.95), (4, 0, 22.0, 21.05), (7, 0, 22.0, 21.0),
                       (7, 1, 22.05, 21.0), (4, 1, 25.0, 25.0), (5, 0, 25.0, 25.0), (6, 1, 25.1, 25.0)):
        slot = 3 if leg_active[n, c, 2] else 2
        leg_pose[n, c, slot], leg_active[n, c, slot] = [x, y, 0.0], True
    table_size = np.broadcast_to(np.asarray(PARAMS.table_size), (N, C, K, 3))
    samples = F.FusedSamples(*map(jnp.asarray, (table_pose, table_active, table_size, leg_pose,
                                                np.full(leg_active.shape, float(PARAMS.leg_width)), leg_parent,
                                                leg_corner, leg_active,
                                                np.zeros((N, 1, C)), table_active.sum(-1)[:, None, :].astype(np.int32),
                                                leg_active.sum(-1)[:, None, :].astype(np.int32),
                                                np.zeros((N, 1, C), np.int32))))
    run = F.FusedRun(scene_runs["unswept"].states, scene_runs["unswept"].state_of_rung, samples,
                     scene_runs["unswept"].stats)
    tables, diagnostics = summarise(run, FusedSettings(burn_in=0.5))
    assert diagnostics["draws"] == 8
    assert [t["existence"] for t in tables] == [1.0, 3 / 8]
    a = tables[0]
    np.testing.assert_allclose(a["pose"], [10.0, 5.0, 0.3], atol=1e-12)
    cov = np.asarray(a["covariance"])
    np.testing.assert_allclose(cov[0, 0], np.var(np.repeat(wobble, 4), ddof=1), rtol=1e-6)
    np.testing.assert_allclose(cov[2, 2], cov[0, 0], rtol=1e-6)  # headings unwrapped across the copies
    assert a["legs"] == [{"corner": 1, "existence": 1.0, "pose": [12.0, 7.0, pytest.approx(0.3)]}]
    assert tables[1]["legs"] == [{"corner": 0, "existence": 1.0, "pose": [22.0, 21.0, 0.0]}]
    assert tables[1]["samples"] == 3
    # A lone leg within a leg width of a held leg of its own draw is that leg twice.
    posts = summarise_posts(run, FusedSettings(burn_in=0.5))
    assert [(p["existence"], p["samples"]) for p in posts] == [(3 / 8, 3), (2 / 8, 2)]
    np.testing.assert_allclose(posts[0]["pose"][:2], [(25.0 + 25.0 + 25.1) / 3, 25.0], atol=1e-6)
    np.testing.assert_allclose(posts[1]["pose"][:2], [22.025, 21.0], atol=1e-6)


def test_a_lone_leg_in_a_gap_of_a_wall_is_wall_and_one_in_front_a_post():
    model, width = ArenaModel(PARAMS), float(PARAMS.leg_width)
    # Two pieces of a bottom wall (faces at y = 0, facing +y), a gap of 2.6 dm between them.
    pieces = np.array([[5.0, 0.0, math.pi / 2], [8.8, 0.0, math.pi / 2]])
    continues = lambda x, y, p=pieces: _continues_a_wall(np.array([x, y]), p, model, width)  # noqa: E731
    assert continues(7.0, -0.25)  # its face on the wall's line, in the gap
    assert continues(5.7, -0.9)  # less than two leg widths behind
    assert not continues(7.0, 0.3)  # standing against the wall: a post
    assert not continues(7.0, 0.1)  # in front of the line
    assert not continues(7.0, -1.1)  # two leg widths and more behind
    # Beyond one piece's end, as far as WALL_GAP_PIECES pieces along its line.
    reach = (0.5 + WALL_GAP_PIECES) * model.wall_length
    assert continues(5.0 - reach + 0.05, -0.25, pieces[:1]) and not continues(5.0 - reach - 0.05, -0.25, pieces[:1])


def test_leader_clusters_equal_recounting_every_round():
    # The summary's clusters, with counts kept up to date block by block, are the ones
    # a full recount of the remaining poses' neighbours gives before every cluster.
    rng = np.random.default_rng(0)
    centres = rng.uniform(-10, 10, (8, 3))
    points = np.concatenate([centres[rng.integers(0, 8, 600)] + rng.normal(0, [0.4, 0.4, 0.2], (600, 3)),
                             rng.uniform(-10, 10, (60, 3)), np.repeat(centres[:1], 5, 0)])
    # Exact copies scattered through the order, as a chain that kept a table gives them.
    points = np.concatenate([points, points[rng.integers(0, len(points), 400)]])[rng.permutation(len(points) + 400)]
    remaining, expected = np.ones(len(points), bool), []
    while remaining.any():
        idx = np.flatnonzero(remaining)
        p = points[idx]
        close = (np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1) < 1.0) & (
            heading_error(p[:, None, 2], p[None, :, 2]) < 0.25)
        members = idx[close[np.argmax(close.sum(1))]]
        remaining[members] = False
        expected.append(members)
    got = _leader_clusters(points, 1.0, 0.25, block=64)
    assert len(got) == len(expected) > 8
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)
    # Clusters only as large as a map lists: the same clusters, cut where the first one
    # falls short (the sizes never grow from one cluster to the next).
    kept = _leader_clusters(points, 1.0, 0.25, block=64, keep=lambda n: n >= 40)
    assert 0 < len(kept) < len(got) and all(len(c) >= 40 for c in kept) and len(got[len(kept)]) < 40
    assert [len(c) for c in got] == sorted((len(c) for c in got), reverse=True)
    for a, b in zip(kept, got):
        np.testing.assert_array_equal(a, b)
    assert _leader_clusters(np.zeros((0, 3)), 1.0, 0.25) == []
    # A square (a chair) near the end of its quarter-turn range: its samples land on both
    # sides of it (0.74 and 0.74 - pi/2), and are one chair; two rectangles so turned are not one.
    rng = np.random.default_rng(1)
    chair = np.column_stack([rng.normal(5.0, 0.02, (40, 2)), 0.74 + rng.normal(0, 0.02, 40)])
    chair[::3, 2] -= math.pi / 2
    assert len(_leader_clusters(chair, 1.0, 0.25, square=np.ones(40, bool))) == 1
    assert len(_leader_clusters(chair, 1.0, 0.25)) == 2


def wrap(angle):
    return (angle + math.pi) % (2 * math.pi) - math.pi


def test_settings_follow_the_device():
    # A CPU keeps the defaults; an accelerator has more rungs from 1 to the same
    # beta_min, and a field that is given wins.
    assert FusedSettings.for_device("cpu", table_sizes=None) == FusedSettings(table_sizes=None)
    gpu = FusedSettings.for_device("gpu", table_sizes=None)
    assert gpu.num_rungs == ACCELERATOR_RUNGS > FusedSettings().num_rungs
    assert dataclasses.replace(gpu, num_rungs=FusedSettings().num_rungs) == FusedSettings(table_sizes=None)
    assert FusedSettings.for_device("gpu", num_rungs=8).num_rungs == 8
    assert (FusedSettings.for_device() == FusedSettings()) == (jax.default_backend() == "cpu")  # None: this backend
    with pytest.raises(ValueError, match="platform must be 'cpu', 'gpu' or 'tpu', got 'cuda'"):
        FusedSettings.for_device("cuda")


def test_run_fused_checks_its_arguments(scene_runs):
    run = scene_runs["unswept"]
    model, data = _scene()
    problem = F.FusedProblem(model, data)
    with pytest.raises(ValueError, match="ladder"):
        F.run_fused(jax.random.key(0), problem, run.states, jnp.array([1.0, 1.5]), 2, 2)
    with pytest.raises(ValueError, match="thin"):
        F.run_fused(jax.random.key(0), problem, run.states, jnp.array([1.0, 0.5]), 2, 0)
    with pytest.raises(ValueError, match="rungs"):
        F.run_fused(jax.random.key(0), problem, run.states, jnp.array([1.0, 0.7, 0.5]), 2, 2)
    with pytest.raises(ValueError, match="beta_min"):
        FusedSettings(beta_min=0.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "rotated", "against_wall", "leg_width_apart", "single", "empty", "twelve",
                                  "post_against_wall"])
def test_fused_map_on_arenas(name, tmp_path):
    arena = {"paper": paper_arena(),
             "rotated": Arena(((8.0, 8.0, 0.7), (20.0, 9.0, -1.2), (14.0, 21.0, 1.5))),
             "against_wall": Arena(((3.6, 10.0, math.pi / 2), (18.0, 18.0, 0.3))),
             # Facing legs 13 and 14 dm along x: their squares 0.5 dm (a leg width) apart.
             "leg_width_apart": Arena(((10.0, 15.0, 0.0), (17.0, 15.0, 0.0))),
             "single": Arena(((15.0, 15.0, 0.5),)), "empty": Arena(()),
             "twelve": random_arena(0, 12, 36, 36),
             # A post 0.05 dm from the left wall, its back face beside the wall's line.
             "post_against_wall": Arena(((15.0, 15.0, 0.5),), posts=((0.3, 12.0, 0.0),))}[name]
    result = run_fused_mapping(arena, "realistic", 0, FusedSettings())
    m = result.metrics
    assert m["tables_outside_walls"] == 0
    # Every confident post is a true one (none where a wall's pieces leave a gap).
    assert m["map_posts"] == m["posts_found"] == len(arena.posts), result.posts
    if arena.tables:
        assert m["f1"] >= 0.95 and m["centre_error"] < 0.1
    else:
        assert m["map_tables"] == 0 and m["f1"] == 1.0
    write_json(tmp_path / "metrics.json", score_fused(result))  # strict JSON: undefined scores are null
    write_json(tmp_path / "map.json", result.to_json())



def test_rounds_go_on_while_agreeing_chains_still_find_tables():
    # Four ladders that agree at every record (R-hat 1) but have gained a table from one
    # round to the next are still climbing: only a flat count may stop the run.
    settings = FusedSettings(num_samples=10, min_rounds=2, max_rounds=4)

    def ladders(counts):  # [N] shared by every one of 4 ladders -> [N, 4]
        return np.repeat(np.asarray(counts)[:, None], 4, 1)

    assert stop_reason(ladders([3] * 10 + [4] * 10), settings) is None
    assert stop_reason(ladders([4] * 20), settings) == "mixed"
    assert stop_reason(ladders([4] * 10), settings) is None  # fewer than min_rounds
    assert stop_reason(ladders([3] * 30 + [4] * 10), settings) == "max_rounds"
    disagreeing = np.stack([np.full(20, 2), np.full(20, 4), np.full(20, 2), np.full(20, 4)], 1)
    assert stop_reason(disagreeing, settings) is None  # flat, but the ladders disagree
    with pytest.raises(ValueError, match="max_count_drift"):
        FusedSettings(max_count_drift=-1.0)


def _records_of_tables(tables_of_record, max_tables=3):
    """Samples of two chains that both hold, at record ``n``, the tables (poses)
    ``tables_of_record[n]``: no legs."""
    N, C, K = len(tables_of_record), 2, max_tables
    table_pose, table_active = np.zeros((N, C, K, 3)), np.zeros((N, C, K), bool)
    for n, poses in enumerate(tables_of_record):
        table_pose[n, :, :len(poses)], table_active[n, :, :len(poses)] = poses, True
    no_legs = np.zeros((N, C, 1), np.int32)
    counts = lambda x: x.sum(-1)[:, None, :].astype(np.int32)  # noqa: E731
    return F.FusedSamples(*map(jnp.asarray, (table_pose, table_active,
                                            np.broadcast_to(np.asarray(PARAMS.table_size), (N, C, K, 3)),
                                            np.zeros((N, C, 1, 3)), np.ones((N, C, 1)), no_legs - 1, no_legs - 1,
                                            no_legs.astype(bool), np.zeros((N, 1, C)), counts(table_active),
                                            np.zeros((N, 1, C), np.int32), np.zeros((N, 1, C), np.int32))))


def test_rounds_go_on_until_the_confident_tables_hold_still():
    # Rounds of 4 records; each map keeps the second half of its records.
    settings = FusedSettings(num_samples=4, min_rounds=2, max_rounds=8)
    a, b = [10.0, 5.0, 0.3], [20.0, 20.0, 0.0]
    assert map_held_still(_records_of_tables([[a]] * 8), settings)
    # The same table turned by a half turn is the same table.
    assert map_held_still(_records_of_tables([[a]] * 4 + [[[10.05, 5.0, 0.3 - math.pi]]] * 4), settings)
    # A table found in the last round: the map one round before (records 2-3) lacks it.
    assert not map_held_still(_records_of_tables([[a]] * 4 + [[a, b]] * 4), settings)
    # As many tables, but one moved by 2 dm: no match.
    assert not map_held_still(_records_of_tables([[a, b]] * 4 + [[[12.0, 5.0, 0.3], b]] * 4), settings)
    # A table held in under half the draws is not confident: its coming and going is no change.
    flicker = [[a, b] if n % 4 == 0 else [a] for n in range(8)]
    assert map_held_still(_records_of_tables(flicker), settings)

    asked = []
    answer = lambda value: lambda: asked.append(value) or value  # noqa: E731
    agreeing = np.ones((8, 4))
    assert stop_reason(agreeing, settings, answer(False)) is None
    assert stop_reason(agreeing, settings, answer(True)) == "mixed"
    assert stop_reason(agreeing, dataclasses.replace(settings, hold_still=False), answer(False)) == "mixed"
    disagreeing = np.stack([np.full(8, 2), np.full(8, 4)] * 2, 1)
    assert stop_reason(disagreeing, settings, answer(True)) is None
    assert stop_reason(np.ones((32, 4)), settings, answer(False)) == "max_rounds"
    assert asked == [False, True]  # only where the count's rule passed, and hold_still is on


def test_ablation_summarises_resumable_sweeps(tmp_path, monkeypatch):
    from tactile_bb import ablation

    calls = []

    class Result:
        def __init__(self, metrics):
            self.metrics = metrics

    def fake_run(arena, noise, seed, settings):
        calls.append((type(settings).__name__, noise, seed))
        f1 = 0.5 if type(settings).__name__ == "MappingSettings" else 0.9 + 0.05 * seed
        return Result({"precision": f1, "recall": f1, "f1": f1, "centre_error": None if seed == 0 else 0.1,
                       "phantoms": seed, "phantoms_near_walls": 0, "map_tables": 6, "runtime_s": 1.0})

    monkeypatch.setattr(ablation, "_run", fake_run)
    rows = ablation.run_ablation(2, tmp_path, noises=("realistic",), modes=("paper", "all"), progress=False)
    assert len(calls) == 6  # two modes x three arenas (the paper's and two random ones)
    by_mode = {r["mode"]: r for r in rows}
    assert by_mode["paper"]["f1"]["mean"] == 0.5
    np.testing.assert_allclose(by_mode["all"]["f1"]["mean"], 0.95)
    np.testing.assert_allclose(by_mode["all"]["f1"]["std"], np.std([0.9, 0.95, 1.0]))
    assert by_mode["all"]["centre_error"]["defined"] == 2  # undefined scores are left out, and counted
    assert (tmp_path / "ablation.json").exists() and (tmp_path / "all" / "sweep.csv").exists()
    ablation.run_ablation(2, tmp_path, noises=("realistic",), modes=("paper", "all"), progress=False)
    assert len(calls) == 6  # resumed: nothing recomputed
    with pytest.raises(ValueError, match="modes"):
        ablation.run_ablation(1, tmp_path, modes=("walls_only",))


def test_ablation_modes_are_the_devices_defaults_with_one_change():
    from tactile_bb.ablation import MODES, mode_settings
    from tactile_bb.mapping import MappingSettings
    from tactile_bb.mapping.fused import ACCELERATOR_RUNGS

    assert mode_settings("paper") == MappingSettings()
    assert mode_settings("all", "cpu") == FusedSettings()
    assert mode_settings("no_walls", "cpu") == FusedSettings(walls=False)
    assert mode_settings("told_sizes", "gpu") == FusedSettings.for_device("gpu", table_sizes=None)
    # On a card every fused mode has the card's ladder, so the modes differ in their change alone.
    assert {mode_settings(m, "gpu").num_rungs for m in MODES if m != "paper"} == {ACCELERATOR_RUNGS}
    with pytest.raises(ValueError, match="mode: unknown 'walls_only'"):
        mode_settings("walls_only")


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_incremental_map_equals_the_batch_map_in_distribution():
    # The map after the last of two warm-started updates (half the trajectory, then all
    # of it) against one batch run, over three seeds: the same scores within their spread.
    from tactile_bb.mapping.fused import FusedMapper

    batch, incremental = [], []
    for seed in range(3):
        batch.append(run_fused_mapping(paper_arena(), "realistic", seed, FusedSettings()).metrics)
        mapper = FusedMapper(paper_arena(), "realistic", seed, FusedSettings())
        for upto in (200, 400):
            mapper.update(upto)
        incremental.append(mapper.result().metrics)
    for score in ("f1", "centre_error"):
        a = np.array([m[score] for m in batch])
        b = np.array([m[score] for m in incremental])
        spread = max(a.std() + b.std(), 0.02 if score == "f1" else 0.01)
        assert abs(a.mean() - b.mean()) <= 2 * spread, (score, a, b)


def test_arena_data_bins_in_index_order_and_keeps_its_reports():
    # Every cell lists its shapelets in index order, the first ``capacity`` of them (the
    # rest are counted as overflow, with those off the grid); data for another mask
    # over the same reports keeps their device arrays and equals data built afresh.
    rng = np.random.default_rng(0)
    xy, theta = rng.normal(2.0, 2.5, (500, 2)), rng.uniform(-np.pi, np.pi, 500)
    mask = rng.uniform(size=500) < 0.7
    free = rasterise_free_space(np.zeros((0, 2)), np.zeros((0, 2)), DOMAIN)
    data, overflow = arena_data(xy, theta, mask, free, DOMAIN, 1.0, capacity=3)
    cells = np.asarray(data.grid.cells)
    ij = np.floor((xy - np.asarray(data.grid.origin)) / 1.0).astype(int)
    inside = mask & (ij >= 0).all(-1) & (ij < np.array(cells.shape[:2])).all(-1)
    want, kept = np.full(cells.shape, -1), 0
    for s in np.flatnonzero(inside):
        slots = want[ij[s, 0], ij[s, 1]]
        if (slots < 0).any():
            slots[np.flatnonzero(slots < 0)[0]] = s
            kept += 1
    np.testing.assert_array_equal(cells, want)
    assert overflow == mask.sum() - kept and kept < inside.sum() < mask.sum()
    again, _ = arena_data(xy, theta, ~mask, free, DOMAIN, 1.0, capacity=3, base=data.shapelets)
    fresh, _ = arena_data(xy, theta, ~mask, free, DOMAIN, 1.0, capacity=3)
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(fresh), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert again.shapelets.xy is data.shapelets.xy
    with pytest.raises(ValueError, match="base"):
        arena_data(xy[:10], theta[:10], mask[:10], free, DOMAIN, 1.0, base=data.shapelets)


def test_the_raster_marks_exactly_the_cells_of_its_sample_points():
    # The definition, point by point: every segment sampled at the longest one's
    # quarter-cell spacing, a cell free where a sample falls. Segments off the
    # raster, across its edge, of zero length, and a Fortran-ordered ``into``.
    rng = np.random.default_rng(3)
    start = rng.uniform(-2.0, 12.0, (3000, 2))
    end = start + rng.normal(0.0, 0.8, (3000, 2)) * (rng.uniform(size=(3000, 1)) > 0.1)
    resolution = 0.05
    want = np.zeros(np.asarray(rasterise_free_space(start[:0], end[:0], DOMAIN, resolution).free).shape, bool)
    steps = int(np.ceil(np.linalg.norm(end - start, axis=-1).max() / (resolution / 4))) + 1
    points = (start[:, None] + np.linspace(0.0, 1.0, steps)[None, :, None] * (end - start)[:, None]).reshape(-1, 2)
    ij = np.floor((points - np.asarray(DOMAIN)[[0, 2]]) / resolution).astype(int)
    on = (ij >= 0).all(1) & (ij < want.shape).all(1)
    want[ij[on, 0], ij[on, 1]] = True
    assert 0 < want.sum() < want.size and not on.all()
    np.testing.assert_array_equal(np.asarray(rasterise_free_space(start, end, DOMAIN, resolution).free), want)
    # Grown in two calls (each samples at its own longest segment's spacing): the
    # union of the two rasters, marked in place whatever ``into``'s memory order.
    halves = [np.asarray(rasterise_free_space(start[part], end[part], DOMAIN, resolution).free)
              for part in (slice(0, 1500), slice(1500, None))]
    into = np.zeros(want.shape, bool, order="F")
    rasterise_free_space(start[:1500], end[:1500], DOMAIN, resolution, into=into)
    grown = rasterise_free_space(start[1500:], end[1500:], DOMAIN, resolution, into=into)
    np.testing.assert_array_equal(into, halves[0] | halves[1])
    np.testing.assert_array_equal(np.asarray(grown.free), into)


def test_a_raster_grown_in_place_leaves_the_ones_sent_before_alone():
    host = np.array(rasterise_free_space(np.zeros((0, 2)), np.zeros((0, 2)), DOMAIN).free)
    first = rasterise_free_space(np.array([[0.0, 0.0]]), np.array([[2.0, 0.0]]), DOMAIN, into=host)
    before = np.array(first.free)
    second = rasterise_free_space(np.array([[0.0, 4.0]]), np.array([[2.0, 4.0]]), DOMAIN, into=host)
    np.testing.assert_array_equal(np.asarray(first.free), before)  # not aliased by the host raster
    np.testing.assert_array_equal(np.asarray(second.free), host)
    assert np.asarray(second.free).sum() > before.sum() > 0
    with pytest.raises(ValueError, match="into"):
        rasterise_free_space(np.zeros((0, 2)), np.zeros((0, 2)), DOMAIN, into=np.zeros((3, 3), bool))


def test_the_mappers_free_space_follows_the_poses_it_is_given():
    # Grown pose by pose, shrunk, and grown and shrunk at once: always the raster of
    # exactly the poses given (a forgotten pose's sweeps must not linger).
    from tactile_bb.mapping.fused import FusedMapper, free_space

    mapper = FusedMapper(random_arena(1, 2, width=20, height=20), "realistic", 0, FusedSettings.fast(grid=(3, 3, 2)))
    count = mapper.poses.shape[0]
    rng = np.random.default_rng(0)
    masks = [np.arange(count) < 3, np.arange(count) < 7, np.arange(count) == 5]
    masks.append(rng.uniform(size=count) < 0.5)
    masks.append(~masks[-1])
    for visited in masks:
        got = mapper.free_space_of(visited).free
        want = free_space(mapper.contacts, mapper.poses, mapper.robot, mapper.domain, which=np.flatnonzero(visited)).free
        np.testing.assert_array_equal(got, want)
    assert np.asarray(got).any() and not np.array_equal(got, free_space(
        mapper.contacts, mapper.poses, mapper.robot, mapper.domain, which=np.arange(count)).free)
    with pytest.raises(ValueError, match="visited"):
        mapper.free_space_of(np.zeros(count, bool))


def test_blocks_of_the_ladders_give_the_run_of_all_of_them(driver_run, monkeypatch):
    # What the processes of a job do: each runs a block of the ladders, drawing what
    # those ladders draw in a run of all of them; gathered, the blocks are that run.
    from tactile_bb.distributed import Share
    from tactile_bb.mapping import ladders

    problem, config, empty, _, run = driver_run
    states = F.initial_states(problem, empty, 2, 1, config)
    blocks = [F.run_fused(jax.random.key(1), problem, states, geometric_ladder(2, 0.5), 60, 20, config=config,
                          first_ladder=c, num_ladders=2) for c in range(2)]
    stacked = jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *blocks)
    monkeypatch.setattr(ladders, "_allgather", lambda tree: stacked)
    for index in range(2):
        whole = ladders.gathered_run(blocks[index], Share(index, 2))
        assert jax.tree.structure(whole) == jax.tree.structure(run)
        for got, want in zip(jax.tree.leaves(whole), jax.tree.leaves(run)):
            got, want = np.asarray(got), np.asarray(want)
            assert got.shape == want.shape and got.dtype == want.dtype
            if np.issubdtype(want.dtype, np.floating):
                # A batch of another width may associate a sum otherwise: the running
                # log-joints differ in their last bits (1e-14 measured), nothing else.
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
            else:  # every structure, parent, corner and count exactly
                np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="block"):
        F.run_fused(jax.random.key(1), problem, states, geometric_ladder(2, 0.5), 60, 20, config=config,
                    first_ladder=2, num_ladders=2)
    with pytest.raises(ValueError, match="do not divide over 3 processes"):
        ladders.block_of(Share(0, 3), 4)
