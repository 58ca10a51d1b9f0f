"""The fused map: one posterior over the arena's tables, legs and wall pieces given
every report of the trajectory and the free space its whiskers swept
(``tactile_bb.models.arena``, sampled by ``tactile_bb.inference.fused``).

Pipeline: poses -> contacts and swept segments -> reports -> the arena's data (a
grid of shapelets, a free-space raster) -> parallel tempering of the arena board ->
posterior samples -> the map (``summarise``): tables clustered across samples, each
with its existence probability (the fraction of samples holding it), mean pose and
pose covariance, and its legs; the wall pieces of the best chain.

``run_fused_mapping`` does all of it in one batch, continuing the chains (one
compiled run, rounds of ``num_samples`` records) until the R-hat of the table count
over the ladders reaches ``target_rhat``, the count stops drifting between rounds and
the map's confident tables are those of the round before (``stop_reason``), or
``max_rounds`` ran; ``FusedMapper`` does
it along the trajectory, one stretch of poses at a time, each run warm-started from
the last with every state kept at its rung.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tactile_bb.checkpoint import Checkpoint, CheckpointError, digest_of
from tactile_bb.distributed import Share
from tactile_bb.geometry import wrap_angle
from tactile_bb.inference import blackboard as bb
from tactile_bb.inference import geometric_ladder, rhat
from tactile_bb.inference import proposals as Q
from tactile_bb.inference.diagnostics import import_arviz_in_background
from tactile_bb.inference.fused import (FusedConfig, FusedProblem, FusedRun, concatenate_runs, initial_states,
                                       run_fused, run_jit, rung_ordered_states)
from tactile_bb.mapping.ladders import block_of, fewest, gathered_counts, gathered_run
from tactile_bb.mapping.per_pose import model_params, report_noise, simulate_reports
from tactile_bb.mapping.stages import Stages
from tactile_bb.mapping.scoring import distance_to_walls, heading_error, inside_walls, match_tables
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
            try:
                TableClasses.checked([list(z[:2]) + [z[2] if len(z) == 3 else 1.0] for z in self.table_sizes])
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


def _circular_mean_pi(theta: np.ndarray, order: int = 2) -> float:
    """Mean heading modulo a half turn (a table's symmetry), or modulo ``2 pi / order``."""
    return float(wrap_angle(np.angle(np.mean(np.exp(1j * order * theta))) / order, 2 * math.pi / order))


# The least existence of a table or post the map lists (fewer draws are noise).
MIN_EXISTENCE = 0.05


def summarise(run: FusedRun, settings: FusedSettings, stopped: str | None = None) -> tuple[list[dict], dict]:
    """Tables of the posterior samples after burn-in, clustered across samples: each
    cluster's existence probability (the fraction of draws holding a table in it),
    mean pose, covariance and legs. Returns the map (clusters of existence >=
    ``MIN_EXISTENCE``, most probable first) and diagnostics (R-hat of the table count
    over ladders, swap and move rates, overflow). ``stopped``: the stop rule's reason
    where the rounds' loop has read it on these samples (read again where None)."""
    samples = jax.tree.map(np.asarray, run.samples)
    records = samples.table_active.shape[0]
    tables, draws = _map_tables(samples, settings)
    counts = cold_table_counts(run)
    diagnostics = {
        "rhat_num_tables": count_rhat(counts, settings.burn_in),
        "rounds": records // settings.num_samples,
        "count_drift": round_drift(counts, settings.num_samples),
        # Read again, the map's check would cluster the earlier records a second time.
        "stopped": stopped or stop_reason(counts, settings, lambda: map_held_still(samples, settings, tables)),
        "swap_rates": run.stats.swap_rates(),
        "acceptance": run.stats.acceptance(),
        "capacity_overflow": int(np.asarray(run.stats.overflow)),
        "draws": int(draws),
    }
    return tables, diagnostics


def _map_tables(samples, settings: FusedSettings) -> tuple[list[dict], int]:
    """``summarise``'s tables of NumPy samples (every record; burn-in is dropped here),
    and the number of draws after burn-in."""
    start = int(settings.burn_in * samples.table_active.shape[0])
    samples = _one_copy_of_squares(jax.tree.map(lambda x: x[start:], samples))
    active = samples.table_active  # [N, C, K]
    draws = active.shape[0] * active.shape[1]
    rows = np.argwhere(active)  # (n, c, k) of every sampled table
    points = samples.table_pose[active]
    sizes = samples.table_size[active][:, :2]  # [n, 2] width, breadth
    square = np.abs(sizes[:, 0] - sizes[:, 1]) < 1e-6
    draw_of = rows[:, 0] * active.shape[1] + rows[:, 1]
    tables = []
    for members, existence in _listed_clusters(points, draw_of, draws, settings.match_distance, settings.match_angle,
                                               square):
        order = 4 if square[members].mean() > 0.5 else 2  # a square's headings repeat every quarter turn
        theta0 = _circular_mean_pi(points[members, 2], order)
        unwrapped = np.column_stack([points[members, :2],
                                     theta0 + wrap_angle(points[members, 2] - theta0, 2 * math.pi / order)])
        # Members on the far side of the heading range's end describe the same table turned
        # by a half (a quarter, for a square) turn: their corners are relabelled with it.
        turns = np.round((unwrapped[:, 2] - points[members, 2]) / (math.pi / 2)).astype(np.int64)
        cov = np.cov(unwrapped.T) if len(members) > 1 else np.zeros((3, 3))
        tables.append({"existence": existence,
                       "pose": [float(v) for v in unwrapped.mean(0)],
                       "covariance": np.asarray(cov, float).tolist(),
                       **_cluster_size(sizes[members], settings),
                       "legs": _cluster_legs(samples, rows[members], turns), "samples": int(len(members))})
    return sorted(tables, key=lambda t: -t["existence"]), draws


def _one_copy_of_squares(samples):
    """Samples (NumPy) with every square table (a chair) turned by whole quarter turns to
    a heading on ``[-pi/4, pi/4]``, its legs' corners relabelled with it: the board holds
    a square twice (``tactile_bb.models.classes``), the map once."""
    square = np.abs(samples.table_size[..., 0] - samples.table_size[..., 1]) < 1e-6  # [N, C, K]
    if not square.any():
        return samples
    theta = samples.table_pose[..., 2]
    turns = np.where(square, np.round(theta / (math.pi / 2)), 0).astype(np.int64)  # [N, C, K]
    pose = samples.table_pose.copy()
    pose[..., 2] = theta - turns * (math.pi / 2)
    parent = samples.leg_parent
    turn_of_leg = np.where(parent >= 0, np.take_along_axis(turns, np.clip(parent, 0, None), -1), 0)
    corner = np.where(parent >= 0, (samples.leg_corner + turn_of_leg) % 4, samples.leg_corner)
    return eqx.tree_at(lambda s: (s.table_pose, s.leg_corner), samples, (pose, corner.astype(samples.leg_corner.dtype)))


def summarise_posts(run: FusedRun, settings: FusedSettings, model: ArenaModel | None = None) -> list[dict]:
    """Lone legs (no active parent) of the posterior samples after burn-in, clustered
    across samples (centres within ``match_distance``): each cluster's existence (the
    fraction of draws holding one), mean pose and sample count, most probable first;
    clusters of existence >= ``MIN_EXISTENCE``. A lone leg whose centre lies within a
    leg width of a table's leg in the same draw is that leg counted twice (the model's
    soft overlap penalty lets a well-felt leg carry a copy), not a post. With the arena
    ``model`` a cluster that continues a mapped wall (its centre within two leg widths
    behind the line of one of the map's pieces, and within half a piece and a leg
    width of it along the line) explains that wall's reports: it is wall, not a post."""
    samples = jax.tree.map(np.asarray, run.samples)
    start = int(settings.burn_in * samples.leg_active.shape[0])
    samples = jax.tree.map(lambda x: x[start:], samples)
    parent = samples.leg_parent
    held = np.take_along_axis(samples.table_active, np.clip(parent, 0, None), -1) & (parent >= 0)
    lone = samples.leg_active & ~held  # [N, C, M]
    draws = lone.shape[0] * lone.shape[1]
    rows = np.argwhere(lone)
    held_legs = samples.leg_active & held
    # Each draw's held legs, packed into H <= M slots: a lone leg is compared with those
    # only (on the paper arena's default map at most 41 of the 80 slots).
    per_draw = held_legs.sum(-1)  # [N, C]
    n, c, m = np.nonzero(held_legs)
    slot = np.arange(len(n)) - np.repeat(np.cumsum(per_draw).reshape(-1) - per_draw.reshape(-1), per_draw.reshape(-1))
    most = int(per_draw.max()) if per_draw.size else 0
    held_xy = np.zeros(per_draw.shape + (most, 2), samples.leg_pose.dtype)  # [N, C, H, 2]
    held_width = np.zeros(per_draw.shape + (most,), samples.leg_width.dtype)
    held_slot = np.zeros(per_draw.shape + (most,), bool)
    held_xy[n, c, slot] = samples.leg_pose[n, c, m, :2]
    held_width[n, c, slot] = samples.leg_width[n, c, m]
    held_slot[n, c, slot] = True

    def copies(r):  # [L] whether lone leg r[l] lies on a held leg of its draw
        d = held_xy[r[:, 0], r[:, 1]] - samples.leg_pose[r[:, 0], r[:, 1], r[:, 2], None, :2]  # [L, H, 2]
        reach = 0.5 * (samples.leg_width[r[:, 0], r[:, 1], r[:, 2]][:, None] + held_width[r[:, 0], r[:, 1]])
        distance = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)  # as np.linalg.norm sums two squares
        return np.any((distance < reach) & held_slot[r[:, 0], r[:, 1]], -1)

    copy = np.concatenate([copies(rows[i:i + 4096]) for i in range(0, len(rows), 4096)] or [np.zeros(0, bool)])
    rows = rows[~copy]
    points = samples.leg_pose[rows[:, 0], rows[:, 1], rows[:, 2]]
    draw_of = rows[:, 0] * lone.shape[1] + rows[:, 1]
    posts = []
    for members, existence in _listed_clusters(points, draw_of, draws, settings.match_distance, math.pi):  # any heading
        heading = wrap_angle(np.angle(np.mean(np.exp(4j * points[members, 2]))) / 4, math.pi / 2)
        posts.append({"existence": existence,
                      "pose": [float(points[members, 0].mean()), float(points[members, 1].mean()), float(heading)],
                      "samples": int(len(members))})
    if model is not None and model.walls:
        pieces = _best_walls(run)
        width = float(np.max(samples.leg_width)) if samples.leg_width.size else 0.0
        posts = [p for p in posts if not _continues_a_wall(np.asarray(p["pose"][:2]), pieces, model, width)]
    return sorted(posts, key=lambda p: -p["existence"])


def _continues_a_wall(point: np.ndarray, pieces: np.ndarray, model: ArenaModel, width: float) -> bool:
    """Whether ``point`` stands less than ``2 width`` behind the line of one of
    ``pieces [N, 3]`` and within ``wall_length / 2 + width`` of it along the line."""
    n = np.stack([np.cos(pieces[:, 2]), np.sin(pieces[:, 2])], -1)
    d = point[None] - pieces[:, :2]
    normal, along = np.sum(d * n, -1), n[:, 0] * d[:, 1] - n[:, 1] * d[:, 0]
    return bool(np.any((normal < 0) & (normal > -2 * width) & (np.abs(along) <= model.wall_length / 2 + width)))


def _cluster_size(sizes: np.ndarray, settings: FusedSettings) -> dict:
    """A cluster's size ``sizes [n, 2]`` (width, breadth of its sampled tables): mean
    and spread, and the probability of each rival size (with the most probable)."""
    out = {"size": [float(v) for v in sizes.mean(0)], "size_sd": [float(v) for v in sizes.std(0)]}
    if settings.table_sizes is not None:
        rival = np.asarray([z[:2] for z in settings.table_sizes], float)
        which = np.argmin(np.sum((sizes[:, None] - rival[None]) ** 2, -1), 1)
        probability = np.bincount(which, minlength=len(rival)) / len(which)
        names = [f"{z[0]:g}x{z[1]:g}" for z in settings.table_sizes]
        out["class"] = names[int(np.argmax(probability))]
        out["class_probability"] = {n: float(q) for n, q in zip(names, probability)}
    return out


def _listed_clusters(points: np.ndarray, draw_of: np.ndarray, draws: int, max_distance: float, max_angle: float,
                     square: np.ndarray | None = None):
    """``(members, existence)`` of each ``_leader_clusters`` cluster of ``points [n, 3]``
    that the map lists: held in at least ``MIN_EXISTENCE`` of the ``draws`` (point
    ``i`` drawn in ``draw_of[i]``). A cluster is no more probable than its size
    allows, so the clustering stops at the first one too small."""
    share = lambda n: n / max(draws, 1)  # noqa: E731
    for members in _leader_clusters(points, max_distance, max_angle, square=square,
                                    keep=lambda n: share(n) >= MIN_EXISTENCE):
        existence = share(len(np.unique(draw_of[members])))
        if existence >= MIN_EXISTENCE:
            yield members, existence


def _leader_clusters(points: np.ndarray, max_distance: float, max_angle: float, block: int = 512,
                     square: np.ndarray | None = None, keep=None) -> list[np.ndarray]:
    """Greedy clusters of table poses ``points [n, 3]``: the remaining pose with the
    most remaining neighbours (centre within ``max_distance``, heading within
    ``max_angle`` modulo a half turn, or a quarter turn between two squares where
    ``square [n]`` says so) leads a cluster of all of them, until none is
    left. Neighbour counts are computed once, in blocks of poses within one strip of x
    (``max_distance`` wide), sorted by y (a block meets only the poses of its bounding
    box grown by ``max_distance``), and lowered as clusters are removed: at most
    O(u^2) time and O(block u) memory for u distinct poses, where recounting every
    round cost O(k n^2) for k clusters and an n x n matrix.

    A chain that kept a table from one record to the next repeats its pose exactly (on
    the paper arena's default run, 6 325 sampled tables held 1 206 distinct poses):
    the copies have the same neighbours, so the counting runs over distinct poses, each
    weighted by its copies, and gives the clusters of counting every copy.

    With ``keep`` (a test of a cluster's size, copies counted) the clustering stops at
    the first leader whose cluster fails it: the leaders' counts never grow, so every
    later cluster would fail too (a map lists none of them)."""
    square = np.zeros(len(points), bool) if square is None else np.asarray(square, bool)
    if len(points) == 0:
        return []
    _, first, of_point, copies = np.unique(np.column_stack([points, square]), axis=0, return_index=True,
                                                  return_inverse=True, return_counts=True)
    of_point = of_point.reshape(-1)
    points, square = points[first], square[first]
    xy = points[:, :2]
    # |theta_a - theta_b| < max_angle modulo pi  <=>  cos 2(theta_a - theta_b) > cos 2 max_angle
    c2, s2 = np.cos(2 * points[:, 2]), np.sin(2 * points[:, 2])
    cos_max = math.cos(2 * max_angle) if max_angle <= math.pi / 2 else -np.inf
    c4, s4 = np.cos(4 * points[:, 2]), np.sin(4 * points[:, 2])
    cos_max4 = math.cos(4 * max_angle) if max_angle <= math.pi / 4 else -np.inf

    squares = bool(square.any())

    def close(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # [len(a), len(b)]
        d = xy[a, None] - xy[None, b]
        near = d[..., 0] ** 2 + d[..., 1] ** 2 < max_distance ** 2
        # The heading tests are left out where they pass whatever the headings (a leg's
        # heading: any) and where no pose is a square's.
        if cos_max == -np.inf:
            return near
        half_turn = c2[a, None] * c2[None, b] + s2[a, None] * s2[None, b] > cos_max
        if not squares:
            return near & half_turn
        quarter_turn = c4[a, None] * c4[None, b] + s4[a, None] * s4[None, b] > cos_max4
        return near & np.where(square[a, None] & square[None, b], quarter_turn, half_turn)

    strip = max_distance if max_distance > 0 else 1.0

    def count(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:  # neighbours of cols among rows' copies
        out = np.zeros(len(cols), np.int64)
        if len(rows) == 0 or len(cols) == 0:
            return out
        # The legs along a wall share an x range but not a y range.
        column = np.floor(xy[rows, 0] / strip)
        order = np.lexsort((xy[rows, 1], column))
        rows, column = rows[order], column[order]
        edges = np.flatnonzero(np.r_[True, column[1:] != column[:-1], True])
        for begin, end in zip(edges[:-1], edges[1:]):
            for i in range(begin, end, block):
                chunk = rows[i:min(i + block, end)]
                x, y = xy[chunk, 0], xy[chunk, 1]
                reach = np.flatnonzero((xy[cols, 0] > x.min() - max_distance) & (xy[cols, 0] < x.max() + max_distance)
                                       & (xy[cols, 1] > y[0] - max_distance) & (xy[cols, 1] < y[-1] + max_distance))
                out[reach] += copies[chunk] @ close(chunk, cols[reach])
        return out

    everyone = np.arange(len(points))
    counts = count(everyone, everyone)
    remaining = np.ones(len(points), bool)
    clusters = []
    while remaining.any():
        idx = np.flatnonzero(remaining)
        most = counts[idx].max()
        if keep is not None and not keep(most):
            break
        # The first pose of equals, in the order the poses were given.
        tied = idx[counts[idx] == most]
        leader = tied[np.argmin(first[tied])]
        members = idx[close(np.array([leader]), idx)[0]]
        remaining[members] = False
        rest = np.flatnonzero(remaining)
        if rest.size:
            counts[rest] -= count(members, rest)
        clusters.append(np.flatnonzero(np.isin(of_point, members)))
    return clusters


def _cluster_legs(samples, rows, turns=None) -> list[dict]:
    """Per corner: the fraction of a cluster's sampled tables ``rows [n, (n, c, k)]``
    with a leg there, and the legs' mean pose; a table whose heading the cluster reads
    ``turns [n]`` quarter turns further has its corners relabelled to match."""
    n, chain, k = rows.T
    parent, corner = samples.leg_parent[n, chain], samples.leg_corner[n, chain]  # [T, M]
    if turns is not None:
        corner = (corner - np.asarray(turns)[:, None]) % 4
    mine = samples.leg_active[n, chain] & (parent == k[:, None])
    legs = []
    for c in range(4):
        hit = mine & (corner == c)
        has = hit.any(1)
        if has.any():
            found = samples.leg_pose[n, chain][np.arange(len(n)), np.argmax(hit, 1)][has]
            heading = wrap_angle(np.angle(np.mean(np.exp(4j * found[:, 2]))) / 4, math.pi / 2)
            legs.append({"corner": c, "existence": float(has.mean()),
                         "pose": [float(found[:, 0].mean()), float(found[:, 1].mean()), float(heading)]})
    return legs


def _best_walls(run: FusedRun) -> np.ndarray:
    """The wall pieces ``[N, 3]`` of the best chain at beta = 1 (the map's walls)."""
    states = jax.tree.map(np.asarray, run.states)
    labels = np.asarray(run.state_of_rung)
    C = labels.shape[1]
    rows = labels[0] * C + np.arange(C)
    best = rows[int(np.argmax(states.log_joint[rows]))]
    return states.wall_pose[best][states.wall_active[best]]


def _wall_segments(run: FusedRun, model: ArenaModel) -> np.ndarray:
    """The wall pieces of the best chain at beta = 1, as segment ends ``[N, 4]``."""
    pose = _best_walls(run)
    t = np.stack([-np.sin(pose[:, 2]), np.cos(pose[:, 2])], -1) * model.wall_length / 2
    return np.concatenate([pose[:, :2] - t, pose[:, :2] + t], -1).reshape(-1, 4)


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
    walls = _wall_segments(run, model)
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


def table_count_rhat(run: FusedRun, burn_in: float) -> float:
    """R-hat over the ladders of the number of tables at beta = 1, after burn-in (1.0
    when every draw agrees, infinite when each ladder is flat at its own count; NaN
    with a single ladder)."""
    return count_rhat(cold_table_counts(run), burn_in)


def cold_table_counts(run: FusedRun) -> np.ndarray:
    """``[N, C]`` the number of tables of every ladder's beta = 1 chain at each record."""
    return np.asarray(run.samples.num_tables)[:, 0]


def count_rhat(counts: np.ndarray, burn_in: float) -> float:
    """``table_count_rhat`` of table counts ``[N, C]``."""
    counts = counts[int(burn_in * counts.shape[0]):].T
    return float("nan") if counts.shape[0] < 2 else rhat(counts)


def round_drift(counts: np.ndarray, num_samples: int) -> float:
    """The change of the mean table count ``[N, C]`` (over every ladder) from the
    second-last round of ``num_samples`` records to the last (NaN after one round)."""
    if counts.shape[0] < 2 * num_samples:
        return float("nan")
    return float(counts[-num_samples:].mean() - counts[-2 * num_samples:-num_samples].mean())


def stop_reason(counts: np.ndarray, settings: FusedSettings, still: Callable[[], bool] | None = None) -> str | None:
    """Why the rounds may stop, given the table counts ``[N, C]`` of the rounds so far,
    or None while they must go on: "mixed" once R-hat and the drift are both small
    (a NaN R-hat, one ladder, counts as small) and, with ``settings.hold_still``,
    ``still()`` says the map held still (``map_held_still``; asked only then, and
    taken as true where None); "max_rounds" at the cap."""
    rounds = counts.shape[0] // settings.num_samples
    if rounds >= settings.max_rounds:
        return "max_rounds"
    if rounds < settings.min_rounds:
        return None
    drift = round_drift(counts, settings.num_samples)
    if not count_rhat(counts, settings.burn_in) > settings.target_rhat and not abs(drift) > settings.max_count_drift:
        if not settings.hold_still or still is None or still():
            return "mixed"
    return None


def map_held_still(samples, settings: FusedSettings, now: list[dict] | None = None) -> bool:
    """Whether the map of ``samples`` (a run's, every record so far; ``summarise``'s
    tables) holds the confident tables (existence >= ``existence_threshold``) of the
    map one round (``num_samples`` records) before: as many, each matched to its own
    within ``match_distance`` and ``match_angle`` (mod a half turn). ``now``: the
    tables of all of ``samples``, where already summarised. The map's cost, O(records
    x tables) on the host, is paid only where the count's rule passes."""
    samples = jax.tree.map(np.asarray, samples)
    records = samples.table_active.shape[0]
    earlier = jax.tree.map(lambda x: x[:max(records - settings.num_samples, 0)], samples)
    now = _map_tables(samples, settings)[0] if now is None else now
    poses = lambda tables: np.asarray([t["pose"] for t in tables if t["existence"] >= settings.existence_threshold],
                                      float).reshape(-1, 3)
    after, before = poses(now), poses(_map_tables(earlier, settings)[0])
    if len(after) != len(before):
        return False
    match = match_tables(after, before, settings.match_distance, settings.match_angle)
    return bool(np.all(match >= 0) and len(np.unique(match)) == len(match))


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
                             tables, _wall_segments(self.run, self.model), diagnostics, self.settings,
                             posts=summarise_posts(self.run, self.settings, self.model))
        result.metrics = score_fused(result)
        return result


def score_fused(result: FusedResult) -> dict:
    """Precision, recall and F1 of the confident four-legged objects over the arena's
    tables and chairs (a match needs the right kind); centre, heading and size errors
    of the matched ones; phantoms, those within a table's breadth of a wall, tables
    outside the walls; the kinds confused; posts and all objects pooled (JSON-ready;
    undefined scores null)."""
    s, arena = result.settings, result.arena
    # Four-legged objects: the tables, then the chairs; a match needs the right kind
    # (a square frame is a chair's), a chair's heading counted modulo a quarter turn.
    truth = np.asarray(list(arena.tables) + list(arena.chairs), float).reshape(-1, 3)
    true_chair = np.arange(len(truth)) >= len(arena.tables)
    true_sizes = np.concatenate([arena.sizes(), np.tile(np.asarray(arena.chair_size, float), (len(arena.chairs), 1))])
    predicted = result.confident_tables()
    confident = [t for t in result.tables if t["existence"] >= s.existence_threshold]
    found_sizes = np.asarray([t.get("size", arena.table_size) for t in confident], float).reshape(-1, 2)
    found_chair = np.abs(found_sizes[:, 0] - found_sizes[:, 1]) < 0.5  # a square frame: a chair
    matches = np.full(len(predicted), -1)
    for chair in (False, True):
        mine, theirs = np.flatnonzero(found_chair == chair), np.flatnonzero(true_chair == chair)
        if len(mine) == 0 or len(theirs) == 0:
            continue
        if chair:  # headings modulo a quarter turn: compare them doubled, modulo a half
            twice = lambda x: np.column_stack([x[:, :2], 2 * x[:, 2]])
            sub = match_tables(twice(predicted[mine]), twice(truth[theirs]), s.match_distance, 2 * s.match_angle)
        else:
            sub = match_tables(predicted[mine], truth[theirs], s.match_distance, s.match_angle)
        matches[mine] = np.where(sub >= 0, theirs[np.clip(sub, 0, None)], -1)
    # A true object of one kind with a confident object of the other kind on it (centre
    # within the match distance) and none of its own kind.
    confused = 0
    for i in range(len(truth)):
        near = np.linalg.norm(predicted[:, :2] - truth[i, :2], axis=1).reshape(-1) < s.match_distance
        if np.any(near & (found_chair != true_chair[i])) and not np.any(matches == i):
            confused += 1
    # One true table matched twice counts once: the second is a phantom.
    first = np.zeros(len(matches), bool)
    seen = set()
    for i, m in enumerate(matches):
        if m >= 0 and m not in seen:
            first[i] = True
            seen.add(int(m))
    tp = int(first.sum())
    precision = tp / len(predicted) if len(predicted) else float("nan")
    recall = tp / len(truth) if len(truth) else float("nan")
    if len(predicted) == 0 and len(truth) == 0:
        f1 = 1.0
    elif math.isnan(precision) or math.isnan(recall) or precision + recall == 0:
        f1 = 0.0
    else:
        f1 = 2 * precision * recall / (precision + recall)
    phantoms = predicted[~first]
    breadth = float(min(result.arena.table_size))
    near = distance_to_walls(phantoms[:, :2], result.arena.walls) < breadth if len(phantoms) else np.zeros(0, bool)
    outside = ~inside_walls(predicted[:, :2], result.arena.walls) if len(predicted) else np.zeros(0, bool)
    matched = predicted[first]
    centre = np.linalg.norm(matched[:, :2] - truth[matches[first], :2], axis=1) if tp else np.zeros(0)
    quarter = true_chair[matches[first]] if tp else np.zeros(0, bool)
    heading = (np.where(quarter, heading_error(2 * matched[:, 2], 2 * truth[matches[first], 2]) / 2,
                        heading_error(matched[:, 2], truth[matches[first], 2])) if tp else np.zeros(0))
    # Sizes of the matched tables against the truth: the mean absolute error of width
    # and breadth, and the fraction whose most probable rival size is the true one.
    found_size = found_sizes[first]
    true_size = true_sizes[matches[first]] if tp else np.zeros((0, 2))
    size_error = np.abs(found_size - true_size).mean(1) if tp else np.zeros(0)
    if s.table_sizes is None:  # told: every table is the size the model was given
        chosen = np.tile(np.asarray(result.arena.table_size, float), (tp, 1))
    else:
        chosen = np.asarray([[float(v) for v in t["class"].split("x")] for t, f in zip(confident, first) if f],
                            float).reshape(-1, 2)
    size_right = np.all(np.abs(chosen - true_size) < 1e-6, 1)
    # Posts: confident lone legs within half a match distance of a true post (the
    # nearest), each true post matched once; objects: tables and posts pooled, a match
    # needing the right kind.
    true_posts = np.asarray(result.arena.posts, float).reshape(-1, 3)
    found_posts = result.confident_posts()
    post_tp = 0
    if len(true_posts) and len(found_posts):
        gap = np.linalg.norm(found_posts[:, None, :2] - true_posts[None, :, :2], axis=-1)
        taken = set()
        for i in np.argsort(gap.min(1)):
            j = int(np.argmin(np.where(np.isin(np.arange(len(true_posts)), list(taken)), np.inf, gap[i])))
            if gap[i, j] < s.match_distance / 2 and j not in taken:
                taken.add(j)
        post_tp = len(taken)

    def f1_of(found, predicted_count, true_count):
        if predicted_count == 0 and true_count == 0:
            return 1.0
        return 2 * found / (predicted_count + true_count)

    metrics = {
        "precision": precision, "recall": recall, "f1": f1,
        "posts": int(len(true_posts)), "map_posts": int(len(found_posts)), "posts_found": int(post_tp),
        "post_f1": f1_of(post_tp, len(found_posts), len(true_posts)),
        "chairs": int(true_chair.sum()), "chairs_found": int(np.sum(true_chair[matches[first]])) if tp else 0,
        "class_confusion": confused / len(truth) if len(truth) else float("nan"),
        "object_f1": f1_of(tp + post_tp, len(predicted) + len(found_posts), len(truth) + len(true_posts)),
        "centre_error": float(centre.mean()) if tp else float("nan"),
        "heading_error": float(heading.mean()) if tp else float("nan"),
        "size_error": float(size_error.mean()) if tp else float("nan"),
        "size_accuracy": float(size_right.mean()) if tp else float("nan"),
        "map_tables": int(len(predicted)), "tables": int(len(truth)), "tables_found": tp,
        "phantoms": int(len(phantoms)), "phantoms_near_walls": int(near.sum()), "tables_outside_walls": int(outside.sum()),
        "wall_pieces": int(len(result.walls)), "reports": int(len(result.reports_theta)),
        "runtime_s": float(result.runtime_s), **{k: v for k, v in result.diagnostics.items()},
        "settings": {"noise": result.noise.name, "sigma_r": result.noise.sigma_r, "sigma_theta": result.noise.sigma_theta,
                     "seed": result.seed, **dataclasses.asdict(result.settings)},
    }
    reasons = {"precision": "no table passed the existence threshold", "recall": "the arena has no table",
               "centre_error": "no table matched", "heading_error": "no table matched",
               "size_error": "no table matched", "size_accuracy": "no table matched",
               "class_confusion": "the arena has no table or chair"}
    metrics["undefined"] = {k: why for k, why in reasons.items() if isinstance(metrics[k], float) and math.isnan(metrics[k])}
    return metrics
