"""Single-chain CPU baselines of the blackboard sampler: NumPy, and the same code under Numba.

The six moves of ``tactile_bb.inference.blackboard`` with the same proposals, the
same acceptance rules (``"rjmcmc"`` with every proposal density, or the paper's
Barker rule) and the same ``"linked"`` support, one chain and one proposal at a
time. Each move computes only its local change, as the JAX kernels do: the leg
moves update the cached shapelet cause sums (O(S + M)), the table moves visit the
table's children and the other tables (O(K + M)); an exact recomputation runs every
``refresh_every`` steps. This is what a careful engineer would write for one CPU
core, and it is the fair baseline of the benchmarks.

One source gives two baselines: the helpers are vectorised NumPy restricted to what
Numba compiles, registered with ``numba.extending.register_jitable`` when Numba is
installed (the ``bench`` extra), so ``backend="numpy"`` runs them interpreted and
``backend="numba"`` compiles the chain driver (no GIL; one chain per core in threads).
Random numbers come from one ``numpy.random.Generator`` per chain, whose stream Numba
reproduces, so both backends give the same chain for the same seed up to the last
bits of ``exp`` and ``log``.

Continuous targets only (no candidate sets); the board's capacities, the shapelets
and the domain are those of a ``Problem``.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
import time

import numpy as np

from tactile_bb.inference.proposals import _num_images
from tactile_bb.inference.reference.local import (
    _LEG_PERIOD,
    Chain,
    Data,
    Params,
    Settings,
    _refresh,
    numba,
)
from tactile_bb.inference.reference.moves import _COMPILED, _driver

BACKENDS = ("numpy", "numba")
__all__ = ["BACKENDS", "ReferenceRun", "numba", "reference_chains"]


# ------------------------------------------------------------------ public entry point
@dataclasses.dataclass(frozen=True)
class ReferenceRun:
    """Chains of a baseline run. ``trace`` ``[chains, T, 4]`` holds, every ``thin`` steps,
    the log-joint (nats) and the numbers of tables, legs and orphan legs; ``counts``
    ``[chains, 4, 6]`` the proposals, valid proposals, acceptances and capacity
    overflows per move type (``blackboard.MOVES``); ``boards`` the final boards as
    NumPy arrays by ``Board`` field name, with a leading chain axis; ``seconds`` the
    wall time of the sampling alone (Numba's compilation excluded)."""

    trace: np.ndarray
    counts: np.ndarray
    boards: dict
    seconds: float
    backend: str
    workers: int

    @property
    def log_joint(self) -> np.ndarray:
        return self.trace[..., 0]

    @property
    def num_tables(self) -> np.ndarray:
        return self.trace[..., 1].astype(np.int64)

    @property
    def overflow(self) -> int:
        return int(self.counts[:, 3].sum())


def _params(params) -> Params:
    f = lambda name: float(np.asarray(getattr(params, name)))
    size = np.array([f("table_width"), f("table_breadth"), f("leg_width")])
    return Params(math.log(f("c_T")), math.log(f("c_L")), math.log(f("c_S")), math.log(f("alpha")),
                  math.log(f("alpha_S")), f("sigma_p"), f("sigma_theta"), f("sigma_r"), f("sigma_w"), f("sigma_tau"),
                  math.log(f("eps_a")), math.log(f("eps_o")), math.log(f("eps_c")), math.log(f("delta3")), size,
                  f("leg_width"))


def _settings(config, beta: float) -> Settings:
    sc = config.scales
    probs = np.asarray(config.move_probs, float)
    return Settings(
        config.acceptance == "rjmcmc", config.support == "linked", float(config.adopt_radius), float(config.link_delta),
        int(config.refresh_every), np.cumsum(probs) / probs.sum(), float(beta), sc.birth_xy, sc.birth_theta, sc.child_xy,
        sc.child_theta, sc.table_xy, sc.table_theta, sc.walk_leg_xy, sc.walk_leg_theta, sc.walk_table_xy,
        sc.walk_table_theta, sc.uniform_weight, sc.child_uniform_weight, sc.table_broad_weight, sc.corner_boost,
        sc.corner_radius, int(sc.max_partners), _num_images(sc.birth_theta, _LEG_PERIOD),
        _num_images(sc.child_theta, _LEG_PERIOD), _num_images(sc.table_theta, 2 * math.pi))


def _data(problem) -> Data:
    sh = problem.shapelets
    xy = np.asarray(sh.xy, float)
    return Data(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), np.asarray(sh.theta, float),
                np.asarray(sh.texture, float), np.asarray(sh.mask, bool), np.asarray(problem.domain, float))


_BOARD_FIELDS = ("table_pose", "table_size", "table_texture", "table_active", "leg_pose", "leg_width", "leg_texture",
                 "leg_parent", "leg_corner", "leg_active")


def _chain(board, num_shapelets) -> Chain:
    columns = {}
    for name in _BOARD_FIELDS:
        value = np.array(getattr(board, name))
        dtype = bool if name.endswith("active") else (np.int64 if name in ("leg_parent", "leg_corner") else float)
        columns[name] = np.ascontiguousarray(value, dtype=dtype)
    num_legs = columns["leg_active"].size
    return Chain(**columns, cause_sums=np.ones(num_shapelets), contrib=np.zeros((num_legs, num_shapelets)),
                 leg_linked=np.zeros(num_legs, bool), leg_overlap=np.zeros((num_legs, num_legs), bool),
                 log_joint=np.zeros(1))


def reference_chains(seed: int, problem, board, config, num_steps: int, num_chains: int = 1, *, beta: float = 1.0,
                     thin: int = 1, backend: str = "numpy", workers: int | None = None) -> ReferenceRun:
    """``num_chains`` independent chains of ``num_steps`` proposals each, all started at
    ``board`` (as ``init_states`` takes it), targeting ``P^beta`` of ``problem``.

    ``backend="numpy"`` runs one chain after another in this process;
    ``backend="numba"`` compiles the driver (first call only) and runs ``workers``
    chains at once in threads (default: one per core). Chain ``i`` draws from
    ``numpy.random.default_rng(SeedSequence(seed).spawn(num_chains)[i])``."""
    from tactile_bb.inference.sampler import sanitise
    from tactile_bb.models import canonical_board, validate_board, validate_shapelets

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    for name, value in (("num_steps", num_steps), ("num_chains", num_chains), ("thin", thin)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta > 0):
        raise ValueError(f"beta must be a positive finite number, got {beta!r}")
    if getattr(problem, "leg_candidates", None) is not None or getattr(problem, "table_candidates", None) is not None:
        raise ValueError("problem: the baselines sample the continuous target only (no candidate poses)")
    if config.prune:
        raise ValueError("config: the baselines do not run the paper's pruning (prune=True)")
    validate_board(board)
    validate_shapelets(problem.shapelets)
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    p, st, data = _params(problem.params), _settings(config, beta), _data(problem)
    start_board = canonical_board(sanitise(board))
    seeds = np.random.SeedSequence(seed).spawn(num_chains)
    chains = [_chain(start_board, data.x.size) for _ in range(num_chains)]
    traces = np.zeros((num_chains, num_steps // thin, 4))
    counts = np.zeros((num_chains, 4, 6))
    run = _driver(backend)
    refresh = _refresh if backend == "numpy" else _COMPILED["refresh"]
    if backend == "numba":  # compile outside the timed part, on a throwaway chain
        scratch = _chain(start_board, data.x.size)
        refresh(p, st, data, scratch)
        run(np.random.default_rng(0), p, st, data, scratch, 1, 1, np.zeros((1, 4)), np.zeros((4, 6)))

    def one(i):
        refresh(p, st, data, chains[i])
        run(np.random.default_rng(seeds[i]), p, st, data, chains[i], num_steps, thin, traces[i], counts[i])

    start = time.perf_counter()
    if backend == "numpy":
        with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
            for i in range(num_chains):
                one(i)
        workers = 1
    else:
        workers = min(workers, num_chains)
        with concurrent.futures.ThreadPoolExecutor(workers) as pool:
            list(pool.map(one, range(num_chains)))
    seconds = time.perf_counter() - start
    boards = {name: np.stack([getattr(c, name) for c in chains]) for name in _BOARD_FIELDS}
    return ReferenceRun(traces, counts, boards, seconds, backend, workers)
