"""Sweeps under JAX's multi-process runtime: processes started on the loopback address
share one sweep and write one result set."""

import csv
import json
import socket
import subprocess
import sys

import numpy as np
import pytest

from tactile_bb.distributed import Share, start

_WORKER = """
import json, os, sys, time
from types import SimpleNamespace
from tactile_bb.distributed import start
from tactile_bb.mapping import MappingSettings
from tactile_bb.sim.arena import paper_arena
from tactile_bb.sweep import run_sweep

out, log, port, index = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
share = start(f"127.0.0.1:{port}", 2, index)

def run(arena, noise, seed, settings):
    with open(log, "a") as f:  # appends of one short line are atomic
        f.write(f"{noise} {seed} {share.index}\\n")
    time.sleep(0.3)
    return SimpleNamespace(metrics={"f1": seed / 10, "runtime_s": 0.3})

rows = run_sweep(paper_arena(), ["noiseless", "realistic"], list(range(4)), out, MappingSettings.fast(),
                 progress=False, run=run, poll_s=0.05, share=share)
print(json.dumps({"share": list(share), "f1": [r["f1"] for r in rows]}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(600)
def test_two_processes_of_one_job_share_a_sweep_and_write_one_result_set(tmp_path):
    out, log, port = tmp_path / "sweep", tmp_path / "calls.log", _free_port()
    procs = [subprocess.Popen([sys.executable, "-c", _WORKER, str(out), str(log), str(port), str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outputs = [p.communicate() for p in procs]
    expected = [s / 10 for s in range(4)] * 2
    shares = []
    for p, (stdout, stderr) in zip(procs, outputs):
        assert p.returncode == 0, stderr[-3000:]
        answer = json.loads(stdout.splitlines()[-1])
        assert answer["f1"] == pytest.approx(expected)  # every process returns every row
        shares.append(tuple(answer["share"]))
    assert sorted(shares) == [(0, 2), (1, 2)]
    calls = [line.split() for line in log.read_text().splitlines()]
    configs = sorted((noise, int(seed)) for noise, seed, _ in calls)
    assert configs == sorted((n, s) for n in ("noiseless", "realistic") for s in range(4))  # each exactly once
    assert {int(index) for _, _, index in calls} == {0, 1}  # both took their share
    with open(out / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["f1"]) for r in rows] == pytest.approx(expected)
    assert len(list((out / "runs").glob("*.json"))) == 8 and not list(out.rglob("*.claim"))


def test_a_job_is_described_whole_or_not_at_all(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    assert start() == Share(0, 1)  # no job: one process, nothing started
    with pytest.raises(ValueError, match="--coordinator, --process-id"):
        start(num_processes=2)
    with pytest.raises(ValueError, match="--process-id must lie in"):
        start("127.0.0.1:1", 2, 2)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES must be an integer"):
        start()
    assert [i for i in range(7) if Share(1, 3).owns(i)] == [1, 4]


def _tactile_bb(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tactile_bb.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_fused_map_split_over_two_processes_is_the_one_process_map(tmp_path):
    # Each process runs one of the two ladders; gathered, they give the one-process
    # map: every table, post and score, and the wall pieces to their last bits.
    alone = _tactile_bb("map", "--fast", "--out", str(tmp_path / "alone"))
    port = _free_port()
    job = [_tactile_bb("map", "--fast", "--out", str(tmp_path / "job"), "--coordinator", f"127.0.0.1:{port}",
                       "--num-processes", "2", "--process-id", str(i)) for i in range(2)]
    for p in [alone] + job:
        _, stderr = p.communicate()
        assert p.returncode == 0, stderr[-3000:]
    one, two = (json.loads((tmp_path / name / "map.json").read_text()) for name in ("alone", "job"))
    assert one["map"] == two["map"] and one["posts"] == two["posts"]
    np.testing.assert_allclose(np.array(two["walls"]), np.array(one["walls"]), rtol=0, atol=1e-6)
    scores = [json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("alone", "job")]
    timing = ("stage_s", "stage_compile_s", "runtime_s", "per_pose")
    assert {k: v for k, v in scores[0].items() if k not in timing} == {k: v for k, v in scores[1].items() if k not in timing}
    assert not (tmp_path / "job" / "checkpoint").exists()
