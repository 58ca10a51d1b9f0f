"""When a fused map's rounds stop: the R-hat of the table count over the ladders,
its drift between rounds, and the map's confident tables holding still
(``stop_reason``, read by the driver after every round)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import numpy as np

from tactile_bb.inference import rhat
from tactile_bb.inference.fused import FusedRun
from tactile_bb.mapping.scoring import match_tables
from tactile_bb.mapping.summary import map_tables

if TYPE_CHECKING:
    from tactile_bb.mapping.fused import FusedSettings


def table_count_rhat(run: FusedRun, burn_in: float) -> float:
    """R-hat over the ladders of the number of tables at beta = 1, after burn-in (1.0
    when every draw agrees, infinite when each ladder is flat at its own count; NaN
    with a single ladder)."""
    return count_rhat(cold_table_counts(run), burn_in)


def cold_table_counts(run: FusedRun) -> np.ndarray:
    """``[N, C]`` the number of tables of every ladder's beta = 1 chain at each record."""
    return np.asarray(run.samples.num_tables)[:, 0]


def count_rhat(counts: np.ndarray, burn_in: float) -> float:
    """``table_count_rhat`` of table counts ``[N, C]``."""
    counts = counts[int(burn_in * counts.shape[0]):].T
    return float("nan") if counts.shape[0] < 2 else rhat(counts)


def round_drift(counts: np.ndarray, num_samples: int) -> float:
    """The change of the mean table count ``[N, C]`` (over every ladder) from the
    second-last round of ``num_samples`` records to the last (NaN after one round)."""
    if counts.shape[0] < 2 * num_samples:
        return float("nan")
    return float(counts[-num_samples:].mean() - counts[-2 * num_samples:-num_samples].mean())


def stop_reason(counts: np.ndarray, settings: FusedSettings, still: Callable[[], bool] | None = None) -> str | None:
    """Why the rounds may stop, given the table counts ``[N, C]`` of the rounds so far,
    or None while they must go on: "mixed" once R-hat and the drift are both small
    (a NaN R-hat, one ladder, counts as small) and, with ``settings.hold_still``,
    ``still()`` says the map held still (``map_held_still``; asked only then, and
    taken as true where None); "max_rounds" at the cap."""
    rounds = counts.shape[0] // settings.num_samples
    if rounds >= settings.max_rounds:
        return "max_rounds"
    if rounds < settings.min_rounds:
        return None
    drift = round_drift(counts, settings.num_samples)
    if not count_rhat(counts, settings.burn_in) > settings.target_rhat and not abs(drift) > settings.max_count_drift:
        if not settings.hold_still or still is None or still():
            return "mixed"
    return None


def map_held_still(samples, settings: FusedSettings, now: list[dict] | None = None) -> bool:
    """Whether the map of ``samples`` (a run's, every record so far; ``summarise``'s
    tables) holds the confident tables (existence >= ``existence_threshold``) of the
    map one round (``num_samples`` records) before: as many, each matched to its own
    within ``match_distance`` and ``match_angle`` (mod a half turn). ``now``: the
    tables of all of ``samples``, where already summarised. The map's cost, O(records
    x tables) on the host, is paid only where the count's rule passes."""
    samples = jax.tree.map(np.asarray, samples)
    records = samples.table_active.shape[0]
    earlier = jax.tree.map(lambda x: x[:max(records - settings.num_samples, 0)], samples)
    now = map_tables(samples, settings)[0] if now is None else now
    poses = lambda tables: np.asarray([t["pose"] for t in tables if t["existence"] >= settings.existence_threshold],
                                      float).reshape(-1, 3)
    after, before = poses(now), poses(map_tables(earlier, settings)[0])
    if len(after) != len(before):
        return False
    match = match_tables(after, before, settings.match_distance, settings.match_angle)
    return bool(np.all(match >= 0) and len(np.unique(match)) == len(match))
