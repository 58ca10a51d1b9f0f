"""Strain preprocessing in JAX: zero-phase Butterworth low-pass, moving average,
alignment to contact onset and fixed windows.

Filter coefficients are designed by SciPy as second-order sections; the filtering
itself is a ``lax.scan`` per section, run forward and backward with SciPy's
``sosfiltfilt`` padding and initial conditions, so it matches it to rounding and
jits, vmaps and differentiates like the rest of the package.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

MIN_SAMPLES = 32


def check_signals(signals, name: str = "signals", channels: int | None = None, min_samples: int = MIN_SAMPLES) -> np.ndarray:
    """Validate strain ``[..., samples, channels]`` at a public boundary (NumPy)."""
    arr = np.asarray(signals, float)
    if arr.ndim < 2:
        raise ValueError(f"{name} must be [..., samples, channels], got shape {arr.shape}")
    if channels is not None and arr.shape[-1] != channels:
        raise ValueError(f"{name} must have {channels} channels, got {arr.shape[-1]}")
    if arr.shape[-2] < min_samples:
        raise ValueError(f"{name} has {arr.shape[-2]} samples, fewer than the {min_samples} needed")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def butter_lowpass(cutoff_hz: float = 17.0, sample_rate_hz: float = 2000.0, order: int = 4) -> np.ndarray:
    """Butterworth low-pass as second-order sections ``[n, 6]`` (the paper: 17 Hz)."""
    if not 0 < cutoff_hz < sample_rate_hz / 2:
        raise ValueError(f"cutoff_hz must lie in (0, {sample_rate_hz / 2}), got {cutoff_hz}")
    from scipy import signal  # not at import (1 s, scipy.stats with it): the mapping path does not need it

    return signal.butter(order, cutoff_hz, fs=sample_rate_hz, output="sos")


def _sosfilt(sos, x, zi):
    """Direct form II transposed, section by section, along axis 0 of ``x [T]``; ``zi
    [sections, 2]`` are the initial states (SciPy's ``sosfilt_zi`` times the cascade's
    first input)."""
    for section in range(sos.shape[0]):
        b0, b1, b2, _, a1, a2 = (sos[section, i] for i in range(6))

        def step(state, xt):
            z1, z2 = state
            yt = b0 * xt + z1
            return (b1 * xt - a1 * yt + z2, b2 * xt - a2 * yt), yt

        _, x = jax.lax.scan(step, (zi[section, 0], zi[section, 1]), x)
    return x


def filtfilt(sos: np.ndarray, x: Float[Array, " T"]) -> Float[Array, " T"]:
    """Zero-phase filtering of one channel, as ``scipy.signal.sosfiltfilt`` (odd padding)."""
    from scipy import signal

    sos = np.asarray(sos, float)
    zi = signal.sosfilt_zi(sos)  # steady state per unit step; scaled by the first sample
    padlen = 3 * (2 * len(sos) + 1 - min((sos[:, 2] == 0).sum(), (sos[:, 5] == 0).sum()))
    if x.shape[0] <= padlen:
        raise ValueError(f"signal of {x.shape[0]} samples is too short for this filter (needs > {padlen})")
    left = 2 * x[0] - x[padlen:0:-1]
    right = 2 * x[-1] - x[-2:-padlen - 2:-1]
    ext = jnp.concatenate([left, x, right])
    sos_j = jnp.asarray(sos, x.dtype)
    zi_j = jnp.asarray(zi, x.dtype)
    forward = _sosfilt(sos_j, ext, zi_j * ext[0])
    backward = _sosfilt(sos_j, forward[::-1], zi_j * forward[-1])[::-1]
    return backward[padlen:-padlen]


def moving_average(x: Float[Array, " T"], width: int = 5) -> Float[Array, " T"]:
    """Centred ``width``-point moving average; the ends average what the window covers."""
    kernel = jnp.ones(width, x.dtype)
    return jnp.convolve(x, kernel, mode="same") / jnp.convolve(jnp.ones_like(x), kernel, mode="same")


def smooth(signals: Float[Array, "T C"], sos: np.ndarray, width: int = 5) -> Float[Array, "T C"]:
    """The paper's chain per channel: zero-phase low-pass, then a moving average."""
    return jax.vmap(lambda x: moving_average(filtfilt(sos, x), width), in_axes=1, out_axes=1)(signals)


def window(signals: Float[Array, "T C"], onset, length: int, before: int = 0) -> Float[Array, "length C"]:
    """``length`` samples starting ``before`` samples ahead of ``onset`` (edges held)."""
    index = jnp.clip(onset - before + jnp.arange(length), 0, signals.shape[0] - 1)
    return signals[index]


def detect_onset(magnitude: Float[Array, " T"], threshold) -> Array:
    """First sample whose magnitude exceeds ``threshold`` (-1 if none)."""
    above = magnitude > threshold
    return jnp.where(jnp.any(above), jnp.argmax(above), -1)
