"""Compile less: JAX's persistent compilation cache, a lighter CPU optimisation level,
a GPU compile spread over the host's cores and without XLA's autotuning, a garbage
collector that seldom walks the heap while programs are traced, all on by default
for the command line; GPU random hashes as kernels, which the per-pose map
lowers with; and a program compiled on a thread beside the caller's work, where the
host has cores to spare.

A first ``tactile-bb map`` spends most of its time compiling; with the cache, later
processes load the compiled programs from disk instead (JAX keys each entry by the
program, the device and the JAX/XLA versions, so a stale entry is never used).
"""

from __future__ import annotations

import contextlib
import gc
import importlib.util
import os
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import jax
import jax.monitoring

from tactile_bb.exported import WORKS_FOR, use_exported_store

ENV_DIR = "TACTILE_BB_CACHE_DIR"  # where the cache lives; "off" (or "0", "") disables it
ENV_EXPORTED = "TACTILE_BB_EXPORTED"  # "off" (or "0") keeps the exported-program store off
OPT_FLAG = "--xla_backend_optimization_level"
GPU_THREADS_FLAG = "--xla_gpu_force_compilation_parallelism"
GPU_AUTOTUNE_FLAG = "--xla_gpu_autotune_level"
# Any PJRT plugin (CUDA, ROCm) installs the jax_plugins namespace; TPUs come with libtpu.
GPU_PLUGINS = ("jax_plugins", "jax_cuda12_plugin", "jax_cuda13_plugin")
ACCELERATOR_PLUGINS = GPU_PLUGINS + ("libtpu",)


def _installed(plugins) -> bool:
    return any(importlib.util.find_spec(name) for name in plugins)


def use_quick_compilation() -> None:
    """The command line's compiler settings, before JAX starts its backends: a lighter
    LLVM level on a CPU (``use_quick_cpu_compilation``), a GPU program's LLVM module
    compiled on every core (``use_parallel_gpu_compilation``) without autotuning
    (``use_untuned_gpu_compilation``), and a garbage collector that seldom walks the
    heap while programs are traced (``use_fewer_collections``)."""
    use_quick_cpu_compilation()
    use_parallel_gpu_compilation()
    use_untuned_gpu_compilation()
    use_fewer_collections()


def use_quick_cpu_compilation(level: int = 1) -> bool:
    """Compile CPU programs at LLVM optimisation ``level`` (XLA's default is 2).

    On a 2-core CPU level 1 cut XLA's compile of a first per-pose map by about 14 % and
    of a small sampler program by up to 40 %, and they ran as fast (the README's speed
    section); the fused map's did not change. Level 0 compiles in half the time
    but runs three times slower. Sets ``XLA_FLAGS``, so it must run before JAX starts
    its backends. Changes nothing where the flag is already set (the user's choice
    stands) or an accelerator plugin is installed (the flag would reach its compiler
    too). Returns whether it set the flag."""
    flags = os.environ.get("XLA_FLAGS", "")
    if OPT_FLAG in flags or _installed(ACCELERATOR_PLUGINS):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {OPT_FLAG}={int(level)}".strip()
    return True


def use_parallel_gpu_compilation(threads: int | None = None) -> bool:
    """Let XLA's GPU compiler split a program's LLVM module over ``threads`` host threads
    (default: the machine's cores, as ``parallel.use_cpu_cores`` counts them; XLA's
    default is one).

    On one H200 with 16 host cores a first one-round fused map took 69.3 and 69.4 s
    with it against 73.4 and 87.3 s without (XLA's compile of it 49.7-49.8 s against
    55.1-62.4 s), and mapped the same. Sets ``XLA_FLAGS``, so it must run before JAX
    starts its backends. Changes nothing where the flag is already set, no GPU plugin
    is installed, or only one thread is given. Returns whether it set the flag."""
    flags = os.environ.get("XLA_FLAGS", "")
    if threads is None:
        threads = os.cpu_count() or 1
    if GPU_THREADS_FLAG in flags or threads < 2 or not _installed(GPU_PLUGINS):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {GPU_THREADS_FLAG}={int(threads)}".strip()
    return True


def use_untuned_gpu_compilation() -> bool:
    """Turn XLA's GPU autotuning off (``--xla_gpu_autotune_level=0``): each kernel's
    default configuration, not the fastest in this process's timing of a few.

    Autotuning is where XLA's compile is not deterministic: near-tied candidates are
    ranked by a noisy clock, and two candidates need not round alike. On one H100 the
    paper arena's per-pose maps of seeds 0-2 came out with other polished poses in 3
    of 9 fresh processes with it; without it, 13 fresh processes on that H100 and on
    H200s gave the same bits. A first map compiled no slower (0.8 s quicker per-pose,
    4.2 s fused, within these hosts' spread), and later maps ran as fast. Sets
    ``XLA_FLAGS``, so it must run before JAX starts its backends. Changes nothing
    where the flag is already set or no GPU plugin is installed. Returns whether it
    set the flag."""
    flags = os.environ.get("XLA_FLAGS", "")
    if GPU_AUTOTUNE_FLAG in flags or not _installed(GPU_PLUGINS):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {GPU_AUTOTUNE_FLAG}=0".strip()
    return True


# Net allocations of tracked objects between two passes over the young generation
# (CPython's default is 700; its oldest generation, the whole heap, is walked after
# ten passes over the middle one).
YOUNG_COLLECTION_EVERY = 50_000


def use_fewer_collections(young: int = YOUNG_COLLECTION_EVERY) -> bool:
    """Let CPython's cyclic garbage collector run rarely while JAX traces and lowers:
    the objects alive now (the imports') are frozen out of its passes (``gc.freeze``),
    and its young generation is collected every ``young`` allocations instead of 700
    (the older ones after 20 and 100 of the younger passes).

    Tracing and lowering a program allocate hundreds of thousands of objects, and at
    the defaults every tenth pass of the middle generation walks the whole heap. On a
    2-core CPU a first per-pose map of the paper arena spent 1.3-1.6 s in the
    collector (six full passes), and 0.12-0.16 s with these settings, on the same
    tables; `tests/test_fused.py` alone 4.7 s against 0.9 s, at the same peak memory.
    What reference counting frees is freed as before; a cycle waits longer. Changes
    nothing where the young generation's threshold is already ``young`` or more (the
    user's choice stands). Returns whether it changed the thresholds."""
    if gc.get_threshold()[0] >= young:
        return False
    gc.freeze()
    gc.set_threshold(young, 20, 100)
    return True


def spare_cores(minimum: int = 2) -> bool:
    """Whether the host has at least ``minimum`` cores, so that a compile on a thread
    beside the caller's (``Beside``) has a core of its own: a core that XLA's
    compile of one program, on one thread, leaves idle. A first per-pose map with
    its polish compiled so took 23.2 s against 25.1 s on a 2-core CPU (means of seven
    alternated pairs) and 20.5 s against 25.9 s on a 16-core H200 host (three).
    Work that already runs two compiles at once (the command line's two maps) asks
    for more."""
    return (os.cpu_count() or 1) >= minimum


LOWERING_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
MIN_LOWERING_S = 0.1  # the per-pose map's sampler lowers in 0.5-1.5 s, an eager operation in milliseconds


class Beside:
    """``fn(*args)`` run on a thread of its own (a daemon: an interrupted caller does
    not wait for it); ``wait()`` joins it and returns its result or raises its error,
    and ``seconds`` is then its wall time. Its compiles are the thread's: ``Stages``
    of the caller's thread does not count them.

    With ``after_lowering`` the thread starts once the caller's thread has lowered its
    next program to StableHLO (a lowering of at least ``MIN_LOWERING_S``: a program,
    not one of the eager operations around it), or calls ``go()`` (where its programs
    were compiled already). JAX traces under Python's lock, and two traces at once
    take as long as one after the other, while XLA's compile, which follows the
    lowering, leaves the lock free. Such a thread compiles its caller's programs
    ahead of it, and the exported-program store lists what it uses as the caller's
    (a next session loads them in the caller's order)."""

    def __init__(self, fn: Callable, *args, name: str = "tactile_bb-beside", after_lowering: bool = False):
        self._outcome: dict = {}
        self.seconds = 0.0
        self._go = threading.Event()
        self._cancelled = False
        self._caller = threading.get_ident()
        if after_lowering:
            jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        else:
            self._go.set()

        def work():
            self._go.wait()
            if after_lowering:
                jax.monitoring.unregister_event_duration_listener(self._on_duration)
            if self._cancelled:
                self._outcome["error"] = RuntimeError(f"{name}: cancelled before it started")
                return
            start = time.perf_counter()
            try:
                self._outcome["result"] = fn(*args)
            except BaseException as err:  # noqa: BLE001 (raised again in the waiting thread)
                self._outcome["error"] = err
            self.seconds = time.perf_counter() - start

        self._thread = threading.Thread(target=work, name=name, daemon=True)
        if after_lowering:
            setattr(self._thread, WORKS_FOR, threading.current_thread())
        self._thread.start()

    def _on_duration(self, event: str, duration: float, **_) -> None:
        if event == LOWERING_EVENT and duration >= MIN_LOWERING_S and threading.get_ident() == self._caller:
            self._go.set()

    def go(self) -> None:
        """Start the work now, if it has not started."""
        self._go.set()

    def cancel(self) -> None:
        """Drop the work if it has not started (the caller failed before its programs
        were compiled): a compile left running would outlive the call, and a process
        that exits meanwhile aborts in XLA. Work already started runs on."""
        self._cancelled = True
        self._go.set()

    def wait(self):
        self.go()
        self._thread.join()
        if "error" in self._outcome:
            raise self._outcome["error"]
        return self._outcome["result"]


@contextlib.contextmanager
def threefry_kernels() -> Iterator[None]:
    """Within (this thread): a program lowered for a GPU runs each threefry hash as one
    kernel of its own (JAX's ``jax_threefry_gpu_kernel_lowering``) instead of inlining
    its twenty rounds into the kernels that use the bits. The bits are the same; XLA
    has less to compile, and each hash is one more kernel launch. No effect on a CPU.

    Measured on one H100 (the paper's 400-pose map, fresh processes on empty caches,
    three alternated pairs): a first map 30.9 s against 42.4 s (means of three), later
    maps 0.321 s against 0.331 s (medians of eighteen), the same maps. A fused-map step, a chain of small
    kernels, took 2.4 times as long on an H200, so the fused map keeps the default."""
    # JAX exposes the setting as a config option only; its scoped form is internal.
    from jax._src import config as jax_config

    state = getattr(jax_config, "threefry_gpu_kernel_lowering", None)
    with state(True) if state is not None else contextlib.nullcontext():
        yield


def default_cache_dir() -> Path:
    """``$TACTILE_BB_CACHE_DIR``, else ``$XDG_CACHE_HOME/tactile_bb/jax`` (``~/.cache`` by default)."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR]).expanduser()
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "tactile_bb" / "jax"


def use_compilation_cache(path: str | os.PathLike | None = None, min_compile_seconds: float = 0.0) -> Path | None:
    """Store compiled programs under ``path`` (default ``default_cache_dir()``) and load
    them in later processes; programs that compile in under ``min_compile_seconds`` are
    not stored (by default every one is: the small programs of op-by-op work, dozens
    in a map, cost 1.8 s of compiling in each new process on a 2-core CPU when they
    were left out, and load in milliseconds). Returns the folder in use, or None
    where the cache is off: disabled by ``TACTILE_BB_CACHE_DIR=off``, or the folder
    cannot be written (a warning, never an error: the cache only saves time). A
    cache folder already chosen through JAX's own setting
    (``JAX_COMPILATION_CACHE_DIR``) is kept. The exported-program store
    (``tactile_bb.exported``: programs traced once, not in every process) goes in
    its ``exported`` subfolder, unless ``TACTILE_BB_EXPORTED=off``."""
    if os.environ.get(ENV_DIR, None) in ("off", "0") or (ENV_DIR in os.environ and not os.environ[ENV_DIR]):
        return None
    if path is None and jax.config.jax_compilation_cache_dir:
        folder = Path(jax.config.jax_compilation_cache_dir)
        _use_store(folder)
        return folder
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        warnings.warn(f"compilation cache off: cannot write {folder} ({err.strerror or err})", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    _use_store(folder)
    return folder


def _use_store(cache_folder: Path) -> None:
    if os.environ.get(ENV_EXPORTED, "").lower() not in ("off", "0"):
        use_exported_store(cache_folder / "exported")
