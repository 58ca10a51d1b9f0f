"""Programs traced once: the big programs' StableHLO kept on disk (``jax.export``), so
that a later process skips tracing and lowering them.

JAX's persistent compilation cache keys a program by its lowered form, so every
process still traces and lowers a program before the cache can answer: on a 2-core
CPU, 16 s of a second ``tactile-bb map``'s 23 s of compiling. ``exported_jit(fn)`` is
``eqx.filter_jit(fn)`` (arrays traced, everything else static) until a store is
chosen (``use_exported_store``; the command line and benchmarks choose one beside the
compilation cache). Then each call is looked up by everything that determines its
program:

- the function (module and name) and the package's own source (a digest of every
  ``.py`` file of ``tactile_bb``), so an edit never reuses a stale program;
- the versions of Python and of the libraries a trace runs through (JAX, jaxlib,
  NumPy, Equinox, Optimistix, Lineax) and JAX's flags that change a trace;
- the static arguments (pickled, so every field counts), the arrays' tree, shapes,
  dtypes, weak types and shardings, and the devices (their ids), XLA's flags and the
  backend's build.

A match runs the stored program. Beside its StableHLO an entry keeps the program's
compiled form (``jax.experimental.serialize_executable``): a later process loads it
(one XLA load and no lowering; lowering the fused sampler's program cost 0.18 s of a
second ``tactile-bb map`` on a 2-core CPU) and times the load as a compilation
(``LOAD_EVENT``, which ``mapping.stages`` counts). Only a program XLA compiled in
that process is kept so: a CPU program loaded from the compilation cache serialises
without its kernels. An entry without one runs its StableHLO (``jax.export.deserialize``
and ``Exported.call``, whose compiled form the compilation cache holds). A miss
traces, exports, compiles and stores the program, and runs what it compiled, so a
first and a later run execute the same program. The store only ever saves time: an
entry that cannot be read is replaced, a function that cannot be exported (a host
callback, a static argument that cannot be pickled) runs as ``eqx.filter_jit``
would, and the store keeps at most ``max_bytes`` (the entries used least recently go
first).

Within ``preloading(key)`` (the command line opens one per command, keyed by its
arguments) the compiled programs that the last session of ``key`` used are loaded
on a background thread, in the order it used them, while this session works: a
second ``tactile-bb map`` loads the fused map's program (1.3-1.6 s on a 2-core CPU)
while the per-pose map runs. A program is still timed as ``LOAD_EVENT``, for as
long as the session waited on it; the background thread's own loads are timed as
``PRELOAD_EVENT`` and summed by ``preload_seconds``. The list names the main
thread's programs first (the command line's first map runs its two maps on two
threads; the next runs them one after the other).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import pickle
import platform
import threading
import time
import warnings
import zlib
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.monitoring
from jax.experimental import serialize_executable

from tactile_bb.arrays import device_array
from tactile_bb.files import atomic_write

SUFFIX = ".jaxexport"
# JAX's own timings see no compile when a stored executable loads: the load is timed here.
LOAD_EVENT = "/tactile_bb/exported/executable_load_duration"
PRELOAD_EVENT = "/tactile_bb/exported/executable_preload_duration"
DEFAULT_MAX_BYTES = 512 * 2**20
# An entry is two pickles: the compiled program's bytes (read without importing
# anything, so a background thread can load it), then the rest. Part of every key.
ENTRY_FORMAT = 2
PROGRAMS_SUFFIX = ".programs"  # a session's list of the entries it used, in order
# Libraries whose Python code runs while a program is traced.
TRACED_LIBRARIES = ("jax", "jaxlib", "numpy", "equinox", "optimistix", "lineax")
# JAX settings that change what a trace produces.
TRACE_FLAGS = ("jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable",
               "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_threefry_gpu_kernel_lowering")

_store: dict[str, Any] = {"folder": None, "max_bytes": DEFAULT_MAX_BYTES, "preloader": None, "preloaded_s": 0.0}


def use_exported_store(folder: str | os.PathLike | None, max_bytes: int = DEFAULT_MAX_BYTES) -> Path | None:
    """Keep exported programs under ``folder`` (``None`` turns the store off). Returns
    the folder in use, or None where it is off or cannot be written (a warning)."""
    if max_bytes <= 0:
        raise ValueError(f"max_bytes must be positive, got {max_bytes}")
    if folder is None:
        _store["folder"] = None
        return None
    path = Path(folder).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        warnings.warn(f"exported-program store off: cannot write {path} ({err.strerror or err})", stacklevel=2)
        _store["folder"] = None
        return None
    _store.update(folder=path, max_bytes=int(max_bytes))
    return path


def exported_store() -> Path | None:
    """The folder exported programs are kept in, or None where the store is off."""
    return _store["folder"]


@functools.cache
def source_digest() -> str:
    """SHA-256 of the package's source files, the interpreter and the traced libraries'
    versions: a program exported under another digest is never used."""
    digest = hashlib.sha256(f"python {platform.python_version()}\n".encode())
    for name in TRACED_LIBRARIES:
        try:
            digest.update(f"{name} {metadata.version(name)}\n".encode())
        except metadata.PackageNotFoundError:
            digest.update(f"{name} absent\n".encode())
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _sharding_key(x) -> tuple:
    # The devices count: a compiled program runs on the devices it was compiled for.
    sharding = getattr(x, "sharding", None)
    if isinstance(sharding, jax.sharding.NamedSharding):
        return ("named", tuple(sharding.mesh.shape.items()), str(sharding.spec),
                tuple(d.id for d in sharding.mesh.devices.flat))
    if sharding is None:
        return ("single", jax.devices()[0].id)
    if isinstance(sharding, jax.sharding.SingleDeviceSharding):
        return ("single", next(iter(sharding.device_set)).id)
    return (type(sharding).__name__, str(sharding))


def _leaf_key(x) -> tuple:
    aval = jax.typeof(x)
    return (tuple(aval.shape), str(aval.dtype), bool(getattr(aval, "weak_type", False)), _sharding_key(x))


def _environment_key() -> tuple:
    devices = jax.devices()
    # XLA's flags and the backend's build decide the compiled form kept beside the StableHLO.
    return (tuple((flag, str(getattr(jax.config, flag, None))) for flag in TRACE_FLAGS),
            devices[0].platform, devices[0].device_kind, len(devices), jax.process_count(),
            os.environ.get("XLA_FLAGS", ""), devices[0].client.platform_version)


def _evict(folder: Path, max_bytes: int) -> None:
    entries = []
    for path in folder.glob(f"*{SUFFIX}"):
        try:
            entries.append((path.stat().st_mtime, path.stat().st_size, path))
        except FileNotFoundError:  # another process evicted it
            pass
    total = sum(size for _, size, _ in entries)
    for _, size, path in sorted(entries):
        if total <= max_bytes:
            break
        path.unlink(missing_ok=True)
        total -= size


class _Program(NamedTuple):
    call: Callable  # the flat arrays in, the flat array outputs out
    out_treedef: Any
    out_static: Any


class ExportedJit:
    """``eqx.filter_jit(fn)`` whose programs are kept in the exported-program store;
    see the module docstring."""

    def __init__(self, fn: Callable, name: str | None = None, static_argnums: tuple[int, ...] | None = None):
        functools.update_wrapper(self, fn)
        self._fn = fn
        self._name = name or fn.__name__
        self._static_argnums = None if static_argnums is None else tuple(static_argnums)
        self._jit = eqx.filter_jit(fn) if static_argnums is None else jax.jit(fn, static_argnums=static_argnums)
        self._programs: dict[Any, _Program | None] = {}  # None: this signature runs as filter_jit

    def __call__(self, *args, **kwargs):
        folder = _store["folder"]
        if folder is None:
            return self._jit(*args, **kwargs)
        dynamic, static = self._partition(args, kwargs)
        leaves, treedef = jax.tree.flatten(dynamic)
        # Inside another trace the function is inlined there; an array spread over the
        # processes of a job has no one process's program to keep.
        if any(isinstance(x, jax.core.Tracer) or not getattr(x, "is_fully_addressable", True) for x in leaves):
            return self._jit(*args, **kwargs)
        static_leaves, static_treedef = jax.tree.flatten(static)
        signature = (treedef, static_treedef, tuple(static_leaves), tuple(_leaf_key(x) for x in leaves),
                     _environment_key(), folder)
        if signature not in self._programs:
            self._programs[signature] = self._load_or_export(folder, leaves, treedef, static, signature)
        program = self._programs[signature]
        if program is None:
            return self._jit(*args, **kwargs)
        out = program.call(*leaves)
        return eqx.combine(jax.tree.unflatten(program.out_treedef, out), program.out_static)

    def _partition(self, args, kwargs):
        """(dynamic, static) halves of the arguments, as ``eqx.filter_jit`` splits them or,
        with ``static_argnums``, as ``jax.jit`` does (every other leaf traced, a Python
        number as a weakly typed array)."""
        if self._static_argnums is None:
            return eqx.partition((args, kwargs), eqx.is_array)
        if kwargs:
            raise TypeError(f"{self._name}: keyword arguments are not supported with static_argnums")
        static_at = {i % len(args) for i in self._static_argnums}
        dynamic = tuple(None if i in static_at else jax.tree.map(device_array, a) for i, a in enumerate(args))
        static = tuple(a if i in static_at else jax.tree.map(lambda _: None, a) for i, a in enumerate(args))
        return (dynamic, {}), (static, {})

    def _path(self, folder: Path, treedef, static, signature) -> Path | None:
        try:
            described = pickle.dumps((self._fn.__module__, self._fn.__qualname__, treedef, static, signature[3:5]),
                                     protocol=4)
        except Exception:  # noqa: BLE001 (a static argument that cannot be pickled has no stable key)
            return None
        digest = hashlib.sha256(f"{source_digest()} format {ENTRY_FORMAT}".encode() + described).hexdigest()
        stem = "".join(c if c.isalnum() or c == "_" else "_" for c in self._name)
        return folder / f"{stem}-{digest[:40]}{SUFFIX}"

    def _load_or_export(self, folder: Path, leaves, treedef, static, signature) -> _Program | None:
        path = self._path(folder, treedef, static, signature)
        if path is None:
            return None
        preloader = _store["preloader"]
        if preloader is not None:
            preloader.note_use(path)
        if path.exists():
            try:
                start = time.perf_counter()
                executable, entry = _read_entry(path)
                out_treedef = jax.tree.structure(entry["out_skeleton"])
                os.utime(path)  # recently used: evicted last
                call = preloader.take(path) if preloader is not None else None
                if call is None:
                    call = _load_executable(executable)
                if call is not None:
                    jax.monitoring.record_event_duration_secs(LOAD_EVENT, time.perf_counter() - start,
                                                              fun_name=f"jit({self._name})")
                    return _Program(call, out_treedef, entry["out_static"])
                exported = jax.export.deserialize(bytearray(entry["exported"]))
                return _Program(self._caller(exported), out_treedef, entry["out_static"])
            except Exception as err:  # noqa: BLE001 (a damaged or foreign entry is replaced, never fatal)
                warnings.warn(f"exported program {path.name} unreadable ({type(err).__name__}); exporting anew",
                              stacklevel=3)
                path.unlink(missing_ok=True)
        held = {}

        def flat(*flat_leaves):
            args, kwargs = eqx.combine(jax.tree.unflatten(treedef, flat_leaves), static)
            out_dynamic, out_static = eqx.partition(self._fn(*args, **kwargs), eqx.is_array)
            out_leaves, held["out_treedef"] = jax.tree.flatten(out_dynamic)
            held["out_static"] = out_static
            return out_leaves

        flat.__name__ = flat.__qualname__ = self._name
        try:
            exported = jax.export.export(jax.jit(flat))(*leaves)
            # A tree's structure is kept as a skeleton (its leaves zeros): a pickled treedef
            # of Equinox modules unpickles with sentinels Equinox no longer recognises.
            skeleton = jax.tree.unflatten(held["out_treedef"], [0] * held["out_treedef"].num_leaves)
            compiled, fresh = _compile(self._caller(exported), leaves)
            blob = pickle.dumps(_dump_executable(compiled) if fresh else None, protocol=4) + pickle.dumps(
                {"exported": bytes(exported.serialize()), "out_skeleton": skeleton, "out_static": held["out_static"]},
                protocol=4)
        except Exception as err:  # noqa: BLE001 (what cannot be exported still runs, compiled as before)
            warnings.warn(f"{self._name}: not kept in the exported-program store ({type(err).__name__}: {err})",
                          stacklevel=3)
            return None
        atomic_write(path, lambda f: f.write(blob), binary=True)
        _evict(folder, _store["max_bytes"])
        return _Program(compiled, held["out_treedef"], held["out_static"])

    def _caller(self, exported) -> Callable:
        def call(*flat_leaves):
            return exported.call(*flat_leaves)

        call.__name__ = call.__qualname__ = self._name  # JAX's logs and timings name the program
        return jax.jit(call)

    def lower(self, *args, **kwargs):
        """``eqx.filter_jit``'s lowering (the program as traced here, store or not)."""
        return self._jit.lower(*args, **kwargs)


CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"


def _compile(jitted, leaves) -> tuple[Any, bool]:
    """The compiled program and whether XLA compiled it here: a CPU program loaded from
    the compilation cache serialises without its kernels (it then fails when run),
    so only a fresh compile is kept."""
    hits = []

    def on_event(event: str, **_) -> None:
        if event == CACHE_HIT_EVENT:
            hits.append(event)

    jax.monitoring.register_event_listener(on_event)
    try:
        compiled = jitted.lower(*leaves).compile()
    finally:
        jax.monitoring.unregister_event_listener(on_event)
    return compiled, not hits


def _dump_executable(compiled) -> bytes | None:
    """The compiled program and the ids of the devices it runs on, compressed (None
    where it cannot be serialised: it is then compiled, through the compilation cache,
    in every process)."""
    try:
        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        # serialize() reads the same attribute: the devices the program was compiled for.
        device_ids = [d.id for d in compiled._executable._unloaded_executable.device_list]
        return zlib.compress(pickle.dumps((payload, in_tree, out_tree, device_ids), protocol=4), 1)
    except Exception:  # noqa: BLE001 (a backend without serialisation keeps the StableHLO only)
        return None


def _load_executable(blob: bytes | None):
    if blob is None:
        return None
    payload, in_tree, out_tree, device_ids = pickle.loads(zlib.decompress(blob))
    devices = {d.id: d for d in jax.devices()}
    return serialize_executable.deserialize_and_load(payload, in_tree, out_tree,
                                                     execution_devices=[devices[i] for i in device_ids])


class _BytesOnly(pickle.Unpickler):
    """Unpickles plain data only: no class is looked up (or imported)."""

    def find_class(self, module, name):
        raise pickle.UnpicklingError(f"an entry's compiled program refers to {module}.{name}")


def _read_executable(path: Path) -> bytes | None:
    with path.open("rb") as f:
        return _BytesOnly(f).load()


def _read_entry(path: Path) -> tuple[bytes | None, dict]:
    with path.open("rb") as f:
        return _BytesOnly(f).load(), pickle.load(f)


# A thread that compiles its caller's programs ahead of it (``compilation.Beside``)
# names the caller here: its uses are the caller's, in the session's list.
WORKS_FOR = "tactile_bb_works_for"


def _working_for(thread: threading.Thread) -> threading.Thread:
    return getattr(thread, WORKS_FOR, None) or thread


class _Preloader:
    """Loads the compiled programs a session's ``manifest`` lists, on one background
    thread started by the first program asked for (JAX is running by then, so a
    ``jax.distributed`` job has been joined), and writes the entries this session
    used into it (those of the main thread first, each thread's in order of use)."""

    def __init__(self, folder: Path, manifest: Path):
        self.folder, self.manifest = folder, manifest
        try:
            self.listed = manifest.read_text().split()
        except OSError:  # a first session, or a list that cannot be read: nothing to preload
            self.listed = []
        self.used: list[str] = []
        self.seconds = 0.0
        self._pool: ThreadPoolExecutor | None = None
        self._futures: dict[str, Future] = {}
        self._lock = threading.Lock()  # programs may be asked for from several threads
        self._beside: set[str] = set()  # entries first used on a thread beside the main one

    def note_use(self, path: Path) -> None:
        with self._lock:
            if path.parent == self.folder and path.name not in self.used:
                self.used.append(path.name)
                if _working_for(threading.current_thread()) is not threading.main_thread():
                    self._beside.add(path.name)
            if self._pool is None and self.listed:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="tactile_bb-preload")
                self._futures = {name: self._pool.submit(self._load, self.folder / name) for name in self.listed}

    def _load(self, path: Path):
        start = time.perf_counter()
        try:
            call = _load_executable(_read_executable(path))
        except Exception:  # noqa: BLE001 (gone, damaged or foreign: the session reads it itself and says so)
            call = None
        duration = time.perf_counter() - start
        self.seconds += duration
        jax.monitoring.record_event_duration_secs(PRELOAD_EVENT, duration, fun_name=path.name)
        return call

    def take(self, path: Path):
        """The program loaded from ``path`` in the background (waiting for it), or None."""
        with self._lock:
            future = self._futures.pop(path.name, None) if path.parent == self.folder else None
        return None if future is None else future.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._futures.clear()
        # The main thread's programs first: a next session that runs the same work one
        # piece after the other (nothing left to compile) asks for them first.
        used = [n for n in self.used if n not in self._beside] + [n for n in self.used if n in self._beside]
        if used and used != self.listed:
            try:
                atomic_write(self.manifest, lambda f: f.write("\n".join(used) + "\n"))
            except OSError as err:
                warnings.warn(f"exported-program store: cannot write {self.manifest} ({err.strerror or err})",
                              stacklevel=3)


@contextlib.contextmanager
def preloading(key: str):
    """Within: the compiled programs the last session of ``key`` used load on a
    background thread while this one works (no effect where the store is off); the
    programs this session uses become the list for the next session of ``key``."""
    folder = _store["folder"]
    if folder is None or _store["preloader"] is not None:  # off, or inside another session
        yield
        return
    manifest = folder / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}{PROGRAMS_SUFFIX}"
    preloader = _store["preloader"] = _Preloader(folder, manifest)
    try:
        yield
    finally:
        _store["preloader"] = None
        preloader.close()
        _store["preloaded_s"] += preloader.seconds


def preloads() -> bool:
    """Whether this session has a previous one's list of programs to load in the
    background (those still stored then need no compile)."""
    running = _store["preloader"]
    return running is not None and bool(running.listed)


def preload_seconds() -> float:
    """Seconds spent loading programs on background threads in this process, sessions
    ended and running."""
    running = _store["preloader"]
    return _store["preloaded_s"] + (running.seconds if running is not None else 0.0)


def exported_jit(fn: Callable | None = None, *, name: str | None = None, static_argnums: tuple[int, ...] | None = None):
    """``ExportedJit(fn)``; as a decorator with or without arguments. ``name`` starts
    the store's file names; ``static_argnums`` gives ``jax.jit``'s treatment of the
    arguments instead of ``eqx.filter_jit``'s (a port of a ``jax.jit`` function keeps
    what it traced, so its results do not change)."""
    if fn is None:
        return lambda f: ExportedJit(f, name, static_argnums)
    return ExportedJit(fn, name, static_argnums)


__all__ = ["LOAD_EVENT", "PRELOAD_EVENT", "ExportedJit", "exported_jit", "exported_store", "preload_seconds",
           "preloading", "preloads", "source_digest", "use_exported_store"]
