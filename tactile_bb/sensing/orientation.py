"""Surface orientation from all whiskers' strain (paper §2.5, eq. 3, Fig. 9) and better.

The paper's classifier: a template per wall angle, the mean of three runs of all
channels over a fixed window from contact onset; the template of least mean squared
error (eq. 3) wins; four-fold leave-one-run-out. Ours keeps the templates but
interpolates: each window is projected onto the segments between neighbouring
templates, and the closest segment gives a continuous angle.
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
        predictions["ours"][test] = classify_interpolated(windows[test], templates, angles)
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
    both classifiers (errors in degrees)."""
    windows, angle_deg = jnp.asarray(windows), np.asarray(angle_deg, float)
    angles = np.unique(angle_deg)
    if len(angles) < 3:
        raise ValueError(f"angle_deg: off-grid tests need at least 3 angles, got {len(angles)}")
    train, held = angles[::2], angles[1::2]
    templates = jnp.stack([jnp.mean(windows[np.flatnonzero(angle_deg == a)], 0) for a in train])
    test = np.flatnonzero(np.isin(angle_deg, held))
    errors = template_errors(windows[test], templates)
    truth = angle_deg[test]
    return {"paper": classify_paper(errors, train) - truth,
            "ours": classify_interpolated(windows[test], templates, train) - truth}
