"""Classifiers with known answers, the filters against SciPy, bad input, and the report."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from tactile_bb import cli
from tactile_bb.sensing.orientation import (classify_interpolated, classify_paper, fit_angle_posterior, fit_angle_regression,
                                            leave_one_run_out, predict_angle, predict_angle_posterior, prepare_windows,
                                            template_errors)
from tactile_bb.sensing.preprocess import butter_lowpass, filtfilt, moving_average, smooth
from tactile_bb.sensing.radial import cross_validated_errors, fit_linear, paper_design, preprocess_counts
from tactile_bb.sensing.report import calibration_posterior
from tactile_bb.sim.datasets import orientation_dataset, radial_dataset, save_dataset
from tactile_bb.sim.behaviours import BodyWhisk


@pytest.mark.parametrize("cutoff", [17.0, 150.0])
def test_zero_phase_lowpass_matches_scipy_sosfiltfilt(cutoff):
    rng = np.random.default_rng(0)
    x = rng.standard_normal(1500).cumsum() + 5.0
    sos = butter_lowpass(cutoff, 2000.0)
    ours = np.asarray(jax.jit(lambda v: filtfilt(sos, v))(jnp.asarray(x)))
    np.testing.assert_allclose(ours, signal.sosfiltfilt(sos, x), rtol=1e-9, atol=1e-9 * np.abs(x).max())


def test_moving_average_and_smoothing_chain():
    x = jnp.arange(10.0)
    np.testing.assert_allclose(moving_average(x)[2:-2], x[2:-2])  # a line is its own average
    np.testing.assert_allclose(moving_average(x)[0], np.mean([0.0, 1.0, 2.0]))
    y = smooth(jnp.ones((400, 3)), butter_lowpass())
    np.testing.assert_allclose(y, 1.0, rtol=1e-9)


def test_exact_line_recovered_and_matches_closed_form():
    rng = np.random.default_rng(1)
    f1 = rng.uniform(0.001, 0.02, 40)
    exact = fit_linear(paper_design(jnp.asarray(f1)), jnp.asarray(3000.0 * f1 - 7.0))
    assert bool(exact.ok)
    np.testing.assert_allclose(exact.coef, [3000.0, -7.0], rtol=1e-9)
    noisy_target = 3000.0 * f1 - 7.0 + rng.standard_normal(40)
    fit = fit_linear(paper_design(jnp.asarray(f1)), jnp.asarray(noisy_target))
    closed, *_ = np.linalg.lstsq(np.asarray(paper_design(f1)), noisy_target, rcond=None)
    np.testing.assert_allclose(fit.coef, closed, rtol=1e-8)


def test_a_failing_fit_is_flagged_per_item_under_vmap():
    f1 = jnp.linspace(0.001, 0.02, 30)
    X = jnp.stack([paper_design(f1)] * 3)
    y = jnp.stack([2.0 * f1 + 1.0, jnp.full(30, jnp.nan), -f1])
    fit = fit_linear(X, y)
    assert fit.ok.tolist() == [True, False, True]
    np.testing.assert_allclose(fit.coef[0], [2.0, 1.0], rtol=1e-9)
    np.testing.assert_allclose(fit.coef[2], [-1.0, 0.0], atol=1e-9)


def test_cross_validation_of_an_exact_line_has_no_error():
    f1 = np.linspace(0.001, 0.02, 40)
    groups = np.arange(40) % 2
    target = np.where(groups == 0, 1000.0 * f1, 50.0 - 2000.0 * f1)  # a different line per group
    errors = cross_validated_errors(np.asarray(paper_design(f1)), target, groups)
    np.testing.assert_allclose(errors, 0.0, atol=1e-6)


def test_template_classifier_recovers_every_angle_from_noiseless_templates():
    rng = np.random.default_rng(2)
    angles = np.arange(20, 161, 10)
    templates = jnp.asarray(rng.standard_normal((len(angles), 200, 8)))
    np.testing.assert_array_equal(classify_paper(template_errors(templates, templates), angles), angles)
    # Four identical runs per angle: every held-out run matches its own template.
    windows = jnp.repeat(templates, 4, axis=0)
    errors = leave_one_run_out(windows, np.repeat(angles, 4), np.tile(np.arange(4), len(angles)))
    assert np.all(errors["paper"] == 0)
    # One estimator alone gives the same errors as in company.
    alone = leave_one_run_out(windows, np.repeat(angles, 4), np.tile(np.arange(4), len(angles)), estimators=("paper",))
    assert list(alone) == ["paper"] and np.array_equal(alone["paper"], errors["paper"])
    with pytest.raises(ValueError, match="estimators"):
        leave_one_run_out(windows, np.repeat(angles, 4), np.tile(np.arange(4), len(angles)), estimators=("best",))


def test_interpolation_is_exact_for_signals_linear_in_the_angle():
    angles = np.arange(20, 161, 10, dtype=float)
    direction = np.random.default_rng(4).standard_normal((50, 8))
    templates = jnp.asarray(angles[:, None, None] * direction[None])
    truth = np.array([47.0, 90.0, 123.4])
    windows = jnp.asarray(truth[:, None, None] * direction[None])
    errors = template_errors(windows, templates)
    np.testing.assert_array_equal(classify_paper(errors, angles), [50.0, 90.0, 120.0])
    np.testing.assert_allclose(classify_interpolated(windows, templates, angles), truth, rtol=1e-9)


def test_angle_regression_recovers_angles_between_its_training_angles():
    """Windows whose features are linear in the angle (the centroids constant): a
    barely penalised regression, fitted at 20, 40, ... 160, is exact in between to
    the solver's tolerance (1e-4 relative on the coefficients)."""
    direction = np.abs(np.random.default_rng(5).standard_normal((50, 2))) + 0.1
    make = lambda angles: jnp.asarray(np.asarray(angles, float)[:, None, None] * direction[None])
    train = np.arange(20, 161, 20, dtype=float)
    model = fit_angle_regression(make(train), train, ridge=1e-9)
    test = np.array([30.0, 75.0, 150.0])
    np.testing.assert_allclose(predict_angle(model, make(test)), test, rtol=1e-3)
    with pytest.raises(ValueError, match="ridge"):
        fit_angle_regression(make(train), train, ridge=-1.0)


def test_angle_posterior_recovers_angles_between_its_training_angles_and_knows_its_spread():
    """Windows linear in the angle plus noise, four runs at 20, 40, ... 160: the
    posterior mean recovers angles in between, and a noisier window gets a wider
    posterior. The features' noise (0.5 % of a run's peak per sample, averaged over
    400 samples) moves a reading by well under a degree; 2 degrees is the bound."""
    rng = np.random.default_rng(6)
    direction = np.abs(rng.standard_normal((400, 8))) + 0.1
    make = lambda angles, noise: jnp.asarray(np.asarray(angles, float)[:, None, None] * direction[None]
                                             * (1 + noise * rng.standard_normal((len(angles), 400, 8))))
    train = np.repeat(np.arange(20, 161, 20, dtype=float), 4)
    model = fit_angle_posterior(make(train, 0.005), train)
    test = np.array([30.0, 75.0, 150.0])
    mean, sd = predict_angle_posterior(model, make(test, 0.005))
    np.testing.assert_allclose(mean, test, atol=2.0)
    assert np.all(sd > 0)
    _, vague = predict_angle_posterior(model, make(test, 0.2))
    assert np.all(vague > sd)
    with pytest.raises(ValueError, match="shrinkage"):
        fit_angle_posterior(make(train, 0.005), train, shrinkage=2.0)
    with pytest.raises(ValueError, match="distinct angles"):
        fit_angle_posterior(make(train[:8], 0.005), train[:8], degree=3)
    with pytest.raises(ValueError, match="windows must be"):
        predict_angle_posterior(model, jnp.zeros((2, 400, 6)))
    with pytest.raises(ValueError, match="angle_deg"):
        fit_angle_posterior(make(train, 0.005), train[:-1])


def test_bad_signals_get_clear_errors():
    good = np.zeros((2, 500, 2))
    with pytest.raises(ValueError, match="NaN"):
        preprocess_counts(np.where(np.arange(500)[None, :, None] == 7, np.nan, good), 0.1, 2000.0)
    with pytest.raises(ValueError, match="channels"):
        preprocess_counts(np.zeros((2, 500, 3)), 0.1, 2000.0)
    with pytest.raises(ValueError, match="samples"):
        preprocess_counts(np.zeros((2, 10, 2)), 0.1, 2000.0)
    with pytest.raises(ValueError, match="onset"):
        prepare_windows(np.zeros((3, 4, 500, 2)), np.zeros(2), 0.1, 2000.0)
    with pytest.raises(ValueError, match="too short"):
        filtfilt(butter_lowpass(), jnp.zeros(10))


def test_calibration_posterior_recovers_the_line_and_its_noise():
    rng = np.random.default_rng(3)
    f1 = rng.uniform(0.004, 0.02, 200)
    distance = 60.0 - 2500.0 * f1 + 2.0 * rng.standard_normal(200)
    samples, spread = calibration_posterior(f1, distance, seed=0)
    a0, a1, sigma = samples.mean(0)
    # Posterior sds for 200 points: a0 ~0.4, a1 ~30, sigma ~0.1; allow 4 of them.
    assert a0 == pytest.approx(60.0, abs=1.6) and a1 == pytest.approx(-2500.0, abs=120.0)
    assert sigma == pytest.approx(2.0, abs=0.4)
    assert spread >= sigma


@pytest.mark.timeout(600)
def test_sensing_report_cli_writes_both_methods(tmp_path, capsys):
    radial = radial_dataset(seed=0, repeats=3)
    orientation = orientation_dataset(seed=0, angles_deg=(40, 90, 140), repeats=4,
                                      behaviour=BodyWhisk(turn_away_time=0.4))
    save_dataset(radial, tmp_path / "data", "radial")
    save_dataset(orientation, tmp_path / "data", "orientation")
    assert cli.main(["sensing-report", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out")]) == 0
    report = json.loads((tmp_path / "out" / "sensing.json").read_text())
    for method in ("paper", "ours"):
        assert set(report[method]["radial_se_mm"]) == {"1", "2", "3", "4", "combined"}
        assert np.isfinite(report[method]["orientation_mean_deg"]) and report[method]["orientation_se_deg"] >= 0
        assert report[method]["orientation_contact_se_deg"] >= 0
    assert 0 <= report["orientation_runs_without_contact"] <= report["orientation_runs"] == 12
    assert "published" in capsys.readouterr().out
