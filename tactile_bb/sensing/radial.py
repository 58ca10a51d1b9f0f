"""Radial distance of a contact from whisker strain (paper §2.4, Table 1) and better.

The paper's estimator: f1 = peak deflection magnitude during the whisk (eq. 1), and a
least-squares line r = a1 f1 + a0 (eq. 2) per whisker or for all together. Ours adds
features of the contact's time course (how long it lasts and how fast it rises),
which carry the contact speed that peak deflection alone confounds with distance.
Both are linear least squares fitted with optimistix, vmapped over whiskers or folds;
a fit that fails is flagged per item.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from tactile_bb.sensing.preprocess import butter_lowpass, check_signals, smooth


class LinearFit(eqx.Module):
    """Coefficients ``[..., F]`` of ``y = X @ coef`` and whether each fit succeeded."""

    coef: Float[Array, "*batch F"]
    ok: Bool[Array, "*batch"]


def _residuals(coef, args):
    features, target, weight = args
    return weight * (features @ coef - target)


@eqx.filter_jit
def fit_linear(features: Float[Array, "*batch N F"], target: Float[Array, "*batch N"],
               weight: Float[Array, "*batch N"] | None = None) -> LinearFit:
    """Weighted linear least squares by Gauss-Newton (optimistix), batched over leading
    axes; ``weight`` 0 drops a row (for folds). Failures (NaN data, a singular design)
    come back as ``ok = False`` for that item only."""
    if weight is None:
        weight = jnp.ones(target.shape, features.dtype)

    def one(x, y, w):
        # Columns and target scaled to unit weighted RMS: features in rad and in s differ
        # by orders of magnitude, and in float32 an ill-conditioned design leaves the
        # iterates wandering at rounding level instead of meeting the tolerance.
        rms = lambda v: jnp.sqrt(jnp.sum(w[:, None] * v**2, 0) / jnp.maximum(jnp.sum(w), 1.0))
        x_scale = jnp.where(rms(x) > 0, rms(x), 1.0)
        y_scale = jnp.where(rms(y[:, None])[0] > 0, rms(y[:, None])[0], 1.0)
        # Linear, so exact after one step; the tolerance only has to stop it at float32 rounding.
        solver = optx.GaussNewton(rtol=1e-4, atol=1e-6)
        sol = optx.least_squares(_residuals, solver, jnp.zeros(x.shape[-1], x.dtype),
                                 args=(x / x_scale, y / y_scale, w), throw=False, max_steps=16)
        coef = sol.value * y_scale / x_scale
        ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(coef))
        return coef, ok

    fn = one
    for _ in range(target.ndim - 1):
        fn = jax.vmap(fn)
    coef, ok = fn(features, target, weight)
    return LinearFit(coef, ok)


def peak_deflection(deflection: Float[Array, "T 2"]) -> Float[Array, ""]:
    """f1 of eq. 1: the peak deflection magnitude (rad)."""
    return jnp.max(jnp.linalg.norm(deflection, axis=-1))


def contact_features(deflection: Float[Array, "T 2"], sample_rate: float, fraction: float = 0.2) -> Float[Array, " 4"]:
    """Peak magnitude (rad), contact duration (s) and peak rise rate (rad/s) above
    ``fraction`` of the peak, and a constant 1."""
    magnitude = jnp.linalg.norm(deflection, axis=-1)
    peak = jnp.max(magnitude)
    duration = jnp.sum(magnitude > fraction * peak) / sample_rate
    rise = jnp.max(jnp.diff(magnitude)) * sample_rate
    return jnp.stack([peak, duration, rise, jnp.ones_like(peak)])


def paper_design(f1):
    """Design rows ``[f1, 1]`` of the paper's line."""
    return jnp.stack([f1, jnp.ones_like(f1)], -1)


def ours_design(features):
    """Design rows of our estimator from ``contact_features``: distance is closer to
    linear in compliance (1 / peak) than in peak, and speed enters through the
    duration and the rise rate, normalised by the peak."""
    peak, duration, rise, one = (features[..., i] for i in range(4))
    return jnp.stack([peak, 1e-3 / peak, duration, rise / peak * 1e-3, one], -1)


def preprocess_counts(counts, full_scale: float, sample_rate: float, cutoff_hz: float = 17.0):
    """Counts ``[N, T, 2]`` to smoothed deflection (rad): the paper's low-pass and moving average."""
    counts = check_signals(counts, "counts", channels=2)
    sos = butter_lowpass(cutoff_hz, sample_rate)
    rad = jnp.asarray(counts) * full_scale / 2**15
    return jax.jit(jax.vmap(lambda x: smooth(x, sos)))(rad)


def cross_validated_errors(design, target, groups, num_folds: int = 5, seed: int = 0):
    """Held-out prediction errors ``[N]`` of the linear model over ``num_folds`` random
    folds, fitted separately per value of ``groups`` (e.g. per whisker); all folds and
    groups in one batched fit."""
    design, target, groups = np.asarray(design), np.asarray(target), np.asarray(groups)
    rng = np.random.default_rng(seed)
    fold = np.empty(len(target), int)
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        fold[idx] = rng.permutation(len(idx)) % num_folds
    unique = np.unique(groups)
    # weight[g, k, n]: row n trains fold k of group g
    weight = (groups[None, None, :] == unique[:, None, None]) & (fold[None, None, :] != np.arange(num_folds)[None, :, None])
    X = np.broadcast_to(design, weight.shape + design.shape[-1:])
    y = np.broadcast_to(target, weight.shape)
    fit = fit_linear(jnp.asarray(X), jnp.asarray(y), jnp.asarray(weight, design.dtype))
    if not bool(jnp.all(fit.ok)):
        raise ValueError(f"{int(jnp.sum(~fit.ok))} of {fit.ok.size} fold fits failed")
    coef = np.asarray(fit.coef)  # [G, K, F]
    g_index = np.searchsorted(unique, groups)
    predictions = np.einsum("nf,nf->n", design, coef[g_index, fold])
    return predictions - target


def standard_error(errors) -> float:
    """Root-mean-square held-out error: the standard error of the estimate."""
    return float(np.sqrt(np.mean(np.square(errors))))
