"""Surface orientation from all whiskers' strain (paper §2.5, eq. 3, Fig. 9) and better.

The paper's classifier: a template per wall angle, the mean of three runs of all
channels over a fixed window from contact onset; the template of least mean squared
error (eq. 3) wins; four-fold leave-one-run-out. Ours keeps the templates but
interpolates: each window is projected onto the segments between neighbouring
templates, and the closest segment gives a continuous angle. Or it regresses the
angle on features of the windows (which whiskers touch, how hard, when), a ridge
least squares fitted with optimistix.
"""

from __future__ import annotations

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


def fit_angle_regression(windows, angle_deg, ridge: float = 0.1) -> AngleRegression:
    """Least squares (optimistix, through `fit_linear`) of the angle on
    `window_features`, with a ridge penalty ``ridge`` per row on every standardised
    coefficient but the intercept. The default was picked on the seed-0 dataset among
    0.01 ... 1 (no nested selection)."""
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    features = window_features(jnp.asarray(windows))
    mean, scale = jnp.mean(features, 0), jnp.std(features, 0)
    scale = jnp.where(scale > 0, scale, 1.0)
    z = (features - mean) / scale
    n, f = z.shape
    design = jnp.concatenate([jnp.concatenate([z, jnp.ones((n, 1), z.dtype)], 1),
                              jnp.sqrt(ridge * n) * jnp.eye(f, f + 1, dtype=z.dtype)], 0)
    target = jnp.concatenate([jnp.asarray(angle_deg, z.dtype), jnp.zeros(f, z.dtype)])
    fit = fit_linear(design, target)
    if not bool(fit.ok):
        raise ValueError("the angle regression fit failed")
    return AngleRegression(mean, scale, fit.coef)


def predict_angle(model: AngleRegression, windows) -> np.ndarray:
    """Regressed wall angles (degrees) of ``windows [N, L, C]``."""
    z = (window_features(jnp.asarray(windows)) - model.mean) / model.scale
    return np.asarray(z @ model.coef[:-1] + model.coef[-1])


def leave_one_run_out(windows, angle_deg, run) -> dict:
    """Four-fold protocol: for each run index, templates (their mean per angle) and the
    angle regression from the other runs, predictions for the held-out one, by the
    paper's rule, the template interpolation and the regression."""
    windows, angle_deg, run = jnp.asarray(windows), np.asarray(angle_deg, float), np.asarray(run)
    angles = np.unique(angle_deg)
    predictions = {name: np.empty(len(run)) for name in ("paper", "interpolated", "regression")}
    for held in np.unique(run):
        train, test = run != held, np.flatnonzero(run == held)
        templates = jnp.stack([jnp.mean(windows[np.flatnonzero(train & (angle_deg == a))], 0) for a in angles])
        errors = template_errors(windows[test], templates)
        predictions["paper"][test] = classify_paper(errors, angles)
        predictions["interpolated"][test] = classify_interpolated(windows[test], templates, angles)
        model = fit_angle_regression(windows[np.flatnonzero(train)], angle_deg[train])
        predictions["regression"][test] = predict_angle(model, windows[test])
    return {name: p - angle_deg for name, p in predictions.items()}


def summarise_errors(errors, angle_deg) -> dict:
    """Mean and spread of the errors (degrees), and per-angle means (the Fig. 9 layout).
    ``se`` is the standard deviation of the errors, what the paper calls the standard error."""
    errors, angle_deg = np.asarray(errors, float), np.asarray(angle_deg, float)
    per_angle = {str(int(a)): float(np.mean(errors[angle_deg == a])) for a in np.unique(angle_deg)}
    return dict(mean_deg=float(errors.mean()), se_deg=float(errors.std(ddof=1)),
                mean_abs_deg=float(np.abs(errors).mean()), per_angle_deg=per_angle)


def off_grid_errors(windows, angle_deg) -> dict:
    """Walls between the template angles: templates (mean of every run) at every
    other angle, 20, 40, ...; predictions for the runs at the angles in between, by
    every estimator, the regression fitted on the same runs (errors in degrees)."""
    windows, angle_deg = jnp.asarray(windows), np.asarray(angle_deg, float)
    angles = np.unique(angle_deg)
    if len(angles) < 3:
        raise ValueError(f"angle_deg: off-grid tests need at least 3 angles, got {len(angles)}")
    train, held = angles[::2], angles[1::2]
    templates = jnp.stack([jnp.mean(windows[np.flatnonzero(angle_deg == a)], 0) for a in train])
    test = np.flatnonzero(np.isin(angle_deg, held))
    errors = template_errors(windows[test], templates)
    truth = angle_deg[test]
    trained = np.flatnonzero(np.isin(angle_deg, train))
    model = fit_angle_regression(windows[trained], angle_deg[trained])
    return {"paper": classify_paper(errors, train) - truth,
            "interpolated": classify_interpolated(windows[test], templates, train) - truth,
            "regression": predict_angle(model, windows[test]) - truth}
