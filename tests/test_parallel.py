"""Spreading batches over CPU cores: importing starts no JAX backend, and a batch
split over two CPU devices gives the same numbers as on one."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest


def _python(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=500)
    if out.returncode:
        raise AssertionError(out.stderr[-3000:])
    return out.stdout.strip().splitlines()[-1]


def test_importing_the_package_starts_no_jax_backend():
    code = """
        import tactile_bb, tactile_bb.cli, tactile_bb.mapping, tactile_bb.sim, tactile_bb.inference
        from jax._src import xla_bridge
        print(xla_bridge.backends_are_initialized())
    """
    assert _python(code) == "False"


@pytest.mark.timeout(600)
def test_batch_split_over_two_cpu_devices_matches_one_device():
    code = """
        import json
        import jax
        from tactile_bb.parallel import use_cpu_cores
        assert use_cpu_cores(2)
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp, numpy as np
        import tactile_bb as tbb
        from tactile_bb.inference import anneal_many, domain_around
        from tactile_bb.inference.sampler import anneal_many_jit
        from tactile_bb.models import Board
        from tactile_bb.models.synthetic import random_scene

        params = tbb.ModelParams.paper()
        rng = np.random.default_rng(3)
        scenes = [random_scene(rng, num_tables=1, num_orphans=1, max_tables=4, max_legs=16) for _ in range(4)]
        boards = jax.tree.map(lambda *x: jnp.stack(x), *[b for b, _ in scenes])
        shapelets = jax.tree.map(lambda *x: jnp.stack(x), *[s for _, s in scenes])
        split = tbb.evaluate_log_joint(params, boards, shapelets)
        whole = jax.jit(jax.vmap(lambda b, s: tbb.log_joint(params, b, s)))(boards, shapelets)

        keys = jax.random.split(jax.random.key(0), 4)
        domains = jax.vmap(lambda s: domain_around(s, 8.0))(shapelets)
        empty = Board.empty(4, 16, params)
        schedule = jnp.linspace(0.2, 1.0, 30)
        sharded = anneal_many(keys, params, shapelets, domains, empty, schedule, 2)
        single = anneal_many_jit(keys, params, shapelets, domains, empty, schedule, 2, tbb.inference.SamplerConfig())
        print(json.dumps(dict(
            devices=len(jax.devices()),
            log_joint_split=np.asarray(split).tolist(), log_joint_whole=np.asarray(whole).tolist(),
            map_sharded=np.asarray(sharded.states.map_log_joint).tolist(),
            map_single=np.asarray(single.states.map_log_joint).tolist(),
            shards=len(sharded.states.map_log_joint.sharding.device_set))))
    """
    out = json.loads(_python(code))
    assert out["devices"] == 2 and out["shards"] == 2
    assert out["log_joint_split"] == pytest.approx(out["log_joint_whole"], rel=1e-12)
    np.testing.assert_allclose(out["map_sharded"], out["map_single"], rtol=1e-9)
