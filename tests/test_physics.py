"""Whisker physics against beam theory, with the C engine; MJX (JAX and Warp) against it."""

import math

import mujoco
import numpy as np
import pytest

from tactile_bb.sim.behaviours import BodyWhisk, PhysicalRobot, base_path, body_whisk_runs, sweep_runs
from tactile_bb.sim.datasets import load_dataset, radial_dataset, save_dataset, wall_pose
from tactile_bb.sim.physics import (ADC_BITS, PhysicsOverflowError, WarpCapacity, check_overflow, planar_quat,
                                    read_sensor, rollout, rollout_c, rollout_mjx, warp_capacity)
from tactile_bb.sim.whisker import POLE, WALL, Obstacle, WhiskerSpec, beam_tip_deflection, whisker_model

SPEC = WhiskerSpec()
ROBOT = PhysicalRobot()


def _static_load(spec, force, steps=16000):
    """Hold a constant ``force`` (N, follicle frame) at the tip until the whisker settles."""
    model = whisker_model(spec)
    data = mujoco.MjData(model)
    tip_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"link{spec.num_links - 1}")
    tip_offset = np.array([spec.total_length - spec.hinge_positions()[-1], 0.0, 0.0])
    for _ in range(steps):
        tip = data.xpos[tip_body] + data.xmat[tip_body].reshape(3, 3) @ tip_offset
        data.qfrc_applied[:] = 0
        mujoco.mj_applyFT(model, data, np.asarray(force, float), np.zeros(3), tip, tip_body, data.qfrc_applied)
        mujoco.mj_step(model, data)
    return tip, data.sensordata.copy()


def test_static_tip_load_matches_the_tapered_beam():
    force = 1e-3  # N: a small-deflection load (about 6% of the free length at the tip)
    tip, (horizontal, vertical) = _static_load(SPEC, [0.0, force, 0.0])
    expected_tip = beam_tip_deflection(SPEC, force)
    assert tip[1] == pytest.approx(expected_tip, rel=0.10)
    base_moment = SPEC.hinge_stiffness()[0] * horizontal
    assert base_moment == pytest.approx(force * (SPEC.total_length - SPEC.hinge_positions()[0]), rel=0.10)
    assert abs(vertical) < 1e-6 * abs(horizontal) + 1e-12


def test_the_two_channels_separate_horizontal_from_vertical_loads():
    _, (h_of_h, v_of_h) = _static_load(SPEC, [0.0, 5e-4, 0.0], steps=6000)
    _, (h_of_v, v_of_v) = _static_load(SPEC, [0.0, 0.0, 5e-4], steps=6000)
    assert abs(h_of_h) > 100 * abs(v_of_h)
    assert abs(v_of_v) > 100 * abs(h_of_v)
    assert h_of_h * v_of_v < 0  # +y bends about +z; +z bends about -y (right-handed hinges)


def _sweep_peaks(spec, distances_mm, rate=math.pi / 6):
    arc = spec.total_length - 1e-3 * np.asarray(distances_mm, float)
    rec = sweep_runs(spec, ROBOT, 2, arc, np.full(arc.shape, rate))
    return np.abs(rec.deflection[:, 2, :, 0]).max(1), rec


def test_deflection_grows_as_the_contact_nears_the_base():
    peaks, rec = _sweep_peaks(SPEC, [1, 10, 20, 30, 40, 50])
    assert np.all(np.diff(peaks) > 0), peaks
    others = np.delete(rec.deflection, 2, axis=1)
    assert np.all(others == 0)  # the post is out of the other whiskers' reach


def test_halving_the_timestep_changes_peak_deflection_by_under_2_percent():
    coarse, _ = _sweep_peaks(SPEC, [10, 40])
    fine, _ = _sweep_peaks(SPEC.replace(timestep=SPEC.timestep / 2), [10, 40])
    np.testing.assert_allclose(fine, coarse, rtol=0.02)


def test_a_batch_of_body_whisks_has_no_nan_and_detects_the_wall():
    rng = np.random.default_rng(0)
    angles = rng.uniform(math.radians(40), math.radians(140), 8)
    reach = ROBOT.radius + SPEC.total_length * math.cos(ROBOT.pitch)
    walls = np.array([wall_pose(a, reach + 0.02, rng.uniform(-0.05, 0.05)) for a in angles])
    rec = body_whisk_runs(SPEC, ROBOT, BodyWhisk(drive_time=0.6, turn_away_time=0.3), np.zeros((8, 3)), walls,
                          rng.uniform(0.08, 0.12, 8), WALL, rng=rng)
    assert np.all(np.isfinite(rec.deflection))
    assert np.all(rec.onset > 0)
    assert np.all(np.abs(rec.counts) <= 2 ** (ADC_BITS - 1))


def test_sensor_quantises_to_16_bits_with_stated_noise():
    rng = np.random.default_rng(1)
    counts = read_sensor(rng, np.zeros((20000, 2)), noise_counts=3.0)
    assert np.all(counts == np.round(counts))
    # Rounding adds variance 1/12 count^2 to the Gaussian's 9.
    sd = counts.std()
    assert sd == pytest.approx(math.sqrt(9 + 1 / 12), rel=4 * 1 / math.sqrt(2 * counts.size))
    assert np.all(read_sensor(rng, np.full((3, 2), 1.0)) == 2 ** (ADC_BITS - 1) - 1)  # clipped at full scale


def test_base_path_integrates_arcs_exactly():
    path = base_path((0.0, 0.0, 0.0), [(1.0, 0.1, math.pi / 2)], 1e-3)
    radius = 0.1 / (math.pi / 2)
    np.testing.assert_allclose(path[-1], [radius, radius, math.pi / 2], atol=1e-9)


def test_bad_inputs_raise_naming_the_argument():
    with pytest.raises(ValueError, match="youngs_modulus"):
        WhiskerSpec(youngs_modulus=-1.0)
    with pytest.raises(ValueError, match="timestep"):
        WhiskerSpec(timestep=3e-4)
    with pytest.raises(ValueError, match="obstacle_pos"):
        rollout_c(SPEC, np.zeros((2, 4)), np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="finite"):
        rollout_c(SPEC, np.full((1, 4, 3), np.nan), planar_quat(np.zeros((1, 4))))
    with pytest.raises(ValueError, match="backend"):
        rollout(SPEC, np.zeros((1, 4, 3)), planar_quat(np.zeros((1, 4))), backend="gpu")
    with pytest.raises(ValueError, match="shape"):
        Obstacle("sphere", (0.1,))
    with pytest.raises(ValueError, match="arc_lengths"):
        sweep_runs(SPEC, ROBOT, 0, [0.01], [1.0])


def test_radial_dataset_round_trips_with_metadata(tmp_path):
    data = radial_dataset(seed=2, distances_mm=(0, 30), repeats=2, robot=PhysicalRobot(mount_angles=(0.3,)))
    assert data["counts"].shape[0] == 4 and data["counts"].shape[2] == 2
    npz, _ = save_dataset(data, tmp_path, "radial")
    back = load_dataset(npz)
    np.testing.assert_array_equal(back["counts"], data["counts"])
    assert back["metadata"]["kind"] == "radial" and back["metadata"]["noise_counts"] == 3.0
    assert back["metadata"]["arrays"]["counts"] == list(data["counts"].shape)


def _press(steps=80):
    """A post pressed across the whisker: ``(pos [1, steps, 3], quat [1, steps, 4])``."""
    y = np.linspace(0.004, -0.002, steps)
    return np.stack([np.full(steps, 0.1), y, np.zeros(steps)], -1)[None], planar_quat(np.zeros((1, steps)))


@pytest.mark.gpu
@pytest.mark.timeout(600)
@pytest.mark.parametrize("impl", ["jax", "warp"])
def test_mjx_agrees_with_the_c_engine_on_a_short_contact(impl):
    """40 samples (80 steps) of a post pressed across the whisker: the same contact, and
    base deflection within 2% of its peak (MJX's solver stops at a tolerance), for both
    of MJX's implementations, with no Warp overflow (``rollout_mjx`` raises on one).

    Marked ``gpu``: on the 2-core CPU the compiled ``mjx.step`` of this model compiled
    in 23 s and then never returned (every thread asleep), so it runs where MJX is used.
    (Warp's CPU device does run it, in about 40 s of kernel builds.)"""
    pytest.importorskip("mujoco.mjx")
    if impl == "warp":
        pytest.importorskip("warp")
    pos, quat = _press()
    c = rollout(SPEC, pos, quat, POLE, backend="c")
    m = rollout_mjx(SPEC, pos, quat, POLE, impl=impl)
    assert c.shape == m.shape == (1, pos.shape[1] // SPEC.substeps, 2)
    peak = np.abs(c).max()
    assert peak > 1e-3  # the post did bend the whisker
    np.testing.assert_allclose(m, c, atol=0.02 * peak)


@pytest.mark.gpu
@pytest.mark.timeout(600)
def test_an_undersized_warp_buffer_is_an_error_not_a_log_line(monkeypatch):
    """Three worlds given room for two contacts in all: the broadphase drops some, and
    the rollout says so."""
    pytest.importorskip("warp")
    import jax.numpy as jnp

    from tactile_bb.sim import physics

    pos, quat = (jnp.asarray(np.repeat(x, 3, 0), jnp.float32) for x in _press(40))
    _, overflow = physics.mjx_rollout_fn(SPEC, POLE, "warp", 3)(pos, quat)
    check_overflow(overflow, "warp")  # the rule's buffers: no overflow
    physics.mjx_rollout_fn.cache_clear()
    monkeypatch.setattr(physics, "warp_capacity", lambda model, runs: WarpCapacity(1, 80, 2))  # naconmax 2
    try:
        _, overflow = physics.mjx_rollout_fn(SPEC, POLE, "warp", 3)(pos, quat)
    finally:
        physics.mjx_rollout_fn.cache_clear()  # no undersized function left for later tests
    with pytest.raises(PhysicsOverflowError, match="broadphase"):
        check_overflow(overflow, "warp")


def test_warp_capacity_counts_every_pair_at_its_most_contacts():
    """The whisker model: ten explicit segment/obstacle pairs, capsule against capsule (a
    post) or box (a wall), two contacts each at most, four pyramidal rows per contact."""
    for obstacle in (POLE, WALL):
        capacity = warp_capacity(whisker_model(SPEC, obstacle), 100)
        assert (capacity.contacts_per_world, capacity.njmax, capacity.naconmax) == (20, 80, 2000)
    # A free box on a plane, no explicit pairs: one filtered pair, up to four contacts.
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="1 1 .1"/><body><freejoint/>'
        '<geom type="box" size=".1 .1 .1" condim="4"/></body></worldbody></mujoco>')
    capacity = warp_capacity(model, 3)
    assert (capacity.contacts_per_world, capacity.njmax, capacity.naconmax) == (4, 24, 12)
    with pytest.raises(ValueError, match="runs"):
        warp_capacity(model, 0)
    with pytest.raises(PhysicsOverflowError, match="nefc .* in 1 of 3 runs"):
        check_overflow(np.array([0, 1, 1 << 9]), "warp")  # bit 9, the solver's iteration limit, is no overflow
    check_overflow(np.array([1 << 9, 1 << 10, 0]), "warp")
