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
# On a GPU (``-m gpu``) a test process that has run one operation holds no card's
# memory from its subprocesses (JAX takes three quarters of it at the first by default).
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

from tactile_bb.compilation import use_quick_cpu_compilation  # noqa: E402

# As the command line compiles; subprocesses and notebook kernels inherit the flag.
use_quick_cpu_compilation()

import jax  # noqa: E402
import jax.monitoring  # noqa: E402
import pytest  # noqa: E402

from tactile_bb.compilation import use_fewer_collections  # noqa: E402
from tactile_bb.mapping.stages import COMPILE_EVENTS  # noqa: E402

# As the command line runs: the collector seldom walks the heap, which grows here
# with every program the tests compile (tests/test_fused.py alone: 4.7 s of
# collecting at CPython's defaults, 0.9 s so).
use_fewer_collections()

# References are compared in float64 throughout the suite.
jax.config.update("jax_enable_x64", True)


_CPU_BY_TEST: dict[str, float] = {}
_COMPILE_BY_TEST: dict[str, float] = {}
_compiling = [0.0, 0]  # seconds this process spent tracing, lowering and compiling; XLA compiles
# Per program name: [seconds tracing, lowering and compiling, XLA compiles].
_BY_PROGRAM: dict[str, list] = {}
# TACTILE_BB_TEST_COMPILE_LOG=FILE appends every trace, lowering or compile over 1 s, with its test.
_COMPILE_LOG = os.environ.get("TACTILE_BB_TEST_COMPILE_LOG")


def _count(table: dict[str, list], name: str, seconds: float, compiles: int) -> None:
    entry = table.setdefault(name, [0.0, 0])
    entry[0] += seconds
    entry[1] += compiles


def _on_duration(event: str, duration: float, fun_name: str = "?", **_) -> None:
    if event in COMPILE_EVENTS:
        _compiling[0] += duration
        _compiling[1] += event == COMPILE_EVENTS[-1]
        _count(_BY_PROGRAM, fun_name, duration, event == COMPILE_EVENTS[-1])
        if _COMPILE_LOG and duration > 1.0:
            with open(_COMPILE_LOG, "a") as log:
                log.write(f"{os.getpid()}\t{os.environ.get('PYTEST_CURRENT_TEST', '?').split(' ')[0]}\t{event.rsplit('/', 1)[-1]}"
                          f"\t{fun_name}\t{duration:.2f}\n")


jax.monitoring.register_event_duration_secs_listener(_on_duration)


@pytest.fixture(autouse=True)
def _exported_store_stays_off():
    """A test that runs the command line in this process turns the exported-program
    store on (``use_compilation_cache``); later tests run traced programs, as any
    library user does, so a monkeypatched function is traced anew. Command-line
    subprocesses keep the store (in the suite's cache folder)."""
    from tactile_bb.exported import exported_store, use_exported_store

    before = exported_store()
    yield
    use_exported_store(before)


def _cpu_split() -> tuple[float, float]:
    """CPU seconds of this process and of its waited-for children."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, children.ru_utime + children.ru_stime


def _cpu_seconds() -> float:
    return sum(_cpu_split())


# Each file's tests run on one worker (``--dist loadgroup``, every item in its file's
# group: a test without a group would go to any worker, and a file's fixtures and
# programs would be built on both). Notebooks whose kernels compile the same programs
# (02 and 03 the annealing of one small problem; 03 and 06 the per-pose map of the
# paper arena) are one group, run one after the other, so that the later ones load
# those programs from the suite's cache folder.
SHARED_NOTEBOOKS = ("02_blackboard_inference.ipynb", "03_mapping.ipynb", "06_fused_map.ipynb")


def pytest_collection_modifyitems(config, items):
    for item in items:
        group = "notebooks_sharing_programs" if item.path.name in SHARED_NOTEBOOKS else item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    start, compiling = _cpu_seconds(), _compiling[0]
    yield
    _CPU_BY_TEST[item.nodeid] = _cpu_seconds() - start
    _COMPILE_BY_TEST[item.nodeid] = _compiling[0] - compiling


def _accounts() -> dict:
    mine, theirs = _cpu_split()
    return dict(cpu_by_test=_CPU_BY_TEST, compile_by_test=_COMPILE_BY_TEST, mine=mine, theirs=theirs,
                compiling=list(_compiling), by_program=_BY_PROGRAM)


_WORKER_ACCOUNTS: list[dict] = []


def pytest_sessionfinish(session):
    # Under pytest-xdist each worker hands its CPU accounts to the controller, which
    # prints the suite's total (the workers are its children, but not yet reaped).
    if hasattr(session.config, "workeroutput"):
        session.config.workeroutput["tactile_bb_accounts"] = _accounts()


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    accounts = getattr(node, "workeroutput", {}).get("tactile_bb_accounts")
    if accounts:
        _WORKER_ACCOUNTS.append(accounts)


def pytest_terminal_summary(terminalreporter):
    if hasattr(terminalreporter.config, "workeroutput"):
        return
    own = _accounts()
    workers = _WORKER_ACCOUNTS or [own]
    by_test, compile_by_test, by_program = {}, {}, {}
    for accounts in workers:
        by_test.update(accounts["cpu_by_test"])
        compile_by_test.update(accounts["compile_by_test"])
        for name, (seconds, programs) in accounts.get("by_program", {}).items():
            _count(by_program, name, seconds, programs)
    # TACTILE_BB_TEST_CPU_TOP=0 lists every test.
    top = sorted(by_test.items(), key=lambda kv: -kv[1])[:int(os.environ.get("TACTILE_BB_TEST_CPU_TOP", "25")) or None]
    if top:
        terminalreporter.write_line("CPU time of the costliest tests (s, setup and subprocesses included), and the "
                                    "wall time its process spent compiling in them:")
        for nodeid, seconds in top:
            terminalreporter.write_line(f"  {seconds:7.1f}  {compile_by_test.get(nodeid, 0.0):7.1f}  {nodeid}")
    # Where the compile time goes, by program (TACTILE_BB_TEST_PROGRAMS_TOP, 0 for all).
    programs_top = sorted(by_program.items(), key=lambda kv: -kv[1][0])
    programs_top = programs_top[:int(os.environ.get("TACTILE_BB_TEST_PROGRAMS_TOP", "10")) or None]
    if programs_top:
        terminalreporter.write_line("Wall time the test processes spent tracing, lowering and compiling, by program "
                                    "(s, XLA compiles):")
        for name, (seconds, programs) in programs_top:
            terminalreporter.write_line(f"  {seconds:7.1f}  {programs:5d}  {name}")
    # The suite is budgeted by CPU time (a loaded machine stretches wall time).
    mine = sum(a["mine"] for a in workers) + (own["mine"] if _WORKER_ACCOUNTS else 0.0)
    theirs = sum(a["theirs"] for a in workers)
    programs, compiling = sum(a["compiling"][1] for a in workers), sum(a["compiling"][0] for a in workers)
    terminalreporter.write_line(f"pytest CPU time: {(mine + theirs) / 60:.1f} min ({mine / 60:.1f} in pytest's "
                                f"{len(workers)} test process(es) and controller, {theirs / 60:.1f} in subprocesses and "
                                f"notebook kernels); they compiled {programs} programs in {compiling / 60:.1f} min wall")
