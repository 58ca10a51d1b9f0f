"""Surface orientation from all whiskers' strain (paper §2.5, eq. 3, Fig. 9) and better.

The paper's classifier: a template per wall angle, the mean of three runs of all
channels over a fixed window from contact onset; the template of least mean squared
error (eq. 3) wins; four-fold leave-one-run-out. Ours keeps the templates but
interpolates: each window is projected onto the segments between neighbouring
templates, and the closest segment gives a continuous angle. Or it regresses the
angle on features of the windows (which whiskers touch, how hard, when), a ridge
least squares fitted with optimistix. Or, the estimator the mapping run uses, it
inverts a generative model of the features given the angle (`AnglePosterior`): a
posterior over the angle per window, whose mean is the reading and whose spread is
that contact's sigma_theta.
"""

from __future__ import annotations

import math
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from tactile_bb.sensing.preprocess import butter_lowpass, check_signals, smooth, window
from tactile_bb.sensing.radial import fit_linear


def prepare_windows(counts, onset, full_scale: float, sample_rate: float, seconds: float = 2.0,
                    cutoff_hz: float = 17.0) -> Float[Array, "N L C"]:
    """Counts ``[N, W, T, 2]`` to smoothed, onset-aligned windows ``[N, L, 2W]`` (rad)."""
    counts = check_signals(counts, "counts", channels=2)
    if counts.ndim != 4:
        raise ValueError(f"counts must be [runs, whiskers, samples, 2], got shape {counts.shape}")
    onset = np.asarray(onset)
    if onset.shape != counts.shape[:1]:
        raise ValueError(f"onset must be [runs], got shape {onset.shape}")
    n, w, t, _ = counts.shape
    signals = np.moveaxis(counts, 1, 2).reshape(n, t, 2 * w) * full_scale / 2**15
    length = int(round(seconds * sample_rate))
    sos = butter_lowpass(cutoff_hz, sample_rate)
    fn = jax.jit(jax.vmap(lambda x, o: window(smooth(x, sos), o, length)))
    return fn(jnp.asarray(signals), jnp.asarray(np.maximum(onset, 0)))


def template_errors(windows: Float[Array, "N L C"], templates: Float[Array, "A L C"]) -> Float[Array, "N A"]:
    """E(T_i) of eq. 3: mean squared error of each window against each template."""
    return jnp.mean((windows[:, None] - templates[None]) ** 2, axis=(-2, -1))


def classify_paper(errors, angles) -> np.ndarray:
    """The template of least error wins (degrees)."""
    return np.asarray(angles)[np.argmin(np.asarray(errors), -1)]


def classify_interpolated(windows: Float[Array, "N L C"], templates: Float[Array, "A L C"], angles) -> np.ndarray:
    """Interpolate between neighbouring templates (degrees).

    Each window is projected onto every segment between adjacent templates,
    T_i + t (T_i+1 - T_i) with t in [0, 1]; the segment closest to it gives
    a = a_i + t (a_i+1 - a_i). Exact for signals linear in the angle, and, unlike
    interpolating the distances, unbiased where a window matches one template and
    the two neighbours lie at very different distances (which the whiskers' on/off
    contacts make common)."""
    n, a = windows.shape[0], templates.shape[0]
    x, t_flat = windows.reshape(n, -1), templates.reshape(a, -1)
    step = t_flat[1:] - t_flat[:-1]  # [A-1, F]
    norm2 = jnp.sum(step**2, -1)
    dist2 = template_errors(windows, templates)[:, :-1] * x.shape[1]  # ||x - T_i||^2, [N, A-1]
    along = x @ step.T - jnp.sum(t_flat[:-1] * step, -1)  # <x - T_i, D_i>
    t = jnp.clip(along / jnp.where(norm2 > 0, norm2, 1.0), 0.0, 1.0)
    residual = dist2 - 2 * t * along + t**2 * norm2
    best = np.asarray(jnp.argmin(residual, -1))
    angles = np.asarray(angles, float)
    return angles[best] + np.asarray(t)[np.arange(n), best] * (angles[best + 1] - angles[best])


class AngleRegression(eqx.Module):
    """A ridge regression of the wall angle (degrees) on standardised window features."""

    mean: Float[Array, " F"]
    scale: Float[Array, " F"]
    coef: Float[Array, " F1"]


def window_features(windows: Float[Array, "N L C"]) -> Float[Array, "N F"]:
    """Per channel: peak magnitude (rad), mean (rad) and the magnitude's centroid in
    time (fraction of the window): which whiskers touch, how hard and when."""
    magnitude = jnp.abs(windows)
    time = jnp.linspace(0.0, 1.0, windows.shape[1])[None, :, None]
    centroid = jnp.sum(magnitude * time, 1) / jnp.maximum(jnp.sum(magnitude, 1), 1e-12)
    return jnp.concatenate([jnp.max(magnitude, 1), jnp.mean(windows, 1), centroid], -1)


def angle_features(windows: Float[Array, "N L C"], fraction: float = 0.2) -> Float[Array, "N F"]:
    """`window_features` and, per whisker (channel pairs): when its deflection first
    exceeds ``fraction`` of the run's largest (fraction of the window; 1 if never),
    the direction of its peak deflection (cosine, sine), its peak relative to the
    run's largest, when it peaks, and its mean magnitude (rad). Which whiskers touch,
    in what order and which way they bend: what carries the wall's angle."""
    n, length, channels = windows.shape
    if channels % 2:
        raise ValueError(f"windows must hold two channels per whisker, got {channels} channels")
    per_whisker = windows.reshape(n, length, channels // 2, 2)
    magnitude = jnp.linalg.norm(per_whisker, axis=-1)  # [N, L, W]
    peak = jnp.max(magnitude, 1)
    largest = jnp.maximum(jnp.max(peak, 1, keepdims=True), 1e-12)
    above = magnitude > fraction * largest[:, None, :]
    onset = jnp.where(jnp.any(above, 1), jnp.argmax(above, 1) / length, 1.0)
    at_peak = jnp.argmax(magnitude, 1)  # [N, W]
    vector = jnp.take_along_axis(per_whisker, at_peak[:, None, :, None], 1)[:, 0]  # [N, W, 2]
    direction = jnp.arctan2(vector[..., 1], vector[..., 0])
    return jnp.concatenate([window_features(windows), onset, jnp.cos(direction), jnp.sin(direction), peak / largest,
                            at_peak / length, jnp.mean(magnitude, 1)], -1)


class AnglePosterior(eqx.Module):
    """A generative model of the standardised `angle_features` ``z`` of a wall run at
    angle ``a``: ``z ~ Student-t_nu(B(a) coef, S)``, with ``B`` the Legendre
    polynomials up to ``degree`` of ``a`` over the calibration range, ``S`` the
    residual covariance shrunk towards its diagonal. Inverted on a grid of angles
    (flat prior over the range), with the likelihood tempered by ``temperature``
    (the features are fewer independent measurements than their count): the posterior
    mean is the reading, its standard deviation that contact's sigma_theta (deg)."""

    mean: Float[Array, " F"]
    scale: Float[Array, " F"]
    coef: Float[Array, "F D"]
    precision: Float[Array, "F F"]
    grid_deg: Float[Array, " G"]
    range_deg: tuple[float, float] = eqx.field(static=True)
    nu: float = eqx.field(static=True)
    temperature: float = eqx.field(static=True)

    @property
    def prior_sd_deg(self) -> float:
        """The flat prior's standard deviation: the spread of a reading with no evidence."""
        return (self.range_deg[1] - self.range_deg[0]) / math.sqrt(12.0)


def _legendre_basis(angle_deg, range_deg, degree: int):
    lo, hi = range_deg
    x = (2 * jnp.asarray(angle_deg) - lo - hi) / (hi - lo)
    rows = [jnp.ones_like(x), x]
    for k in range(1, degree):  # Bonnet's recursion
        rows.append(((2 * k + 1) * x * rows[k] - k * rows[k - 1]) / (k + 1))
    return jnp.stack(rows[: degree + 1], -1)


def fit_angle_posterior(windows, angle_deg, degree: int | None = None, shrinkage: float = 0.3, nu: float = 5.0,
                        temperature: float = 4.0, resolution_deg: float = 0.5,
                        range_deg: tuple[float, float] | None = None, mask=None) -> AnglePosterior:
    """Fit `AnglePosterior` to calibration ``windows [N, L, C]`` at ``angle_deg [N]``:
    the mean's coefficients by least squares (optimistix, through `fit_linear`, one
    fit per feature), the covariance from the residuals. The defaults were picked on
    the seed-0 dataset (degree 2 ... 5, shrinkage 0.1 ... 0.9, temperature 1 ... 100,
    Gaussian or Student-t) and checked on independent datasets (RESULTS.md).
    ``degree`` defaults to 3, or one less than the number of distinct angles;
    ``range_deg`` (the walls the sensor may meet, the prior's support) to the
    training angles' range. ``mask [N]`` (bool) fits to the runs it marks only, as
    if the others were not given: the folds of a cross-validation then share one
    shape and one compiled fit."""
    windows, angle_deg = jnp.asarray(windows), np.asarray(angle_deg, float)
    if windows.ndim != 3 or angle_deg.shape != windows.shape[:1]:
        raise ValueError(f"windows must be [N, L, C] and angle_deg [N], got shapes {windows.shape} and {angle_deg.shape}")
    mask = _checked_mask(mask, angle_deg.shape[0])
    if not (np.all(np.isfinite(angle_deg)) and bool(jnp.all(jnp.isfinite(windows)))):
        raise ValueError("windows and angle_deg must be finite (NaN or inf found)")
    distinct = len(np.unique(angle_deg[mask]))
    degree = min(3, distinct - 1) if degree is None else degree
    if degree < 1 or not 0 <= shrinkage <= 1 or not nu > 0 or not temperature > 0 or not resolution_deg > 0:
        raise ValueError(f"fit_angle_posterior: need degree >= 1, shrinkage in [0, 1], nu > 0, temperature > 0 and "
                         f"resolution_deg > 0, got {degree}, {shrinkage}, {nu}, {temperature}, {resolution_deg}")
    if distinct <= degree:
        raise ValueError(f"angle_deg: a degree-{degree} mean needs more than {degree} distinct angles, got {distinct}")
    range_deg = ((float(angle_deg[mask].min()), float(angle_deg[mask].max())) if range_deg is None
                 else tuple(map(float, range_deg)))
    if not range_deg[0] < range_deg[1]:
        raise ValueError(f"range_deg must be an increasing pair, got {range_deg}")
    mean, scale, coef, precision, ok = _posterior_fit(windows, jnp.asarray(angle_deg, windows.dtype), jnp.asarray(mask),
                                                      shrinkage, range_deg, degree)
    if not bool(ok):
        raise ValueError("the angle posterior's mean fit failed")
    grid = jnp.arange(range_deg[0], range_deg[1] + resolution_deg / 2, resolution_deg, dtype=mean.dtype)
    return AnglePosterior(mean, scale, coef, precision, grid, range_deg, float(nu), float(temperature))


def _checked_mask(mask, n: int) -> np.ndarray:
    if mask is None:
        return np.ones(n, bool)
    mask = np.asarray(mask)
    if mask.shape != (n,) or mask.dtype != bool or not mask.any():
        raise ValueError(f"mask must be a boolean [{n}] marking at least one run, got dtype {mask.dtype} and shape "
                         f"{mask.shape}")
    return mask


def _masked_standardised(features, mask):
    """Features standardised by the marked rows' mean and (population) spread; the
    other rows set to 0, so that nothing of theirs reaches a fit."""
    count = jnp.sum(mask)
    keep = mask[:, None]
    mean = jnp.sum(jnp.where(keep, features, 0.0), 0) / count
    scale = jnp.sqrt(jnp.sum(jnp.where(keep, (features - mean) ** 2, 0.0), 0) / count)
    scale = jnp.where(scale > 0, scale, 1.0)
    return jnp.where(keep, (features - mean) / scale, 0.0), mean, scale


@partial(jax.jit, static_argnames=("range_deg", "degree"))
def _posterior_fit(windows, angle_deg, mask, shrinkage, range_deg, degree):
    z, mean, scale = _masked_standardised(angle_features(windows), mask)
    basis = _legendre_basis(angle_deg, range_deg, degree).astype(z.dtype)  # [N, D]
    f = z.shape[1]
    weight = mask.astype(z.dtype)
    fit = fit_linear(jnp.broadcast_to(basis, (f,) + basis.shape), z.T, jnp.broadcast_to(weight, (f,) + weight.shape))
    residual = jnp.where(mask[:, None], z - basis @ fit.coef.T, 0.0)
    covariance = residual.T @ residual / jnp.maximum(jnp.sum(weight) - basis.shape[1], 1.0)
    covariance = ((1 - shrinkage) * covariance + shrinkage * jnp.diag(jnp.diag(covariance))
                  + 1e-3 * jnp.eye(f, dtype=z.dtype))  # the jitter keeps features constant in training usable
    return mean, scale, fit.coef, jnp.linalg.inv(covariance), jnp.all(fit.ok)


@eqx.filter_jit
def _angle_weights(model: AnglePosterior, windows):
    z = (angle_features(windows) - model.mean) / model.scale
    centre = _legendre_basis(model.grid_deg, model.range_deg, model.coef.shape[1] - 1) @ model.coef.T  # [G, F]
    gap = z[:, None, :] - centre[None]
    mahalanobis = jnp.einsum("ngf,fh,ngh->ng", gap, model.precision, gap)
    log_like = -0.5 * (model.nu + z.shape[1]) * jnp.log1p(mahalanobis / model.nu) / model.temperature
    return jax.nn.softmax(log_like, -1)


def _checked_windows(model: AnglePosterior, windows):
    windows = jnp.asarray(windows)
    channels = model.mean.shape[0] // 6
    if windows.ndim != 3 or windows.shape[-1] != channels:
        raise ValueError(f"windows must be [N, L, {channels}], got shape {windows.shape}")
    return windows


def angle_posterior(model: AnglePosterior, windows) -> np.ndarray:
    """The posterior ``[N, G]`` over ``model.grid_deg`` of each of ``windows [N, L, C]``
    (probabilities of the grid's angles, summing to 1)."""
    return np.asarray(_angle_weights(model, _checked_windows(model, windows)))


def predict_angle_posterior(model: AnglePosterior, windows) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and standard deviation (degrees) of the wall angle of each of
    ``windows [N, L, C]``."""
    weight = _angle_weights(model, _checked_windows(model, windows))
    mean = weight @ model.grid_deg
    sd = jnp.sqrt(jnp.maximum(weight @ model.grid_deg**2 - mean**2, 0.0))
    return np.asarray(mean), np.asarray(sd)


def fit_angle_regression(windows, angle_deg, ridge: float = 0.1, mask=None) -> AngleRegression:
    """Least squares (optimistix, through `fit_linear`) of the angle on
    `window_features`, with a ridge penalty ``ridge`` per row on every standardised
    coefficient but the intercept. The default was picked on the seed-0 dataset among
    0.01 ... 1 (no nested selection). ``mask [N]`` as in `fit_angle_posterior`."""
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    windows = jnp.asarray(windows)
    mask = _checked_mask(mask, windows.shape[0])
    mean, scale, coef, ok = _regression_fit(windows, jnp.asarray(angle_deg, windows.dtype), jnp.asarray(mask), ridge)
    if not bool(ok):
        raise ValueError("the angle regression fit failed")
    return AngleRegression(mean, scale, coef)


@jax.jit
def _regression_fit(windows, angle_deg, mask, ridge):
    z, mean, scale = _masked_standardised(window_features(windows), mask)
    n, f = z.shape
    count = jnp.sum(mask).astype(z.dtype)
    design = jnp.concatenate([jnp.concatenate([z, jnp.ones((n, 1), z.dtype)], 1),
                              jnp.sqrt(ridge * count) * jnp.eye(f, f + 1, dtype=z.dtype)], 0)
    target = jnp.concatenate([jnp.where(mask, angle_deg, 0.0), jnp.zeros(f, z.dtype)])
    fit = fit_linear(design, target, jnp.concatenate([mask.astype(z.dtype), jnp.ones(f, z.dtype)]))
    return mean, scale, fit.coef, fit.ok


def predict_angle(model: AngleRegression, windows) -> np.ndarray:
    """Regressed wall angles (degrees) of ``windows [N, L, C]``."""
    z = (window_features(jnp.asarray(windows)) - model.mean) / model.scale
    return np.asarray(z @ model.coef[:-1] + model.coef[-1])


ESTIMATORS = ("paper", "interpolated", "regression", "posterior")


def leave_one_run_out(windows, angle_deg, run, contact=None, estimators=ESTIMATORS) -> dict:
    """Four-fold protocol: for each run index, templates (their mean per angle), the
    angle regression and the angle posterior from the other runs, predictions for
    the held-out one by each of ``estimators`` (of `ESTIMATORS`); errors in degrees.
    With ``contact [N]`` (whether the run detected a contact) only runs with a
    contact calibrate: a run that touched nothing holds no signature of its angle."""
    unknown = set(estimators) - set(ESTIMATORS)
    if unknown:
        raise ValueError(f"estimators: unknown {sorted(unknown)}; choose from {ESTIMATORS}")
    windows, angle_deg, run = jnp.asarray(windows), np.asarray(angle_deg, float), np.asarray(run)
    contact = np.ones(len(run), bool) if contact is None else np.asarray(contact, bool)
    angles = np.unique(angle_deg)
    predictions = {name: np.empty(len(run)) for name in estimators}
    host = np.asarray(windows)  # the templates' means, once off the device
    # Every fold fits on all runs with a mask and predicts all of them: one shape, so
    # one compiled program per fit for the whole protocol (subsets of each fold's size
    # compiled some 470 small programs).
    for held in np.unique(run):
        train, test = (run != held) & contact, np.flatnonzero(run == held)
        if {"paper", "interpolated"} & set(estimators):
            present, templates = _templates(host, angle_deg, train, angles)
        if "paper" in estimators:
            predictions["paper"][test] = classify_paper(template_errors(windows[test], templates), present)
        if "interpolated" in estimators:
            predictions["interpolated"][test] = classify_interpolated(windows[test], templates, present)
        if "regression" in estimators:
            model = fit_angle_regression(windows, angle_deg, mask=train)
            predictions["regression"][test] = predict_angle(model, windows)[test]
        if "posterior" in estimators:
            # The prior covers every angle of the protocol, also one whose runs are all held out.
            posterior = fit_angle_posterior(windows, angle_deg, range_deg=(angles[0], angles[-1]), mask=train)
            predictions["posterior"][test] = predict_angle_posterior(posterior, windows)[0][test]
    return {name: p - angle_deg for name, p in predictions.items()}


def _templates(windows: np.ndarray, angle_deg, mask, angles):
    """The angles of ``angles`` that the runs of ``mask`` hold, and each one's template
    ``[A, L, C]``: the mean window (of ``windows``, a NumPy array) of those runs at that angle."""
    present = np.array([a for a in angles if np.any(mask & (angle_deg == a))])
    return present, jnp.asarray(np.stack([windows[mask & (angle_deg == a)].mean(0) for a in present]))


def summarise_errors(errors, angle_deg) -> dict:
    """Mean and spread of the errors (degrees), and per-angle means (the Fig. 9 layout).
    ``se`` is the standard deviation of the errors, what the paper calls the standard error."""
    errors, angle_deg = np.asarray(errors, float), np.asarray(angle_deg, float)
    per_angle = {str(int(a)): float(np.mean(errors[angle_deg == a])) for a in np.unique(angle_deg)}
    return dict(mean_deg=float(errors.mean()), se_deg=float(errors.std(ddof=1)),
                mean_abs_deg=float(np.abs(errors).mean()), per_angle_deg=per_angle)


def off_grid_errors(windows, angle_deg, contact=None) -> dict:
    """Walls between the template angles: templates (mean of every run) at every
    other angle, 20, 40, ...; predictions for the runs at the angles in between, by
    every estimator, the regression and the posterior fitted on the same runs
    (errors in degrees). ``contact`` as in `leave_one_run_out`."""
    windows, angle_deg = jnp.asarray(windows), np.asarray(angle_deg, float)
    contact = np.ones(len(angle_deg), bool) if contact is None else np.asarray(contact, bool)
    angles = np.unique(angle_deg)
    if len(angles) < 3:
        raise ValueError(f"angle_deg: off-grid tests need at least 3 angles, got {len(angles)}")
    trained = np.isin(angle_deg, angles[::2]) & contact
    train, templates = _templates(np.asarray(windows), angle_deg, trained, angles[::2])
    held = angles[1::2]
    test = np.flatnonzero(np.isin(angle_deg, held))
    errors = template_errors(windows[test], templates)
    truth = angle_deg[test]
    model = fit_angle_regression(windows, angle_deg, mask=trained)
    posterior = fit_angle_posterior(windows, angle_deg, range_deg=(angles[0], angles[-1]), mask=trained)
    return {"paper": classify_paper(errors, train) - truth,
            "interpolated": classify_interpolated(windows[test], templates, train) - truth,
            "regression": predict_angle(model, windows)[test] - truth,
            "posterior": predict_angle_posterior(posterior, windows)[0][test] - truth}
