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
from tactile_bb.mapping.stages import without_timings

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


def _start_job_of_two(worker: str, out, log) -> list[subprocess.Popen]:
    """``worker`` started as processes 0 and 1 of a job on the loopback address."""
    port = _free_port()
    return [subprocess.Popen([sys.executable, "-c", worker, str(out), str(log), str(port), str(i)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]


def _job_of_two(worker: str, out, log) -> list[dict]:
    """``worker`` run as processes 0 and 1 of a job; the JSON line each printed last."""
    procs = _start_job_of_two(worker, out, log)
    answers = []
    for p, (stdout, stderr) in zip(procs, [p.communicate() for p in procs]):
        assert p.returncode == 0, stderr[-3000:]
        answers.append(json.loads(stdout.splitlines()[-1]))
    assert sorted(tuple(a["share"]) for a in answers) == [(0, 2), (1, 2)]
    return answers


@pytest.mark.timeout(600)
def test_two_processes_of_one_job_share_a_sweep_and_write_one_result_set(tmp_path):
    out, log = tmp_path / "sweep", tmp_path / "calls.log"
    expected = [s / 10 for s in range(4)] * 2
    for answer in _job_of_two(_WORKER, out, log):
        assert answer["f1"] == pytest.approx(expected)  # every process returns every row
    calls = [line.split() for line in log.read_text().splitlines()]
    configs = sorted((noise, int(seed)) for noise, seed, _ in calls)
    assert configs == sorted((n, s) for n in ("noiseless", "realistic") for s in range(4))  # each exactly once
    assert {int(index) for _, _, index in calls} == {0, 1}  # both took their share
    with open(out / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["f1"]) for r in rows] == pytest.approx(expected)
    assert len(list((out / "runs").glob("*.json"))) == 8 and not list(out.rglob("*.claim"))


_EXPLORE_WORKER = """
import json, sys, time
import tactile_bb.exploration.experiment as experiment
from tactile_bb.distributed import start
from tactile_bb.exploration.loop import ExploreSettings

out, log, port, index = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
share = start(f"127.0.0.1:{port}", 2, index)
settings = ExploreSettings.fast()

def run(arena, noise, seed, policy_run):
    with open(log, "a") as f:  # appends of one short line are atomic
        f.write(f"{policy_run.policy} {seed} {share.index}\\n")
    time.sleep(0.3)
    curve = [seed / 10 + (policy_run.policy == "corrected") / 20] * settings.num_poses
    return experiment._Result(dict(f1=curve, update_s=[0.1], score_s=[0.2], poses_visited=settings.num_poses,
                                   final_f1=curve[-1], f1_curve=curve, median_update_s=0.1, median_score_s=0.2))

experiment._run = run
summary = experiment.run_exploration_experiment(4, out, ("random", "corrected"), settings=settings, progress=False,
                                                share=share)
print(json.dumps({"share": list(share), "summary": summary}))
"""


@pytest.mark.timeout(600)
def test_two_processes_of_one_job_share_an_exploration_and_write_one_summary(tmp_path):
    out, log = tmp_path / "explore", tmp_path / "calls.log"
    first, second = _job_of_two(_EXPLORE_WORKER, out, log)
    assert first["summary"] == second["summary"]  # every process returns the whole summary
    calls = [line.split() for line in log.read_text().splitlines()]
    runs = sorted((policy, int(arena)) for policy, arena, _ in calls)
    assert runs == sorted((p, a) for p in ("random", "corrected") for a in range(1, 5))  # each exactly once
    assert {int(index) for _, _, index in calls} == {0, 1}  # both took their share
    first_arena = {i: next(int(a) for _, a, p in calls if int(p) == i) for i in (0, 1)}
    assert first_arena == {0: 1, 1: 2}  # each started on its own share of the arenas
    written = json.loads((out / "explore.json").read_text())
    assert written["policies"]["random"]["mean_f1"] == pytest.approx([0.25] * written["num_poses"])
    assert written == json.loads(json.dumps(first["summary"]))
    assert not list(out.rglob("*.claim"))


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
    assert Share(1, 3).own_first(7) == [1, 4, 0, 2, 3, 5, 6]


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
    fused_scores = [{k: v for k, v in without_timings(s).items() if k != "per_pose"} for s in scores]
    assert fused_scores[0] == fused_scores[1]
    # Each process keeps its own ladders' checkpoint (a resume of the job reads them).
    assert sorted(p.name for p in (tmp_path / "job" / "checkpoint").glob("*.json")) == ["fused-0-of-2.json",
                                                                                      "fused-1-of-2.json"]


_CHECKPOINTED_MAP_WORKER = """
import json, os, sys, time
from tactile_bb.distributed import start
from tactile_bb.files import strict_json

out, log, port, index = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
mode = os.environ["MODE"]  # whole | cut | resumed
share = start(f"127.0.0.1:{port}", 2, index)
import tactile_bb.mapping.fused as fused_mapping
from tactile_bb.checkpoint import Checkpoint
from tactile_bb.mapping.fused import FusedSettings, run_fused_mapping
from tactile_bb.mapping.stages import without_timings
from tactile_bb.sim.arena import random_arena

folder = os.path.join(out, mode if mode != "resumed" else "cut")
if mode == "cut":
    # A kill between the two processes' saves: process 0 dies once it has saved round
    # 2, process 1 as it starts round 2, with round 1 saved.
    sample, save = fused_mapping._sample, Checkpoint.save

    def dies_at_its_second_round(*args, **kwargs):
        if index == 1 and dies_at_its_second_round.calls == 1:
            record = os.path.join(folder, "fused-0-of-2.json")
            while not (os.path.exists(record) and json.load(open(record))["progress"] == 2):
                time.sleep(0.1)
            os._exit(3)
        dies_at_its_second_round.calls += 1
        return sample(*args, **kwargs)

    def dies_after_saving_round_two(self, tree, progress):
        path = save(self, tree, progress)
        if index == 0 and progress == 2:
            os._exit(3)
        return path

    dies_at_its_second_round.calls = 0
    fused_mapping._sample, Checkpoint.save = dies_at_its_second_round, dies_after_saving_round_two
settings = FusedSettings.fast(grid=(2, 2, 4), num_samples=20, thin=10, min_rounds=3, max_rounds=3)
result = run_fused_mapping(random_arena(1, 2, width=20, height=20), "realistic", 0, settings, checkpoint=folder,
                           resume=mode == "resumed")
metrics = without_timings(result.metrics)
print(json.dumps({"share": list(share), "map": strict_json([result.tables, metrics, result.walls.tolist()])}))
"""


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_split_map_killed_between_its_processes_saves_resumes_to_the_whole_run(tmp_path, monkeypatch):
    """Process 0 has saved round 2 and process 1 only round 1 when the job dies; the
    resumed job samples round 2 in process 1 alone and ends where the job never
    killed ends, bit for bit (the map, its scores, every checkpoint file)."""
    out, log = tmp_path, tmp_path / "unused.log"
    monkeypatch.setenv("MODE", "whole")
    whole = _job_of_two(_CHECKPOINTED_MAP_WORKER, out, log)
    assert whole[0]["map"] == whole[1]["map"]
    monkeypatch.setenv("MODE", "cut")
    killed = _start_job_of_two(_CHECKPOINTED_MAP_WORKER, out, log)
    errors = [p.communicate()[1] for p in killed]
    assert [p.returncode for p in killed] == [3, 3], [e[-2000:] for e in errors]
    progress = [json.loads((out / "cut" / f"fused-{i}-of-2.json").read_text())["progress"] for i in range(2)]
    assert progress == [2, 1]
    monkeypatch.setenv("MODE", "resumed")
    resumed = _job_of_two(_CHECKPOINTED_MAP_WORKER, out, log)
    assert resumed[0]["map"] == resumed[1]["map"] == whole[0]["map"]
    for i in range(2):
        name = f"fused-{i}-of-2.3.eqx"
        assert (out / "cut" / name).read_bytes() == (out / "whole" / name).read_bytes()
    assert sorted(p.name for p in (out / "cut").iterdir()) == sorted(p.name for p in (out / "whole").iterdir())
