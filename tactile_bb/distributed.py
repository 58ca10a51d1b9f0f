"""Several processes, one job: JAX's multi-process runtime (``jax.distributed``, one
controller per process) for sweeps that outgrow one machine.

``start`` joins the job: the coordinator's address, the number of processes and this
process's index come from the arguments, else from ``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``, else from a cluster JAX recognises
(SLURM, Open MPI, Kubernetes) when ``detect`` is set. It returns this process's
``Share`` of the work: a sweep's configuration ``i`` is first offered to process
``i % count`` (``Share.owns``), and a process that has done its own takes over any
configuration nobody has claimed yet, so that one slow or dead process holds up
only its configuration in flight (``tactile_bb.sweep``). A fused map splits its
ladders over the processes instead (``tactile_bb.mapping.ladders``).

A launch on two hosts, one command per host, the output folder on a file system
both see::

    host-a$ tactile-bb sweep --coordinator host-a:12355 --num-processes 2 --process-id 0 --out /shared/sweep
    host-b$ tactile-bb sweep --coordinator host-a:12355 --num-processes 2 --process-id 1 --out /shared/sweep

Under SLURM, ``srun tactile-bb sweep --distributed --out /shared/sweep`` reads all
three from the job.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax

ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


class Share(NamedTuple):
    """This process's place in the job: ``index`` of ``count`` processes."""

    index: int = 0
    count: int = 1

    def owns(self, i: int) -> bool:
        """Whether work item ``i`` is offered to this process first."""
        return i % self.count == self.index

    def own_first(self, num_items: int) -> list[int]:
        """Work items ``0 .. num_items - 1``, this process's own first (in order), then
        the others': the processes of a job start on disjoint items."""
        return sorted(range(num_items), key=lambda i: not self.owns(i))


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value in (None, ""):
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None


def start(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
          detect: bool = False) -> Share:
    """Join the multi-process job described by the arguments or the environment, and
    return this process's share; ``Share(0, 1)`` (and nothing started) where neither
    describes one and ``detect`` is off. Must run before JAX first touches a device."""
    coordinator = coordinator or os.environ.get(ENV[0]) or None
    num_processes = num_processes if num_processes is not None else _env_int(ENV[1])
    process_id = process_id if process_id is not None else _env_int(ENV[2])
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if not any(given) and not detect:
        return Share()
    if not detect and not all(given):
        missing = [flag for flag, g in zip(("--coordinator", "--num-processes", "--process-id"), given) if not g]
        raise ValueError(f"a multi-process job needs {', '.join(missing)} too (or {', '.join(ENV)}; "
                         "--distributed reads them from the cluster)")
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"--num-processes must be >= 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must lie in [0, {num_processes}), got {process_id}")
    if jax.distributed.is_initialized():
        return Share(jax.process_index(), jax.process_count())
    # CPU processes meet at collectives (the barrier below) through Gloo.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes, process_id)
    # The processes' collective contexts connect at their first collective, and give
    # up on a peer 30 s late: meet now, while every process is at the same point, not
    # after work that one of them may finish minutes before the others.
    barrier("start")
    return Share(jax.process_index(), jax.process_count())


def barrier(name: str) -> None:
    """Wait until every process of the job has reached ``barrier(name)`` (no-op alone)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
