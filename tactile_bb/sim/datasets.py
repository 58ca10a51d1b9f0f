"""Strain datasets collected as the paper collected them, with their metadata.

``radial``: per whisker, ``repeats`` contacts at each of the points every 10 mm over
the 50 mm from the tip (a post met by the whisk's rotation, at a random turning
speed). ``orientation``: the robot drives into a wall at 20..160 degrees in 10
degree steps, ``repeats`` runs each (random speed and start offset), and body
whisks. Saved as ``DIR/NAME.npz`` (arrays) and ``DIR/NAME.json`` (metadata).
"""

from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from pathlib import Path

import numpy as np

from tactile_bb.files import atomic_write, write_json
from tactile_bb.sim.behaviours import BodyWhisk, PhysicalRobot, body_whisk_runs, sweep_runs
from tactile_bb.sim.physics import FULL_SCALE_RAD, Backend
from tactile_bb.sim.whisker import WALL, WhiskerSpec


def radial_dataset(seed: int = 0, spec: WhiskerSpec = WhiskerSpec(), robot: PhysicalRobot = PhysicalRobot(),
                   distances_mm=(0, 10, 20, 30, 40, 50), repeats: int = 5, backend: Backend = "c",
                   noise_counts: float = 3.0, rate_range=(math.pi / 12, math.pi / 4)) -> dict:
    """Contacts at known distances from the tip: ``counts [N, samples, 2]`` of the touching whisker."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    rng = np.random.default_rng(seed)
    counts, distance, whisker_id, rates = [], [], [], []
    for w in range(robot.num_whiskers):
        d = np.repeat(np.asarray(distances_mm, float), repeats)
        # The tip point itself is the capsule's end cap: contacts start 1 mm in.
        arc = spec.total_length - 1e-3 * np.maximum(d, 1.0)
        rate = rng.uniform(*rate_range, size=d.shape)
        rec = sweep_runs(spec, robot, w, arc, rate, backend=backend, rng=rng, noise_counts=noise_counts)
        counts.append(rec.counts[:, w])
        distance.append(d)
        whisker_id.append(np.full(d.shape, w))
        rates.append(rate)
    samples = min(c.shape[1] for c in counts)
    return dict(counts=np.concatenate([c[:, :samples] for c in counts]), distance_from_tip_mm=np.concatenate(distance),
                whisker=np.concatenate(whisker_id), turn_rate=np.concatenate(rates),
                metadata=_metadata("radial", seed, spec, robot, backend, noise_counts,
                                   distances_mm=list(distances_mm), repeats=repeats, rate_range=list(rate_range)))


def wall_pose(angle: float, distance: float, lateral: float = 0.0) -> tuple[float, float, float]:
    """Pose of a wall whose face makes ``angle`` (rad) with the robot's heading (+x) at
    perpendicular ``distance`` (m) from its centre, shifted ``lateral`` m along the wall."""
    normal = angle - math.pi / 2
    return (distance * math.cos(normal) - lateral * math.sin(normal),
            distance * math.sin(normal) + lateral * math.cos(normal), normal)


def orientation_dataset(seed: int = 0, spec: WhiskerSpec = WhiskerSpec(), robot: PhysicalRobot = PhysicalRobot(),
                        angles_deg=tuple(range(20, 161, 10)), repeats: int = 4, backend: Backend = "c",
                        noise_counts: float = 3.0, speed_range=(0.08, 0.12),
                        behaviour: BodyWhisk = BodyWhisk()) -> dict:
    """Wall runs: ``counts [N, W, samples, 2]`` of all whiskers, ``onset [N]`` the detection sample."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    rng = np.random.default_rng(seed)
    angle = np.repeat(np.asarray(angles_deg, float), repeats)
    run = np.tile(np.arange(repeats), len(angles_deg))
    reach = robot.radius + spec.total_length * math.cos(robot.pitch)
    clearance = rng.uniform(0.02, 0.04, size=angle.shape)
    obstacles = np.array([wall_pose(math.radians(a), reach + c) for a, c in zip(angle, clearance)])
    speeds = rng.uniform(*speed_range, size=angle.shape)
    rec = body_whisk_runs(spec, robot, behaviour, np.zeros((len(angle), 3)), obstacles, speeds, WALL, backend, rng,
                          noise_counts)
    return dict(counts=rec.counts, onset=rec.onset, angle_deg=angle, run=run, speed=speeds,
                metadata=_metadata("orientation", seed, spec, robot, backend, noise_counts,
                                   angles_deg=list(angles_deg), repeats=repeats, speed_range=list(speed_range),
                                   behaviour=dataclasses.asdict(behaviour)))


def _metadata(kind, seed, spec, robot, backend, noise_counts, **extra) -> dict:
    return dict(kind=kind, seed=seed, backend=backend, sample_rate_hz=spec.sample_rate, units="counts (16-bit ADC)",
                noise_counts=noise_counts, full_scale_rad=FULL_SCALE_RAD, whisker=dataclasses.asdict(spec),
                robot=dataclasses.asdict(robot), **extra)


def save_dataset(data: dict, out: str | Path, name: str) -> tuple[Path, Path]:
    """Write ``out/name.npz`` (every array) and ``out/name.json`` (the metadata)."""
    out = Path(out)
    arrays = {k: v for k, v in data.items() if k != "metadata"}
    # The metadata first: a reader that finds the arrays finds their description too.
    meta = dict(data["metadata"], arrays={k: list(np.shape(v)) for k, v in arrays.items()})
    write_json(out / f"{name}.json", meta)
    atomic_write(out / f"{name}.npz", lambda f: np.savez_compressed(f, **arrays), binary=True)
    return out / f"{name}.npz", out / f"{name}.json"


DATASET_ARRAYS = ("counts",)  # what every dataset holds (sensing reads the strain counts)


def load_dataset(path: str | Path) -> dict:
    """Read a dataset written by ``save_dataset`` (give the ``.npz`` path); a missing,
    truncated or incomplete file is a ``ValueError`` naming it."""
    path = Path(path)
    meta_path = path.with_suffix(".json")
    try:
        # Our own handle: np.load leaves its own open when the archive is broken.
        with open(path, "rb") as f, np.load(f) as npz:
            data = {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise ValueError(f"dataset: no such file {path}") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"dataset: {path} is not a readable .npz ({type(e).__name__}: {e})") from None
    for name in DATASET_ARRAYS:
        if name not in data:
            raise ValueError(f"dataset: {path} has no array {name!r} (it holds {sorted(data)})")
    try:
        data["metadata"] = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise ValueError(f"dataset: {path} has no metadata file {meta_path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"dataset: {meta_path} is not valid JSON ({e})") from None
    return data
