import json
import math
import unittest.mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactile_bb import cli
from tactile_bb.mapping import MappingResult, MappingSettings
from tactile_bb.mapping.scoring import distance_to_walls, match_tables, per_pose_scores
from tactile_bb.sim import Robot, arena_from_json, load_arena, noise_preset, paper_arena, pose_grid, random_arena, whisker_contacts
from tactile_bb.sim.contacts import queue_indices
from tactile_bb.sweep import run_sweep

# One whisker straight ahead, no sweep: hand-computable contacts.
STRAIGHT = Robot(whisker_angles=(0.0,), sweep=0.0, sweep_samples=1)
NO_WALLS = jnp.array([[100.0, 100.0, 101.0, 100.0]])


_whisker_contacts = jax.jit(whisker_contacts, static_argnums=0)  # one compile per robot and shapes


def _contact(robot, pose, legs, walls=NO_WALLS):
    c = _whisker_contacts(robot, jnp.asarray([pose], float), jnp.asarray(legs, float).reshape(-1, 3), 0.5, walls)
    return jax.tree.map(lambda x: np.asarray(x)[0, 0], c)


def test_whisker_straight_at_a_leg_side():
    # Base at x = 1.65; leg face at x = 2.5 - 0.25 = 2.25: radial 0.6, normal facing -x.
    c = _contact(STRAIGHT, (0, 0, 0), [(2.5, 0.0, 0.0)])
    assert c.touched and c.obj == 0
    assert c.radial == pytest.approx(0.6)
    assert abs(math.remainder(c.normal - math.pi, 2 * math.pi)) < 1e-9
    assert not c.tip  # 0.6 dm from the base of a 1.4 dm whisker is a shaft contact
    np.testing.assert_allclose(c.point, [2.25, 0.0], atol=1e-9)


def test_whisker_at_a_corner_and_missing():
    # A diamond leg (45 deg) whose corner points at the whisker: first touch at the corner.
    half_diag = 0.25 * math.sqrt(2)
    c = _contact(STRAIGHT, (0, 0, 0), [(2.8, 0.0, math.pi / 4)])
    assert c.touched
    assert c.radial == pytest.approx(2.8 - half_diag - 1.65, abs=1e-9)
    assert c.tip == (c.radial >= 1.1)
    # Shifted sideways by more than half the diagonal: no contact.
    miss = _contact(STRAIGHT, (0, 0, 0), [(2.8, half_diag + 0.01, math.pi / 4)])
    assert not miss.touched
    # Out of reach ahead: no contact either.
    assert not _contact(STRAIGHT, (0, 0, 0), [(3.5, 0.0, 0.0)]).touched


def test_whisker_touches_a_wall_at_its_tip():
    wall = jnp.array([[3.0, -5.0, 3.0, 5.0]])
    c = _contact(STRAIGHT, (0, 0, 0), np.zeros((0, 3)) + [[50.0, 50.0, 0.0]], wall)
    assert c.touched and c.obj == -1
    assert c.radial == pytest.approx(1.35)
    assert c.tip
    assert abs(math.remainder(c.normal - math.pi, 2 * math.pi)) < 1e-9


def test_body_whisk_finds_a_leg_beside_the_whisker():
    # Leg at 30 deg to the side of the only whisker: found only by sweeping.
    robot = Robot(whisker_angles=(0.0,), sweep=math.pi / 4, sweep_samples=91)
    leg = (2.6 * math.cos(0.5), 2.6 * math.sin(0.5), 0.0)
    assert not _contact(STRAIGHT, (0, 0, 0), [leg]).touched
    assert _contact(robot, (0, 0, 0), [leg]).touched


def test_queue_keeps_the_seven_most_recent_reports():
    touched = np.zeros((4, 6), bool)
    touched[0, :5] = True
    touched[2, :4] = True
    idx, mask = queue_indices(touched, 7)
    assert mask[0].sum() == 5 and mask[1].sum() == 5 and mask[3].sum() == 7
    np.testing.assert_array_equal(idx[3], [2, 3, 4, 12, 13, 14, 15])


def test_pose_grid_is_the_papers_400_poses():
    poses = pose_grid(paper_arena())
    assert poses.shape == (400, 3)
    assert len(np.unique(poses[:, 2])) == 4


def test_match_tables_and_scores_on_hand_made_predictions():
    truth = np.array([[5.0, 5.0, 0.0], [15.0, 5.0, 1.0]])
    predicted = np.array([[5.3, 5.0, math.pi + 0.1], [15.0, 5.0, 0.2], [25.0, 25.0, 0.0]])
    np.testing.assert_array_equal(match_tables(predicted, truth, 1.0, 0.25), [0, -1, -1])
    precision, recall, f1 = per_pose_scores([predicted, predicted[:1]], [[0, 1], []], truth, 1.0, 0.25)
    assert precision == pytest.approx((1 / 3 + 1) / 2)
    assert recall == pytest.approx(0.5)
    assert f1 == pytest.approx(2 * precision * recall / (precision + recall))
    walls = [[0, 0, 30, 0]]
    np.testing.assert_allclose(distance_to_walls([[5, 2], [40, 3]], walls), [2, math.hypot(10, 3)])


def test_bad_arena_json_and_noise_names_raise(tmp_path):
    good = paper_arena().to_json()
    assert arena_from_json(good) == paper_arena()
    for broken, field in [({k: v for k, v in good.items() if k != "tables"}, "tables"),
                          ({**good, "table_size": [6.0]}, "table_size"),
                          ({**good, "tables": [{"x": 1, "y": 2}]}, "theta"),
                          ({**good, "leg_width": "wide"}, "leg_width"),
                          ({**good, "unit": "m"}, "unit")]:
        with pytest.raises(ValueError, match=field):
            arena_from_json(broken)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_arena(bad)
    with pytest.raises(ValueError, match="unknown preset 'loud'"):
        noise_preset("loud")
    assert noise_preset("realistic").sigma_r == 0.1


def test_random_arenas_do_not_overlap():
    from tactile_bb.models.reference import overlap

    arena = random_arena(3, 6)
    assert len(arena.tables) == 6
    assert arena == random_arena(3, 6)
    extent = (arena.table_size[0] + arena.leg_width + 1.0, arena.table_size[1] + arena.leg_width + 1.0)  # gap 1
    for i, a in enumerate(arena.tables):
        assert not any(overlap(a, extent, b, extent) for b in arena.tables[i + 1:])
    with pytest.raises(ValueError, match="could not place"):
        random_arena(0, 60)


def test_overlaps_any_agrees_with_the_pairwise_test():
    from tactile_bb.models.reference import overlap
    from tactile_bb.sim.arena import overlaps_any

    rng = np.random.default_rng(0)
    extent = (7.5, 5.5)
    hits = 0
    for _ in range(300):
        pose = (*rng.uniform(0, 20, 2), rng.uniform(-math.pi, math.pi))
        placed = np.column_stack([rng.uniform(0, 20, (4, 2)), rng.uniform(-math.pi, math.pi, 4)])
        expected = any(overlap(pose, extent, b, extent) for b in placed)
        assert overlaps_any(pose, placed, extent) == expected
        hits += expected
    assert 50 < hits < 250  # both outcomes well represented
    assert not overlaps_any((0.0, 0.0, 0.0), np.zeros((0, 3)), extent)


def _fake_run(arena, noise, seed, settings, calls=[]):
    calls.append((noise, seed))
    result = MappingResult.__new__(MappingResult)
    result.metrics = {"precision": 0.5, "recall": 0.5, "f1": 0.5, "pose_error": 0.1, "phantoms": seed,
                      "phantoms_near_walls": 0, "tables_found": 6, "map_tables": 7, "runtime_s": 0.0}
    return result


def test_sweep_resumes_after_a_kill_without_recomputing(tmp_path):
    calls = []

    def counting(arena, noise, seed, settings):
        calls.append((noise, seed))
        if len(calls) == 3:
            raise KeyboardInterrupt  # killed mid-sweep
        return _fake_run(arena, noise, seed, settings)

    with pytest.raises(KeyboardInterrupt):
        run_sweep(paper_arena(), ["noiseless", "realistic"], [0, 1], tmp_path, progress=False, run=counting)
    # Run files are named by configuration and the hash of what determines them; the
    # killed run left neither a file nor its claim.
    done = sorted((p.name.rsplit("_", 1)[0], p.suffix) for p in (tmp_path / "runs").iterdir())
    assert done == [("noiseless_seed0", ".json"), ("noiseless_seed1", ".json")]
    first = next((tmp_path / "runs").glob("noiseless_seed0_*.json"))
    before = first.read_text()
    calls.clear()
    rows = run_sweep(paper_arena(), ["noiseless", "realistic"], [0, 1], tmp_path, progress=False, run=counting)
    assert calls == [("realistic", 0), ("realistic", 1)]
    assert first.read_text() == before
    assert len(rows) == 4 and (tmp_path / "sweep.csv").read_text().count("\n") == 5


def test_cli_map_end_to_end_small(tmp_path):
    """The main job on a 3 x 3 x 4 grid of a two-table arena: files and their fields."""
    arena = random_arena(1, 2, width=20, height=20)
    (tmp_path / "arena.json").write_text(json.dumps(arena.to_json()))
    from tactile_bb.mapping import run_mapping
    result = run_mapping(arena, "realistic", 0, MappingSettings.fast(grid=(3, 3, 4)))
    m = result.metrics
    for key in ("precision", "recall", "f1", "pose_error", "phantoms", "phantoms_near_walls", "runtime_s", "settings"):
        assert key in m
    assert m["poses"] == 36
    assert all(set(t) == {"x", "y", "theta", "pose"} for t in result.map_tables())
    assert cli.main(["arena", "--random", "--tables", "2", "--seed", "1", "--out", str(tmp_path / "a2.json")]) == 0
    assert load_arena(tmp_path / "a2.json") == random_arena(1, 2)
    assert cli.main(["map", "--arena", str(tmp_path / "missing.json"), "--out", str(tmp_path)]) == 2
    assert cli.main(["map", "--noise", "loud", "--out", str(tmp_path)]) == 2


def test_a_polish_compiled_beside_the_sampler_is_the_one_the_map_runs(monkeypatch):
    """Where the host has cores to spare, the polish's program compiles on a thread
    while the sampler works, and the map's own polish then compiles nothing: the
    thread compiled the very program the map runs (its shapes, types and placement).
    The earlier test's sampler program, on the paper arena; 150 polish steps make a
    polish program of its own. Bit-identical maps beside or not are checked on the
    400-pose map (``benchmarks/NOTES.md``); these 36-pose maps hold no table."""
    from tactile_bb.mapping import per_pose

    arena, settings = paper_arena(), MappingSettings.fast(grid=(3, 3, 4), polish_steps=150)
    beside = per_pose.run_mapping(arena, "realistic", 0, settings, compile_beside=True)
    compiled = beside.metrics["stage_compile_s"]
    assert compiled["polish_beside"] > 0 and compiled["polish"] == 0.0
    monkeypatch.setattr(per_pose, "spare_cores", lambda: False)  # the default follows the host
    alone = per_pose.run_mapping(arena, "realistic", 0, settings)
    assert "polish_beside" not in alone.metrics["stage_compile_s"]
    assert alone.metrics["stage_compile_s"]["polish"] == 0.0  # the program compiled beside, reused


def test_polish_moves_poses_when_a_shapelet_lies_inside_a_leg():
    # In float32 (as maps run) a report inside a leg's square once gave NaN gradients,
    # and BFGS then never left the starting poses. Everything is cast to float32 here
    # (the suite runs with x64 enabled; toggling it within one process is unsafe).
    from tactile_bb.geometry import rect_corners
    from tactile_bb.mapping import polish_tables
    from tactile_bb.models import Board, Shapelets, log_joint
    from tactile_bb.params import ModelParams

    from precision import as_float32 as f32
    params = f32(ModelParams.paper())
    width, breadth, half = float(params.table_width), float(params.table_breadth), float(params.leg_width) / 2
    true_pose = np.array([0.0, 0.0, 0.3])
    corners = np.asarray(rect_corners(jnp.asarray(true_pose), width, breadth))
    normal = true_pose[2]
    # Two reports on leg sides and one just inside the first leg.
    rows = [(*(corners[0] + half * np.array([math.cos(normal), math.sin(normal)])), normal),
            (*(corners[1] + half * np.array([math.cos(normal + math.pi / 2), math.sin(normal + math.pi / 2)])),
             normal + math.pi / 2),
            (*(corners[0] + 0.3 * half * np.array([math.cos(normal), math.sin(normal)])), normal)]
    shapelets = f32(Shapelets.from_list(rows))
    start = true_pose + np.array([0.08, -0.06, 0.05])
    start_corners = np.asarray(rect_corners(jnp.asarray(start), width, breadth))
    board = f32(Board.from_lists([tuple(start)], [(*start_corners[c], start[2], 0, c) for c in range(2)],
                                 max_tables=2, max_legs=4, params=params))
    assert board.table_pose.dtype == jnp.float32 and shapelets.xy.dtype == jnp.float32
    batch = lambda tree: jax.tree.map(lambda x: jnp.asarray(x)[None], tree)
    polished = jax.tree.map(lambda x: x[0], polish_tables(params, batch(board), batch(shapelets)))
    full = jax.jit(log_joint)  # compiled once: op by op it compiled some 200 small programs
    before = float(full(params, board, shapelets))
    after = float(full(params, polished, shapelets))
    assert np.isfinite(after) and after > before + 1.0
    assert np.abs(np.asarray(polished.table_pose[0]) - start).max() > 1e-3


def test_a_legs_parent_row_has_the_plain_gathers_values_and_gradient():
    # The polish differentiates the log-joint through each leg's parent row; that
    # row's gradient is summed over the legs by a reduction (the same bits from run to
    # run on a GPU), and is the gradient the plain gather gives.
    import equinox as eqx

    from tactile_bb.models import board as board_module, logjoint
    from tactile_bb.models.synthetic import random_scene
    from tactile_bb.params import ModelParams

    board, shapelets = random_scene(np.random.default_rng(4), num_tables=2, num_orphans=2, max_tables=4, max_legs=16)
    assert np.sum(np.asarray(board.leg_parent) == 0) >= 2  # legs sharing a parent
    params = ModelParams.paper()

    def value_and_grad():  # traced anew at each call: it reads logjoint.parent_row then
        def loss(table_pose, leg_pose):
            moved = eqx.tree_at(lambda b: (b.table_pose, b.leg_pose), board, (table_pose, leg_pose))
            return logjoint.log_joint(params, moved, shapelets)
        return jax.jit(jax.value_and_grad(loss, (0, 1)))(board.table_pose, board.leg_pose)

    ours = value_and_grad()
    with unittest.mock.patch.object(logjoint, "parent_row", board_module.table_row):
        plain = value_and_grad()
    assert float(ours[0]) == float(plain[0])
    # In float64 the two sums differ only in their order: rounding at 1e-16 relative
    # per term, far inside 1e-12.
    for mine, theirs in zip(ours[1], plain[1]):
        np.testing.assert_allclose(np.asarray(mine), np.asarray(theirs), rtol=1e-12, atol=1e-12)
    assert np.abs(np.asarray(ours[1][0])).max() > 0  # the tables' poses do get a gradient


_POLISH_TWICE = """
    import hashlib, json
    from tactile_bb.compilation import use_quick_compilation
    use_quick_compilation()  # as the command line compiles: on a GPU, without autotuning
    import numpy as np
    from tactile_bb.mapping import MappingSettings, run_mapping
    from tactile_bb.sim import paper_arena
    runs = [run_mapping(paper_arena(), "realistic", 1, MappingSettings()) for _ in range(2)]
    digest = lambda x: hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
    print(json.dumps([[digest(r.raw_tables), digest(r.tables)] for r in runs]))
"""


@pytest.mark.gpu
@pytest.mark.timeout(900)
def test_a_map_is_the_same_bits_twice_on_a_gpu():
    """The paper arena's seed-1 map, twice in each of two fresh processes in float32
    (subprocesses: the suite runs in float64), each compiling for itself (no shared
    cache): the sampler's boards and the polished tables alike. On one H100 the
    polished poses had differed by up to 0.003 between runs in one process, through
    the order of a GPU's atomic adds in the polish's gradient, and between processes
    in 3 of 9, through XLA's autotuning (which the command line turns off)."""
    import os
    import subprocess
    import sys
    import textwrap

    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    processes = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", textwrap.dedent(_POLISH_TWICE)], capture_output=True, text=True,
                             env=env)
        assert out.returncode == 0, out.stderr[-3000:]
        first, second = json.loads(out.stdout.strip().splitlines()[-1])
        assert first == second
        processes.append(first)
    assert processes[0] == processes[1]


def test_a_maps_keys_in_one_program_are_the_eager_splits():
    from tactile_bb.mapping import fused, per_pose

    key = jax.random.key(7)
    k_sense, k_infer = jax.random.split(key)
    got_sense, got_keys = per_pose._map_keys(key, 5)
    assert np.array_equal(jax.random.key_data(got_sense), jax.random.key_data(k_sense))
    assert np.array_equal(jax.random.key_data(got_keys), jax.random.key_data(jax.random.split(k_infer, 5)))
    got_sense, got_fused = fused._map_keys(key)
    assert np.array_equal(jax.random.key_data(got_sense), jax.random.key_data(k_sense))
    assert np.array_equal(jax.random.key_data(got_fused), jax.random.key_data(jax.random.fold_in(key, 3)))


def test_stages_split_out_the_compile_time():
    """``stage_compile_s``: a stage that compiles a new function records JAX's compile
    time, one that reuses it records none."""
    import jax
    import jax.numpy as jnp

    from tactile_bb.mapping.stages import Stages

    first, second = jnp.arange(257.0), jnp.arange(257.0) + 1.0  # eager ops compile too: before the stages
    fn = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) ** 2))
    stages = Stages("test", 2, progress=False)
    stages.end("first", fn(first))
    stages.end("second", fn(second))
    stages.close()
    assert 0 < stages.compile_seconds["first"] <= stages.seconds["first"]
    assert stages.compile_seconds["second"] == 0.0


def test_stages_count_the_compiles_of_their_own_thread_only():
    # The command line runs the fused map beside the per-pose one: each map's
    # stage_compile_s must hold its own thread's compiles, not the other's.
    import threading

    import jax.monitoring

    from tactile_bb.mapping.stages import COMPILE_EVENTS, Stages

    stages = Stages("test", 2, progress=False)
    try:
        other = threading.Thread(target=lambda: jax.monitoring.record_event_duration_secs(COMPILE_EVENTS[-1], 5.0))
        other.start()
        other.join()
        stages.end("other thread")
        jax.monitoring.record_event_duration_secs(COMPILE_EVENTS[0], 0.25)
        jax.monitoring.record_event_duration_secs(COMPILE_EVENTS[-1], 0.5)
        stages.end("own thread")
    finally:
        stages.close()
    assert stages.compile_seconds == {"other thread": 0.0, "own thread": 0.75}
