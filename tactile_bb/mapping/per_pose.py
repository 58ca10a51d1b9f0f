"""The paper's mapping experiment: poses -> contacts -> shapelet queues -> per-pose MAP
tables (all poses in one compiled call) -> optional polish -> scores.

Each pose is an independent inference problem over the 7 most recent shapelets along
the trajectory (MODEL.md section 6); results come back as plain data
(``MappingResult``) for plots, CLIs and sweeps.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from tactile_bb.arrays import device_array
from tactile_bb.compilation import Beside, spare_cores, threefry_kernels
from tactile_bb.exported import exported_jit
from tactile_bb.inference import SamplerConfig, anneal_many, domain_around, paper_schedule
from tactile_bb.models import QUEUE_LENGTH, Board, Shapelets, canonical_board, log_joint
from tactile_bb.params import ModelParams
from tactile_bb.mapping.scoring import score_mapping
from tactile_bb.mapping.stages import Stages
from tactile_bb.physical_sensor import PhysicalSensor, physical_reports
from tactile_bb.sim.arena import Arena, pose_grid
from tactile_bb.sim.contacts import (NoiseModel, Robot, noise_preset, noisy_shapelets, queue_indices, report_shapelets,
                                     whisker_contacts)


@dataclass(frozen=True)
class MappingSettings:
    """Sampler and scoring settings of a mapping run (lengths in dm, angles in rad).

    The schedule is the paper's (T = 7.5 - 0.5 t down to 1, ``steps_per_level`` moves per
    chain at each level) followed by ``cold_steps`` moves cooling geometrically to
    ``t_cold``, which lets the exact (``rjmcmc``) chains settle into the MAP."""

    num_chains: int = 4
    steps_per_level: int = 10
    cold_steps: int = 300
    t_cold: float = 0.05
    max_tables: int = 4
    max_legs: int = 16
    acceptance: str = "rjmcmc"
    polish: bool = True
    polish_steps: int = 200
    match_distance: float = 1.0
    match_angle: float = 0.25
    wall_distance: float = 4.0
    grid: tuple[int, int, int] = (10, 10, 4)

    def __post_init__(self):
        for name in ("num_chains", "steps_per_level", "max_tables", "max_legs", "polish_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"MappingSettings.{name} must be >= 1, got {getattr(self, name)}")
        if self.acceptance not in ("rjmcmc", "paper"):
            raise ValueError(f"MappingSettings.acceptance must be 'rjmcmc' or 'paper', got {self.acceptance!r}")

    @classmethod
    def fast(cls, **kw) -> "MappingSettings":
        """A cheap setting for tests and notebooks."""
        return cls(**{"num_chains": 2, "steps_per_level": 8, "cold_steps": 80, **kw})

    def schedule(self) -> jnp.ndarray:
        cold = 1.0 / np.geomspace(1.0, self.t_cold, self.cold_steps) if self.cold_steps else np.zeros(0)
        return device_array(np.concatenate([np.asarray(paper_schedule(self.steps_per_level)), cold]))

    def sampler_config(self) -> SamplerConfig:
        return SamplerConfig.paper() if self.acceptance == "paper" else SamplerConfig()


@dataclass
class MappingResult:
    """Everything a mapping run produced, as NumPy data."""

    arena: Arena
    noise: NoiseModel
    seed: int
    poses: np.ndarray  # [P, 3]
    shapelet_xy: np.ndarray  # [P, 7, 2]
    shapelet_theta: np.ndarray  # [P, 7]
    shapelet_mask: np.ndarray  # [P, 7]
    shapelet_obj: np.ndarray  # [P, 7] leg index or -1 - wall index
    tables: np.ndarray  # [P, K, 3] MAP tables (polished if asked)
    tables_active: np.ndarray  # [P, K]
    raw_tables: np.ndarray  # [P, K, 3] before polishing
    map_log_joint: np.ndarray  # [P]
    overflow: int
    runtime_s: float
    settings: MappingSettings
    metrics: dict = field(default_factory=dict)

    def map_tables(self) -> list[dict]:
        """Every per-pose MAP table as ``{"x", "y", "theta", "pose"}``."""
        out = []
        for p, k in zip(*np.nonzero(self.tables_active)):
            x, y, th = self.tables[p, k]
            out.append({"x": float(x), "y": float(y), "theta": float(th), "pose": int(p)})
        return out


# The small steps around the sampler run compiled, one program each: op by op, each of
# their dozens of operations would be compiled on its own at a first run.
_noisy_jit = exported_jit(noisy_shapelets, static_argnums=())
_contacts_jit = exported_jit(whisker_contacts, static_argnums=(0,))


@exported_jit(static_argnums=())
def _queues_and_domains(xy, theta, mask, margin, sigma=None):
    dtype = jnp.zeros(()).dtype
    shapelets = Shapelets(jnp.asarray(xy, dtype), jnp.asarray(theta, dtype), jnp.zeros(theta.shape, dtype),
                          jnp.asarray(mask), None if sigma is None else jnp.asarray(sigma, dtype))
    return shapelets, jax.vmap(lambda s: domain_around(s, margin))(shapelets)


@functools.partial(jax.jit, static_argnums=1)
def _map_keys(key, num_poses: int):
    """The contacts' key and the sampler's ``num_poses`` keys, as two eager splits
    would give them, in one program (each split and its unstacking would compile on
    its own, in every process)."""
    k_sense, k_infer = jax.random.split(key)
    return k_sense, jax.random.split(k_infer, num_poses)


@exported_jit(static_argnums=())
def _best_boards(states) -> Board:
    """Each problem's MAP board over its chains."""
    best = jnp.argmax(states.map_log_joint, -1)
    return jax.tree.map(lambda x: x[jnp.arange(best.shape[0]), best], states.map_board)


def simulate_reports(key, arena: Arena, poses: np.ndarray, noise: NoiseModel, robot: Robot = Robot(),
                     sensor: PhysicalSensor | None = None):
    """Contacts at every pose and their reports ``(xy [P, W, 2], theta [P, W], contacts,
    sigma)``. Reports carry ``noise`` (``sigma`` is then ``None``: every report has
    the model's spreads), or with a ``sensor`` come from simulated strain through its
    classifiers, each with its own spreads ``sigma [P, W, 2]`` (dm, rad)."""
    legs = device_array(arena.leg_poses())
    walls = device_array(np.asarray(arena.walls, float))
    contacts = _contacts_jit(robot, device_array(poses), legs, device_array(arena.leg_widths(), legs.dtype), walls)
    if sensor is None:
        xy, theta = _noisy_jit(key, contacts, noise.sigma_r, noise.sigma_theta)
        sigma = None
    else:
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel())
        radial, theta, sigma = physical_reports(rng, sensor, contacts.touched, contacts.radial, contacts.normal,
                                                contacts.direction, robot.whisker_angles)
        xy, theta = report_shapelets(contacts, radial, theta)
    return np.asarray(xy), np.asarray(theta), contacts, sigma


def simulate_shapelets(key, arena: Arena, poses: np.ndarray, noise: NoiseModel, robot: Robot = Robot(),
                       sensor: PhysicalSensor | None = None):
    """Contacts at every pose and the shapelet queue each pose sees (``simulate_reports``
    gathered into each pose's queue of the most recent reports): ``(xy, theta, mask,
    obj, contacts, sigma)``, ``sigma`` the queued reports' own spreads or ``None``."""
    xy, theta, contacts, sigma = simulate_reports(key, arena, poses, noise, robot, sensor)
    touched = np.asarray(contacts.touched)
    idx, mask = queue_indices(touched, QUEUE_LENGTH)
    flat = lambda a: np.asarray(a).reshape((-1,) + np.asarray(a).shape[2:])
    queued = None if sigma is None else flat(sigma)[idx]
    return flat(xy)[idx], flat(theta)[idx], mask, flat(contacts.obj)[idx], contacts, queued


def report_noise(noise, sensor: PhysicalSensor | None) -> NoiseModel:
    """The noise of the reports: a preset or pair, or a physical sensor's calibrated spreads."""
    return noise_preset(noise) if sensor is None else NoiseModel(sensor.sigma_r, sensor.sigma_theta, name="physics")


def model_params(arena: Arena, sensor: PhysicalSensor | None = None) -> ModelParams:
    """The paper's constants for ``arena``'s table size, with a physical sensor's
    calibrated sigma_r and sigma_theta if one is given (sigma_theta at least the
    paper's: it also sets how far a leg's heading may stray from its table's, and
    legs are estimated from several reports, not read)."""
    paper = ModelParams.paper()
    sigmas = {} if sensor is None else dict(sigma_r=sensor.sigma_r,
                                             sigma_theta=max(sensor.sigma_theta, float(paper.sigma_theta)))
    return ModelParams.paper(table_width=arena.table_size[0], table_breadth=arena.table_size[1],
                             leg_width=arena.leg_width, **sigmas)


@functools.partial(jax.jit, static_argnames="max_steps")
def polish_tables(params: ModelParams, boards: Board, shapelets: Shapelets, max_steps: int = 200) -> Board:
    """Structure fixed, maximise the log-joint over every active pose (BFGS, optimistix,
    at most ``max_steps`` iterations; a board keeps its poses unless the result is better).
    One compiled call per batch shape and ``max_steps``."""
    def one(board, sh):
        def loss(y, _):
            b = eqx.tree_at(lambda b: (b.table_pose, b.leg_pose), board, y)
            return -log_joint(params, b, sh)

        y0 = (board.table_pose, board.leg_pose)
        sol = optx.minimise(loss, optx.BFGS(rtol=1e-6, atol=1e-6), y0, max_steps=max_steps, throw=False)
        better = loss(sol.value, None) <= loss(y0, None)
        y = jax.tree.map(lambda a, b: jnp.where(better, a, b), sol.value, y0)
        return eqx.tree_at(lambda b: (b.table_pose, b.leg_pose), board, y)

    return jax.vmap(one)(boards, shapelets)


# The polish moves headings freely; the board's copy is the canonical one.
_polish_jit = exported_jit(lambda params, boards, shapelets, max_steps: canonical_board(
    polish_tables(params, boards, shapelets, max_steps=max_steps)), name="polish", static_argnums=(3,))


def _polish_on_one_device(params: ModelParams, boards: Board, shapelets: Shapelets, max_steps: int) -> Board:
    # On one device: the sampler's boards are bit-identical for any device split,
    # but BFGS would amplify the last-bit differences of another shard layout.
    boards, shapelets = jax.device_put((boards, shapelets), jax.local_devices()[0])
    return _polish_jit(params, boards, shapelets, max_steps)


def _polish_empty_boards(params: ModelParams, empty: Board, shapelets: Shapelets, max_steps: int) -> None:
    """The polish of ``empty`` at every problem of ``shapelets``, waited for: the
    program the map's polish runs (the same shapes and placement), compiled on boards
    with nothing to move."""
    count = shapelets.mask.shape[0]
    boards = jax.tree.map(lambda x: device_array(np.broadcast_to(np.asarray(x), (count,) + x.shape)), empty)
    jax.block_until_ready(_polish_on_one_device(params, boards, shapelets, max_steps))


def run_mapping(arena: Arena, noise="realistic", seed: int = 0, settings: MappingSettings = MappingSettings(),
                params: ModelParams | None = None, progress: bool = False,
                sensor: PhysicalSensor | None = None, compile_beside: bool | None = None) -> MappingResult:
    """Run the paper's mapping experiment on ``arena`` and score it (``progress``
    shows a bar over the stages: contacts, inference, polish, scoring).

    With a calibrated physical ``sensor`` the reports come from simulated strain (the
    ``noise`` argument is then ignored) and, unless ``params`` is given, the model's
    sigma_r and sigma_theta are the sensor's calibrated spreads.

    With ``compile_beside`` (by default where the host has a core to spare,
    ``compilation.spare_cores``) the polish's program compiles on a thread while the
    sampler's compiles and runs: the thread's seconds are
    ``stage_compile_s["polish_beside"]``, not the polish stage's. The map is the same."""
    stages = Stages("map", 4, progress)
    noise = report_noise(noise, sensor)
    params = model_params(arena, sensor) if params is None else params
    poses = pose_grid(arena, *settings.grid)
    k_sense, keys = _map_keys(jax.random.key(seed), poses.shape[0])
    # On a GPU the hashes run as kernels: a first map compiles 11 s less on an H100, later ones run as fast.
    with threefry_kernels():
        stages.begin("contacts")
        xy, theta, mask, obj, _, sigma = simulate_shapelets(k_sense, arena, poses, noise, sensor=sensor)
        stages.end("contacts")
        stages.begin(f"inference ({poses.shape[0]} poses x {settings.num_chains} chains)")
        shapelets, domains = _queues_and_domains(xy, theta, mask, math.hypot(*arena.table_size) + 1.0, sigma)
        empty = Board.empty(settings.max_tables, settings.max_legs, params)
        # A first map's polish compiles in about 4 s: beside the sampler's XLA compile.
        if compile_beside is None:
            compile_beside = spare_cores()
        beside = (Beside(_polish_empty_boards, params, empty, shapelets, settings.polish_steps, name="polish",
                         after_lowering=True) if settings.polish and compile_beside else None)
        try:
            result = anneal_many(keys, params, shapelets, domains, empty, settings.schedule(), settings.num_chains,
                                 settings.sampler_config())
        except BaseException:
            if beside is not None:
                beside.cancel()
            raise
        if beside is not None:  # where the sampler's program was compiled already
            beside.go()
    boards = _best_boards(result.states)
    raw = np.asarray(boards.table_pose)
    stages.end("inference")
    stages.begin("polish")
    if beside is not None:
        beside.wait()
    if settings.polish:
        boards = _polish_on_one_device(params, boards, shapelets, settings.polish_steps)
    stages.end("polish", boards)
    stages.begin("scoring")
    active = np.asarray(boards.table_active)
    out = MappingResult(
        arena=arena, noise=noise, seed=seed, poses=poses, shapelet_xy=xy, shapelet_theta=theta, shapelet_mask=mask,
        shapelet_obj=obj, tables=np.asarray(boards.table_pose), tables_active=active, raw_tables=raw,
        map_log_joint=np.max(np.asarray(result.states.map_log_joint), -1), overflow=int(np.sum(np.asarray(result.stats.overflow))),
        runtime_s=0.0, settings=settings,
    )
    out.runtime_s = stages.elapsed()
    out.metrics = score_mapping(out, params)
    stages.end("scoring")
    out.metrics["stage_s"] = stages.seconds
    out.metrics["stage_compile_s"] = stages.compile_seconds
    if beside is not None:
        out.metrics["stage_compile_s"]["polish_beside"] = beside.seconds
    out.metrics["sensor"] = "geometric" if sensor is None else dict(kind="physics", **sensor.summary())
    stages.close()
    return out
