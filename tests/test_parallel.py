"""Spreading batches over CPU cores: importing starts no JAX backend (nor imports SciPy,
ArviZ, Matplotlib, pandas or MuJoCo), and a batch (and a tempering run's ladders)
split over one, two or four CPU devices gives the same numbers (pytest-timeout, not a
fixed subprocess timeout, bounds each test: load must not fail it)."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest


def _python(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True)
    if out.returncode:
        raise AssertionError(out.stderr[-3000:])
    return out.stdout.strip().splitlines()[-1]


def test_importing_the_package_starts_no_jax_backend():
    # Nor imports the heavy libraries a map does not need at start (SciPy alone took
    # 1 s of every command's start): they are imported where they are used.
    code = """
        import sys
        import tactile_bb, tactile_bb.cli, tactile_bb.mapping, tactile_bb.mapping.fused, tactile_bb.sim, tactile_bb.inference
        from jax._src import xla_bridge
        heavy = sorted({name.split(".")[0] for name in sys.modules} & {"scipy", "arviz", "matplotlib", "pandas", "mujoco"})
        print(xla_bridge.backends_are_initialized(), heavy)
    """
    assert _python(code) == "False []"


_MAP_ON_DEVICES = """
    import json, sys
    import jax
    from tactile_bb.parallel import use_cpu_cores
    assert use_cpu_cores(int(sys.argv[1]))
    import numpy as np
    import tactile_bb as tbb
    from tactile_bb.mapping import MappingSettings, run_mapping
    from tactile_bb.mapping.stages import without_timings
    from tactile_bb.models.synthetic import random_scene
    from tactile_bb.sim.arena import paper_arena

    # 198 poses: 2 devices shard the batch evenly (the polish on another shard layout
    # drifted by 1e-4 dm here), 4 need it padded.
    result = run_mapping(paper_arena(), "realistic", 0, MappingSettings.fast(grid=(11, 6, 3)))
    rng = np.random.default_rng(3)
    scenes = [random_scene(rng, num_tables=1, num_orphans=1, max_tables=4, max_legs=16) for _ in range(4)]
    boards = jax.tree.map(lambda *x: np.stack(x), *[b for b, _ in scenes])
    shapelets = jax.tree.map(lambda *x: np.stack(x), *[s for _, s in scenes])
    log_joint = tbb.evaluate_log_joint(tbb.ModelParams.paper(), boards, shapelets)
    metrics = without_timings(result.metrics)
    # Tempering with its ladders split over the devices, swaps included: every array of the result.
    import hashlib
    # Under the leg moves alone (birth/death, walk): the split is the driver's, and the
    # program compiles in half the time of all six moves'.
    from tactile_bb.inference import Problem, SamplerConfig, geometric_ladder, parallel_tempering
    from tactile_bb.inference.blackboard import MOVES
    leg_moves = tuple(0.5 if name in ("leg_birth_death", "leg_walk") else 0.0 for name in MOVES)
    board, sh = scenes[0]
    run = parallel_tempering(jax.random.key(5), Problem.around(tbb.ModelParams.paper(), sh), board,
                             geometric_ladder(3, 0.3), 4, 100, swap_every=5, config=SamplerConfig(move_probs=leg_moves))
    split = len(run.states.log_joint.sharding.device_set)
    tempering = [hashlib.sha256(np.asarray(x).tobytes()).hexdigest() for x in jax.tree.leaves(run)]
    print(json.dumps(dict(devices=len(jax.devices()), tables=result.tables.tolist(), raw=result.raw_tables.tolist(),
                          active=result.tables_active.tolist(), metrics=metrics, log_joint=np.asarray(log_joint).tolist(),
                          tempering=tempering, tempering_devices=split,
                          swaps=float(np.sum(np.asarray(run.tempered.swap_accepts))))))
"""


def _map_on(count: int) -> dict:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(_MAP_ON_DEVICES), str(count)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    run = json.loads(out.stdout.strip().splitlines()[-1])
    assert run["devices"] == count
    return run


@pytest.fixture(scope="module")
def one_device():
    run = _map_on(1)
    assert np.any(run["active"]), "the run should find some tables"
    return run


# What the README claims: the split of a batch over devices changes no number, the
# polished tables and the scores included. Four devices (a padded batch, and ladders
# split four ways) run in the suite, two (the 2-core machine's own split) with -m slow.
@pytest.mark.timeout(900)
@pytest.mark.parametrize("count", [4, pytest.param(2, marks=pytest.mark.slow)])
def test_results_on_more_cpu_devices_are_bit_identical_to_one(one_device, count):
    run = _map_on(count)
    assert run["tempering_devices"] == count and one_device["tempering_devices"] == 1
    assert one_device["swaps"] > 0, "the tempering run should swap rungs"
    for key in ("tables", "raw", "active", "metrics", "log_joint", "tempering"):
        assert run[key] == one_device[key], (count, key)
