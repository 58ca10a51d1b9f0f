"""The exported-program store: a stored program runs without tracing and gives the
bits the traced one gives; everything that determines a program keys it (static
arguments, shapes, the package's source); a damaged entry is replaced, a function
that cannot be exported still runs, and the store keeps to its size. A session loads
the programs the last session of its key used on a background thread."""

import subprocess
import sys
import textwrap
import threading

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactile_bb import exported
from tactile_bb.exported import PRELOAD_EVENT, PROGRAMS_SUFFIX, SUFFIX, ExportedJit, exported_store, use_exported_store

TRACES: list[str] = []  # one entry per trace of the functions below


class Scene(eqx.Module):
    centres: jax.Array
    num_draws: int = eqx.field(static=True)


def scatter(key, scene: Scene, scale, shift: float):
    """Draws around every centre: keys, a static field, a Python number (static under
    filter_jit semantics) and an array."""
    TRACES.append("scatter")
    draws = jax.random.normal(key, (scene.num_draws,) + scene.centres.shape) * scale + shift
    return Scene(scene.centres + draws.mean(0), scene.num_draws), {"spread": draws.std(0), "count": scene.num_draws}


def scaled(x, factor, power: int):
    TRACES.append("scaled")
    return (x * factor) ** power


@pytest.fixture
def store(tmp_path):
    previous = exported_store()
    yield use_exported_store(tmp_path / "exported")
    use_exported_store(previous)


@pytest.fixture
def xla_compiles_here(tmp_path):
    """An empty compilation cache for the test, so that XLA compiles its programs in
    this process: a test that ran the command line before, in this worker, lets the
    suite's cache keep even the smallest programs, and a program loaded from there is
    one the store must not keep compiled."""
    from jax._src import compilation_cache  # jax's own tests reset the cache this way

    previous = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla_cache"))
    compilation_cache.reset_cache()
    yield
    jax.config.update("jax_compilation_cache_dir", previous)
    compilation_cache.reset_cache()


def _inputs(n=5):
    return jax.random.key(3), Scene(jnp.linspace(0.0, 1.0, n), 4), jnp.float32(0.5)


def _same(a, b):
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    return (jax.tree.structure(a) == jax.tree.structure(b) and len(leaves_a) == len(leaves_b)
            and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(leaves_a, leaves_b)))


def test_a_stored_program_runs_without_tracing_and_gives_the_traced_bits(store):
    TRACES.clear()
    key, scene, scale = _inputs()
    plain = eqx.filter_jit(scatter)(key, scene, scale, 0.25)
    first = ExportedJit(scatter)(key, scene, scale, 0.25)
    assert len(list(store.glob(f"*{SUFFIX}"))) == 1
    traced = len(TRACES)
    # A new wrapper has no program in memory, as in another process: it reads the store.
    second = ExportedJit(scatter)(key, scene, scale, 0.25)
    assert len(TRACES) == traced
    assert _same(first, plain) and _same(second, plain)
    assert second[1]["count"] == 4 and isinstance(second[0], Scene)


def test_static_arguments_shapes_and_the_source_key_the_program(store, monkeypatch):
    TRACES.clear()
    key, scene, scale = _inputs()
    ExportedJit(scatter)(key, scene, scale, 0.25)
    ExportedJit(scatter)(key, scene, scale, 0.5)  # another static number
    ExportedJit(scatter)(key, Scene(scene.centres, 3), scale, 0.25)  # another static field
    ExportedJit(scatter)(key, Scene(jnp.zeros(7), 4), scale, 0.25)  # another shape
    assert len(TRACES) == 4 and len(list(store.glob(f"*{SUFFIX}"))) == 4
    monkeypatch.setattr(exported, "source_digest", lambda: "an edited package")
    again = ExportedJit(scatter)(key, scene, scale, 0.25)
    assert len(TRACES) == 5 and len(list(store.glob(f"*{SUFFIX}"))) == 5
    assert _same(again, eqx.filter_jit(scatter)(key, scene, scale, 0.25))


def test_jax_jit_semantics_trace_python_numbers_as_jax_jit_does(store):
    TRACES.clear()
    fn = ExportedJit(scaled, static_argnums=(2,))
    x = jnp.arange(4.0)
    out = fn(x, 1.5, 2)
    assert np.array_equal(out, jax.jit(scaled, static_argnums=2)(x, 1.5, 2))
    fn(x, 2.5, 2)  # a traced number: the same program
    assert len(TRACES) == 2  # the export's trace and jax.jit's reference
    assert np.array_equal(ExportedJit(scaled, static_argnums=(2,))(x, 2.5, 2), (x * 2.5) ** 2)
    assert len(TRACES) == 2
    assert np.array_equal(fn(x, 1.5, 3), (x * 1.5) ** 3) and len(TRACES) == 3  # a static one: another program


def test_a_damaged_entry_is_replaced_with_a_warning(store):
    key, scene, scale = _inputs()
    expected = ExportedJit(scatter)(key, scene, scale, 0.25)
    (path,) = store.glob(f"*{SUFFIX}")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.warns(UserWarning, match="unreadable"):
        out = ExportedJit(scatter)(key, scene, scale, 0.25)
    assert _same(out, expected)
    assert len(path.read_bytes()) > 100  # exported anew


def test_what_cannot_be_exported_runs_as_filter_jit_with_a_warning(store):
    def with_callback(x):
        return jax.pure_callback(lambda v: np.asarray(v) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    with pytest.warns(UserWarning, match="not kept in the exported-program store"):
        out = ExportedJit(with_callback)(jnp.arange(3.0))
    assert np.array_equal(out, [0.0, 2.0, 4.0])
    assert not list(store.glob(f"*{SUFFIX}"))


def test_off_it_is_filter_jit_and_writes_nothing(tmp_path):
    previous = exported_store()
    use_exported_store(None)
    try:
        key, scene, scale = _inputs()
        assert _same(ExportedJit(scatter)(key, scene, scale, 0.25), eqx.filter_jit(scatter)(key, scene, scale, 0.25))
    finally:
        use_exported_store(previous)
    assert not any(tmp_path.iterdir())


def test_inside_another_trace_the_function_is_inlined(store):
    key, scene, scale = _inputs()
    outer = jax.jit(lambda s: ExportedJit(scatter)(key, Scene(s, 4), scale, 0.25)[0].centres)
    assert np.array_equal(outer(scene.centres), eqx.filter_jit(scatter)(key, scene, scale, 0.25)[0].centres)
    assert not list(store.glob(f"*{SUFFIX}"))


def test_the_store_keeps_to_its_size_dropping_the_least_recently_used(tmp_path, xla_compiles_here):
    previous = exported_store()
    try:
        folder = use_exported_store(tmp_path / "small")
        key, scene, scale = _inputs()
        ExportedJit(scatter)(key, scene, scale, 0.25)
        (kept,) = folder.glob(f"*{SUFFIX}")
        use_exported_store(folder, max_bytes=int(kept.stat().st_size * 1.5))  # room for one entry
        ExportedJit(scatter)(key, Scene(jnp.zeros(9), 4), scale, 0.25)
        assert [p.name for p in folder.glob(f"*{SUFFIX}")] != [kept.name]
        assert len(list(folder.glob(f"*{SUFFIX}"))) == 1
    finally:
        use_exported_store(previous)
    with pytest.raises(ValueError, match="max_bytes"):
        use_exported_store(tmp_path, max_bytes=0)


_SECOND_PROCESS = """
    import json, sys, jax, jax.numpy as jnp, jax.monitoring
    sys.path.insert(0, {tests!r})
    import test_exported as t
    from tactile_bb.compilation import use_compilation_cache
    events = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, duration, fun_name="", **_: events.append((event, fun_name)))
    folder = use_compilation_cache({cache!r})
    key, scene, scale = t._inputs()
    out = t.ExportedJit(t.scatter)(key, scene, scale, 0.25)
    count = lambda name: sum(e == name and f == "jit(scatter)" for e, f in events)
    print(json.dumps(dict(traces=len(t.TRACES), centres=[float(v) for v in out[0].centres],
                          store=str(t.exported_store()),
                          lowered=count("/jax/core/compile/jaxpr_to_mlir_module_duration"),
                          loaded=count(t.exported.LOAD_EVENT))))
"""


def test_a_second_process_runs_the_first_ones_program_untraced(tmp_path):
    """A second process loads the first one's compiled program: no trace, no lowering,
    the load timed. Where the first process's compile came from the compilation cache
    (its store entry lost), the entry keeps the StableHLO only, and a later process
    runs that, with the same bits (a cache-loaded CPU program would serialise broken)."""
    import json
    import os
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    code = textwrap.dedent(_SECOND_PROCESS.format(tests=str(Path(__file__).parent), cache=str(tmp_path / "cache")))

    def run():
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    first, second = run(), run()
    assert first["store"] == str(tmp_path / "cache" / "exported")
    assert first["traces"] == 1 and first["loaded"] == 0
    assert second["traces"] == 0 and second["lowered"] == 0 and second["loaded"] == 1
    assert first["centres"] == second["centres"]
    for entry in (tmp_path / "cache" / "exported").glob(f"*{SUFFIX}"):
        entry.unlink()
    third, fourth = run(), run()  # the compile of the third comes from the compilation cache
    assert third["traces"] == 1 and fourth["traces"] == 0
    assert fourth["loaded"] == 0 and fourth["lowered"] == 1
    assert third["centres"] == fourth["centres"] == first["centres"]


def test_an_entry_keeps_a_compiled_program_only_where_xla_compiled_it(store, monkeypatch, xla_compiles_here):
    key, scene, scale = _inputs()
    expected = ExportedJit(scatter)(key, scene, scale, 0.25)
    (path,) = store.glob(f"*{SUFFIX}")
    assert exported._read_entry(path)[0] is not None
    path.unlink()
    real = exported._compile
    monkeypatch.setattr(exported, "_compile", lambda jitted, leaves: (real(jitted, leaves)[0], False))
    assert _same(ExportedJit(scatter)(key, scene, scale, 0.25), expected)
    assert exported._read_entry(path)[0] is None
    assert _same(ExportedJit(scatter)(key, scene, scale, 0.25), expected)  # from the StableHLO


def test_xla_flags_and_device_ids_key_the_program(store, monkeypatch):
    key, scene, scale = _inputs()
    ExportedJit(scatter)(key, scene, scale, 0.25)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")  # read by the key, not by XLA here
    ExportedJit(scatter)(key, scene, scale, 0.25)
    assert len(list(store.glob(f"*{SUFFIX}"))) == 2
    assert exported._sharding_key(jnp.zeros(2))[-1] == jax.devices()[0].id


def test_the_compilation_cache_brings_the_store_unless_it_is_turned_off(monkeypatch):
    import jax as _jax

    from tactile_bb.compilation import ENV_EXPORTED, use_compilation_cache

    if not _jax.config.jax_compilation_cache_dir:
        pytest.skip("needs the suite's compilation cache folder (conftest)")
    previous = exported_store()
    try:
        use_exported_store(None)
        monkeypatch.setenv(ENV_EXPORTED, "off")
        folder = use_compilation_cache()
        assert folder is not None and exported_store() is None
        monkeypatch.delenv(ENV_EXPORTED)
        assert use_compilation_cache() == folder and exported_store() == folder / "exported"
    finally:
        use_exported_store(previous)


def test_a_session_loads_the_programs_the_last_one_of_its_key_used_in_the_background(
        store, monkeypatch, xla_compiles_here):
    """The second session of a key takes its program from the background thread, with
    the traced bits, and times its wait as the load; a session of another key loads
    nothing in the background."""
    events, loaded_on = [], []
    real_load = exported._load_executable

    def load(blob):
        loaded_on.append(threading.current_thread().name)
        return real_load(blob)

    def listener(event, duration, fun_name="", **_):
        events.append((event, fun_name))

    key, scene, scale = _inputs()
    with exported.preloading("map --seed 1"):
        first_preloads = exported.preloads()  # a first session of its key: nothing to load
        expected = ExportedJit(scatter)(key, scene, scale, 0.25)
    (entry,) = store.glob(f"*{SUFFIX}")
    (listed,) = store.glob(f"*{PROGRAMS_SUFFIX}")
    assert listed.read_text().split() == [entry.name]
    monkeypatch.setattr(exported, "_load_executable", load)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        with exported.preloading("map --seed 2"):
            other_preloads = exported.preloads()
            other = ExportedJit(scatter)(key, scene, scale, 0.25)
        assert loaded_on == ["MainThread"] and not [e for e, _ in events if e == PRELOAD_EVENT]
        before = exported.preload_seconds()
        with exported.preloading("map --seed 1"):
            second_preloads = exported.preloads()
            out = ExportedJit(scatter)(key, scene, scale, 0.25)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert (first_preloads, other_preloads, second_preloads, exported.preloads()) == (False, False, True, False)
    # The second session of the key loaded on the background thread only.
    assert len(loaded_on) == 2 and loaded_on[1].startswith("tactile_bb-preload")
    assert [f for e, f in events if e == PRELOAD_EVENT] == [entry.name]
    assert [f for e, f in events if e == exported.LOAD_EVENT] == ["jit(scatter)", "jit(scatter)"]
    assert exported.preload_seconds() > before
    assert _same(out, expected) and _same(other, expected)
    assert listed.read_text().split() == [entry.name]


def test_a_listed_entry_gone_or_damaged_is_read_as_without_the_list(store, xla_compiles_here):
    key, scene, scale = _inputs()
    with exported.preloading("map"):
        expected = ExportedJit(scatter)(key, scene, scale, 0.25)
    (listed,) = store.glob(f"*{PROGRAMS_SUFFIX}")
    (entry,) = store.glob(f"*{SUFFIX}")
    listed.write_text(f"gone{SUFFIX}\n{entry.name}\n")
    entry.write_bytes(entry.read_bytes()[:100])
    with pytest.warns(UserWarning, match="unreadable"), exported.preloading("map"):
        out = ExportedJit(scatter)(key, scene, scale, 0.25)
    assert _same(out, expected)
    assert len(entry.read_bytes()) > 100  # exported anew
    assert listed.read_text().split() == [entry.name]  # the list names what the session used


def test_a_sessions_list_names_the_main_threads_programs_first(store):
    # The command line's first run maps beside the main thread; the next run, whose
    # programs are all stored, maps on the main thread alone and asks for its
    # per-pose programs (the main thread's) first, so they are loaded first.
    # A thread that compiles the main thread's programs ahead of it (the per-pose
    # polish, compiled beside the sampler) counts as the main thread.
    from tactile_bb.compilation import Beside

    key, scene, scale = _inputs()
    with exported.preloading("map"):
        beside = threading.Thread(target=lambda: ExportedJit(scatter, name="beside")(key, scene, scale, 0.25))
        beside.start()
        beside.join()
        ExportedJit(scatter, name="main")(key, scene, scale, 0.25)
        Beside(ExportedJit(scatter, name="ahead"), key, scene, scale, 0.25, after_lowering=True).wait()
    (listed,) = store.glob(f"*{PROGRAMS_SUFFIX}")
    assert [name.split("-")[0] for name in listed.read_text().split()] == ["main", "ahead", "beside"]
