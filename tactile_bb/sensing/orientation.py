"""Surface orientation from all whiskers' strain (paper §2.5, eq. 3, Fig. 9) and better.

The paper's classifier: a template per wall angle, the mean of three runs of all
channels over a fixed window from contact onset; the template of least mean squared
error (eq. 3) wins; four-fold leave-one-run-out. Ours keeps the templates but
interpolates: a V through the RMS distances to the best template and its two
neighbours gives a continuous angle between them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from tactile_bb.sensing.preprocess import butter_lowpass, check_signals, smooth, window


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


def classify_interpolated(errors, angles) -> np.ndarray:
    """Interpolate between the best template and its neighbours (degrees).

    Where the signals vary linearly with the angle, the RMS distance to the template
    at angle a_i is c |a - a_i|: a V through the three distances around the minimum
    gives a = a_best + step (d_left - d_right) / (d_left + d_right), exact for such
    signals. The grid's ends fall back to the template."""
    distance, angles = np.sqrt(np.maximum(np.asarray(errors), 0.0)), np.asarray(angles, float)
    best = np.argmin(distance, -1)
    inner = np.clip(best, 1, len(angles) - 2)
    rows = np.arange(len(distance))
    left, right = distance[rows, inner - 1], distance[rows, inner + 1]
    total = left + right
    offset = np.where(total > 0, (left - right) / np.where(total > 0, total, 1.0), 0.0)
    step = angles[1] - angles[0]
    estimate = angles[inner] + np.clip(offset, -1.0, 1.0) * step
    at_edge = (best == 0) | (best == len(angles) - 1)
    return np.where(at_edge, angles[best], estimate)


def leave_one_run_out(windows, angle_deg, run) -> dict:
    """Four-fold protocol: for each run index, templates from the other runs (their mean
    per angle), predictions for the held-out one, by both classifiers."""
    windows, angle_deg, run = jnp.asarray(windows), np.asarray(angle_deg, float), np.asarray(run)
    angles = np.unique(angle_deg)
    predictions = {"paper": np.empty(len(run)), "ours": np.empty(len(run))}
    for held in np.unique(run):
        train, test = run != held, np.flatnonzero(run == held)
        templates = jnp.stack([jnp.mean(windows[np.flatnonzero(train & (angle_deg == a))], 0) for a in angles])
        errors = template_errors(windows[test], templates)
        predictions["paper"][test] = classify_paper(errors, angles)
        predictions["ours"][test] = classify_interpolated(errors, angles)
    return {name: p - angle_deg for name, p in predictions.items()}


def summarise_errors(errors, angle_deg) -> dict:
    """Mean and spread of the errors (degrees), and per-angle means (the Fig. 9 layout).
    ``se`` is the standard deviation of the errors, what the paper calls the standard error."""
    errors, angle_deg = np.asarray(errors, float), np.asarray(angle_deg, float)
    per_angle = {str(int(a)): float(np.mean(errors[angle_deg == a])) for a in np.unique(angle_deg)}
    return dict(mean_deg=float(errors.mean()), se_deg=float(errors.std(ddof=1)),
                mean_abs_deg=float(np.abs(errors).mean()), per_angle_deg=per_angle)
