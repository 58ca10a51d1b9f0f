"""The fused map's ablation: the paper's per-pose experiment against the fused map
without walls, without free space, with the paper's nearest-side rule, with
everything (rival table sizes included), and with everything but told the arena's
table size, on the paper arena and random six-table arenas at each noise preset.

Each mode is a resumable sweep (``tactile_bb.sweep``) in ``DIR/<mode>/``: arena 0 is
the paper's, arena k > 0 ``random_arena(k)``, and the reports of arena k use seed k.
``DIR/ablation.json`` holds one row per mode and noise: the mean and standard
deviation over arenas of each score.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from tactile_bb.distributed import Share
from tactile_bb.files import write_json
from tactile_bb.mapping import MappingSettings, run_mapping
from tactile_bb.mapping.fused import FusedSettings, run_fused_mapping
from tactile_bb.sim.arena import paper_arena, random_arena
from tactile_bb.sweep import run_sweep

# Each fused mode is the device's defaults (``FusedSettings.for_device``) with these
# fields changed, resolved when the ablation runs: importing starts no JAX backend.
_FUSED_CHANGES = {
    "no_walls": dict(walls=False),
    "no_free_space": dict(free_space=False),
    "nearest_side": dict(side_rule="nearest"),
    "all": {},
    "told_sizes": dict(table_sizes=None),  # everything, told the arena's table size
}
MODES = ("paper",) + tuple(_FUSED_CHANGES)
SCORES = ("precision", "recall", "f1", "centre_error", "size_error", "size_accuracy", "class_confusion", "post_f1",
          "object_f1", "phantoms", "phantoms_near_walls", "map_tables", "runtime_s")


def mode_settings(mode: str, platform: str | None = None) -> MappingSettings | FusedSettings:
    """The settings of ``mode``: the paper's per-pose experiment, or a fused map at the
    defaults of the device ``platform`` ("cpu", "gpu", "tpu"; None: JAX's default
    backend) with the mode's change."""
    if mode not in MODES:
        raise ValueError(f"mode: unknown {mode!r}; choose from {sorted(MODES)}")
    return MappingSettings() if mode == "paper" else FusedSettings.for_device(platform, **_FUSED_CHANGES[mode])


def _arena(index: int, sizes=None, num_chairs: int = 0, num_posts: int = 0):
    if index == 0:
        return paper_arena()
    return random_arena(index, 6, sizes=sizes, num_chairs=num_chairs, num_posts=num_posts)


def _run(arena, noise, seed, settings):
    if isinstance(settings, MappingSettings):
        result = run_mapping(arena, noise, seed, settings)
        result.metrics["centre_error"] = result.metrics["pose_error"]  # matched tables' centre error, per pose
        return result
    return run_fused_mapping(arena, noise, seed, settings)


def run_ablation(num_arenas: int, out, noises=("noiseless", "realistic", "noisy"), modes=tuple(MODES),
                 progress: bool = True, sizes=None, num_chairs: int = 0, num_posts: int = 0,
                 classes=None, share: Share = Share()) -> list[dict]:
    """Every mode on the paper arena and ``num_arenas`` random ones at each noise (their
    tables of sizes drawn from ``sizes`` ``[(width, breadth), ...]`` where given, with
    ``num_chairs`` chairs and ``num_posts`` posts); the fused modes but ``told_sizes``
    weigh the rival sizes ``classes`` where given (``FusedSettings.table_sizes``).
    Writes and returns the summary rows. Scores a mode does not define (the per-pose
    mode's sizes) are left out of its means. The processes of a multi-process job
    (``share``) split every mode's runs; the first writes the summary."""
    if int(num_arenas) != num_arenas or num_arenas < 0:
        raise ValueError(f"num_arenas must be an integer >= 0, got {num_arenas!r}")
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise ValueError(f"modes: unknown {unknown[0]!r}; choose from {sorted(MODES)}")
    out = Path(out)
    arenas = list(range(num_arenas + 1))
    summary = []
    for mode in modes:
        settings = mode_settings(mode)
        if classes is not None and isinstance(settings, FusedSettings) and mode != "told_sizes":
            settings = dataclasses.replace(settings, table_sizes=tuple(map(tuple, classes)))
        rows = run_sweep(lambda index: _arena(index, sizes, num_chairs, num_posts), list(noises), arenas, out / mode,
                         settings, progress, run=_run,
                         columns=("noise", "seed") + SCORES, share=share)
        for noise in noises:
            mine = [r for r in rows if r["noise"] == noise]
            entry = {"mode": mode, "noise": noise, "arenas": len(mine)}
            for score in SCORES:
                values = np.array([math.nan if r[score] is None else float(r[score]) for r in mine])
                defined = values[np.isfinite(values)]
                entry[score] = {"mean": float(defined.mean()) if len(defined) else None,
                                "std": float(defined.std()) if len(defined) else None, "defined": int(len(defined))}
            summary.append(entry)
    if share.index == 0:
        write_json(out / "ablation.json", summary)
    return summary
