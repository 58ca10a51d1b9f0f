"""Exploration: occupancy grids, the paper's entropy change and its correction, the
information of a whisk, the pose graph and the closed loop."""

import math
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactile_bb.exploration.information import outcome_entropy, predicted_touches, unseen_areas, whisk_information
from tactile_bb.exploration.loop import POLICIES, Explorer, ExploreSettings, PoseGraph, blocked_poses, poses_to_reach
from tactile_bb.exploration.occupancy import (binary_entropy, expected_entropy_reduction, foveal_cells, leg_occupancy,
                                              leg_present, paper_entropy_change, table_occupancy)
from tactile_bb.geometry import rect_corners
from tactile_bb.models.arena import rasterise_free_space
from tactile_bb.sim.arena import Arena, box_walls, pose_grid
from tactile_bb.sim.contacts import Robot


def test_occupancy_of_one_table_matches_its_area():
    cells = foveal_cells(jnp.array([10.0, 10.0]), 6.0, 0.05)
    pose = jnp.array([[[10.3, 9.8, 0.4]]])
    occupied = table_occupancy(cells, pose, jnp.array([[True]]), (6.0, 4.0), 0.5)
    area = float(jnp.sum(occupied)) * 0.05**2
    # Cells on the edge are counted whole or not at all: the error is at most the
    # perimeter times a cell's half-diagonal.
    assert abs(area - 6.5 * 4.5) <= 2 * (6.5 + 4.5) * 0.05 * math.sqrt(2) / 2
    assert float(jnp.sum(table_occupancy(cells, pose, jnp.array([[False]]), (6.0, 4.0), 0.5))) == 0
    legs = jnp.concatenate([rect_corners(pose[0, 0], 6.0, 4.0), jnp.full((4, 1), 0.4)], -1)[None]
    leg_area = float(jnp.sum(leg_occupancy(cells, legs, jnp.ones((1, 4), bool), 0.5))) * 0.05**2
    assert abs(leg_area - 4 * 0.25) <= 4 * 4 * 0.5 * 0.05 * math.sqrt(2) / 2


def _toy(n_present: int, n_absent: int, grid: int = 50):
    """Samples of two rival tables: with the candidate's leg every sample holds table
    A (cells 0-9), without it table B (cells 5-19); cells 20+ are background."""
    occupied = np.zeros((n_present + n_absent, grid), bool)
    occupied[:n_present, 0:10] = True
    occupied[n_present:, 5:20] = True
    state = np.zeros((n_present + n_absent, 2), bool)
    state[:n_present, 0] = True  # candidate 0: the leg that tells A from B
    state[::2, 1] = True  # candidate 1: a leg state independent of the tables
    return jnp.asarray(occupied), jnp.asarray(state)


def test_corrected_estimate_has_the_known_answer_and_no_background_bias():
    for n_present, n_absent in ((10, 30), (30, 10), (5, 5)):
        occupied, state = _toy(n_present, n_absent)
        p = n_present / (n_present + n_absent)
        # Cells in exactly one of A, B (5 + 10) are occupied with probability p or 1 - p
        # and known once the leg is: the information is their entropy; shared and
        # background cells give none.
        expected = 15 * float(binary_entropy(p))
        gain = expected_entropy_reduction(occupied, state)
        np.testing.assert_allclose(float(gain[0]), expected, rtol=1e-5)
        # A leg state independent of the tables tells nothing.
        if n_present % 2 == 0 and n_absent % 2 == 0:
            assert abs(float(gain[1])) < 1e-5
        # A sampler that visits every state k times as often changes nothing.
        doubled = expected_entropy_reduction(jnp.repeat(occupied, 3, 0), jnp.repeat(state, 3, 0))
        np.testing.assert_allclose(np.asarray(doubled), np.asarray(gain), atol=1e-5)


def test_paper_estimate_is_dominated_by_the_background():
    occupied, state = _toy(10, 30)
    change = paper_entropy_change(occupied, state)
    # Its background cells alone (30 of them, never occupied) differ by the number of
    # samples in each state: H(1 / 12) - H(1 / 32) per cell.
    background = 30 * float(binary_entropy(1 / 12) - binary_entropy(1 / 32))
    assert background > 0.5 * abs(float(change[0]))
    # It moves with the visit counts, which the posterior does not.
    tripled = paper_entropy_change(jnp.repeat(occupied, 3, 0), jnp.repeat(state, 3, 0))
    assert abs(float(tripled[0]) - float(change[0])) > 0.5
    # A leg state that changes no table still scores when its states' counts differ.
    uneven = jnp.asarray(np.arange(40) < 10)[:, None]
    same_tables = jnp.asarray(np.tile(np.arange(50) < 10, (40, 1)))
    assert abs(float(paper_entropy_change(same_tables, uneven)[0])) > 1.0
    assert abs(float(expected_entropy_reduction(same_tables, uneven)[0])) < 1e-5


def test_leg_state_of_candidate_cells():
    legs = jnp.array([[[1.0, 1.0, 0.0], [5.0, 5.0, 0.0]]])
    present = leg_present(jnp.array([[0.0, 0.0], [5.5, 5.0], [9.0, 9.0]]), legs, jnp.array([[True, False]]), 2.0)
    np.testing.assert_array_equal(np.asarray(present), [[True, False, False]])


ROBOT = Robot()
# Compiled, as the loop runs them: op by op they compile one small program per op.
predicted_touches = jax.jit(predicted_touches, static_argnums=0)
unseen_areas = jax.jit(unseen_areas, static_argnums=(0, 4))


def test_whisk_information_of_an_uncertain_leg():
    pose = jnp.array([[10.0, 10.0, 0.0]])
    leg = jnp.array([10.0 + ROBOT.radius + 0.7, 10.0, 0.0])  # in front of the middle whiskers
    legs = jnp.stack([jnp.stack([leg]), jnp.stack([leg])])  # [S = 2, M = 1, 3]
    walls = jnp.full((1, 4), 1e4)
    touched = predicted_touches(ROBOT, pose, legs, jnp.array([[True], [False]]), 0.5, walls)
    assert bool(jnp.any(touched[0])) and not bool(jnp.any(touched[1]))
    # Whiskers that touch together are one outcome: log 2 between two equal samples.
    np.testing.assert_allclose(float(outcome_entropy(touched)[0]), math.log(2), rtol=1e-6)
    certain = predicted_touches(ROBOT, pose, legs, jnp.array([[True], [True]]), 0.5, walls)
    assert float(outcome_entropy(certain)[0]) == pytest.approx(0.0, abs=1e-7)
    # Unseen space: all of it unswept, then all of it swept free.
    domain = np.array([0.0, 20.0, 0.0, 20.0])
    nothing = rasterise_free_space(np.zeros((0, 2)), np.zeros((0, 2)), domain)
    area = unseen_areas(ROBOT, pose, nothing, walls)
    sweep_area = 2 * ROBOT.sweep * ((ROBOT.radius + ROBOT.whisker_length) ** 2 - ROBOT.radius**2) / 2
    np.testing.assert_allclose(np.asarray(area), sweep_area, rtol=0.05)
    rows = np.arange(5.0, 15.0, 0.05) + 0.025  # one sweep along every row of cells
    everything = rasterise_free_space(np.stack([np.full_like(rows, 5.0), rows], -1),
                                      np.stack([np.full_like(rows, 15.0), rows], -1), domain)
    assert float(jnp.max(unseen_areas(ROBOT, pose, everything, walls))) == 0.0
    # With nothing seen, the prior adds information; with all seen and the leg
    # certain, there is none to gain.
    assert float(whisk_information(certain, area, 0.03)[0]) > 0.5
    assert float(whisk_information(certain, jnp.zeros_like(area), 0.03)[0]) == pytest.approx(0.0, abs=1e-6)
    # A wall piece between the robot and the leg hides it.
    x = 10.0 + ROBOT.radius + 0.3
    hidden = predicted_touches(ROBOT, pose, legs, jnp.array([[True], [False]]), 0.5, jnp.array([[x, 5.0, x, 15.0]]))
    assert not bool(jnp.any(hidden))


def _two_tables() -> Arena:
    """Two tables centred on poses of the grid (2 + 26 k / 9 dm)."""
    x1, x2, y = 2 + 26 * 3 / 9, 2 + 26 * 7 / 9, 2 + 26 * 5 / 9
    return Arena(tables=((x1, y, 0.0), (x2, y, math.pi / 2)), walls=tuple(map(tuple, box_walls(30, 30))))


def _under_table_any(arena: Arena, points: np.ndarray) -> bool:
    for x, y, theta in arena.tables:
        d = points - [x, y]
        u, v = d @ [math.cos(theta), math.sin(theta)], d @ [-math.sin(theta), math.cos(theta)]
        if np.any((np.abs(u) <= 3.25) & (np.abs(v) <= 2.25)):
            return True
    return False


def _leg_clearance(arena: Arena, points: np.ndarray) -> np.ndarray:
    return np.min(np.linalg.norm(points[:, None, :2] - arena.leg_poses()[None, :, :2], axis=-1), -1)


@pytest.mark.parametrize("table_tops_block", [False, True])
def test_pose_graph_never_enters_or_crosses_a_table(table_tops_block):
    arena = _two_tables()
    poses = pose_grid(arena, 10, 10, 4)
    graph = PoseGraph(arena, poses, ROBOT, step=1, table_tops_block=table_tops_block)
    blocked = blocked_poses(arena, poses, ROBOT, table_tops_block)
    np.testing.assert_array_equal(graph.blocked, blocked)
    assert blocked.any() and not blocked.all()
    # No pose the robot may take has its body over a leg, or, with table tops as
    # obstacles, stands under a table.
    assert np.all(_leg_clearance(arena, poses[~blocked]) >= ROBOT.radius + arena.leg_width / math.sqrt(2))
    for table in arena.tables:  # the pose nearest each table's centre is under it
        under = np.argmin(np.linalg.norm(poses[:, :2] - np.asarray(table[:2]), axis=-1))
        assert blocked[under] == table_tops_block
    visited = np.zeros(len(poses), bool)
    spacing = poses[4, 0] - poses[0, 0]
    clearance = ROBOT.radius + arena.leg_width / math.sqrt(2)
    for current in map(int, np.flatnonzero(~blocked)[::4]):  # one heading per position
        chosen = graph.candidates(current, visited)
        assert len(chosen) and not blocked[chosen].any()
        assert np.all(np.abs(poses[chosen, :2] - poses[current, :2]) <= spacing * 1.001)
        t = np.linspace(0, 1, 50)[None, :, None]
        paths = poses[current, :2] + t * (poses[chosen, None, :2] - poses[current, :2])  # [C, 50, 2]
        assert np.all(_leg_clearance(arena, paths.reshape(-1, 2)) >= clearance - 0.05)
        if table_tops_block:
            assert not _under_table_any(arena, paths.reshape(-1, 2))
    # Every position one can stand at reaches another pose unless all are visited.
    start = int(np.flatnonzero(~blocked)[0])
    visited[~blocked] = True
    assert len(graph.candidates(start, visited)) == 0
    assert graph.step_towards_unvisited(start, visited) is None
    visited[int(np.flatnonzero(~blocked)[-1])] = False
    towards = graph.step_towards_unvisited(start, visited)
    assert towards is not None and not blocked[towards]


def test_frontier_pull_is_the_discounted_value_beyond_the_next_move():
    """One pose of value 1: a position ``d`` moves from it is pulled by
    ``discount^(d - 1)`` (its next move gets one move nearer), 1 within a move, and
    0 where it cannot be reached; a blocked pose's value does not count."""
    arena = _two_tables()
    poses = pose_grid(arena, 10, 10, 4)
    graph = PoseGraph(arena, poses, ROBOT, step=1)
    target = int(np.flatnonzero(~graph.blocked)[37])
    value = np.zeros(len(poses))
    value[target] = 1.0
    pull = graph.frontier_pull(value, 0.5)
    moves = {int(graph.position[target]): 0}  # breadth-first distances to the target's position
    queue = deque(moves)
    while queue:
        i = queue.popleft()
        for j in graph.moves[i]:
            if j not in moves:
                moves[j] = moves[i] + 1
                queue.append(j)
    expected = np.array([0.5 ** max(moves[i] - 1, 0) if i in moves else 0.0 for i in range(len(graph.centres))])
    # Moves are symmetric between free positions, so distances from the target are distances to it.
    free = np.zeros(len(graph.centres), bool)
    free[graph.position[~graph.blocked]] = True
    np.testing.assert_allclose(pull[free], expected[free])
    assert len(moves) > 20 and max(moves.values()) >= 4
    value[np.flatnonzero(graph.blocked)[0]] = 5.0
    np.testing.assert_allclose(graph.frontier_pull(value, 0.5)[free], expected[free])


def test_unexplored_space_is_kept_up_to_date_near_the_robot():
    """The corrected policy's frontier keeps each pose's information from unexplored
    space, recomputing it only near the robot: after whisks along a path it equals the
    value recomputed for every pose, and the path's poses have lost some."""
    from tactile_bb.exploration.loop import FAR, NEAREST_WALLS, _unseen_information

    settings = ExploreSettings.fast()
    explorer = Explorer(_two_tables(), "realistic", 0, settings)
    poses, mapper, graph = explorer.mapper.poses, explorer.mapper, explorer.graph
    assert explorer.max_refresh < len(poses)
    no_walls = jnp.full((NEAREST_WALLS, 4), FAR)
    visited = np.zeros(len(poses), bool)
    current = graph.start(jax.random.key(0))
    for _ in range(4):
        visited[current] = True
        explorer._frontier(current, visited, mapper.free_space_of(visited), no_walls)
        current = int(graph.candidates(current, visited)[-1])
    everyone = []
    for start in range(0, len(poses), explorer.max_refresh):
        chunk = np.arange(start, start + explorer.max_refresh) % len(poses)
        value, _ = _unseen_information(explorer.prediction_robot, jnp.zeros(2), jnp.asarray(poses[chunk]), no_walls,
                                       mapper.free_space_of(visited), settings.leg_density)
        everyone.append(np.asarray(value))
    everyone = np.concatenate(everyone)[: len(poses)]
    np.testing.assert_allclose(explorer._unseen, everyone, rtol=1e-5, atol=1e-6)
    assert np.all(everyone[visited] < everyone.max() - 0.1)  # a whisked pose's own space is explored


def test_corrected_scores_are_the_whisk_information_plus_the_frontier_pull():
    """The ``corrected`` policy's one program (samples after burn-in, the best chain's
    wall pieces, the lone legs at them left out, whisk information, unexplored space
    near the robot) scores what its parts give computed one by one."""
    from tactile_bb.exploration.information import lone_legs_off_walls
    from tactile_bb.exploration.loop import _corrected_scores, _pad

    settings = ExploreSettings.fast()
    explorer = Explorer(_two_tables(), "realistic", 0, settings)
    mapper, graph, poses = explorer.mapper, explorer.graph, explorer.mapper.poses
    current = graph.start(jax.random.key(0))
    visited = np.zeros(len(poses), bool)
    for _ in range(3):
        visited[current] = True
        mapper.update_visited(visited)
        candidates = graph.candidates(current, visited)
        got = explorer.scores("corrected", jax.random.key(1), current, candidates, visited)
        run = mapper.run
        labels, lj = np.asarray(run.state_of_rung), np.asarray(run.states.log_joint)
        rows = labels[0] * labels.shape[1] + np.arange(labels.shape[1])  # the beta = 1 chains
        best = rows[int(np.argmax(lj[rows]))]
        pose, active = np.asarray(run.states.wall_pose[best]), np.asarray(run.states.wall_active[best])
        half = mapper.model.wall_length / 2 * np.stack([-np.sin(pose[:, 2]), np.cos(pose[:, 2])], -1)
        walls = jnp.asarray(np.where(active[:, None], np.concatenate([pose[:, :2] - half, pose[:, :2] + half], -1), 1e4))
        start = int(settings.fused.burn_in * run.samples.table_active.shape[0])
        flat = lambda x: jnp.asarray(np.asarray(x)[start:].reshape((-1,) + x.shape[2:]))
        samples = [flat(x) for x in (run.samples.table_pose, run.samples.table_active, run.samples.leg_pose,
                                     run.samples.leg_active)]
        samples[3] = lone_legs_off_walls(samples[2], samples[3], flat(run.samples.leg_parent), samples[1], walls,
                                         settings.wall_gap)
        params = mapper.params
        information, _ = _corrected_scores(explorer.prediction_robot, jnp.asarray(poses[current, :2]),
                                           jnp.asarray(poses[_pad(candidates, explorer.max_candidates)]), *samples,
                                           (params.table_width, params.table_breadth), params.leg_width, walls,
                                           mapper.data.free, settings.leg_density)
        unseen_before = explorer._unseen.copy()
        pull = explorer._frontier(current, visited, mapper.data.free, walls)  # recomputes the same poses near the robot
        np.testing.assert_allclose(explorer._unseen, unseen_before, rtol=1e-5, atol=1e-6)
        want = np.asarray(information)[: len(candidates)] + settings.frontier_discount * pull[graph.position[candidates]]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        current = int(candidates[int(np.argmax(got))])
    assert np.ptp(got) > 0


def test_poses_to_reach():
    assert poses_to_reach([0.0, 0.5, None, 0.8], 0.8) == 4
    assert poses_to_reach([0.0, 0.5], 0.8) is None


def test_settings_are_checked():
    with pytest.raises(ValueError, match="num_poses"):
        ExploreSettings(num_poses=0)
    with pytest.raises(ValueError, match="hot_beta"):
        ExploreSettings(hot_beta=0.0)
    with pytest.raises(ValueError, match="leg_density"):
        ExploreSettings(leg_density=float("nan"))
    with pytest.raises(ValueError, match="frontier_discount"):
        ExploreSettings(frontier_discount=1.0)
    with pytest.raises(ValueError, match="wall_gap"):
        ExploreSettings(wall_gap=-0.1)


def _check_closed_loop(policies):
    arena = _two_tables()
    explorer = Explorer(arena, "realistic", 0, ExploreSettings.fast(num_poses=6))
    graph = explorer.graph
    for policy in policies:
        out = explorer.run(policy, jax.random.key(1))
        trajectory = out["trajectory"]
        assert len(trajectory) == len(out["f1"]) == 6
        assert len(set(trajectory)) == 6  # moves to unvisited poses while any is in reach
        assert not graph.blocked[trajectory].any()
        for a, b in zip(trajectory, trajectory[1:]):
            assert graph.position[b] in graph.moves[graph.position[a]]
        assert all(f is None or 0 <= f <= 1 for f in out["f1"])
        assert len(out["update_s"]) == len(out["score_s"]) == 5
    assert explorer.run("random", jax.random.key(1))["trajectory"] == explorer.run("random", jax.random.key(1))["trajectory"]
    with pytest.raises(ValueError, match="policy"):
        explorer.run("greedy", jax.random.key(0))


def test_closed_loop():
    _check_closed_loop(("random", "coverage", "corrected"))


@pytest.mark.slow
def test_closed_loop_under_every_policy():
    """The paper's policy too (its high-temperature phase is one more compiled run)."""
    _check_closed_loop(POLICIES)


def test_explore_command_is_resumable(tmp_path, capsys, monkeypatch):
    import json

    from tactile_bb.cli import main

    # Traced programs, as the library runs them: the fast experiment's arena has the
    # shapes of the tests' two-table arena above, so the command reuses their compiled
    # round (the stored programs have tests of their own, in tests/test_exported.py).
    monkeypatch.setenv("TACTILE_BB_EXPORTED", "off")
    argv = ["explore", "--arenas", "1", "--fast", "--poses", "3", "--policies", "random,corrected", "--out", str(tmp_path)]
    assert main(argv) == 0
    summary = json.loads((tmp_path / "explore.json").read_text())  # strict JSON: no NaN
    assert set(summary["policies"]) == {"random", "corrected"}
    assert all(len(v["mean_f1"]) == 3 for v in summary["policies"].values())
    assert (tmp_path / "explore.png").stat().st_size > 0
    runs = sorted(p.name for p in tmp_path.glob("*/runs/*.json"))
    stamps = [p.stat().st_mtime_ns for p in sorted(tmp_path.glob("*/runs/*.json"))]
    assert len(runs) == 2
    assert main(argv) == 0  # every run found done: nothing recomputed
    assert [p.stat().st_mtime_ns for p in sorted(tmp_path.glob("*/runs/*.json"))] == stamps
    assert main(["explore", "--arenas", "0", "--out", str(tmp_path)]) == 2
    assert main(["explore", "--arenas", "1", "--policies", "greedy", "--out", str(tmp_path)]) == 2
    assert "greedy" in capsys.readouterr().err


def test_world_legs_stand_at_every_corner_of_a_sampled_table():
    from tactile_bb.exploration.information import world_legs

    table = jnp.array([[[10.0, 10.0, 0.3], [0.0, 0.0, 0.0]]])
    legs, active = world_legs(table, jnp.array([[True, False]]), jnp.zeros((1, 1, 3)), jnp.array([[False]]), (6.0, 4.0))
    assert legs.shape == (1, 1 + 8, 3)
    np.testing.assert_array_equal(np.asarray(active), [[False] + [True] * 4 + [False] * 4])
    np.testing.assert_allclose(np.asarray(legs[0, 1:5, :2]), np.asarray(rect_corners(table[0, 0], 6.0, 4.0)), atol=1e-6)


def test_lone_legs_against_a_wall_piece_leave_the_worlds():
    from tactile_bb.exploration.information import lone_legs_off_walls

    # Sample 0: a lone leg 0.25 dm behind a piece along x = 0, a lone leg in the open,
    # and a table's child against the piece; sample 1 holds the same legs, their
    # table gone (its child a lone leg now). The second piece is inactive (far away).
    legs = jnp.array([[[-0.25, 5.0, 0.0], [8.0, 8.0, 0.0], [0.3, 12.0, 0.0]]] * 2)
    active = jnp.ones((2, 3), bool)
    parent = jnp.array([[-1, -1, 0], [-1, -1, 0]])
    table_active = jnp.array([[True], [False]])
    walls = jnp.array([[0.0, 0.0, 0.0, 20.0], [1e4, 1e4, 1e4, 1e4]])
    kept = lone_legs_off_walls(legs, active, parent, table_active, walls, 0.6)
    np.testing.assert_array_equal(np.asarray(kept), [[False, True, True], [False, True, False]])
    # Past the piece's end a leg is as far from it as from its end point.
    beyond = lone_legs_off_walls(jnp.array([[[0.0, 20.5, 0.0], [0.0, 20.7, 0.0]]]), jnp.ones((1, 2), bool),
                                 jnp.array([[-1, -1]]), jnp.array([[False]]), walls, 0.6)
    np.testing.assert_array_equal(np.asarray(beyond), [[False, True]])
    assert lone_legs_off_walls(legs, active, parent, table_active, walls, 0.0) is active
