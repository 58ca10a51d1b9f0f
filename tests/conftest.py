import atexit
import os
import resource
import shutil
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
# One persistent compilation cache for the whole run, so that subprocess tests and
# notebook kernels (which inherit the environment) reuse each other's compilations.
_CACHE = tempfile.mkdtemp(prefix="tactile_bb_test_jax_cache_")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

from tactile_bb.compilation import use_quick_cpu_compilation  # noqa: E402

# As the command line compiles; subprocesses and notebook kernels inherit the flag.
use_quick_cpu_compilation()

import jax  # noqa: E402
import jax.monitoring  # noqa: E402
import pytest  # noqa: E402

from tactile_bb.mapping.stages import COMPILE_EVENTS  # noqa: E402

# References are compared in float64 throughout the suite.
jax.config.update("jax_enable_x64", True)


_CPU_BY_TEST: dict[str, float] = {}
_COMPILE_BY_TEST: dict[str, float] = {}
_compiling = [0.0, 0]  # seconds this process spent tracing, lowering and compiling; XLA compiles


def _on_duration(event: str, duration: float, **_) -> None:
    if event in COMPILE_EVENTS:
        _compiling[0] += duration
        _compiling[1] += event == COMPILE_EVENTS[-1]


jax.monitoring.register_event_duration_secs_listener(_on_duration)


def _cpu_split() -> tuple[float, float]:
    """CPU seconds of this process and of its waited-for children."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, children.ru_utime + children.ru_stime


def _cpu_seconds() -> float:
    return sum(_cpu_split())


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    start, compiling = _cpu_seconds(), _compiling[0]
    yield
    _CPU_BY_TEST[item.nodeid] = _cpu_seconds() - start
    _COMPILE_BY_TEST[item.nodeid] = _compiling[0] - compiling


def pytest_terminal_summary(terminalreporter):
    top = sorted(_CPU_BY_TEST.items(), key=lambda kv: -kv[1])[:25]
    if top:
        terminalreporter.write_line("CPU time of the costliest tests (s, setup and subprocesses included), and the "
                                    "wall time this process spent compiling in them:")
        for nodeid, seconds in top:
            terminalreporter.write_line(f"  {seconds:7.1f}  {_COMPILE_BY_TEST.get(nodeid, 0.0):7.1f}  {nodeid}")
    # The suite is budgeted by CPU time (a loaded machine stretches wall time).
    mine, theirs = _cpu_split()
    terminalreporter.write_line(f"pytest CPU time: {(mine + theirs) / 60:.1f} min ({mine / 60:.1f} in pytest, "
                                f"{theirs / 60:.1f} in subprocesses and notebook kernels); this process compiled "
                                f"{_compiling[1]} programs in {_compiling[0] / 60:.1f} min wall")
