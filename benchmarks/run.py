"""The one benchmark runner: ``python benchmarks/run.py [--only NAME] [--quick]``.

Prints a table and merges its rows into ``benchmarks/results.json`` (rows keyed by
name, device and batch) and ``benchmarks/RESULTS.md``. Ratios are taken between
rows measured side by side in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

# The runner times fresh processes (first maps, the command line) beside its own rows.
# On a GPU its own process must not hold the card's memory while they run (JAX would
# preallocate three quarters of it, and theirs could not instantiate their programs):
# it allocates as it goes, and the fresh processes preallocate, as the command line does.
_PREALLOCATE = "XLA_PYTHON_CLIENT_PREALLOCATE"
_OWN_PREALLOCATE = _PREALLOCATE not in os.environ
os.environ.setdefault(_PREALLOCATE, "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import tactile_bb as tbb  # noqa: E402
from tactile_bb.compilation import threefry_kernels, use_quick_compilation  # noqa: E402
from tactile_bb.files import atomic_write, write_json  # noqa: E402
from tactile_bb.parallel import shard_batch, use_cpu_cores  # noqa: E402

use_quick_compilation()  # as the CLI does: a lighter LLVM level on a CPU, every core on a GPU's,
use_cpu_cores()  # and batches spread over every core
from tactile_bb.inference import Problem, SamplerConfig  # noqa: E402
from tactile_bb.inference.reference import reference_chains  # noqa: E402
from tactile_bb.inference.sampler import _anneal  # noqa: E402
from tactile_bb.models import delta_leg, leg_row, log_joint, shapelet_cause_sums  # noqa: E402
from tactile_bb.models.synthetic import random_scene  # noqa: E402

PAPER_SIZES = dict(max_tables=16, max_legs=64, capacity=7)


def device_name() -> str:
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        cpu = platform.processor() or "cpu"
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        return f"CPU {cpu} ({os.cpu_count()} cores)"
    return f"{dev.platform.upper()} {dev.device_kind}"


def timed(fn, *args, repeats=5, min_time=0.2):
    """Best wall time of ``fn(*args)`` (blocking), after one warm-up call."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        n, start = 0, time.perf_counter()
        while True:
            jax.block_until_ready(fn(*args))
            n += 1
            elapsed = time.perf_counter() - start
            if elapsed > min_time:
                break
        best = min(best, elapsed / n)
    return best


def batch_scenes(n, seed=0):
    rng = np.random.default_rng(seed)
    scenes = [random_scene(rng, num_tables=12, num_orphans=8, **PAPER_SIZES) for _ in range(min(n, 64))]
    scenes = [scenes[i % len(scenes)] for i in range(n)]
    # Stacked in NumPy: thousands of small device arrays stack slowly in JAX.
    boards = jax.tree.map(lambda *x: jnp.asarray(np.stack([np.asarray(v) for v in x])), *[b for b, _ in scenes])
    shapelets = jax.tree.map(lambda *x: jnp.asarray(np.stack([np.asarray(v) for v in x])), *[s for _, s in scenes])
    return boards, shapelets


def bench_logdensity(batches, quick):
    params = tbb.ModelParams.paper()
    # Chunked so that the pairwise-overlap intermediates of big batches fit in memory.
    full = jax.jit(lambda boards, shapelets: jax.lax.map(lambda bs: log_joint(params, *bs), (boards, shapelets),
                                                          batch_size=min(boards.table_pose.shape[0], 256)))

    def local_fn(b, s, sums, j, rows_new):
        return delta_leg(params, b, s, sums, j, rows_new)[0]

    local = jax.jit(jax.vmap(local_fn))
    for n in batches:
        boards, shapelets = batch_scenes(n)
        sums = jax.vmap(lambda b, s: shapelet_cause_sums(params, b, s))(boards, shapelets)
        j = jnp.arange(n) % 48
        new = jax.vmap(lambda b, jj: leg_row(b, jj))(boards, j)
        new = tbb.LegRow(new.pose + 0.05, new.width, new.texture, new.parent, new.corner, new.active)
        # The full log-joint runs on one device: its chunked lax.map does not shard well.
        t_full = timed(full, boards, shapelets, repeats=2 if quick else 5)
        args = shard_batch((boards, shapelets, sums, j, new))
        t_local = timed(local, *args, repeats=2 if quick else 5)
        yield ("logdensity_full", n, n / t_full, "evaluations/s")
        yield ("logdensity_local", n, n / t_local, "evaluations/s")


def sampler_problem():
    rng = np.random.default_rng(1)
    board, shapelets = random_scene(rng, num_tables=3, num_orphans=2, **PAPER_SIZES)
    params = tbb.ModelParams.paper()
    return Problem.around(params, shapelets), board


def sampler_rate(problem, board, num_chains, steps, config, repeats):
    """Proposals per second of one compiled annealed run at beta = 1."""
    # Problem and board as arguments, not constants: XLA would constant-fold their
    # broadcasts over the chains (minutes of compile at 65536 chains).
    run = jax.jit(lambda k, p, b: _anneal(k, p, b, jnp.ones(steps), num_chains, config, False).states.log_joint)
    return num_chains * steps / timed(run, jax.random.key(0), problem, board, repeats=repeats, min_time=0.0)


def baseline_rows(problem, board, config, quick):
    """The fair CPU baselines on the benchmark's scene: the NumPy sampler on one chain,
    and its Numba build with one chain per core (if Numba is installed)."""

    from tactile_bb.inference.reference import numba

    steps = 300 if quick else 1500
    run = reference_chains(0, problem, board, config, steps, 1, backend="numpy")
    rows = [("sampler_reference_proposals", 1, steps / run.seconds, "proposals/s")]
    if numba is None:
        print("sampler_numba_proposals: not run (pip install -e '.[bench]' brings numba)", flush=True)
        return rows
    cores = os.cpu_count() or 1
    steps = 20_000 if quick else 200_000
    run = reference_chains(0, problem, board, config, steps, cores, backend="numba")
    rows.append(("sampler_numba_proposals", cores, cores * steps / run.seconds, "proposals/s"))
    return rows


def bench_sampler(chains, quick):
    problem, board = sampler_problem()
    config = SamplerConfig()
    # The baselines first, on an idle machine: straight after a big JAX run, XLA's
    # worker threads still hold the cores for a while and halve the NumPy rate. Their
    # rows come first too, so a run cut short during a big batch keeps them.
    yield from baseline_rows(problem, board, config, quick)
    for n in chains:
        # Enough steps that every move type is drawn many times; fewer for big batches.
        steps = 200 if (quick or n >= 1024) else 500
        rate = sampler_rate(problem, board, n, steps, config, repeats=1 if n >= 1024 else 3)
        yield ("sampler_proposals", n, rate, "proposals/s")


def _ess_rows(prefix, batch, log_joint, num_tables, seconds):
    """ESS per second of the log-joint and of the number of tables, ``[chains, T]``
    traces, the first half dropped as burn-in, over the run's whole wall time. Over
    4096 chains, the ESS of the first 4096 scaled by the chain count (the chains are
    independent). A trace that never changes has no ESS: its row is left out, and
    said so."""
    from tactile_bb.inference.diagnostics import ess

    rows = []
    for name, draws in (("log_joint", log_joint), ("num_tables", num_tables)):
        draws = np.asarray(draws, float)[:, draws.shape[1] // 2:]
        scale = 1.0
        if draws.shape[0] > 4096:  # independent chains: ESS grows with their number
            scale, draws = draws.shape[0] / 4096, draws[:4096]
        if np.ptp(draws) == 0:
            print(f"{prefix}_{name}: not written ({batch} chains: the trace is constant)", flush=True)
            continue
        rows.append((f"{prefix}_{name}", batch, scale * ess(draws) / seconds, "ESS/s"))
    return rows


def bench_mixing(quick, chains=None):
    """Effective samples per second at beta = 1 on the benchmark's scene (started from
    its board): the JAX sampler at each chain count, the baselines on one chain
    (NumPy) and one chain per core (Numba). ESS is ArviZ's bulk ESS over chains. Rows
    are yielded as they are measured, so a run cut short keeps the first ones."""

    from tactile_bb.inference.reference import numba

    problem, board = sampler_problem()
    config = SamplerConfig()
    steps = 400 if quick else 2000
    run = reference_chains(0, problem, board, config, steps, 1, backend="numpy")
    yield from _ess_rows("sampler_ess_per_s_reference", 1, run.log_joint, run.num_tables, run.seconds)
    if numba is not None:
        cores = os.cpu_count() or 1
        run = reference_chains(0, problem, board, config, 20 * steps, 4 * cores, backend="numba")
        yield from _ess_rows("sampler_ess_per_s_numba", cores, run.log_joint, run.num_tables, run.seconds)
    gpu = jax.devices()[0].platform != "cpu"
    for n in chains or ([1, 64, 1024, 8192] + ([65536] if gpu else [])):
        n_steps = (steps // 2 if n >= 8192 else steps) if n >= 1024 else 5 * steps
        fn = jax.jit(lambda k, p, b, n=n, t=n_steps: (lambda r: (r.log_joint_trace, r.num_tables_trace))(
            _anneal(k, p, b, jnp.ones(t), n, config, True)))
        seconds = timed(fn, jax.random.key(0), problem, board, repeats=1, min_time=0.0)
        log_joint, num_tables = (np.asarray(x).T for x in fn(jax.random.key(1), problem, board))
        if n == 1:  # ESS over chains needs a chain axis: one chain is one row
            log_joint, num_tables = log_joint.reshape(1, -1), num_tables.reshape(1, -1)
        yield from _ess_rows("sampler_ess_per_s", n, log_joint, num_tables, seconds)


def paper_map_batch(settings):
    """The per-pose map's inputs on the paper arena (realistic noise, seed 0), as
    ``run_mapping`` builds them: ``(arena, params, poses, queues, domains, empty board)``."""
    from tactile_bb.mapping.per_pose import _queues_and_domains, model_params, simulate_shapelets
    from tactile_bb.sim.arena import paper_arena, pose_grid
    from tactile_bb.sim.contacts import noise_preset

    arena = paper_arena()
    params = model_params(arena)
    poses = pose_grid(arena, *settings.grid)
    xy, theta, mask, *_ = simulate_shapelets(jax.random.key(0), arena, poses, noise_preset("realistic"))
    queues, domains = _queues_and_domains(xy, theta, mask, math.hypot(*arena.table_size) + 1.0)
    return arena, params, poses, queues, domains, tbb.Board.empty(settings.max_tables, settings.max_legs, params)


def bench_time_to_map(quick):
    """Wall time until 95 % of the 400 per-pose problems of the paper arena's map have a
    running MAP (best log-joint over the problem's chains so far) within 0.5 nats of
    the MAP log-joint of an independent reference run twenty times the map's schedule
    (other keys, the same chains). Measured along one run of the map's schedule
    continued at beta = 1 to ten times its length: the first step where 95 % are there,
    times that run's wall time per step (one scan: every step costs the same);
    compilation excluded. Also the fraction there at the end of the map's own schedule."""
    from tactile_bb.inference.sampler import anneal_many_jit
    from tactile_bb.mapping.per_pose import MappingSettings

    settings = MappingSettings.fast() if quick else MappingSettings()
    arena, params, poses, shapelets, domains, empty = paper_map_batch(settings)
    schedule, config = settings.schedule(), settings.sampler_config()

    # On a GPU also with eight times the chains: the reference then uses the most.
    chain_counts = [settings.num_chains] + ([8 * settings.num_chains] if jax.devices()[0].platform != "cpu" else [])

    def run(seed, multiple, trace, num_chains):
        sched = jnp.concatenate([schedule, jnp.ones((multiple - 1) * schedule.shape[0], schedule.dtype)])
        keys = jax.random.split(jax.random.key(seed), poses.shape[0])
        with threefry_kernels():  # as the map lowers it
            return anneal_many_jit(keys, params, shapelets, domains, empty, sched, num_chains, config, trace)

    reference = np.asarray(run(100, 20, False, max(chain_counts)).states.map_log_joint).max(-1)  # [problems]
    rows = []
    for n in chain_counts:
        seconds = timed(lambda: run(1, 10, True, n).log_joint_trace, repeats=1, min_time=0.0)
        trace = np.asarray(run(1, 10, True, n).log_joint_trace)  # [problems, T, chains]
        best = np.maximum.accumulate(trace.max(-1), axis=1)
        reached = (best >= reference[:, None] - 0.5).mean(0)  # fraction of the problems, per step
        rows += [(f"time_to_map_reached_at_schedule_end_{n}chains", poses.shape[0],
                  float(reached[schedule.shape[0] - 1]), "fraction"),
                 (f"time_to_map_reached_at_10x_{n}chains", poses.shape[0], float(reached[-1]), "fraction")]
        steps = np.flatnonzero(reached >= 0.95)
        if steps.size:
            rows.append((f"time_to_map_s_{n}chains", poses.shape[0], (steps[0] + 1) / trace.shape[1] * seconds, "s"))
            rows.append((f"time_to_map_steps_{n}chains", poses.shape[0], steps[0] + 1, "steps"))
        else:
            print(f"time_to_map_s_{n}chains: not written (only {reached[-1]:.1%} of the problems there after 10x "
                  "the schedule)", flush=True)
    return rows


def bench_moves(quick, chains=None):
    """Each kernel alone (move weights one-hot) at the largest chain count asked for:
    where the mixture's time goes."""
    from tactile_bb.inference import MOVES

    problem, board = sampler_problem()
    n = max(chains or [1024 if jax.devices()[0].platform == "cpu" else 65536])
    steps = 100 if quick else 200
    for m, move in enumerate(MOVES):
        config = SamplerConfig(move_probs=tuple(float(i == m) for i in range(len(MOVES))))
        yield (f"sampler_move_{move}", n, sampler_rate(problem, board, n, steps, config, repeats=3), "proposals/s")


_FIRST_AND_SECOND = """
import sys, time
from tactile_bb.compilation import use_compilation_cache, use_quick_compilation
from tactile_bb.parallel import use_cpu_cores
use_quick_compilation()
use_cpu_cores(warn=False)
use_compilation_cache()
from tactile_bb.sim.arena import paper_arena
quick = sys.argv[2] == "quick"
if sys.argv[1] == "paper":
    from tactile_bb.mapping import MappingSettings, run_mapping as run
    settings = MappingSettings.fast() if quick else MappingSettings()
else:  # one round of the device's defaults: later rounds reuse its programs
    import dataclasses
    from tactile_bb.mapping.fused import FusedSettings, run_fused_mapping as run
    settings = dataclasses.replace(FusedSettings.fast() if quick else FusedSettings.for_device(), max_rounds=1)
times = []
for seed in (0, 1):
    start = time.perf_counter()
    run(paper_arena(), "realistic", seed, settings)
    times.append(time.perf_counter() - start)
print(*times)
"""


def fresh_process_env(cache_dir, exported: bool = True) -> dict[str, str]:
    """This process's environment for a fresh process whose cache folder is
    ``cache_dir`` (as ``TACTILE_BB_CACHE_DIR`` gives the command line); without
    ``exported`` the exported-program store is off."""
    from tactile_bb.compilation import ENV_DIR, ENV_EXPORTED

    dropped = ("JAX_COMPILATION_CACHE_DIR", ENV_EXPORTED) + ((_PREALLOCATE,) if _OWN_PREALLOCATE else ())
    env = {k: v for k, v in os.environ.items() if k not in dropped}
    env[ENV_DIR] = str(cache_dir)
    if not exported:
        env[ENV_EXPORTED] = "off"
    return env


def first_and_second(mode: str, quick: bool, cache_dir, xla_flags: str | None = None,
                     exported: bool = True) -> tuple[float, float]:
    """Wall times of a first and a second map (seeds 0, 1) in a fresh process whose
    persistent compilation cache is ``cache_dir`` (as the command line runs them),
    with ``XLA_FLAGS`` replaced by ``xla_flags`` if given; without ``exported`` the
    exported-program store is off (every program traced in the process)."""
    import subprocess

    env = fresh_process_env(cache_dir, exported)
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    out = subprocess.run([sys.executable, "-c", _FIRST_AND_SECOND, mode, "quick" if quick else "full"], env=env,
                         capture_output=True, text=True, check=False)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    first, second = (float(x) for x in out.stdout.split()[-2:])
    return first, second


def compile_rows(name: str, mode: str, quick: bool):
    """``{name}`` (a second run), ``{name}_compile`` (a first run's extra time, a cold
    compilation cache) and ``{name}_compile_cached`` (the same in a new process that
    finds the first's cache), each process started as the command line starts; beside
    them, in the same run, both with the exported-program store off
    (``_compile_traced``, ``_compile_cached_traced``: every program traced anew)."""
    import tempfile

    for exported, suffix in ((True, ""), (False, "_traced")):
        with tempfile.TemporaryDirectory(prefix="tactile_bb_bench_cache_") as cache:
            cold_first, cold_second = first_and_second(mode, quick, cache, exported=exported)
            warm_first, warm_second = first_and_second(mode, quick, cache, exported=exported)
        yield from [(f"{name}_compile{suffix}", 400, max(cold_first - cold_second, 0.0), "s"),
                    (f"{name}_compile_cached{suffix}", 400, max(warm_first - warm_second, 0.0), "s")]
        if exported:
            yield (name, 400, cold_second, "s")


def bench_map(quick):
    """The paper's 400-pose map: a second run, a first run's compilation with a cold
    cache and with a warm one (fresh processes, as ``tactile-bb map`` runs); on a CPU
    also both at XLA's default optimisation level (``_xla_o2``) beside the command
    line's level 1, in the same run."""
    import tempfile

    from tactile_bb.compilation import OPT_FLAG

    rows = list(compile_rows("map_400_poses", "paper", quick))
    if jax.devices()[0].platform == "cpu":
        with tempfile.TemporaryDirectory(prefix="tactile_bb_bench_cache_") as cache:
            first, second = first_and_second("paper", quick, cache, f"{OPT_FLAG}=2")
        rows += [("map_400_poses_xla_o2", 400, second, "s"),
                 ("map_400_poses_compile_xla_o2", 400, max(first - second, 0.0), "s")]
    return rows


def cli_map(cache_dir, out, quick: bool) -> tuple[float, float]:
    """Wall seconds of one ``tactile-bb map --arena paper`` in a fresh process on the
    cache folder ``cache_dir``, and the seconds its two maps spent compiling (both
    ``stage_compile_s`` of ``metrics.json`` summed)."""
    import subprocess

    env = fresh_process_env(cache_dir)
    command = [sys.executable, "-m", "tactile_bb.cli", "map", "--arena", "paper", "--out", str(out)]
    start = time.perf_counter()
    done = subprocess.run(command + (["--fast"] if quick else []), env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(done.stderr[-2000:])
    metrics = json.loads((Path(out) / "metrics.json").read_text())
    return wall, sum(metrics["stage_compile_s"].values()) + sum(metrics["per_pose"]["stage_compile_s"].values())


def bench_cli(quick):
    """The README's main command as a user runs it: a first run on an empty cache
    folder, then a second (``cli_map_second``), which loads the programs the first
    used on a background thread while it works, and beside it, in the same call, a
    second run with the list of those programs moved away (``_no_preload``): each
    with the seconds it spent compiling (``_compile``, ``stage_compile_s`` of both
    maps). Runs with no list (the first, ``_no_preload``) run their two maps side by
    side, so their ``_compile`` sums two threads' overlapping seconds."""
    import tempfile

    from tactile_bb.exported import PROGRAMS_SUFFIX

    with tempfile.TemporaryDirectory(prefix="tactile_bb_bench_cache_") as cache, \
            tempfile.TemporaryDirectory(prefix="tactile_bb_bench_out_") as out:
        wall, compiling = cli_map(cache, Path(out) / "first", quick)
        yield from [("cli_map_first", 400, wall, "s"), ("cli_map_first_compile", 400, compiling, "s")]
        wall, compiling = cli_map(cache, Path(out) / "second", quick)
        yield from [("cli_map_second", 400, wall, "s"), ("cli_map_second_compile", 400, compiling, "s")]
        for listed in (Path(cache) / "exported").glob(f"*{PROGRAMS_SUFFIX}"):
            listed.unlink()
        wall, compiling = cli_map(cache, Path(out) / "third", quick)
        yield from [("cli_map_second_no_preload", 400, wall, "s"),
                    ("cli_map_second_no_preload_compile", 400, compiling, "s")]


def bench_compile(quick):
    """Where a first 400-pose map's compile time goes: for each compiled stage of
    ``run_mapping`` (contacts, inference, polish), tracing and lowering to StableHLO,
    then XLA's compile (``jax.stages``), on the map's own inputs."""
    from tactile_bb.inference.sampler import anneal_many_jit
    from tactile_bb.mapping.per_pose import MappingSettings, _polish_jit
    from tactile_bb.sim.arena import paper_arena, pose_grid
    from tactile_bb.sim.contacts import Robot, whisker_contacts

    arena, settings = paper_arena(), (MappingSettings.fast() if quick else MappingSettings())
    poses = pose_grid(arena, *settings.grid)
    legs, walls = jnp.asarray(arena.leg_poses()), jnp.asarray(np.asarray(arena.walls, float))

    def timed_stage(name, lower):
        start = time.perf_counter()
        lowered = lower()
        traced = time.perf_counter() - start
        start = time.perf_counter()
        lowered.compile()
        return [(f"map_compile_{name}_lower", poses.shape[0], traced, "s"),
                (f"map_compile_{name}_xla", poses.shape[0], time.perf_counter() - start, "s")]

    # Contacts first: simulating the shapelets below compiles that stage.
    rows = timed_stage("contacts", lambda: jax.jit(whisker_contacts, static_argnums=0).lower(
        Robot(), jnp.asarray(poses), legs, arena.leg_width, walls))
    _, params, _, shapelets, domains, empty = paper_map_batch(settings)
    keys = jax.random.split(jax.random.key(1), poses.shape[0])
    boards = jax.tree.map(lambda x: jnp.broadcast_to(x, (poses.shape[0],) + x.shape), empty)
    with threefry_kernels():  # as the map lowers it
        rows += timed_stage("inference", lambda: anneal_many_jit.lower(
            keys, params, shapelets, domains, empty, settings.schedule(), settings.num_chains,
            settings.sampler_config(), False))
    rows += timed_stage("polish", lambda: _polish_jit.lower(params, boards, shapelets, settings.polish_steps))
    return rows


def bench_fused_map(quick):
    """The fused map of the paper arena, 400 poses: the device's default run
    (``FusedSettings.for_device``; seed 1, after a first that compiled), on an
    accelerator the CPU's defaults beside it, then one round's second run and a first
    run's compilation with a cold and a warm cache (fresh processes, as ``tactile-bb
    map`` runs). Rows are yielded as they are measured, so a run cut short keeps the
    first ones."""
    from tactile_bb.mapping.fused import FusedSettings, run_fused_mapping
    from tactile_bb.sim.arena import paper_arena

    settings = FusedSettings.fast() if quick else FusedSettings.for_device()
    run_fused_mapping(paper_arena(), "realistic", 0, dataclasses.replace(settings, max_rounds=1))
    start = time.perf_counter()
    result = run_fused_mapping(paper_arena(), "realistic", 1, settings)
    default = time.perf_counter() - start
    yield from [("map_fused_400_poses", 400, default, "s"),
                ("map_fused_400_poses_rounds", 400, result.diagnostics["rounds"], "rounds"),
                ("map_fused_400_poses_f1", 400, result.metrics["f1"], "F1")]
    if not quick and settings != FusedSettings():
        # An accelerator's defaults beside the CPU's, on the same card.
        cpu = FusedSettings()
        run_fused_mapping(paper_arena(), "realistic", 0, dataclasses.replace(cpu, max_rounds=1))
        start = time.perf_counter()
        result = run_fused_mapping(paper_arena(), "realistic", 1, cpu)
        yield from [("map_fused_400_poses_cpu_settings", 400, time.perf_counter() - start, "s"),
                    ("map_fused_400_poses_cpu_settings_rounds", 400, result.diagnostics["rounds"], "rounds"),
                    ("map_fused_400_poses_cpu_settings_f1", 400, result.metrics["f1"], "F1")]
    for name, batch, value, unit in compile_rows("map_fused_400_poses", "fused", quick):
        yield (name.replace("map_fused_400_poses", "map_fused_400_poses_one_round") if name == "map_fused_400_poses"
               else name, batch, value, unit)


def bench_fused_moves(quick):
    """Seconds per move of the arena sampler against the number of shapelets S, at the
    paper arena's report density (0.77 per dm^2) over a square arena growing with S,
    boards of the default capacities filled by 1 000 steps, 16 chains, every move
    type mixed as in a run: ``fused_move_cost``, the steps alone, and
    ``fused_refresh_cost``, one exact refresh of a chain's caches, O((M + W) S), which
    the sampler runs about every 500 steps and once at the end of a run."""
    from tactile_bb.inference import fused as F
    from tactile_bb.inference import geometric_ladder
    from tactile_bb.mapping.fused import FusedSettings, fused_config
    from tactile_bb.models.arena import ArenaBoard, ArenaModel, arena_data, rasterise_free_space

    settings = FusedSettings()
    steps = 200 if quick else 1000
    params = tbb.ModelParams.paper()
    base = fused_config(settings)
    config = F.FusedConfig(base=base.base, refresh_every=10**9)
    ladder = geometric_ladder(settings.num_rungs, settings.beta_min)
    rows = []
    for count in (100, 1000, 10000):
        rng = np.random.default_rng(0)
        side = math.sqrt(count / 0.77)
        xy = rng.uniform(0, side, (count, 2))
        theta = rng.uniform(-math.pi, math.pi, count)
        domain = np.array([-2.0, side + 2, -2.0, side + 2])
        free = rasterise_free_space(np.zeros((0, 2)), np.zeros((0, 2)), domain)
        model = ArenaModel(params)
        data, _ = arena_data(xy, theta, np.ones(count, bool), free, domain, model.cell, capacity=32)
        problem = F.FusedProblem(model, data)
        empty = ArenaBoard.empty(settings.max_tables, settings.max_legs, settings.max_walls, params)
        states = F.initial_states(problem, empty, settings.num_rungs, settings.num_chains, config)
        states = F.run_fused(jax.random.key(0), problem, states, ladder, 4, 250, config=config).states  # boards fill up
        chains = settings.num_rungs * settings.num_chains
        betas = jnp.ones(chains, states.log_joint.dtype)

        @jax.jit
        def run(key, states=states):
            # The sampler's step alone, scanned: a run's final refresh would dominate.
            def body(states, k):
                return F.fused_step(k, states, problem, betas, config)[0], None
            return jax.lax.scan(body, states, jax.random.split(key, steps))[0].log_joint

        rows.append(("fused_move_cost", count, timed(run, jax.random.key(1), repeats=3) / (steps * chains), "s/move"))
        refresh = jax.jit(jax.vmap(lambda s: F.refresh(problem, s, config)))
        rows.append(("fused_refresh_cost", count, timed(refresh, states, repeats=3) / chains, "s/chain"))
    return rows


def bench_explore(quick):
    """One exploration decision on ``random_arena(1)`` (the 15 x 15 x 4 pose grid):
    the fused map's update after a whisk plus the scoring of every candidate, the
    median over a run of whisks after a first run that compiled; per policy, and
    the corrected policy's two parts."""
    from tactile_bb.exploration.loop import Explorer, ExploreSettings
    from tactile_bb.sim.arena import random_arena

    poses = 10 if quick else 40
    explorer = Explorer(random_arena(1), "realistic", 1, ExploreSettings(num_poses=poses))
    rows = []
    for policy in ("corrected", "paper"):
        explorer.run(policy, jax.random.key(0))  # compiles
        out = explorer.run(policy, jax.random.key(1))
        update, score = np.median(out["update_s"]), np.median(out["score_s"])
        name = "explore_decision" if policy == "corrected" else f"explore_decision_{policy}"
        rows.append((name, poses, float(np.median(np.add(out["update_s"], out["score_s"]))), "s"))
        if policy == "corrected":
            rows += [("explore_update", poses, float(update), "s"), ("explore_score", poses, float(score), "s")]
    return rows


def _compiled(fn, *args):
    """``fn`` compiled for ``args``, and the bytes XLA's own analysis gives its program:
    arguments, outputs and temporaries, less what outputs alias (the memory one call
    holds on the device)."""
    compiled = jax.jit(fn).lower(*args).compile()
    memory = compiled.memory_analysis()
    size = (float("nan") if memory is None else memory.argument_size_in_bytes + memory.output_size_in_bytes
            + memory.temp_size_in_bytes - memory.alias_size_in_bytes)
    return compiled, size


SCALING_CHAINS = {"cpu": (1, 16, 256, 4096, 16384), "accelerator": (1, 16, 256, 4096, 65536)}
SCALING_POSES = (1, 10, 100, 400, 1000, 4000)


def bench_scaling(quick, chain_counts=None, pose_counts=None):
    """Cost curves: seconds against the work, and the compiled program's memory.

    ``scaling_chains_*``: one blackboard step (the default move mixture at beta = 1, the
    sampler benchmark's scene) against the number of chains; ``scaling_poses_*``: the
    per-pose map's inference (the map's schedule and 4 chains, batches split over the
    devices as the command line does) against the number of poses, the paper arena's
    400 queues repeated; the fused map's cost against the number of shapelets is
    ``fused_move_cost`` (``--only fused_moves``). Compilation excluded."""
    from tactile_bb.inference.sampler import anneal_many_jit
    from tactile_bb.mapping import MappingSettings

    problem, board = sampler_problem()
    config = SamplerConfig()
    kind = "cpu" if jax.devices()[0].platform == "cpu" else "accelerator"
    steps = 50 if quick else 200
    for n in (SCALING_CHAINS[kind][: 3 if quick else None] if chain_counts is None else chain_counts):
        run, size = _compiled(lambda k, p, b, n=n: _anneal(k, p, b, jnp.ones(steps), n, config, False).states.log_joint,
                              jax.random.key(0), problem, board)
        seconds = timed(run, jax.random.key(0), problem, board, repeats=1 if n >= 4096 else 3, min_time=0.0)
        yield ("scaling_chains_step_s", n, seconds / steps, "s/step")
        yield ("scaling_chains_bytes", n, size, "bytes")

    settings = MappingSettings()
    _, params, poses, queues, domains, empty = paper_map_batch(settings)
    schedule, sampler = settings.schedule(), settings.sampler_config()
    for count in (SCALING_POSES[: 3 if quick else None] if pose_counts is None else pose_counts):
        index = np.arange(count) % poses.shape[0]
        batch = (jax.random.split(jax.random.key(1), count), jax.tree.map(lambda x: x[index], queues), domains[index])
        batch = shard_batch(batch, count)
        with threefry_kernels():  # as the map lowers it
            run, size = _compiled(lambda k, sh, d: anneal_many_jit(k, params, sh, d, empty, schedule,
                                                                   settings.num_chains, sampler).states.log_joint, *batch)
        yield ("scaling_poses_s", count, timed(run, *batch, repeats=1 if count >= 1000 else 3, min_time=0.0), "s")
        yield ("scaling_poses_bytes", count, size, "bytes")


SCALING_ROWS = ("scaling_chains_step_s", "scaling_chains_bytes", "scaling_poses_s", "scaling_poses_bytes",
                "fused_move_cost")


def plot_scaling(rows, device, redraw: bool = True) -> Path | None:
    """``benchmarks/scaling_<device>.png``: the cost curves of one device's rows (log-log),
    or None where it has none. Without ``redraw`` the plot already drawn is kept."""
    slug = "".join(c if c.isalnum() else "_" for c in device.lower()).strip("_")
    path = HERE / f"scaling_{slug}.png"
    if not redraw and path.exists():
        return path
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # (time row, its memory row, x label, y label)
    series = (("scaling_chains_step_s", "scaling_chains_bytes", "chains", "seconds per step"),
              ("scaling_poses_s", "scaling_poses_bytes", "poses", "seconds"),
              ("fused_move_cost", None, "shapelets (fused map)", "seconds per chain-move"))
    by = {name: sorted((r["batch"], r["value"]) for r in rows if r["device"] == device and r["name"] == name)
          for group in series for name in group[:2] if name}
    if not by["scaling_chains_step_s"] and not by["scaling_poses_s"]:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (name, memory_name, xlabel, ylabel) in zip(axes, series):
        points = by[name]
        if points:
            x, y = np.array(points).T
            ax.loglog(x, y, "o-", label=ylabel)
            if name == "scaling_chains_step_s":  # per-chain cost falls while the device fills
                ax.loglog(x, y / x, "s--", label="seconds per chain-step")
            elif y.max() < 10 * y.min():  # a flat curve drawn flat: at least a decade of axis
                ax.set_ylim(y.min() / 3, y.max() * 3)
        memory = [(b, v) for b, v in by.get(memory_name, []) if math.isfinite(v)]
        if memory:
            mx, my = np.array(memory).T
            twin = ax.twinx()
            twin.loglog(mx, my / 2**20, "^:", color="tab:red")
            twin.set_ylabel("program memory (MiB)", color="tab:red")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if points:
            ax.legend(fontsize=7, loc="upper left")
        else:
            ax.text(0.5, 0.5, "not measured", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(device)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110), binary=True)
    plt.close(fig)
    return path


def physics_inputs(batch, steps):
    """A post pressed across the whisker at a per-run depth: every run in contact."""
    from tactile_bb.sim.physics import planar_quat

    depth = np.linspace(0.002, 0.006, batch)[:, None]
    y = 0.004 - depth * np.linspace(0.0, 1.0, steps)[None]
    pos = np.stack([np.full((batch, steps), 0.1), y, np.zeros((batch, steps))], -1)
    return pos, planar_quat(np.zeros((batch, steps)))


def bench_physics(quick):
    """Whisker-model physics steps per second: the C rollout on every core, and MJX on a GPU."""

    from tactile_bb.sim.physics import mjx_rollout_fn, rollout_c
    from tactile_bb.sim.whisker import POLE, WhiskerSpec

    spec = WhiskerSpec()
    steps = 400
    batch = 256 if quick else 1024
    pos, quat = physics_inputs(batch, steps)
    rollout_c(spec, pos[:8], quat[:8], POLE)  # warm-up
    start = time.perf_counter()
    rollout_c(spec, pos, quat, POLE)
    elapsed = time.perf_counter() - start
    yield (f"physics_c_steps_{os.cpu_count()}cores", batch, batch * steps / elapsed, "steps/s")
    if jax.devices()[0].platform == "cpu":
        return  # MJX on a CPU is orders of magnitude slower than the C engine
    import importlib.util

    from tactile_bb.sim.physics import check_overflow

    for impl in ("jax", "warp"):
        if impl == "warp" and importlib.util.find_spec("warp") is None:
            print("physics_mjx_steps_warp: not run (the Warp implementation needs warp-lang: "
                  "pip install -e '.[gpu]')", flush=True)
            continue
        for n in ([1024] if quick else [1024, 8192, 32768]):
            p, q = (jnp.asarray(x, jnp.float32) for x in physics_inputs(n, steps))
            start = time.perf_counter()
            fn = mjx_rollout_fn(spec, POLE, impl, n if impl == "warp" else None)
            _, overflow = jax.block_until_ready(fn(p, q))
            first = time.perf_counter() - start
            check_overflow(overflow, impl)  # a dropped contact makes the rate meaningless: fail instead
            t = timed(lambda: check_overflow(jax.block_until_ready(fn(p, q))[1], impl), repeats=2, min_time=0.0)
            yield (f"physics_mjx_steps_{impl}", n, n * steps / t, "steps/s")
            yield (f"physics_mjx_compile_{impl}", n, first - t, "s")


BENCHES = {
    "logdensity": lambda quick: bench_logdensity([1, 64, 1024] if quick else [1, 64, 1024, 8192], quick),
    "sampler": lambda quick, chains=None: bench_sampler(chains or ([1, 64, 1024] if quick else [1, 64, 1024, 8192]
                                           + ([65536] if jax.devices()[0].platform != "cpu" else [])), quick),
    "moves": bench_moves,
    "mixing": bench_mixing,
    "time_to_map": bench_time_to_map,
    "map": bench_map,
    "cli": bench_cli,
    "compile": bench_compile,
    "fused_map": bench_fused_map,
    "fused_moves": bench_fused_moves,
    "physics": bench_physics,
    "explore": bench_explore,
    "scaling": bench_scaling,
}


def versions():
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "numpy", "equinox", "optimistix", "mujoco", "mujoco-mjx"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def baseline_ratios(by) -> list[str]:
    """The JAX sampler against both fair baselines, in proposals/s and in ESS/s (the best
    JAX chain count of each measure), for rows of one device and date."""
    out = []
    ref = by.get(("sampler_reference_proposals", 1))
    numba_rows = {b: v for (n, b), v in by.items() if n == "sampler_numba_proposals"}
    jax_rates = {b: v for (n, b), v in by.items() if n == "sampler_proposals"}
    if jax_rates:
        best_n = max(jax_rates, key=jax_rates.get)
        if ref:
            out.append(f"sampler at {best_n} chains / NumPy baseline (1 chain): {jax_rates[best_n] / ref:.0f}x")
        for cores, rate in numba_rows.items():
            out.append(f"sampler at {best_n} chains / Numba baseline ({cores} chains on {cores} cores): "
                       f"{jax_rates[best_n] / rate:.1f}x")
    for quantity in ("log_joint", "num_tables"):
        jax_ess = {b: v for (n, b), v in by.items() if n == f"sampler_ess_per_s_{quantity}"}
        if not jax_ess:
            continue
        best_n = max(jax_ess, key=jax_ess.get)
        for base, label in (("reference", "NumPy baseline"), ("numba", "Numba baseline")):
            for b, v in ((b, v) for (n, b), v in by.items() if n == f"sampler_ess_per_s_{base}_{quantity}"):
                out.append(f"ESS/s of the {quantity.replace('_', ' ')} at {best_n} chains / {label} ({b} "
                           f"{'core' if b == 1 else 'cores'}): {jax_ess[best_n] / v:.1f}x")
    return out


def write_results(new_rows, device):
    path = HERE / "results.json"
    rows = json.loads(path.read_text()) if path.exists() else []
    keys = {(r["name"], r["device"], r["batch"]) for r in new_rows}
    rows = [r for r in rows if (r["name"], r["device"], r["batch"]) not in keys] + new_rows
    rows.sort(key=lambda r: (r["device"], r["name"], r["batch"]))
    write_json(path, rows)
    lines = ["# Benchmark results", "", "Written by `python benchmarks/run.py`; every number below was measured by it.", ""]
    for dev in sorted({r["device"] for r in rows}):
        dev_rows = [r for r in rows if r["device"] == dev]
        newest = max(dev_rows, key=lambda r: r["date"])
        lines += [f"## {dev}", "", f"Versions (newest rows, {newest['date']}): "
                  + ", ".join(f"{k} {v}" for k, v in newest["versions"].items()), "",
                  "| benchmark | batch | value | unit | measured |", "|---|---:|---:|---|---|"]
        for r in dev_rows:
            lines.append(f"| {r['name']} | {r['batch']} | {r['value']:.4g} | {r['unit']} | {r['date']} |")
        by = {(r["name"], r["batch"]): r["value"] for r in dev_rows}
        ratios = []
        for n in (1, 64, 1024, 8192):
            if ("logdensity_local", n) in by and ("logdensity_full", n) in by:
                ratios.append(f"local / full log-density at batch {n}: {by[('logdensity_local', n)] / by[('logdensity_full', n)]:.1f}x")
        # Baseline ratios only between rows of one day's run, newest day first: a later
        # run of some rows (proposals only, say) must not hide another day's (ESS), nor
        # pair them with rows of another day.
        for day in sorted({r["date"] for r in dev_rows}, reverse=True):
            rows_of_day = {(r["name"], r["batch"]): r["value"] for r in dev_rows if r["date"] == day}
            ratios += [f"{line} ({day})" for line in baseline_ratios(rows_of_day)]
        moves = [by.get(("fused_move_cost", n)) for n in (100, 1000, 10000)]
        if all(moves):
            ratios.append(f"fused move cost at 10 000 / 100 shapelets: {moves[2] / moves[0]:.2f}x "
                          f"(1 000 / 100: {moves[1] / moves[0]:.2f}x)")
        if ratios:
            lines += ["", "Ratios (same run, same device):", ""] + [f"- {x}" for x in ratios]
        # Drawn again only when its rows change (the runner writes after every row).
        plot = plot_scaling(rows, dev, redraw=not new_rows or any(r["name"] in SCALING_ROWS for r in new_rows))
        if plot is not None:
            lines += ["", f"Cost curves (`--only scaling`, and `fused_move_cost`): ![cost curves]({plot.name})"]
        lines.append("")
    notes = HERE / "NOTES.md"
    if notes.exists():
        lines += [notes.read_text()]
    text = "\n".join(lines)
    atomic_write(HERE / "RESULTS.md", lambda f: f.write(text))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--only", choices=sorted(BENCHES), action="append", help="run only these benchmarks")
    parser.add_argument("--quick", action="store_true", help="fewer batches and repeats")
    parser.add_argument("--no-write", action="store_true", help="print only")
    counts = lambda v: [] if v == "none" else [int(x) for x in v.split(",")]  # noqa: E731
    parser.add_argument("--chains", type=counts,
                        help="chain counts, e.g. 8192,65536 (sampler, mixing, scaling; moves: the largest; "
                             "'none' skips scaling's chains curve)")
    parser.add_argument("--poses", type=counts, help="scaling's pose counts, e.g. 1000,4000 ('none' skips the curve)")
    args = parser.parse_args(argv)
    device = device_name()
    date = datetime.date.today().isoformat()
    vers = versions()
    rows = []
    for name in args.only or [b for b in BENCHES if b not in ("moves", "scaling")]:  # these on request
        run_bench = (BENCHES[name](args.quick, args.chains) if name in ("sampler", "moves", "mixing")
                     else bench_scaling(args.quick, args.chains, args.poses) if name == "scaling"
                     else BENCHES[name](args.quick))
        for bench, batch, value, unit in run_bench:
            row = dict(name=bench, device=device, batch=batch, value=float(value), unit=unit, date=date, versions=vers)
            rows.append(row)
            print(f"{bench:32s} {batch:>6d} {value:14.4g} {unit}", flush=True)
            if not args.no_write:  # after every row, so an interrupted run keeps what it measured
                write_results([row], device)


if __name__ == "__main__":
    main()
