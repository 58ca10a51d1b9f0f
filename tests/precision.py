"""Float32 copies of pytrees for tests: the suite runs with x64 enabled, and toggling
it within one process is unsafe, so float32 paths are tested on cast inputs."""

import jax
import numpy as np


def as_float32(tree):
    """``tree`` with every floating leaf cast to float32 (other leaves as they are).
    Cast on the host: an eager cast compiles a small program for every shape."""
    return jax.tree.map(
        lambda x: jax.device_put(np.asarray(x, np.float32)) if np.issubdtype(np.asarray(x).dtype, np.floating) else x,
        tree)
