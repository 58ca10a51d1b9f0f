"""The fused map: one posterior over the arena's tables, legs and wall pieces given
every report of the trajectory and the free space its whiskers swept
(``tactile_bb.models.arena``, sampled by ``tactile_bb.inference.fused``).

Pipeline: poses -> contacts and swept segments -> reports -> the arena's data (a
grid of shapelets, a free-space raster) -> parallel tempering of the arena board ->
posterior samples -> the map (``summarise``; the clustering in ``mapping.summary``):
tables clustered across samples, each with its existence probability (the fraction
of samples holding it), mean pose and pose covariance, and its legs; the wall pieces
of the best chain -> its scores (``mapping.scoring.score_fused``).

``run_fused_mapping`` does all of it in one batch, continuing the chains (one
compiled run, rounds of ``num_samples`` records) until the R-hat of the table count
over the ladders reaches ``target_rhat``, the count stops drifting between rounds and
the map's confident tables are those of the round before (``mapping.stopping``), or
``max_rounds`` ran; ``FusedMapper`` does it along the trajectory, one stretch of
poses at a time, each run warm-started from the last with every state kept at its
rung.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tactile_bb.checkpoint import Checkpoint, CheckpointError, digest_of
from tactile_bb.distributed import Share
from tactile_bb.inference import blackboard as bb
from tactile_bb.inference import geometric_ladder
from tactile_bb.inference import proposals as Q
from tactile_bb.inference.diagnostics import import_arviz_in_background
from tactile_bb.inference.fused import (FusedConfig, FusedProblem, FusedRun, concatenate_runs, initial_states,
                                       run_fused, run_jit, rung_ordered_states)
from tactile_bb.mapping.ladders import block_of, fewest, gathered_counts, gathered_run
from tactile_bb.mapping.per_pose import model_params, report_noise, simulate_reports
from tactile_bb.mapping.stages import Stages
from tactile_bb.mapping.scoring import score_fused
from tactile_bb.mapping.stopping import cold_table_counts, count_rhat, map_held_still, round_drift, stop_reason
from tactile_bb.mapping.summary import map_tables, summarise_posts, wall_segments
from tactile_bb.models.arena import ArenaBoard, ArenaModel, arena_data, build_grid, rasterise_free_space
from tactile_bb.models.classes import TableClasses
from tactile_bb.params import ModelParams
from tactile_bb.physical_sensor import PhysicalSensor
from tactile_bb.sim.arena import Arena, pose_grid
from tactile_bb.sim.contacts import NoiseModel, Robot, noise_preset


# Rungs per ladder on an accelerator (``FusedSettings.for_device``): with 4 the paper arena's
# neighbouring rungs swapped at 0.2-0.9 %, with 16 at 17-43 %.
ACCELERATOR_RUNGS = 16


@dataclass(frozen=True)
class FusedSettings:
    """Settings of a fused-map run (lengths in dm).

    ``walls``, ``free_space`` and ``side_rule`` choose the model (the ablation turns
    them off one at a time); the rest size the boards and the tempering run: ``num_rungs``
    inverse temperatures from 1 down to ``beta_min``, ``num_chains`` ladders, and
    ``num_samples`` records ``thin`` steps apart per round, at least ``min_rounds``
    and at most ``max_rounds`` rounds, until the table count's R-hat is at most
    ``target_rhat`` and its mean over the last round differs from the round before's
    by at most ``max_count_drift`` tables; the first ``burn_in`` fraction of all
    records is discarded."""

    walls: bool = True
    free_space: bool = True
    side_rule: str = "soft"
    max_tables: int = 16
    max_legs: int = 80
    max_walls: int = 160
    num_rungs: int = 4
    beta_min: float = 0.3
    num_chains: int = 4
    num_samples: int = 150
    thin: int = 50
    burn_in: float = 0.5
    # The run is continued, num_samples records at a time, until the R-hat of the
    # table count at beta = 1 is at most target_rhat and the count no longer drifts,
    # or max_rounds ran. R-hat alone stopped chains that agreed while they were still
    # finding tables (they all climb together): the drift between rounds sees that.
    target_rhat: float = 1.1
    max_count_drift: float = 0.5
    # The count's R-hat also dips under target_rhat by chance while the ladders still
    # disagree on a table; with hold_still the rounds go on until, besides, the map's
    # confident tables (existence >= existence_threshold) are those of one round before.
    hold_still: bool = True
    min_rounds: int = 2
    max_rounds: int = 8
    existence_threshold: float = 0.5
    match_distance: float = 1.0
    match_angle: float = 0.25
    grid: tuple[int, int, int] = (10, 10, 4)
    # The rival table sizes (width, breadth[, leg width]; dm) the model weighs, equally
    # likely, with the paper's leg width where none is given: the robot is not told
    # the arena's. A square frame is a chair's. None: every table has the size the
    # arena was built with (the model is told it, as in the paper).
    table_sizes: tuple[tuple[float, ...], ...] | None = ((6.0, 4.0), (8.0, 5.0))

    def __post_init__(self):
        if self.table_sizes is not None:
            if (not isinstance(self.table_sizes, (tuple, list)) or len(self.table_sizes) < 1
                    or any(not isinstance(z, (tuple, list)) or len(z) not in (2, 3) for z in self.table_sizes)):
                raise ValueError("FusedSettings.table_sizes must be ((width, breadth[, leg_width]), ...), "
                                 f"got {self.table_sizes!r}")
            try:  # a stand-in leg width where none is given (the model's comes with its parameters)
                TableClasses.checked([list(z[:2]) + [z[2] if len(z) == 3 else 1.0] for z in self.table_sizes],
                                     given=[list(z) for z in self.table_sizes])
            except ValueError as err:
                raise ValueError(f"FusedSettings.table_sizes: {err}") from None
        for name in ("max_tables", "max_legs", "max_walls", "num_rungs", "num_chains", "num_samples", "thin", "min_rounds",
                     "max_rounds"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"FusedSettings.{name} must be an integer >= 1, got {value!r}")
        if not 0 < self.beta_min <= 1:
            raise ValueError(f"FusedSettings.beta_min must lie in (0, 1], got {self.beta_min}")
        if not self.target_rhat >= 1:
            raise ValueError(f"FusedSettings.target_rhat must be >= 1, got {self.target_rhat}")
        if not isinstance(self.hold_still, bool):
            raise ValueError(f"FusedSettings.hold_still must be True or False, got {self.hold_still!r}")
        if not self.max_count_drift >= 0:
            raise ValueError(f"FusedSettings.max_count_drift must be >= 0, got {self.max_count_drift}")
        if not 0 <= self.burn_in < 1:
            raise ValueError(f"FusedSettings.burn_in must lie in [0, 1), got {self.burn_in}")
        if not 0 < self.existence_threshold <= 1:
            raise ValueError(f"FusedSettings.existence_threshold must lie in (0, 1], got {self.existence_threshold}")
        if self.side_rule not in ("nearest", "soft"):
            raise ValueError(f"FusedSettings.side_rule must be 'nearest' or 'soft', got {self.side_rule!r}")

    @classmethod
    def fast(cls, **kw) -> "FusedSettings":
        """A cheap setting for tests and notebooks."""
        return cls(**{"num_chains": 2, "num_rungs": 2, "num_samples": 120, "thin": 40, "max_rounds": 1, **kw})

    @classmethod
    def for_device(cls, platform: str | None = None, **kw) -> "FusedSettings":
        """The defaults for the device that runs the map: ``platform`` ("cpu", "gpu" or
        "tpu"; where None, JAX's default backend), any field overridden by ``kw``.

        On a CPU every chain costs its own time: ``FusedSettings()``. On an accelerator
        a step's chains run side by side, and the step waits on its chain of small
        kernels, not on their work: there each ladder has ``ACCELERATOR_RUNGS`` rungs
        (the same 1 to ``beta_min``), whose neighbours swap at rates of 0.17-0.43
        instead of 0.002-0.009 on the paper arena, and the map needs fewer rounds
        (``benchmarks/NOTES.md``, "Rungs that swap")."""
        if platform is None:  # any backend but the CPU's is an accelerator (a plugin's name may be its own)
            platform = "cpu" if jax.default_backend() == "cpu" else "gpu"
        if platform not in ("cpu", "gpu", "tpu"):
            raise ValueError(f"platform must be 'cpu', 'gpu' or 'tpu', got {platform!r}")
        if platform == "cpu":
            return cls(**kw)
        return cls(**{"num_rungs": ACCELERATOR_RUNGS, **kw})

    def model(self, params: ModelParams) -> ArenaModel:
        """The arena model; its factors reach as far as the likelihood's spread needs
        (2.5 sigma_r beyond a leg's half-diagonal, or a wall piece's surface)."""
        sigma_r = float(params.sigma_r)
        wall_reach = max(0.5, 2.5 * sigma_r)
        classes = self.table_classes(params)
        widest = max([float(params.leg_width)] + ([] if classes is None else np.asarray(classes.leg_widths).tolist()))
        cut = max(0.85, math.hypot(0.6, wall_reach), widest / math.sqrt(2) + 2.5 * sigma_r)
        return ArenaModel(params, table_classes=classes, walls=self.walls,
                          free_space=self.free_space, side_rule=self.side_rule, wall_reach=wall_reach, cut_radius=cut)

    def table_classes(self, params: ModelParams) -> TableClasses | None:
        """The rival sizes as classes, with ``params``' leg width (None when told the size)."""
        if self.table_sizes is None:
            return None
        leg = float(params.leg_width)
        return TableClasses.of([[z[0], z[1], z[2] if len(z) == 3 else leg] for z in self.table_sizes],
                               names=tuple(f"{z[0]:g}x{z[1]:g}" for z in self.table_sizes))

    def largest_table(self, arena: Arena) -> tuple[float, float]:
        """The largest table the model may place (for the domain's margin)."""
        sizes = [tuple(arena.table_size)] if self.table_sizes is None else [z[:2] for z in self.table_sizes]
        return max(sizes, key=lambda s: math.hypot(*s))


# The leg-at-corner normaliser alpha of eq. 9 on the arena's board. The paper's 1.5
# was set for one pose's board, where nothing stands against a hallucinated leg; on
# the arena's, the swept free space and every pose's reports do, and at 1.5 a table
# over three seen legs gained only 2-5 nats over three orphans: on twelve tables in a
# 36 x 36 dm arena three of them stayed below existence 0.5 (F1 0.857). At 5 that map
# has F1 1.0; at 15 (the Gaussian normaliser) too, but phantom tables flicker at
# existence 0.05-0.2 and the rounds run to their cap (benchmarks/NOTES.md).
FUSED_ALPHA = 5.0


def matched_params(arena: Arena, noise: NoiseModel, sensor: PhysicalSensor | None = None,
                   told_sizes: bool = True) -> ModelParams:
    """The model's constants for the fused map: the paper's, with sigma_r and
    sigma_theta at least the reports' own spreads (a model told 0.2 dm of a sensor
    that errs by 0.5 dm finds no table), and alpha ``FUSED_ALPHA``. With
    ``told_sizes`` the table size and leg width are the arena's; without, the
    paper's (the rival sizes are the settings')."""
    if sensor is not None:
        params = model_params(arena, sensor)
    else:
        base = ModelParams.paper()
        sigma_r, sigma_theta = max(float(base.sigma_r), noise.sigma_r), max(float(base.sigma_theta), noise.sigma_theta)
        params = ModelParams.paper(table_width=arena.table_size[0], table_breadth=arena.table_size[1],
                                   leg_width=arena.leg_width, sigma_r=sigma_r, sigma_theta=sigma_theta)
    params = params.replace(alpha=FUSED_ALPHA)
    if told_sizes:
        return params
    paper = ModelParams.paper()
    return params.replace(table_width=paper.table_width, table_breadth=paper.table_breadth, leg_width=paper.leg_width)


@dataclass
class FusedResult:
    """A fused map and what produced it (NumPy data)."""

    arena: Arena
    noise: NoiseModel
    seed: int
    poses: np.ndarray  # [P, 3]
    reports_xy: np.ndarray  # [S, 2] every report
    reports_theta: np.ndarray  # [S]
    reports_obj: np.ndarray  # [S] leg index, or -1 - wall index
    tables: list[dict]  # the map: existence, mean pose, covariance, legs
    walls: np.ndarray  # [N, 4] wall pieces found, segment ends
    diagnostics: dict
    settings: FusedSettings
    runtime_s: float = 0.0
    metrics: dict = field(default_factory=dict)
    posts: list[dict] = field(default_factory=list)  # lone legs: existence, mean pose

    def confident_tables(self) -> np.ndarray:
        """``[N, 3]`` mean poses of the tables whose existence passes the threshold."""
        keep = [t["pose"] for t in self.tables if t["existence"] >= self.settings.existence_threshold]
        return np.asarray(keep, float).reshape(-1, 3)

    def confident_posts(self) -> np.ndarray:
        """``[N, 3]`` mean poses of the posts whose existence passes the threshold."""
        keep = [p["pose"] for p in self.posts if p["existence"] >= self.settings.existence_threshold]
        return np.asarray(keep, float).reshape(-1, 3)

    def to_json(self) -> dict:
        return {"map": self.tables, "posts": self.posts, "walls": self.walls.tolist()}


def arena_domain(poses: np.ndarray, robot: Robot, table_size) -> np.ndarray:
    """Where hypotheses may lie: the poses' bounding box grown by the whiskers' reach
    and half a table's diagonal (the robot is not told where the walls are)."""
    grow = robot.radius + robot.whisker_length + math.hypot(*table_size) / 2 + 1.0
    lo, hi = poses[:, :2].min(0) - grow, poses[:, :2].max(0) + grow
    return np.array([lo[0], hi[0], lo[1], hi[1]])


def free_space(contacts, poses: np.ndarray, robot: Robot, domain, upto: int | None = None, which=None, into=None):
    """The free-space raster of the first ``upto`` poses (all by default), or of the
    poses ``which`` (indices or a mask ``[P]``): every whisker's free sweep, marked in
    the host raster ``into`` too if given (``rasterise_free_space``). The robot's
    body is left out: the paper's pose grid ignores obstacles, so a body may stand
    where a leg is."""
    upto = poses.shape[0] if upto is None else upto
    which = np.arange(upto) if which is None else np.asarray(which)
    # Sliced on the host: slices of device arrays compile one program per length.
    start, end = jax.tree.map(lambda x: np.asarray(x)[which], contacts).swept_segments()
    return rasterise_free_space(start, end, domain, into=into)


def summarise(run: FusedRun, settings: FusedSettings, stopped: str | None = None) -> tuple[list[dict], dict]:
    """Tables of the posterior samples after burn-in, clustered across samples: each
    cluster's existence probability (the fraction of draws holding a table in it),
    mean pose, covariance and legs. Returns the map (clusters of existence >=
    ``MIN_EXISTENCE``, most probable first) and diagnostics (R-hat of the table count
    over ladders, swap and move rates, overflow). ``stopped``: the stop rule's reason
    where the rounds' loop has read it on these samples (read again where None)."""
    samples = jax.tree.map(np.asarray, run.samples)
    records = samples.table_active.shape[0]
    tables, draws = map_tables(samples, settings)
    counts = cold_table_counts(run)
    diagnostics = {
        "rhat_num_tables": count_rhat(counts, settings.burn_in),
        "rounds": records // settings.num_samples,
        "count_drift": round_drift(counts, settings.num_samples),
        # Read again, the map's check would cluster the earlier records a second time.
        "stopped": stopped or stop_reason(counts, settings, lambda: map_held_still(samples, settings, tables)),
        "swap_rates": run.stats.swap_rates(),
        "acceptance": run.stats.acceptance(),
        # Refused for a full board: in all rungs, and in the chains at beta = 1, whose
        # boards are the map (the hot rungs' boards fill first).
        "capacity_overflow": int(np.asarray(run.stats.overflow)),
        "capacity_overflow_beta1": int(np.asarray(run.stats.overflow_beta1)),
        "draws": int(draws),
    }
    return tables, diagnostics


@jax.jit
def _map_keys(key):
    """The contacts' key and the sampler's, as an eager split and fold-in give them,
    in one program (each would compile on its own, in every process)."""
    k_sense, _ = jax.random.split(key)
    return k_sense, jax.random.fold_in(key, 3)


def run_fused_mapping(arena: Arena, noise="realistic", seed: int = 0, settings: FusedSettings = FusedSettings(),
                      params: ModelParams | None = None, progress: bool = False,
                      sensor: PhysicalSensor | None = None, robot: Robot = Robot(),
                      checkpoint: str | Path | None = None, resume: bool = False) -> FusedResult:
    """The fused map of ``arena`` from the paper's 400 poses, scored against it (the
    reports are the per-pose experiment's for the same seed).

    With a ``checkpoint`` folder the run's full state (boards, caches, every sample and
    count so far) is saved there after every round; with ``resume`` a run of the same
    reports, settings, model and seed continues from the last round saved, and gives
    the result of an uninterrupted run bit for bit (a checkpoint of anything else is
    refused with ``CheckpointError``).

    In a multi-process job (``tactile_bb.distributed``) the processes split the
    ladders (``settings.num_chains`` must divide over them) and every one returns the
    map a one-process run gives; each saves its own ladders (``fused-<p>-of-<P>``), and
    the job resumes with as many processes."""
    share = Share(jax.process_index(), jax.process_count())
    block_of(share, settings.num_chains)  # fails now, not after the contacts
    if checkpoint is not None and resume:
        _check_layout(Path(checkpoint), share)
    stages = Stages("fused map", 4, progress)
    noise = report_noise(noise, sensor)
    params = matched_params(arena, noise, sensor, settings.table_sizes is None) if params is None else params
    k_sense, k_fused = _map_keys(jax.random.key(seed))
    poses = pose_grid(arena, *settings.grid)
    stages.begin("contacts")
    xy, theta, contacts, sigma = simulate_reports(k_sense, arena, poses, noise, robot, sensor)
    touched = np.asarray(contacts.touched).reshape(-1)
    xy, theta = xy.reshape(-1, 2), theta.reshape(-1)
    domain = arena_domain(poses, robot, settings.largest_table(arena))
    free = free_space(contacts, poses, robot, domain)
    stages.end("contacts")
    model = settings.model(params)
    # Every whisker of every pose keeps a slot (masked where it touched nothing): the
    # shapes depend on the trajectory alone, so another seed or arena reuses the
    # compiled run.
    data, grid_overflow = arena_data(xy, theta, touched, free, domain, model.cell, sigma=sigma)
    obj = np.asarray(contacts.obj).reshape(-1)[touched]
    xy, theta = xy[touched], theta[touched]
    label = f"inference ({len(theta)} reports, {settings.num_rungs} x {settings.num_chains} chains)"
    stages.begin(label)
    # The stop rule's R-hat after the first round needs ArviZ; started here, its import
    # runs while the sampler's program loads and runs (before this, beside the contacts
    # stage's Python, it only slowed that down).
    import_arviz_in_background()
    saved = None
    if checkpoint is not None:
        digest = digest_of("fused map", dataclasses.asdict(settings), dataclasses.asdict(params), int(seed),
                           jax.tree.leaves(data))
        saved = Checkpoint(checkpoint, checkpoint_name(share), digest)
    run, stopped = _sample_until_mixed(k_fused, model, data, settings, None,
                                       lambda done, r: stages.begin(f"{label}, round {done + 1} (R-hat {r:.2f})"),
                                       checkpoint=saved, resume=resume, share=share)
    stages.end("inference", run.states.log_joint)
    stages.begin("summary")
    tables, diagnostics = summarise(run, settings, stopped)
    diagnostics["grid_overflow"] = grid_overflow
    walls = wall_segments(run, model)
    posts = summarise_posts(run, settings, model)
    stages.end("summary")
    result = FusedResult(arena, noise, seed, poses, xy, theta, obj, tables, walls, diagnostics, settings, posts=posts)
    result.runtime_s = stages.elapsed()
    stages.begin("scoring")
    result.metrics = score_fused(result)
    result.metrics["stage_s"] = stages.seconds  # the scoring stage's time joins it below
    result.metrics["stage_compile_s"] = stages.compile_seconds
    stages.end("scoring")
    stages.close()
    return result


def checkpoint_name(share: Share = Share()) -> str:
    """The name of a fused map's checkpoint: ``fused``, or in a job of ``P`` processes
    ``fused-<p>-of-<P>`` for the ladders of process ``p``."""
    return "fused" if share.count == 1 else f"fused-{share.index}-of-{share.count}"


def _check_layout(folder: Path, share: Share) -> None:
    """A resume finds its own checkpoint, or none of any run: not another job layout's."""
    mine = checkpoint_name(share)
    if (folder / f"{mine}.json").exists():
        return
    others = sorted(p.name for p in folder.glob("fused*.json") if p.stem == "fused" or p.stem.startswith("fused-"))
    if others:
        raise CheckpointError(f"checkpoint {folder} holds {others[0]}, saved by a run of another number of processes; "
                              f"resume it with as many processes (this run would save {mine}.json)")


def _sample_until_mixed(key, model: ArenaModel, data, settings: FusedSettings, previous,
                        on_round=lambda index, rhat: None, checkpoint: Checkpoint | None = None,
                        resume: bool = False, share: Share = Share(),
                        config: FusedConfig | None = None) -> tuple[FusedRun, str]:
    """``_sample``, continued from the rung-ordered states until ``stop_reason`` says
    so (one compiled run), and that reason; ``on_round(rounds_done, rhat)`` hears of
    each further round before it runs. Round ``r`` draws from ``fold_in(key, r)``
    (round 0 from ``key``), so the rounds saved to ``checkpoint`` and those run after
    a resume make the same run. In a multi-process job (``share``) each process runs its block of
    the ladders, the stop rule reads every ladder's counts, and the run returned is
    every ladder's (``tactile_bb.mapping.ladders``); each process checkpoints its own
    block. ``config`` goes to every round (``_sample``)."""
    if share.count > 1 and previous is not None:
        raise ValueError("a fused map split over processes starts afresh")
    run, held = None, 0  # the rounds this process holds
    if checkpoint is not None and resume:
        one_round = _run_like(model, data, settings, previous, block_of(share, settings.num_chains)[1])

        def like(rounds):  # the samples of every round so far, end to end
            grown = lambda x: jax.ShapeDtypeStruct((rounds * x.shape[0],) + x.shape[1:], x.dtype)
            return eqx.tree_at(lambda r: r.samples, one_round, jax.tree.map(grown, one_round.samples))

        run, held = checkpoint.load(like) or (None, 0)
    # A job killed between two processes' saves goes on from the rounds every process
    # holds; a process that saved a later round reads it from its checkpoint instead
    # of sampling it again (every process saw the stop rule let that round run).
    rounds = fewest(held, share)

    def next_round():
        nonlocal run, held
        if held > rounds:
            return
        more = _sample(jax.random.fold_in(key, rounds) if rounds else key, model, data, settings,
                       previous if run is None else rung_ordered_states(run), share, config)
        run, held = (more if run is None else concatenate_runs(run, more)), held + 1
        if checkpoint is not None:
            checkpoint.save(run, held)

    if rounds == 0:
        next_round()
        rounds = 1

    def still():  # every ladder's samples of the rounds so far (a collective in a job, reached by all)
        records = rounds * settings.num_samples
        return map_held_still(jax.tree.map(lambda x: x[:records], gathered_run(run, share).samples), settings)

    while (stopped := stop_reason(counts := gathered_counts(cold_table_counts(run)[:rounds * settings.num_samples],
                                                            share), settings, still)) is None:
        on_round(rounds, count_rhat(counts, settings.burn_in))
        next_round()
        rounds += 1
    if held != rounds:
        raise CheckpointError(f"checkpoint {checkpoint.record}: this process saved {held} rounds, the job stopped after "
                              f"{rounds}; the processes' checkpoints are of different runs")
    return gathered_run(run, share), stopped


def _run_like(model: ArenaModel, data, settings: FusedSettings, previous, num_ladders: int) -> FusedRun:
    """The structure, shapes and dtypes of one round's run of ``num_ladders`` ladders
    (traced, not run): what a checkpoint's leaves are read into."""
    problem = FusedProblem(model, data)
    config = fused_config(settings, model.params).for_model(model)
    if previous is None:
        empty = ArenaBoard.empty(settings.max_tables, settings.max_legs, settings.max_walls, model.params)
        previous = initial_states(problem, empty, settings.num_rungs, num_ladders, config)
    ladder = jnp.asarray(geometric_ladder(settings.num_rungs, settings.beta_min))
    swap_every = 10  # run_fused's default, which _sample keeps
    return eqx.filter_eval_shape(run_jit, jax.random.key(0), problem, previous, ladder, settings.num_samples,
                                 settings.thin, swap_every, config)


def _sample(key, model: ArenaModel, data, settings: FusedSettings, previous, share: Share = Share(),
            config: FusedConfig | None = None) -> FusedRun:
    """One round: of every ladder, or of this process's block of them (``share``), with
    ``config`` (``fused_config`` of the settings and the model's parameters by default)."""
    problem = FusedProblem(model, data)
    config = fused_config(settings, model.params) if config is None else config
    first, size = block_of(share, settings.num_chains)
    if previous is None:
        empty = ArenaBoard.empty(settings.max_tables, settings.max_legs, settings.max_walls, model.params)
        states = initial_states(problem, empty, settings.num_rungs, size, config)
    else:
        states = previous
    ladder = geometric_ladder(settings.num_rungs, settings.beta_min)
    block = {} if share.count == 1 else dict(first_ladder=first, num_ladders=settings.num_chains)
    return run_fused(key, problem, states, ladder, settings.num_samples, settings.thin, config=config, **block)


def fused_config(settings: FusedSettings, params: ModelParams | None = None) -> FusedConfig:
    """The sampler's settings: the table proposal compares every orphan pair of the
    board (the per-pose default of 16 orphans would turn it uniform on an arena).

    The proposal spreads are tuned to the paper's likelihood spreads; a model with
    wider ones (``params``, noisy reports) widens them in proportion, positions by
    ``sigma_r`` and headings by ``sigma_theta``: a leg born from one report a quarter
    radian off would otherwise walk back in steps of 0.03 rad."""
    paper = ModelParams.paper()
    r = 1.0 if params is None else max(1.0, float(params.sigma_r) / float(paper.sigma_r))
    a = 1.0 if params is None else max(1.0, float(params.sigma_theta) / float(paper.sigma_theta))

    def widened(spreads):  # every "*_xy" spread by r, every "*_theta" spread by a
        return {f.name: getattr(spreads, f.name) * (r if f.name.endswith("_xy") else a)
                for f in dataclasses.fields(spreads) if f.name.endswith(("_xy", "_theta"))}

    scales = Q.ProposalScales(max_partners=settings.max_legs, **widened(Q.ProposalScales()))
    return FusedConfig(base=bb.SamplerConfig(scales=scales), **widened(FusedConfig()))


class FusedMapper:
    """The fused map along the trajectory: ``update(k)`` brings the map up to pose
    ``k`` (the data of poses ``0..k-1``), warm-starting the chains from the last
    update. Shapes are fixed by the whole trajectory (reports not yet made are
    masked), so every update reuses one compiled run."""

    def __init__(self, arena: Arena, noise="realistic", seed: int = 0, settings: FusedSettings = FusedSettings(),
                 params: ModelParams | None = None, robot: Robot = Robot()):
        self.arena, self.settings, self.robot, self.seed = arena, settings, robot, seed
        self.noise = noise_preset(noise)
        self.params = matched_params(arena, self.noise, told_sizes=settings.table_sizes is None) if params is None else params
        self.model = settings.model(self.params)
        # Built once: it reads the parameters back from the device, a wait per update.
        self.config = fused_config(settings, self.params)
        k_sense, self.key = _map_keys(jax.random.key(seed))
        self.poses = pose_grid(arena, *settings.grid)
        xy, theta, self.contacts, _ = simulate_reports(k_sense, arena, self.poses, self.noise, robot)
        self.touched = np.asarray(self.contacts.touched)  # [P, W]
        self.xy, self.theta = xy.reshape(-1, 2), theta.reshape(-1)
        self.domain = arena_domain(self.poses, robot, settings.largest_table(arena))
        self.states = None
        self.run = None
        self.stopped = None  # why the last update's rounds stopped
        self.data = None
        self.updates = 0
        self._rasterised = np.zeros(self.poses.shape[0], bool)  # poses whose sweeps the raster holds
        self._free_raster = None
        self._free_host = None  # the same raster on the host, where new sweeps are marked
        # One capacity for every update: the fullest cell of the whole trajectory.
        self.capacity = build_grid(self.xy, self.touched.reshape(-1), self.domain, self.model.cell)[0].cells.shape[2]

    def update(self, upto: int) -> FusedRun:
        """Run the chains on the data of poses ``0 .. upto - 1`` (until mixed, as
        ``run_fused_mapping`` does; ``max_rounds=1`` makes each update one round)."""
        if not 0 < upto <= self.poses.shape[0]:
            raise ValueError(f"upto must lie in [1, {self.poses.shape[0]}], got {upto}")
        visited = np.zeros(self.poses.shape[0], bool)
        visited[:upto] = True
        return self.update_visited(visited)

    def update_visited(self, visited) -> FusedRun:
        """Run the chains on the data of the poses ``visited`` (a mask ``[P]``), in any
        order along the trajectory: what an exploring robot has seen. The free space
        of poses seen before is kept, so a step costs the new poses' sweeps."""
        visited = np.asarray(visited)
        self.free_space_of(visited)  # checks the mask
        mask = self.touched & visited[:, None]
        data, _ = arena_data(self.xy, self.theta, mask.reshape(-1), self._free_raster, self.domain, self.model.cell,
                             self.capacity, base=None if self.data is None else self.data.shapelets)
        key = jax.random.fold_in(self.key, self.updates)
        self.run, self.stopped = _sample_until_mixed(key, self.model, data, self.settings, self.states,
                                                     config=self.config)
        self.states = rung_ordered_states(self.run)
        self.data = data
        self.updates += 1
        return self.run

    def free_space_of(self, visited):
        """The free-space raster of the poses ``visited`` (a mask ``[P]``), which the next
        update uses: the sweeps of poses rasterised before are kept and only the new
        ones are added; where a pose is forgotten, the raster is built over."""
        visited = np.asarray(visited)
        if visited.shape != self.poses.shape[:1] or visited.dtype != bool or not visited.any():
            raise ValueError(f"visited must be a boolean mask [{self.poses.shape[0]}] with a pose in it, "
                             f"got dtype {visited.dtype} and shape {visited.shape}")
        if (~visited & self._rasterised).any():
            self._rasterised = np.zeros_like(self._rasterised)
            self._free_raster = self._free_host = None
        fresh = visited & ~self._rasterised
        if fresh.any():
            self._free_raster = free_space(self.contacts, self.poses, self.robot, self.domain,
                                           which=np.flatnonzero(fresh), into=self._free_host)
            self._free_host = np.array(self._free_raster.free) if self._free_host is None else self._free_host
            self._rasterised = self._rasterised | visited
        return self._free_raster

    def result(self) -> FusedResult:
        """The map after the last update, scored."""
        if self.run is None:
            raise ValueError("FusedMapper.result: no update has run yet")
        tables, diagnostics = summarise(self.run, self.settings, self.stopped)
        touched = self.touched.reshape(-1)
        obj = np.asarray(self.contacts.obj).reshape(-1)[touched]
        result = FusedResult(self.arena, self.noise, self.seed, self.poses, self.xy[touched], self.theta[touched], obj,
                             tables, wall_segments(self.run, self.model), diagnostics, self.settings,
                             posts=summarise_posts(self.run, self.settings, self.model))
        result.metrics = score_fused(result)
        return result


