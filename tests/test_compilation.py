"""The persistent compilation cache the command line turns on: a second process loads
what the first compiled; off when asked; an unwritable folder costs a warning only.
And the lighter CPU optimisation level: set once, never over a user's own choice; GPU
random hashes as kernels within ``threefry_kernels`` only, in the per-pose map."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactile_bb.compilation import use_compilation_cache

_COMPILE_ONCE = """
    import json, os, jax, jax.numpy as jnp
    from tactile_bb.compilation import use_compilation_cache
    events = []
    jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
    folder = use_compilation_cache(min_compile_seconds=0)
    jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T)(jnp.ones((8, 8))).block_until_ready()
    print(json.dumps(dict(folder=str(folder), hits=events.count("/jax/compilation_cache/cache_hits"),
                          misses=events.count("/jax/compilation_cache/cache_misses"))))
"""


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["TACTILE_BB_CACHE_DIR"] = str(tmp_path / "cache")
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", textwrap.dedent(_COMPILE_ONCE)], env=env, capture_output=True,
                             text=True)
        assert out.returncode == 0, out.stderr[-2000:]
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    assert runs[0]["folder"] == str(tmp_path / "cache")
    assert runs[0]["misses"] >= 1 and runs[0]["hits"] == 0
    assert runs[1]["hits"] == runs[0]["misses"] and runs[1]["misses"] == 0
    assert any((tmp_path / "cache").iterdir())


def test_the_cache_is_off_when_asked(monkeypatch):
    monkeypatch.setenv("TACTILE_BB_CACHE_DIR", "off")
    assert use_compilation_cache() is None


def test_an_unwritable_cache_folder_costs_a_warning_only(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.warns(UserWarning, match="compilation cache off: cannot write"):
        assert use_compilation_cache(blocker / "cache") is None


def test_quick_cpu_compilation_sets_the_level_once_and_keeps_a_users_choice(monkeypatch):
    from tactile_bb import compilation

    monkeypatch.setattr(compilation.importlib.util, "find_spec", lambda name: None)  # a CPU-only install
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert compilation.use_quick_cpu_compilation()
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=1"
    assert not compilation.use_quick_cpu_compilation()  # already set: unchanged
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=3")
    assert not compilation.use_quick_cpu_compilation()
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=3"
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(compilation.importlib.util, "find_spec", lambda name: name == "jax_plugins")  # a GPU plugin
    assert not compilation.use_quick_cpu_compilation()
    assert "XLA_FLAGS" not in os.environ


def test_fewer_collections_raise_the_young_threshold_once_and_keep_a_users_choice():
    import gc

    from tactile_bb import compilation

    before = gc.get_threshold()
    try:
        gc.set_threshold(700, 10, 10)  # CPython's defaults
        alive = [[] for _ in range(100)]  # tracked objects made since any earlier freeze
        frozen = gc.get_freeze_count()
        assert compilation.use_fewer_collections()
        assert gc.get_threshold() == (compilation.YOUNG_COLLECTION_EVERY, 20, 100)
        assert gc.get_freeze_count() >= frozen + len(alive)  # they are out of the collector's passes now
        assert not compilation.use_fewer_collections()  # already set: unchanged
        gc.set_threshold(10**6, 5, 5)
        assert not compilation.use_fewer_collections()  # a user's choice stands
        assert gc.get_threshold() == (10**6, 5, 5)
    finally:
        gc.set_threshold(*before)


def test_parallel_gpu_compilation_only_where_a_gpu_plugin_is_installed(monkeypatch):
    from tactile_bb import compilation

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(compilation.importlib.util, "find_spec", lambda name: None)  # a CPU-only install
    assert not compilation.use_parallel_gpu_compilation(16)
    assert "XLA_FLAGS" not in os.environ
    monkeypatch.setattr(compilation.importlib.util, "find_spec", lambda name: name == "libtpu")  # a TPU's only
    assert not compilation.use_parallel_gpu_compilation(16)
    monkeypatch.setattr(compilation.importlib.util, "find_spec", lambda name: name == "jax_cuda12_plugin")
    assert not compilation.use_parallel_gpu_compilation(1)  # one thread: nothing to split
    compilation.use_quick_compilation()  # every setting, as the command line asks for them
    threads = os.cpu_count() or 1
    expected = (f"--xla_gpu_force_compilation_parallelism={threads} " if threads > 1 else "") + "--xla_gpu_autotune_level=0"
    assert os.environ.get("XLA_FLAGS") == expected  # the CPU's level is not set beside a GPU plugin
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_force_compilation_parallelism=3")
    assert not compilation.use_parallel_gpu_compilation(16)  # a user's choice stands
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_force_compilation_parallelism=3"


def test_gpu_autotuning_is_turned_off_only_where_a_gpu_plugin_is_installed(monkeypatch):
    from tactile_bb import compilation

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(compilation.importlib.util, "find_spec", lambda name: name == "libtpu")
    assert not compilation.use_untuned_gpu_compilation()
    assert "XLA_FLAGS" not in os.environ
    monkeypatch.setattr(compilation.importlib.util, "find_spec", lambda name: name == "jax_cuda12_plugin")
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_autotune_level=4")
    assert not compilation.use_untuned_gpu_compilation()  # a user's choice stands
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_autotune_level=4"
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert compilation.use_untuned_gpu_compilation()
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2 --xla_gpu_autotune_level=0"


def test_work_after_the_callers_lowering_waits_for_a_program_of_that_thread():
    # The polish's compile starts once the sampler's program is lowered (so that the
    # two traces do not share Python's lock); an eager operation's lowering, or
    # another thread's, does not start it. (Its result and error: test_reliability.)
    import threading
    import time

    import jax.monitoring

    from tactile_bb import compilation
    from tactile_bb.compilation import Beside

    threads = []
    work = Beside(lambda x: threads.append(threading.current_thread()) or jnp.sin(x), jnp.arange(3.0), name="sine",
                  after_lowering=True)
    jax.monitoring.record_event_duration_secs(compilation.LOWERING_EVENT, 0.01)  # an eager operation's lowering
    other = threading.Thread(target=jax.monitoring.record_event_duration_secs,  # another thread's program
                             args=(compilation.LOWERING_EVENT, 0.5))
    other.start()
    other.join()
    time.sleep(0.2)
    assert not threads, "the work should wait for this thread's next program"
    jax.monitoring.record_event_duration_secs(compilation.LOWERING_EVENT, 0.5)  # this thread lowered a program
    work._thread.join(timeout=60)
    assert threads and threads[0] is not threading.current_thread() and threads[0].name == "sine"
    np.testing.assert_allclose(np.asarray(work.wait()), np.sin(np.arange(3.0)))
    assert work.seconds >= 0


def test_work_cancelled_before_it_started_never_runs():
    # A map whose sampler fails drops its polish's compile: a compile left running
    # would outlive the call (a process exiting meanwhile aborts in XLA).
    from tactile_bb.compilation import Beside

    ran = []
    work = Beside(lambda: ran.append(1), name="dropped", after_lowering=True)
    work.cancel()
    work._thread.join(timeout=60)
    assert not work._thread.is_alive() and not ran
    with pytest.raises(RuntimeError, match="dropped: cancelled"):
        work.wait()


def test_threefry_kernels_lower_a_gpu_programs_hashes_as_kernels_and_key_the_store():
    # Lowered for a GPU without one (as jax.export does): inside, each hash is one call
    # of JAX's kernel; outside, its rounds are inlined. The exported store keys by it.
    from tactile_bb import exported
    from tactile_bb.compilation import threefry_kernels

    def gpu_text():
        lowered = jax.jit(lambda key: jax.random.uniform(key, (8,))).trace(jax.random.key(0))
        return lowered.lower(lowering_platforms=("cuda",)).as_text()

    outside, key_outside = gpu_text(), exported._environment_key()
    with threefry_kernels():
        inside, key_inside = gpu_text(), exported._environment_key()
    assert "threefry2x32_ffi" in inside and "threefry2x32_ffi" not in outside
    assert key_inside != key_outside and exported._environment_key() == key_outside


def test_the_per_pose_map_lowers_its_draws_with_threefry_kernels(monkeypatch):
    from jax._src import config as jax_config

    from tactile_bb.mapping import per_pose
    from tactile_bb.sim.arena import paper_arena

    seen = []
    simulate_shapelets = per_pose.simulate_shapelets

    def simulate(*args, **kwargs):  # the contacts, then the sampler: both within
        seen.append(("contacts", jax_config.threefry_gpu_kernel_lowering.value))
        return simulate_shapelets(*args, **kwargs)

    def anneal(*args, **kwargs):
        seen.append(("inference", jax_config.threefry_gpu_kernel_lowering.value))
        raise RuntimeError("stop here")

    monkeypatch.setattr(per_pose, "simulate_shapelets", simulate)
    monkeypatch.setattr(per_pose, "anneal_many", anneal)
    with pytest.raises(RuntimeError, match="stop here"):
        per_pose.run_mapping(paper_arena(), "realistic", 0, per_pose.MappingSettings.fast())
    assert seen == [("contacts", True), ("inference", True)]
    assert not jax_config.threefry_gpu_kernel_lowering.value  # and off again after
