"""Resumable batch sweeps over noise levels and seeds.

Each finished configuration lands in ``DIR/runs/<noise>_seed<seed>.json`` through an
atomic rename, so an interrupted sweep loses at most the run in progress and a rerun
skips everything already on disk; ``sweep.csv`` is rebuilt from those files.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from pathlib import Path

from tqdm import tqdm

from tactile_bb.mapping import MappingSettings, run_mapping

COLUMNS = ("noise", "seed", "precision", "recall", "f1", "pose_error", "pose_error_unpolished", "phantoms", "phantoms_near_walls",
           "tables_found", "map_tables", "runtime_s")


def write_json_atomic(path: Path, data) -> None:
    """Write JSON so that readers see the old file or the new one, never half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def run_sweep(arena, noises, seeds, out: str | Path, settings: MappingSettings = MappingSettings(),
              progress: bool = True, run=run_mapping) -> list[dict]:
    """Run every (noise, seed) not yet on disk under ``out``; return all rows.

    ``arena`` is an ``Arena`` or a function ``seed -> Arena`` (a random arena per seed)."""
    out = Path(out)
    runs = out / "runs"
    todo = [(n, s) for n in noises for s in seeds if not (runs / f"{n}_seed{s}.json").exists()]
    for noise, seed in tqdm(todo, desc="sweep", disable=not progress):
        result = run(arena(seed) if callable(arena) else arena, noise, seed, settings)
        metrics = dict(result.metrics)
        row = {k: metrics.get(k) for k in COLUMNS if k not in ("noise", "seed")}
        row.update(noise=noise, seed=seed)
        write_json_atomic(runs / f"{noise}_seed{seed}.json", {"row": row, "metrics": metrics})
    rows = []
    for noise in noises:
        for seed in seeds:
            rows.append(json.loads((runs / f"{noise}_seed{seed}.json").read_text())["row"])
    tmp = out / "sweep.csv.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows({k: r.get(k) for k in COLUMNS} for r in rows)  # rows of older runs may lack a column
    os.replace(tmp, out / "sweep.csv")
    return rows
