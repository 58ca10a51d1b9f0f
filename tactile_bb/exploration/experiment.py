"""The many-arena comparison of exploration policies behind ``tactile-bb explore``.

Arena k is ``random_arena(k)`` (six tables; its reports use seed k), explored once
per policy from the same start. Each policy is a resumable sweep
(``tactile_bb.sweep``) in ``DIR/<policy>/``: a finished (policy, arena) run is kept,
keyed by a hash of everything that determines it, and processes sharing ``DIR``
split the runs; in a multi-process job (``tactile_bb.distributed``) each process
starts on its own share of the arenas and the first writes the summary. ``DIR/explore.json`` holds, for each policy, the mean and spread over
arenas of the fused map's F1 after each number of poses, and the comparisons the
targets name.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from tactile_bb.distributed import Share, barrier
from tactile_bb.exploration.loop import POLICIES, Explorer, ExploreSettings, poses_to_reach
from tactile_bb.files import write_json
from tactile_bb.sim.arena import random_arena
from tactile_bb.sweep import run_sweep

COLUMNS = ("noise", "seed", "final_f1", "f1_curve", "median_update_s", "median_score_s", "poses_visited")


@dataclass(frozen=True)
class PolicyRun:
    """One policy's runs: what, with the settings, names a result."""

    policy: str
    settings: ExploreSettings


@dataclass
class _Result:
    metrics: dict


def _arena(index: int):
    return random_arena(index, 6)


@functools.lru_cache(maxsize=1)
def _explorer(arena, noise, seed: int, settings: ExploreSettings) -> Explorer:
    """One arena's world (reports, pose graph), kept for the next policy's run."""
    return Explorer(arena, noise, seed, settings)


def _run(arena, noise, seed, run: PolicyRun) -> _Result:
    with tqdm(total=run.settings.num_poses - 1, desc=f"{run.policy} on arena {seed}", leave=False,
              disable=None) as bar:  # off where stderr is no terminal
        out = _explorer(arena, noise, seed, run.settings).run(run.policy, jax.random.key(seed),
                                                              progress=lambda n: bar.update())
    metrics = dict(out, final_f1=out["f1"][-1], f1_curve=out["f1"],
                   median_update_s=float(np.median(out["update_s"])) if out["update_s"] else None,
                   median_score_s=float(np.median(out["score_s"])) if out["score_s"] else None)
    return _Result(metrics)


def _curve_stats(curves: list[list]) -> dict:
    values = np.array([[np.nan if v is None else v for v in c] for c in curves], float)  # [arenas, poses]
    return {"mean": [float(v) for v in np.nanmean(values, 0)], "std": [float(v) for v in np.nanstd(values, 0)]}


def summarise_policies(rows_by_policy: dict[str, list[dict]], num_poses: int) -> dict:
    """explore.json: per policy the mean and spread of F1 after each number of poses
    and the median decision times; the comparisons of the targets where the
    policies ran (random's final F1, the poses each policy needs to reach it)."""
    summary = {"num_poses": num_poses, "policies": {}}
    for policy, rows in rows_by_policy.items():
        stats = _curve_stats([r["f1_curve"] for r in rows])
        summary["policies"][policy] = {
            "arenas": len(rows), "mean_f1": stats["mean"], "std_f1": stats["std"],
            "final_f1_mean": stats["mean"][-1], "final_f1_std": stats["std"][-1],
            "median_update_s": float(np.median([r["median_update_s"] for r in rows])),
            "median_score_s": float(np.median([r["median_score_s"] for r in rows]))}
    policies = summary["policies"]
    if "random" in policies:
        target = policies["random"]["final_f1_mean"]
        summary["random_final_f1"] = target
        summary["poses_to_random_final_f1"] = {p: poses_to_reach(v["mean_f1"], target) for p, v in policies.items()}
    return summary


def run_exploration_experiment(num_arenas: int, out, policies=POLICIES, noise="realistic",
                               settings: ExploreSettings = ExploreSettings(), progress: bool = True,
                               share: Share = Share()) -> dict:
    """Every policy on ``random_arena(1 .. num_arenas)``; writes and returns the summary
    (in a job of several processes, ``share``, every process returns it and process 0
    writes it)."""
    if isinstance(num_arenas, bool) or int(num_arenas) != num_arenas or num_arenas < 1:
        raise ValueError(f"num_arenas must be an integer >= 1, got {num_arenas!r}")
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        raise ValueError(f"policies: unknown {unknown[0]!r}; choose from {POLICIES}")
    out = Path(out)
    arenas = list(range(1, int(num_arenas) + 1))
    # A job's processes start on disjoint arenas (each builds the worlds of its own).
    own_first = [arenas[i] for i in share.own_first(len(arenas))]
    rows: dict[tuple[str, int], dict] = {}
    # Arenas outer, policies inner: one arena's world (its reports, its pose graph) is
    # built once for all policies. Each call computes one (policy, arena) run or finds
    # it done; a run another process has claimed is passed over, and waited for only
    # once nothing else is left, so that processes sharing the folder split the work.
    for wait in (False, True):
        for index in own_first:
            for policy in policies:
                if (policy, index) in rows:
                    continue
                got = run_sweep(_arena, [noise], [index], out / policy, PolicyRun(policy, settings), progress=False,
                                run=_run, columns=COLUMNS, wait=wait)
                if got:
                    rows[policy, index] = got[0]
                    if progress:
                        print(f"arena {index}/{len(arenas)} {policy:9s} final F1 {_fmt(got[0]['final_f1'])}",
                              flush=True)
    rows = {policy: [rows[policy, index] for index in arenas] for policy in policies}
    summary = summarise_policies(rows, settings.num_poses)
    summary["noise"] = str(noise)
    summary["settings"] = dataclasses.asdict(settings)
    if share.count > 1:
        barrier(f"exploration of {len(arenas)} arenas")
    if share.index == 0:
        write_json(out / "explore.json", summary)
    return summary


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"
