"""Closing the loop: reports from simulated strain, through the calibrated classifiers."""

import math

import numpy as np
import pytest

from tactile_bb.mapping import MappingSettings, run_mapping
from tactile_bb.physical_sensor import UNKNOWN_ANGLE_SD, PhysicalSensorSettings, calibrate, physical_reports
from tactile_bb.sim import Robot, random_arena

ROBOT = Robot()


@pytest.fixture(scope="module")
def sensor():
    return calibrate(0, PhysicalSensorSettings.fast())


def test_reports_scatter_as_the_calibration_says(sensor):
    """Contacts at known places come back with errors of the calibrated size. For N
    errors of spread sigma, sum(e^2) / sigma^2 ~ chi2(N): an RMS above 3 sigma has a
    false-failure rate below 1e-10 at N = 24 (4 poses of 6 whiskers; given the
    calibrated sigma)."""
    rng = np.random.default_rng(4)
    n = 4
    touched = np.ones((n, 6), bool)
    radial = rng.uniform(0.2, 1.35, size=(n, 6))  # dm from the whisker base
    direction = rng.uniform(-math.pi, math.pi, size=(n, 6))
    heading = direction - np.asarray(ROBOT.whisker_angles)
    wall_angle = np.radians(rng.uniform(30.0, 150.0, size=(n, 6)))
    normal = heading + wall_angle + math.pi / 2
    r_hat, n_hat, spread = physical_reports(rng, sensor, touched, radial, normal, direction, ROBOT.whisker_angles)
    radial_rms_mm = 100 * np.sqrt(np.mean((r_hat - radial) ** 2))
    angle_error = np.angle(np.exp(1j * (n_hat - normal)))
    angle_rms_deg = np.degrees(np.sqrt(np.mean(angle_error**2)))
    assert radial_rms_mm < 3 * sensor.radial_se_mm, (radial_rms_mm, sensor.radial_se_mm)
    assert angle_rms_deg < 3 * sensor.orientation_se_deg, (angle_rms_deg, sensor.orientation_se_deg)
    # Each report's own spreads: positive, and its angle errors within them as the
    # overall errors are within the overall spread (RMS z-score below 3).
    assert spread.shape == touched.shape + (2,) and np.all(spread > 0)
    np.testing.assert_allclose(spread[..., 0], np.broadcast_to(sensor.radial_se_mm_per_whisker / 100, touched.shape))
    assert np.sqrt(np.mean((angle_error / spread[..., 1]) ** 2)) < 3
    # Untouched entries pass through unchanged.
    untouched = np.zeros_like(touched)
    same_r, same_n, _ = physical_reports(rng, sensor, untouched, radial, normal, direction, ROBOT.whisker_angles)
    np.testing.assert_array_equal(same_r, radial)
    np.testing.assert_array_equal(same_n, normal)


def test_a_surface_beyond_the_calibrated_angles_is_reported_without_orientation(sensor):
    """Walls at 175 and -100 degrees to the heading lie outside the 20 ... 160 the
    sensor was calibrated on: their readings pile up at the range's end, and the
    reports say so with a uniform angle's spread instead of a confident wrong one."""
    rng = np.random.default_rng(8)
    touched = np.zeros((2, 6), bool)
    touched[:, 2] = True
    direction = np.zeros((2, 6))
    heading = direction - np.asarray(ROBOT.whisker_angles)
    normal = heading + np.radians([[175.0], [-100.0]]) + math.pi / 2
    _, _, spread = physical_reports(rng, sensor, touched, np.full((2, 6), 0.8), normal, direction, ROBOT.whisker_angles)
    np.testing.assert_allclose(spread[:, 2, 1], UNKNOWN_ANGLE_SD)


def test_sensor_checks_the_whisker_count(sensor):
    with pytest.raises(ValueError, match="whisker_angles"):
        physical_reports(np.random.default_rng(0), sensor, np.ones((1, 2), bool), np.ones((1, 2)), np.zeros((1, 2)),
                         np.zeros((1, 2)), (0.0, 0.1))
    with pytest.raises(ValueError, match="radial_repeats"):
        PhysicalSensorSettings(radial_repeats=1)


def test_mapping_with_the_physical_sensor(sensor):
    """A small map from physics reports: the model gets the sensor's calibrated sigmas."""
    arena = random_arena(1, 2, width=20, height=20)
    result = run_mapping(arena, "noisy", 0, MappingSettings.fast(grid=(2, 2, 4)), sensor=sensor)
    assert result.metrics["sensor"]["kind"] == "physics"
    assert result.noise.name == "physics" and result.noise.sigma_r == pytest.approx(sensor.sigma_r)
    assert result.metrics["settings"]["sigma_theta"] == pytest.approx(sensor.sigma_theta)
    assert result.shapelet_mask.any()
    assert np.all(np.isfinite(result.shapelet_xy[result.shapelet_mask]))
