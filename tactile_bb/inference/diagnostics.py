"""Convergence diagnostics of runs, through ArviZ (rank-normalised R-hat, bulk ESS)."""

from __future__ import annotations

import importlib
import math
import sys
import threading
import warnings

import numpy as np

_IMPORTING: list[threading.Thread] = []


def import_arviz_in_background() -> None:
    """Start importing ArviZ on a daemon thread, once per process, for a caller that
    will ask for a diagnostic later (the fused map's stop rule, after its first round).
    The import takes 2-3 s of Python (xarray, pandas, matplotlib); JAX's compiles and
    device waits release the interpreter, so it finishes behind them. A later
    ``import arviz`` waits for the thread's, and raises any error it had."""
    if "arviz" in sys.modules or _IMPORTING:
        return
    thread = threading.Thread(target=_import_arviz, name="tactile_bb-import-arviz", daemon=True)
    _IMPORTING.append(thread)
    thread.start()


def _import_arviz() -> None:
    try:
        importlib.import_module("arviz")
    except Exception:  # raised again by the import of the diagnostic that needs it
        pass


def acceptance_rates(accepted, valid, names) -> dict[str, float]:
    """Accepted / valid proposals per move name, from counts ``[..., len(names)]``
    (summed over any leading axes; NaN for a move never validly proposed)."""
    acc = np.asarray(accepted).reshape(-1, len(names)).sum(0)
    val = np.asarray(valid).reshape(-1, len(names)).sum(0)
    return {name: float(a / v) if v else float("nan") for name, a, v in zip(names, acc, val)}


def ess(draws) -> float:
    """Bulk effective sample size of scalar ``draws`` shaped ``[chains, steps]``."""
    import arviz as az  # heavy (xarray, pandas): only when diagnostics are asked for

    draws = np.asarray(draws, dtype=float)
    if draws.ndim != 2:
        raise ValueError(f"draws must have shape [chains, steps], got {draws.shape}")
    with warnings.catch_warnings():
        # ArviZ guesses the axes were swapped when chains outnumber draws; here they are given.
        warnings.filterwarnings("ignore", "More chains", UserWarning)
        return float(az.ess(az.convert_to_dataset({"x": draws}))["x"].item())


def rhat(draws) -> float:
    """Rank-normalised split R-hat of scalar ``draws`` shaped ``[chains, steps]``: 1.0
    when every draw agrees, infinite when the draws differ but some split of them has
    no within-chain spread (each chain, or each half-chain, flat at its own value;
    bulk or folded): ArviZ would divide zero by zero and answer NaN, which a stop
    rule reading ``rhat > target`` would take for mixed."""
    import arviz as az

    draws = np.asarray(draws, dtype=float)
    if draws.ndim != 2 or draws.shape[0] < 2:
        raise ValueError(f"draws must have shape [chains >= 2, steps], got {draws.shape}")
    if np.all(draws == draws.flat[0]):
        return 1.0
    if np.all(draws == draws[:, :1]):
        return float("inf")
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.filterwarnings("ignore", "invalid value encountered", RuntimeWarning)
        warnings.filterwarnings("ignore", "More chains", UserWarning)
        value = float(az.rhat(az.convert_to_dataset({"x": draws}))["x"].item())
    return float("inf") if math.isnan(value) else value


def run_diagnostics(result, burn_in: float = 0.5) -> dict[str, dict[str, float]]:
    """R-hat and ESS of the log-joint and the number of tables of an annealed or
    tempered run (after discarding the first ``burn_in`` fraction of steps), plus
    acceptance per move and capacity overflows."""
    if not 0 <= burn_in < 1:
        raise ValueError(f"burn_in must lie in [0, 1), got {burn_in}")
    out: dict[str, dict[str, float]] = {}
    series = {"log_joint": np.asarray(result.log_joint_trace), "num_tables": np.asarray(result.num_tables_trace)}
    for name, trace in series.items():
        if trace.size == 0:
            continue
        if trace.ndim == 3:  # tempered: [T, R, C] -> the cold rung
            trace = trace[:, 0, :]
        trace = trace[int(burn_in * trace.shape[0]):].T  # [C, T]
        if trace.shape[0] < 2 or trace.shape[1] < 4:
            continue
        out[name] = {"rhat": rhat(trace), "ess": ess(trace), "mean": float(trace.mean())}
    out["acceptance"] = result.stats.acceptance()
    out["overflow"] = {"count": float(np.asarray(result.stats.overflow))}
    if result.tempered is not None:
        acc, att = np.asarray(result.tempered.swap_accepts), np.asarray(result.tempered.swap_attempts)
        out["swap_rate"] = {f"{r}-{r + 1}": float(a / t) if t else float("nan") for r, (a, t) in enumerate(zip(acc, att))}
    return out
