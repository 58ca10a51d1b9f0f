"""Stages of a mapping run: seconds per stage (``metrics.json``'s ``stage_s``), the part
of them JAX spent compiling (``stage_compile_s``) and a progress bar over them."""

from __future__ import annotations

import threading
import time

import jax
import jax.monitoring

from tactile_bb.compilation import LOWERING_EVENT
from tactile_bb.exported import LOAD_EVENT

# The timings of a compilation: JAX's tracing to a jaxpr and lowering to StableHLO,
# the load of a stored compiled program (timed by the exported-program store) and,
# last, XLA's compile (a persistent-cache hit times its load from the cache there).
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", LOWERING_EVENT,
                  LOAD_EVENT, "/jax/core/compile/backend_compile_duration")


# The fields of ``metrics.json`` that time a run (wall seconds): the only ones that may
# differ between two runs of the same arguments, a resumed run included.
TIMING_FIELDS = ("runtime_s", "stage_s", "stage_compile_s", "background_load_s")


def without_timings(metrics: dict) -> dict:
    """``metrics`` without its ``TIMING_FIELDS``, also inside a nested ``per_pose``."""
    return {k: without_timings(v) if k == "per_pose" and isinstance(v, dict) else v
            for k, v in metrics.items() if k not in TIMING_FIELDS}


class Stages:
    """Times consecutive stages of the thread that makes it; ``end`` waits for the
    arrays a stage produced (JAX dispatches asynchronously) before it reads the clock."""

    def __init__(self, desc: str, total: int, progress: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, disable=not progress, bar_format="{desc}: {n}/{total} {postfix} [{elapsed}]")
        self.start = self.mark = time.perf_counter()
        self.seconds: dict[str, float] = {}
        self.compile_seconds: dict[str, float] = {}
        self._compiling = 0.0
        # JAX times a compilation in the thread that asks for it: another thread's
        # stages (a map run beside this one) are not this run's.
        self._thread = threading.get_ident()
        jax.monitoring.register_event_duration_secs_listener(self._on_duration)

    def _on_duration(self, event: str, duration: float, **_) -> None:
        if event in COMPILE_EVENTS and threading.get_ident() == self._thread:
            self._compiling += duration

    def begin(self, label: str) -> None:
        self.bar.set_postfix_str(label)

    def end(self, name: str, *arrays) -> None:
        jax.block_until_ready(arrays)
        now = time.perf_counter()
        self.seconds[name] = now - self.mark
        self.compile_seconds[name] = self._compiling
        self.mark, self._compiling = now, 0.0
        self.bar.update()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def close(self) -> None:
        jax.monitoring.unregister_event_duration_listener(self._on_duration)
        self.bar.close()
