"""The robot's behaviours, driven kinematically, and the scenarios that use them.

A robot is a round base (an iRobot Create, 0.33 m across) with whiskers on its
front rim, each pointing outward and pitched down a little so that a vertical
surface loads both sensor channels. Its base follows piecewise-constant forward and
turning speeds; every whisker is simulated as its own run, the robot's motion
applied to the obstacle in that whisker's follicle frame.

The body whisk is closed-loop: a first rollout drives forward until a whisker's
deflection crosses ``detect_threshold``; the second rollout replays that drive up
to the detection sample (physics is deterministic, so it reproduces it exactly) and
goes on with the whisk: reverse a little, rotate towards the touching side, rotate
away at pi/24 rad/s, reverse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tactile_bb.sim.physics import Backend, read_sensor, rollout
from tactile_bb.sim.whisker import LEG, POLE, WALL, Obstacle, WhiskerSpec


@dataclass(frozen=True)
class PhysicalRobot:
    """Base radius (m), whisker mount angles on the front rim (rad) and their pitch."""

    radius: float = 0.165
    mount_angles: tuple[float, ...] = tuple(math.radians(a) for a in (-45.0, -15.0, 15.0, 45.0))
    pitch: float = math.radians(8.0)

    @classmethod
    def six_whiskers(cls) -> "PhysicalRobot":
        """The mapping robot's six whiskers."""
        return cls(mount_angles=tuple(math.radians(a) for a in (-50.0, -30.0, -10.0, 10.0, 30.0, 50.0)))

    @property
    def num_whiskers(self) -> int:
        return len(self.mount_angles)


@dataclass(frozen=True)
class BodyWhisk:
    """Speeds (m/s, rad/s), distances (m) and angles (rad) of drive and body whisk."""

    drive_time: float = 1.5
    detect_threshold: float = 2e-3  # rad of base deflection
    reverse_distance: float = 0.005
    turn_towards: float = math.pi / 8
    turn_towards_rate: float = math.pi / 4  # garbled in the paper: a parameter
    turn_away_rate: float = math.pi / 24
    turn_away_time: float = 1.5
    final_reverse_time: float = 0.2


def base_path(start, segments, dt: float) -> np.ndarray:
    """Base poses ``[steps, 3]`` (x, y, heading) from ``start`` through ``segments`` of
    ``(duration_s, forward_speed, turn_rate)``, integrated exactly per step of ``dt``."""
    x, y, heading = (float(v) for v in start)
    poses = []
    for duration, speed, rate in segments:
        n = int(round(duration / dt))
        h = heading + rate * dt * np.arange(1, n + 1)
        if abs(rate) > 1e-12:  # arcs of constant curvature
            px = x + speed / rate * (np.sin(h) - math.sin(heading))
            py = y - speed / rate * (np.cos(h) - math.cos(heading))
        else:
            px = x + speed * dt * np.arange(1, n + 1) * math.cos(heading)
            py = y + speed * dt * np.arange(1, n + 1) * math.sin(heading)
        poses.append(np.stack([px, py, h], -1))
        if n:
            x, y, heading = poses[-1][-1]
    return np.concatenate(poses) if poses else np.zeros((0, 3))


def obstacle_in_follicles(robot: PhysicalRobot, base: np.ndarray, obstacle) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a static obstacle ``(x, y, theta)`` in every whisker's follicle frame along
    the base path ``[steps, 3]``: positions ``[W, steps, 3]`` and (w, x, y, z) quaternions."""
    from scipy.spatial.transform import Rotation  # not at import: the mapping path does not need SciPy

    ox, oy, otheta = (float(v) for v in obstacle)
    positions, quats = [], []
    for alpha in robot.mount_angles:
        heading = base[:, 2] + alpha
        fx = base[:, 0] + robot.radius * np.cos(heading)
        fy = base[:, 1] + robot.radius * np.sin(heading)
        frame = Rotation.from_euler("zy", np.stack([heading, np.full_like(heading, robot.pitch)], -1))
        rel = frame.inv().apply(np.stack([ox - fx, oy - fy, np.zeros_like(fx)], -1))
        rot = frame.inv() * Rotation.from_euler("z", np.full_like(heading, otheta)[:, None])
        xyzw = rot.as_quat()
        positions.append(rel)
        quats.append(np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1))
    return np.stack(positions), np.stack(quats)


@dataclass
class Recording:
    """Simulated strain of a batch of robot runs (NumPy)."""

    deflection: np.ndarray  # [runs, whiskers, samples, 2] rad, noiseless
    counts: np.ndarray  # [runs, whiskers, samples, 2] 16-bit sensor counts, noisy
    onset: np.ndarray  # [runs] sample index of detection (-1: no contact)
    sample_rate: float
    metadata: dict = field(default_factory=dict)


def _simulate(spec, robot, paths, obstacles, obstacle_shape, backend):
    """Rollouts of every whisker of every run: deflection ``[runs, W, samples, 2]``."""
    steps = max(len(p) for p in paths)
    steps += (-steps) % spec.substeps
    pos, quat = [], []
    for path, obstacle in zip(paths, obstacles):
        if len(path) < steps:  # hold the last pose
            path = np.concatenate([path, np.repeat(path[-1:], steps - len(path), 0)])
        p, q = obstacle_in_follicles(robot, path, obstacle)
        pos.append(p)
        quat.append(q)
    pos, quat = np.concatenate(pos), np.concatenate(quat)
    out = rollout(spec, pos, quat, obstacle_shape, backend)
    return out.reshape(len(paths), robot.num_whiskers, *out.shape[1:])


def body_whisk_runs(spec: WhiskerSpec, robot: PhysicalRobot, behaviour: BodyWhisk, starts, obstacles, speeds,
                    obstacle_shape: Obstacle = WALL, backend: Backend = "c", rng=None, noise_counts: float = 3.0) -> Recording:
    """Drive from each of ``starts [R, 3]`` at ``speeds [R]`` (m/s) towards ``obstacles [R, 3]``;
    on detection, body whisk. Returns the strain of all whiskers of all runs."""
    starts, obstacles, speeds = (np.asarray(a, float) for a in (starts, obstacles, speeds))
    if starts.ndim != 2 or starts.shape[1] != 3 or obstacles.shape != starts.shape or speeds.shape != starts.shape[:1]:
        raise ValueError("starts and obstacles must be [runs, 3] and speeds [runs]")
    if np.any(speeds <= 0):
        raise ValueError("speeds must be positive")
    rng = rng if rng is not None else np.random.default_rng(0)
    dt = spec.timestep
    drives = [base_path(s, [(behaviour.drive_time, v, 0.0)], dt) for s, v in zip(starts, speeds)]
    first = _simulate(spec, robot, drives, obstacles, obstacle_shape, backend)  # [R, W, samples, 2]
    magnitude = np.linalg.norm(first, axis=-1).max(axis=1)  # [R, samples]
    touched = magnitude > behaviour.detect_threshold
    onset = np.where(touched.any(1), touched.argmax(1), -1)
    paths = []
    for r, (drive, v) in enumerate(zip(drives, speeds)):
        if onset[r] < 0:
            paths.append(drive)
            continue
        detected = drive[: (onset[r] + 1) * spec.substeps]
        whisker = np.argmax(np.linalg.norm(first[r, :, onset[r]], axis=-1))
        side = 1.0 if robot.mount_angles[whisker] >= 0 else -1.0
        whisk = [(behaviour.reverse_distance / v, -v, 0.0),
                 (behaviour.turn_towards / behaviour.turn_towards_rate, 0.0, side * behaviour.turn_towards_rate),
                 (behaviour.turn_away_time, 0.0, -side * behaviour.turn_away_rate),
                 (behaviour.final_reverse_time, -v, 0.0)]
        paths.append(np.concatenate([detected, base_path(detected[-1], whisk, dt)]))
    deflection = _simulate(spec, robot, paths, obstacles, obstacle_shape, backend)
    counts = read_sensor(rng, deflection, noise_counts=noise_counts)
    return Recording(deflection, counts, onset, spec.sample_rate,
                     dict(behaviour=behaviour.__dict__, noise_counts=noise_counts, backend=backend))


def sweep_runs(spec: WhiskerSpec, robot: PhysicalRobot, whisker: int, arc_lengths, rates, push: float = 0.004,
               clearance: float = 0.05, obstacle_shape: Obstacle = POLE, backend: Backend = "c", rng=None,
               noise_counts: float = 3.0) -> Recording:
    """The whisk's rotation alone against a thin post, for contacts at a known place.

    The post stands ``clearance`` rad ahead of whisker ``whisker`` at arc lengths
    ``arc_lengths [R]`` (m from the whisker's base, follicle included); the robot
    turns in place at ``rates [R]`` (rad/s) until the undeformed whisker would
    have swept ``push`` m past the post's centre, then turns back."""
    arc_lengths, rates = np.asarray(arc_lengths, float), np.asarray(rates, float)
    if arc_lengths.shape != rates.shape or arc_lengths.ndim != 1:
        raise ValueError("arc_lengths and rates must be 1-D of the same length")
    if np.any(arc_lengths <= spec.follicle_length) or np.any(arc_lengths > spec.total_length):
        raise ValueError("arc_lengths must lie on the free whisker")
    if np.any(rates <= 0):
        raise ValueError("rates must be positive")
    rng = rng if rng is not None else np.random.default_rng(0)
    alpha, p = robot.mount_angles[whisker], robot.pitch
    side = 1.0 if alpha >= 0 else -1.0  # turn towards the whisker's side
    obstacles, paths = [], []
    for s, rate in zip(arc_lengths, rates):
        reach = robot.radius + s * math.cos(p)
        at = alpha + side * clearance
        obstacles.append((reach * math.cos(at), reach * math.sin(at), at))
        turn = clearance + push / reach
        paths.append(base_path((0.0, 0.0, 0.0), [(turn / rate, 0.0, side * rate), (0.05, 0.0, 0.0),
                                                 (turn / rate, 0.0, -side * rate), (0.1, 0.0, 0.0)], spec.timestep))
    deflection = _simulate(spec, robot, paths, obstacles, obstacle_shape, backend)
    counts = read_sensor(rng, deflection, noise_counts=noise_counts)
    return Recording(deflection, counts, np.zeros(len(rates), int), spec.sample_rate,
                     dict(noise_counts=noise_counts, backend=backend, whisker=whisker, push=push))


__all__ = ["PhysicalRobot", "BodyWhisk", "Recording", "base_path", "obstacle_in_follicles", "body_whisk_runs",
           "sweep_runs", "LEG", "POLE", "WALL", "Obstacle"]
