"""Host data onto the device without compiling anything.

``jnp.asarray(numpy_array)``, ``jnp.zeros`` and ``jnp.full`` each compile a small
program per shape and dtype (a 'stage', a 'broadcast_in_dim'), and every new process
traces, lowers and looks it up again: dozens of them made 0.3 s of a second
``tactile-bb map``'s compiling on a 2-core CPU. ``jax.device_put`` of a NumPy array
compiles nothing and gives the same array (dtype canonicalised as ``jnp.asarray``
does: float64 becomes float32 unless x64 is on), a copy as ``jnp.asarray`` makes one
(``may_alias=False``: the host array may be changed later).
"""

from __future__ import annotations

import jax
import numpy as np


def float_dtype() -> np.dtype:
    """JAX's default float type: float32, or float64 with ``jax_enable_x64``."""
    return np.dtype(jax.dtypes.canonicalize_dtype(np.float64))


def device_array(x, dtype=None) -> jax.Array:
    """``jnp.asarray(x, dtype)`` without a compiled program; a JAX array with no
    ``dtype`` to change is returned as it is (its placement kept)."""
    if isinstance(x, jax.Array) and (dtype is None or x.dtype == np.dtype(dtype)):
        return x
    if dtype is None:
        # A Python number stays weakly typed, as jnp.asarray keeps it.
        return jax.device_put(x if isinstance(x, (bool, int, float, complex)) else np.asarray(x), may_alias=False)
    return jax.device_put(np.asarray(x).astype(jax.dtypes.canonicalize_dtype(dtype), copy=False), may_alias=False)


def device_full(shape, value, dtype) -> jax.Array:
    """``jnp.full(shape, value, dtype)`` without a compiled program."""
    return jax.device_put(np.full(shape, value, jax.dtypes.canonicalize_dtype(dtype)))
