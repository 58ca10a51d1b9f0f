"""Resumable, shareable batch sweeps over noise levels and seeds.

A configuration is named by a hash of everything that determines its result (the
arena's content, the noise model, the seed, the mapping settings, the model's
constants and the package version): it lands in
``DIR/runs/<noise>_seed<seed>_<hash>.json``, and a rerun reuses a file only when
the hash inside it matches, so a sweep with other settings or another arena in the
same folder computes its own results instead of reporting someone else's.

Processes sharing ``DIR`` split the work: each configuration is claimed by an
exclusive claim file before it is computed, and a claim whose process died is taken
over. Every file is written atomically (``tactile_bb.files``), so a killed sweep
loses only the run in progress; ``sweep.csv`` is rebuilt from the run files. The
processes of one ``jax.distributed`` job (``tactile_bb.distributed``) each take
their ``Share`` of the configurations first, then any nobody has claimed, and the
first process writes ``sweep.csv`` once every process has its rows.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import time
from pathlib import Path

from tqdm import tqdm

from tactile_bb import __version__
from tactile_bb.distributed import Share, barrier
from tactile_bb.files import atomic_write, claim, clean_stale_temporaries, release, write_json
from tactile_bb.mapping import MappingSettings, run_mapping
from tactile_bb.mapping.fused import FusedSettings, matched_params
from tactile_bb.mapping.per_pose import model_params
from tactile_bb.params import ModelParams
from tactile_bb.sim.contacts import noise_preset

COLUMNS = ("noise", "seed", "precision", "recall", "f1", "pose_error", "pose_error_unpolished", "phantoms", "phantoms_near_walls",
           "tables_found", "map_tables", "runtime_s")


def run_key(arena, noise, seed: int, settings) -> dict:
    """What determines a run's result, as plain JSON data (``settings``: the run's
    settings dataclass, ``MappingSettings`` or the fused map's, or one holding the fused
    map's as ``settings.fused``)."""
    model = model_of(arena, noise, settings)
    return {
        "arena": arena.to_json(),
        "noise": dataclasses.asdict(noise_preset(noise)),
        "seed": int(seed),
        "settings": json.loads(json.dumps(dataclasses.asdict(settings))),
        "model": {f: float(getattr(model, f)) for f in model.__dataclass_fields__},
        "version": __version__,
    }


def model_of(arena, noise, settings) -> ModelParams:
    """The model constants a run of ``settings`` uses on ``arena``: the fused map's
    (``matched_params``) where ``settings`` or its ``fused`` part are the fused map's,
    else the per-pose experiment's (``model_params``)."""
    fused = settings if isinstance(settings, FusedSettings) else getattr(settings, "fused", None)
    if isinstance(fused, FusedSettings):
        return matched_params(arena, noise_preset(noise), told_sizes=fused.table_sizes is None)
    return model_params(arena)


def run_digest(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _load_run(path: Path, digest: str):
    """The stored row if ``path`` holds the run with ``digest``, else ``None``."""
    try:
        stored = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    return stored["row"] if stored.get("digest") == digest else None


def run_sweep(arena, noises, seeds, out: str | Path, settings=MappingSettings(),
              progress: bool = True, run=run_mapping, poll_s: float = 1.0, columns=COLUMNS, wait: bool = True,
              share: Share = Share()) -> list[dict]:
    """Compute every (noise, seed) of this sweep not yet under ``out``; return all rows.

    ``arena`` is an ``Arena`` or a function ``seed -> Arena`` (a random arena per seed);
    ``run(arena, noise, seed, settings)`` gives a result with ``metrics`` (the
    per-pose experiment by default; ``settings`` is any dataclass), whose ``columns``
    make the rows. Configurations another live process has claimed are waited for,
    not recomputed; with ``wait=False`` they are left out of the rows instead (and
    ``sweep.csv`` is not rebuilt), so that a caller can do other work first. In a
    multi-process job (``share``) this process computes its own configurations
    first, then helps with the rest; every process returns every row."""
    out = Path(out)
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(out)
    configs = []
    for noise in noises:
        for seed in seeds:
            the_arena = arena(seed) if callable(arena) else arena
            key = run_key(the_arena, noise, seed, settings)
            digest = run_digest(key)
            configs.append((noise, seed, the_arena, key, digest, runs / f"{noise}_seed{seed}_{digest}"))
    rows: dict[int, dict] = {}
    pending = share.own_first(len(configs))
    with tqdm(total=len(configs), desc="sweep", disable=not progress) as bar:
        while pending:
            waiting = []
            for i in pending:
                noise, seed, the_arena, key, digest, stem = configs[i]
                row = _load_run(stem.with_suffix(".json"), digest)
                if row is None and claim(stem.with_suffix(".claim")):
                    try:
                        row = _load_run(stem.with_suffix(".json"), digest)  # finished while we looked
                        if row is None:
                            result = run(the_arena, noise, seed, settings)
                            metrics = dict(result.metrics)
                            row = {k: metrics.get(k) for k in columns if k not in ("noise", "seed")}
                            row.update(noise=noise, seed=seed)
                            write_json(stem.with_suffix(".json"), {"digest": digest, "key": key, "row": row,
                                                                   "metrics": metrics})
                    finally:
                        release(stem.with_suffix(".claim"))
                if row is None:
                    waiting.append(i)  # another process holds it
                else:
                    rows[i] = row
                    bar.update()
            if waiting and not wait:
                return [rows[i] for i in range(len(configs)) if i in rows]
            if waiting:
                time.sleep(poll_s)  # a claim whose owner died is retaken by claim() on the next pass
            pending = waiting
    ordered = [rows[i] for i in range(len(configs))]
    if share.count > 1:
        barrier(f"sweep of {len(configs)} configurations")
        if share.index != 0:
            return ordered

    def write_csv(f):
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows({k: r.get(k) for k in columns} for r in ordered)  # rows of older runs may lack a column

    atomic_write(out / "sweep.csv", write_csv)
    return ordered
