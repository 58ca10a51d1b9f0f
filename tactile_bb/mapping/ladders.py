"""The fused map's ladders spread over the processes of a ``jax.distributed`` job.

Process ``p`` of ``P`` runs ladders ``p C/P .. (p + 1) C/P - 1`` of the ``C`` the
settings ask for (``run_fused(..., first_ladder, num_ladders)``: each draws what it
draws in a one-process run, so it takes the same moves; a batch of another width may
sum in another order, and the running log-joints differ in their last bits, about
1e-14 relative, tested). Ladders never interact, so the processes meet only
between rounds: the table counts of every ladder for the stop rule (and, on a
resume, the rounds every process's checkpoint holds), and at the end the whole run,
all gathered with ``process_allgather`` (every process gets them, so every process
takes the same decisions and builds the same map).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from tactile_bb.distributed import Share
from tactile_bb.inference.fused import FusedRun, FusedSamples

# FusedSamples fields recorded per rung ([N, R, C]); the others are the beta = 1
# chains' boards ([N, C, ...]).
_PER_RUNG = ("log_joint", "num_tables", "num_legs", "num_walls")


def block_of(share: Share, num_ladders: int) -> tuple[int, int]:
    """``(first ladder, ladders)`` of this process's block; ``ValueError`` where the
    ladders do not divide over the processes."""
    if num_ladders % share.count:
        raise ValueError(f"FusedSettings.num_chains: {num_ladders} ladders do not divide over "
                         f"{share.count} processes")
    size = num_ladders // share.count
    return share.index * size, size


def _allgather(tree):
    """Every process's ``tree``, stacked: each leaf ``[P, ...]`` (NumPy)."""
    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree))


def fewest(count: int, share: Share) -> int:
    """The smallest of every process's ``count`` (``count`` itself in one process)."""
    if share.count == 1:
        return int(count)
    return int(np.min(_allgather(np.int32(count))))


def gathered_counts(counts: np.ndarray, share: Share) -> np.ndarray:
    """The table counts ``[N, C]`` of every ladder from this process's ``[N, C/P]``."""
    if share.count == 1:
        return counts
    parts = _allgather(counts)  # [P, N, C/P]
    return np.concatenate(list(parts), axis=1)


def gathered_run(run: FusedRun, share: Share) -> FusedRun:
    """The run of every ladder from each process's block: states rung-major over all
    ladders, samples and the rungs' order side by side in ladder order, counts summed."""
    if share.count == 1:
        return run
    parts = _allgather(run)
    R = parts.state_of_rung.shape[1]

    def rows(x):  # [P, R * c, ...] -> [R * P * c, ...]
        P, n = x.shape[:2]
        x = x.reshape((P, R, n // R) + x.shape[2:])
        return jnp.asarray(np.moveaxis(x, 0, 1).reshape((R * P * (n // R),) + x.shape[3:]))

    def side_by_side(x, axis):  # [P, ..., c (at axis), ...] -> [..., P * c, ...]
        return jnp.asarray(np.concatenate(list(x), axis=axis))

    states = jax.tree.map(rows, parts.states)
    samples = FusedSamples(**{name: side_by_side(getattr(parts.samples, name), 2 if name in _PER_RUNG else 1)
                              for name in FusedSamples.__dataclass_fields__})
    stats = jax.tree.map(lambda x: jnp.asarray(x.sum(0)), parts.stats)
    return FusedRun(states, side_by_side(parts.state_of_rung, 1), samples, stats)
