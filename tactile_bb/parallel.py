"""Spreading batches over devices: every GPU of a host, or every core of a CPU.

XLA runs one CPU computation on one core; exposing the cores as separate CPU
devices (``use_cpu_cores``) and splitting a batch's leading axis over them
(``shard_batch``, after ``pad_batch`` makes it divide) lets the batched entry points
(``evaluate_log_joint``, ``anneal_many`` and so the 400-pose map) use all of them.
Results do not depend on the split: batch elements never interact (tested
bit-for-bit on 1, 2 and 4 devices).
"""

from __future__ import annotations

import os
import warnings

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec


def use_cpu_cores(count: int | None = None, warn: bool = True) -> bool:
    """Expose ``count`` CPU cores (default: all) as separate JAX CPU devices.

    Must run before JAX first touches a device (the CLI calls it at start-up).
    Returns whether it took effect; a late call changes nothing (and warns if ``warn``).
    """
    count = int(os.cpu_count() or 1) if count is None else int(count)
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    # The cores meet at collectives (a sharded batch's gathers): on a loaded machine
    # one may arrive 40 s after another, where XLA's default aborts the process.
    flags = os.environ.get("XLA_FLAGS", "")
    for flag in ("xla_cpu_collective_call_terminate_timeout_seconds", "xla_cpu_collective_timeout_seconds"):
        if flag not in flags:
            flags += f" --{flag}=86400"
    os.environ["XLA_FLAGS"] = flags.strip()
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # JAX refuses once its backends exist
        if warn:
            warnings.warn("use_cpu_cores: JAX devices already exist; call it before any JAX computation",
                          stacklevel=2)
        return False
    return True


def pad_batch(tree, batch_size: int):
    """``tree`` with its leading axis padded to a multiple of the local device count by
    repeating the last element (the caller drops the padding from the results)."""
    count = len(jax.local_devices())
    padded = -(-batch_size // count) * count
    if padded == batch_size:
        return tree
    extra = padded - batch_size
    return jax.tree.map(lambda x: jax.numpy.concatenate([x, jax.numpy.repeat(x[-1:], extra, 0)]), tree)


def shard_batch(tree, batch_size: int | None = None):
    """Place every array of ``tree`` split along its leading (batch) axis over all local devices.

    Leaves the tree as it is on one device, or when the batch (``batch_size``, else the
    first leaf's leading length) does not divide evenly over the devices.
    """
    devices = jax.local_devices()
    leaves = jax.tree.leaves(tree)
    if len(devices) == 1 or not leaves:
        return tree
    batch = batch_size if batch_size is not None else np.shape(leaves[0])[0]
    if batch % len(devices):
        return tree
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("batch")))


def split_axis(tree, axis: int, size: int):
    """Inside ``jit``: have XLA split every leaf of ``tree`` along ``axis`` (of length
    ``size``) over all local devices, each device computing its share. Leaves the
    tree as it is on one device, when ``size`` does not divide over the devices, and
    for leaves with no such axis."""
    devices = jax.local_devices()
    if len(devices) == 1 or size % len(devices):
        return tree
    sharding = NamedSharding(jax.sharding.Mesh(np.array(devices), ("batch",)),
                             PartitionSpec(*([None] * axis + ["batch"])))
    place = lambda x: (jax.lax.with_sharding_constraint(x, sharding)
                       if getattr(x, "ndim", 0) > axis and x.shape[axis] == size else x)
    return jax.tree.map(place, tree)
