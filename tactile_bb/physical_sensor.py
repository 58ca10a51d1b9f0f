"""Closing the loop: contact reports from simulated strain instead of the geometric model.

For every whisker contact the geometric model finds, the whisker physics (C engine)
simulates the strain that contact produces and the classifiers turn it back into a
report, as on the robot:

- radial distance: the touching whisker's rotation against a post at the contact's
  arc length, at a random turning speed, read through the sensor (noise, 16-bit) and
  our multi-feature estimator, calibrated per whisker on a radial dataset of the same
  robot over the whole free length;
- surface orientation: the robot whisking against a wall at the contact surface's
  angle to its heading (the paper's orientation scenario; angles binned to
  ``angle_bin_deg`` for the physics, fresh sensor noise per contact), read by the
  angle posterior fitted on an orientation dataset's runs that detected a contact.

The calibration's held-out errors (cross-validated radial errors; orientation
errors of left-out runs and of walls half-way between the calibration angles) are
the sigma_r and sigma_theta handed to the mapping model. Each report also carries
its own spreads: its whisker's radial error, and its angle posterior's standard
deviation, scaled so that the calibration's held-out errors have unit RMS in those
units. A contact whose wall run detected nothing, or whose reading lies within
``edge_deg`` of either end of the calibrated range, says nothing of the surface's
orientation and gets the spread of a uniform angle (pi / sqrt(3) rad): the sensor
cannot tell a wall at the end of its range from one beyond it, and about a quarter
of the mapping robot's contacts meet surfaces beyond it.
Lengths: m in the physics, mm in the classifiers, dm in mapping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import numpy as np

from tactile_bb.sensing.orientation import (AnglePosterior, fit_angle_posterior, leave_one_run_out,
                                            predict_angle_posterior, prepare_windows)
from tactile_bb.sensing.radial import (contact_features, cross_validated_errors, fit_linear, ours_design,
                                       preprocess_counts, standard_error)
from tactile_bb.sim.behaviours import BodyWhisk, PhysicalRobot, body_whisk_runs, sweep_runs
from tactile_bb.sim.datasets import orientation_dataset, radial_dataset, wall_pose
from tactile_bb.sim.physics import FULL_SCALE_RAD, read_sensor
from tactile_bb.sim.whisker import WALL, WhiskerSpec

RATE_RANGE = (math.pi / 12, math.pi / 4)  # rad/s, the radial dataset's turning speeds
ANGLE_RANGE = (20.0, 160.0)  # degrees: the wall angles the orientation calibration covers
UNKNOWN_ANGLE_SD = math.pi / math.sqrt(3.0)  # rad: a uniform angle's standard deviation


@dataclass(frozen=True)
class PhysicalSensorSettings:
    """How the physical sensor is calibrated and run."""

    radial_step_mm: float = 10.0  # calibration contacts every this many mm from the tip ...
    radial_span_mm: float = 130.0  # ... over this much of the 140 mm free whisker
    radial_repeats: int = 3
    orientation_step_deg: float = 10.0  # calibration wall angles, 20 ... 160
    orientation_repeats: int = 4
    angle_bin_deg: float = 2.0  # resolution of the wall angles simulated for contacts
    edge_deg: float = 2.0  # readings this close to either end of ANGLE_RANGE carry no orientation
    noise_counts: float = 3.0
    behaviour: BodyWhisk = BodyWhisk()
    backend: str = "auto"  # whisker physics: MJX on a GPU, the C engine otherwise (see sim.physics.rollout)

    def __post_init__(self):
        if self.backend not in ("c", "mjx", "auto"):
            raise ValueError(f"PhysicalSensorSettings.backend must be 'c', 'mjx' or 'auto', got {self.backend!r}")
        for name in ("radial_step_mm", "radial_span_mm", "orientation_step_deg", "angle_bin_deg", "edge_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PhysicalSensorSettings.{name} must be positive, got {getattr(self, name)}")
        for name in ("radial_repeats", "orientation_repeats"):
            if getattr(self, name) < 2:
                raise ValueError(f"PhysicalSensorSettings.{name} must be >= 2 (cross-validation), got {getattr(self, name)}")

    @classmethod
    def fast(cls) -> "PhysicalSensorSettings":
        """A coarse calibration for tests and notebooks."""
        return cls(radial_step_mm=26.0, radial_repeats=2, orientation_step_deg=35.0, orientation_repeats=2,
                   angle_bin_deg=10.0, behaviour=BodyWhisk(turn_away_time=0.6))


@dataclass(frozen=True)
class PhysicalSensor:
    """A calibrated sensor: per-whisker radial coefficients ``[W, F]`` (mm from the
    tip), the angle posterior fitted on wall runs at ``angles_deg``, and the
    calibration's held-out errors (RMS): overall, the radial per whisker
    ``[W]``, and the factor that turns a posterior standard deviation into a spread
    matching the held-out angle errors."""

    spec: WhiskerSpec
    robot: PhysicalRobot
    settings: PhysicalSensorSettings
    radial_coef: np.ndarray
    orientation_model: AnglePosterior
    angles_deg: np.ndarray
    radial_se_mm: float
    orientation_se_deg: float
    radial_se_mm_per_whisker: np.ndarray
    orientation_sd_scale: float

    @property
    def sigma_r(self) -> float:
        """Radial report spread for the mapping model (dm)."""
        return self.radial_se_mm / 100.0

    @property
    def sigma_theta(self) -> float:
        """Orientation report spread for the mapping model (rad)."""
        return math.radians(self.orientation_se_deg)

    def summary(self) -> dict:
        return dict(radial_se_mm=self.radial_se_mm, orientation_se_deg=self.orientation_se_deg,
                    sigma_r_dm=self.sigma_r, sigma_theta_rad=self.sigma_theta, whiskers=self.robot.num_whiskers,
                    radial_se_mm_per_whisker=self.radial_se_mm_per_whisker.tolist(),
                    orientation_sd_scale=self.orientation_sd_scale,
                    calibration_angles_deg=self.angles_deg.tolist())


def _radial_design(counts, spec: WhiskerSpec) -> np.ndarray:
    deflection = preprocess_counts(counts, FULL_SCALE_RAD, spec.sample_rate)
    features = jax.vmap(lambda d: contact_features(d, spec.sample_rate))(deflection)
    return np.asarray(ours_design(features))


def calibrate(seed: int = 0, settings: PhysicalSensorSettings = PhysicalSensorSettings(),
              robot: PhysicalRobot = PhysicalRobot.six_whiskers(), spec: WhiskerSpec = WhiskerSpec()) -> PhysicalSensor:
    """Simulate the calibration datasets on ``robot`` and fit both classifiers."""
    distances = tuple(np.arange(0.0, settings.radial_span_mm + 1e-9, settings.radial_step_mm))
    radial = radial_dataset(seed, spec, robot, distances, settings.radial_repeats, backend=settings.backend,
                            noise_counts=settings.noise_counts, rate_range=RATE_RANGE)
    design, target, whisker = _radial_design(radial["counts"], spec), radial["distance_from_tip_mm"], radial["whisker"]
    errors = cross_validated_errors(design, target, whisker, num_folds=settings.radial_repeats, seed=seed)
    groups = np.arange(robot.num_whiskers)
    weight = (whisker[None, :] == groups[:, None]).astype(design.dtype)
    fit = fit_linear(np.broadcast_to(design, weight.shape + design.shape[-1:]), np.broadcast_to(target, weight.shape),
                     weight)
    if not bool(np.all(fit.ok)):
        raise ValueError("the radial calibration fit failed")
    angles = tuple(np.arange(ANGLE_RANGE[0], ANGLE_RANGE[1] + 1e-9, settings.orientation_step_deg))
    walls = orientation_dataset(seed + 1, spec, robot, angles, settings.orientation_repeats, backend=settings.backend,
                                noise_counts=settings.noise_counts, behaviour=settings.behaviour)
    windows = np.asarray(prepare_windows(walls["counts"], walls["onset"], FULL_SCALE_RAD, spec.sample_rate))
    contact = walls["onset"] >= 0  # a run that touched nothing holds no signature of its angle
    on_grid = leave_one_run_out(windows, walls["angle_deg"], walls["run"], contact,
                                 estimators=("posterior",))["posterior"][contact]
    model = fit_angle_posterior(windows[contact], walls["angle_deg"][contact], range_deg=ANGLE_RANGE)
    # Contacts meet walls at any angle: validate half-way between the calibration angles too.
    between = tuple(np.asarray(angles[:-1]) + settings.orientation_step_deg / 2)
    checks = orientation_dataset(seed + 2, spec, robot, between, 1, backend=settings.backend,
                                 noise_counts=settings.noise_counts, behaviour=settings.behaviour)
    check_windows = prepare_windows(checks["counts"], checks["onset"], FULL_SCALE_RAD, spec.sample_rate)
    touched = checks["onset"] >= 0
    reading, spread = predict_angle_posterior(model, check_windows)
    off_grid = (reading - checks["angle_deg"])[touched]
    angle_errors = np.concatenate([on_grid, off_grid])
    # The posterior's spread is tempered, not calibrated: scale it so that the walls
    # between the calibration angles (data the fit never saw) have unit RMS z-scores.
    z = off_grid / np.maximum(spread[touched], model.grid_deg[1] - model.grid_deg[0])
    sd_scale = float(np.sqrt(np.mean(np.square(z)))) if z.size else 1.0
    per_whisker = np.array([standard_error(errors[whisker == w]) for w in range(robot.num_whiskers)])
    return PhysicalSensor(spec, robot, settings, np.asarray(fit.coef), model, np.asarray(angles),
                          standard_error(errors), float(np.sqrt(np.mean(np.square(angle_errors)))), per_whisker,
                          sd_scale)


def physical_reports(rng: np.random.Generator, sensor: PhysicalSensor, touched, radial, normal, direction,
                     whisker_angles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reports of the contacts ``touched [P, W]`` (geometric truth: ``radial`` in dm from
    the base, outward ``normal`` and whisker ``direction`` in rad, world frame; the
    mapping robot's ``whisker_angles [W]``) through physics and the classifiers.

    Returns the reported radial distance (dm) and surface normal (rad), ``[P, W]``,
    untouched entries copied from the inputs, and each report's own spreads
    ``[P, W, 2]`` (sigma_r dm, sigma_theta rad; the sensor's overall ones where
    untouched)."""
    touched, radial, normal, direction = (np.asarray(a) for a in (touched, radial, normal, direction))
    if len(whisker_angles) != sensor.robot.num_whiskers:
        raise ValueError(f"whisker_angles: the sensor was calibrated for {sensor.robot.num_whiskers} whiskers, "
                         f"got {len(whisker_angles)}")
    spec = sensor.spec
    free_mm = 1e3 * (spec.total_length - spec.follicle_length)
    radial_out, normal_out = radial.astype(float).copy(), normal.astype(float).copy()
    spread = np.empty(touched.shape + (2,))
    spread[..., 0] = np.asarray(sensor.radial_se_mm_per_whisker)[None, :] / 100.0
    spread[..., 1] = sensor.sigma_theta
    # Radial: each whisker's contacts swept against a post at their arc length.
    for w in range(touched.shape[1]):
        rows = np.flatnonzero(touched[:, w])
        if rows.size == 0:
            continue
        arc = np.clip(spec.follicle_length + 0.1 * radial[rows, w], spec.follicle_length + 1e-3, spec.total_length - 1e-3)
        rates = rng.uniform(*RATE_RANGE, size=rows.size)
        one = PhysicalRobot(sensor.robot.radius, (sensor.robot.mount_angles[w],), sensor.robot.pitch)
        rec = sweep_runs(spec, one, 0, arc, rates, backend=sensor.settings.backend, rng=rng,
                         noise_counts=sensor.settings.noise_counts)
        from_tip = _radial_design(rec.counts[:, 0], spec) @ sensor.radial_coef[w]
        radial_out[rows, w] = np.clip(free_mm - from_tip, 0.0, free_mm) / 100.0
    # Orientation: the wall angle to the robot's heading, simulated once per bin.
    pose_idx, w_idx = np.nonzero(touched)
    if pose_idx.size:
        heading = direction[pose_idx, w_idx] - np.asarray(whisker_angles)[w_idx]
        angle = np.degrees(np.angle(np.exp(1j * (normal[pose_idx, w_idx] - np.pi / 2 - heading))))
        angle = np.clip(angle, *ANGLE_RANGE)
        bins = np.round(angle / sensor.settings.angle_bin_deg) * sensor.settings.angle_bin_deg
        unique, which = np.unique(np.clip(bins, *ANGLE_RANGE), return_inverse=True)
        reach = sensor.robot.radius + spec.total_length * math.cos(sensor.robot.pitch)
        obstacles = np.array([wall_pose(math.radians(a), reach + 0.03) for a in unique])
        speeds = rng.uniform(0.08, 0.12, size=len(unique))
        rec = body_whisk_runs(spec, sensor.robot, sensor.settings.behaviour, np.zeros((len(unique), 3)), obstacles,
                              speeds, WALL, sensor.settings.backend, rng, sensor.settings.noise_counts)
        counts = read_sensor(rng, rec.deflection[which], noise_counts=sensor.settings.noise_counts)
        windows = prepare_windows(counts, rec.onset[which], FULL_SCALE_RAD, spec.sample_rate)
        model = sensor.orientation_model
        estimate, sd = predict_angle_posterior(model, windows)
        estimate = np.clip(estimate, *ANGLE_RANGE)
        resolution = float(model.grid_deg[1] - model.grid_deg[0])
        edge = sensor.settings.edge_deg
        informative = ((rec.onset[which] >= 0) & (estimate > ANGLE_RANGE[0] + edge)
                       & (estimate < ANGLE_RANGE[1] - edge))
        normal_out[pose_idx, w_idx] = np.angle(np.exp(1j * (heading + np.radians(estimate) + np.pi / 2)))
        spread[pose_idx, w_idx, 1] = np.where(informative,
                                              np.radians(np.maximum(sensor.orientation_sd_scale * sd, resolution)),
                                              UNKNOWN_ANGLE_SD)
    return radial_out, normal_out, spread
