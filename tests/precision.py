"""Float32 copies of pytrees for tests: the suite runs with x64 enabled, and toggling
it within one process is unsafe, so float32 paths are tested on cast inputs."""

import jax
import jax.numpy as jnp


def as_float32(tree):
    """``tree`` with every floating leaf cast to float32 (other leaves as they are)."""
    return jax.tree.map(
        lambda x: jnp.asarray(x, jnp.float32) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree)
