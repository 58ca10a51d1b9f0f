"""Results that can be trusted: no stale reuse, no lost or broken files, no
tracebacks, strict JSON, inputs checked at the boundary."""

import json
import math
import os
import signal
import stat
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tactile_bb as tbb
from tactile_bb import cli
from tactile_bb.files import atomic_write, check_output_folder, clean_stale_temporaries, write_json
from tactile_bb.mapping import MappingSettings
from tactile_bb.sim.arena import arena_from_json, paper_arena, random_arena
from tactile_bb.sweep import run_digest, run_key, run_sweep


def _strict_load(path):
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    return json.loads(Path(path).read_text(), parse_constant=refuse)


class _FakeRun:
    """Stands in for ``run_mapping``: records every configuration it computes and
    returns metrics that say which arena and settings they came from."""

    def __init__(self):
        self.calls = []

    def __call__(self, arena, noise, seed, settings):
        self.calls.append((len(arena.tables), noise, seed, settings.num_chains))
        metrics = {"f1": len(arena.tables) / 10 + settings.num_chains / 1000, "precision": math.nan, "runtime_s": 0.0}
        return SimpleNamespace(metrics=metrics)


# ------------------------------------------------------------------ sweeps
def test_a_sweep_never_reuses_another_configurations_result(tmp_path):
    first, second = _FakeRun(), _FakeRun()
    fast = MappingSettings.fast()
    run_sweep(paper_arena(), ["realistic"], [0, 1], tmp_path, fast, progress=False, run=first)
    assert len(first.calls) == 2
    rows = run_sweep(lambda s: random_arena(s, 2), ["realistic"], [0, 1], tmp_path, MappingSettings(),
                     progress=False, run=second)
    assert len(second.calls) == 2  # the paper-arena --fast files are not these runs
    assert [r["f1"] for r in rows] == pytest.approx([0.2 + 0.004] * 2)
    # The same sweep again computes nothing; a run file whose hash does not match is recomputed.
    third = _FakeRun()
    run_sweep(lambda s: random_arena(s, 2), ["realistic"], [0, 1], tmp_path, MappingSettings(), progress=False, run=third)
    assert third.calls == []
    digest = run_digest(run_key(random_arena(0, 2), "realistic", 0, MappingSettings()))
    victim = tmp_path / "runs" / f"realistic_seed0_{digest}.json"
    stored = json.loads(victim.read_text())
    stored["digest"] = "0" * 16
    victim.write_text(json.dumps(stored))
    fourth = _FakeRun()
    run_sweep(lambda s: random_arena(s, 2), ["realistic"], [0, 1], tmp_path, MappingSettings(), progress=False, run=fourth)
    assert fourth.calls == [(2, "realistic", 0, MappingSettings().num_chains)]
    # Undefined scores are null in the run files and the CSV is complete.
    for path in (tmp_path / "runs").glob("*.json"):
        assert _strict_load(path)["row"]["precision"] is None
    assert len((tmp_path / "sweep.csv").read_text().splitlines()) == 3


_SWEEP_WORKER = """
import json, os, sys, time
from types import SimpleNamespace
from tactile_bb.mapping import MappingSettings
from tactile_bb.sim.arena import paper_arena
from tactile_bb.sweep import run_digest, run_key, run_sweep

log = sys.argv[2]

def run(arena, noise, seed, settings):
    with open(log, "a") as f:  # appends of one short line are atomic
        f.write(f"{noise} {seed} {os.getpid()}\\n")
    time.sleep(0.2)
    return SimpleNamespace(metrics={"f1": seed / 10, "runtime_s": 0.2})

rows = run_sweep(paper_arena(), ["noiseless", "realistic"], list(range(6)), sys.argv[1], MappingSettings.fast(),
                 progress=False, run=run, poll_s=0.05)
print(json.dumps([r["f1"] for r in rows]))
"""


@pytest.mark.timeout(600)
def test_two_processes_on_one_folder_compute_each_configuration_once(tmp_path):
    out, log = tmp_path / "sweep", tmp_path / "calls.log"
    procs = [subprocess.Popen([sys.executable, "-c", _SWEEP_WORKER, str(out), str(log)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outputs = [p.communicate() for p in procs]
    for p, (stdout, stderr) in zip(procs, outputs):
        assert p.returncode == 0, stderr[-2000:]
        assert json.loads(stdout.splitlines()[-1]) == pytest.approx([s / 10 for s in range(6)] * 2)
    calls = [line.split()[:2] for line in log.read_text().splitlines()]
    assert sorted(map(tuple, calls)) == sorted((n, str(s)) for n in ("noiseless", "realistic") for s in range(6))
    pids = {line.split()[2] for line in log.read_text().splitlines()}
    assert len(pids) == 2, "both processes should have taken a share"
    csv_lines = (out / "sweep.csv").read_text().splitlines()
    assert len(csv_lines) == 13 and csv_lines[0].startswith("noise,seed")
    assert not list(out.rglob("*.tmp")) and not list(out.rglob("*.claim"))


# ------------------------------------------------------------------ files
_KILLED_WRITER = """
import sys, time
from tactile_bb.files import atomic_write

def write(f):
    f.write('{"half": ')
    f.flush()
    print("writing", flush=True)
    time.sleep(60)

atomic_write(sys.argv[1], write)
"""


@pytest.mark.timeout(300)
def test_a_writer_killed_mid_write_leaves_the_old_file_and_its_temporary_is_cleaned(tmp_path):
    target = tmp_path / "metrics.json"
    write_json(target, {"old": 1})
    with subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(target)], stdout=subprocess.PIPE, text=True) as proc:
        assert proc.stdout.readline().strip() == "writing"
        assert list(tmp_path.glob(".metrics.json.*.tmp")), "the writer should be mid-write"
        assert clean_stale_temporaries(tmp_path) == []  # a live writer's temporary is left alone
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert _strict_load(target) == {"old": 1}
    check_output_folder(tmp_path)  # what every command calls on its output folder first
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))


def test_files_are_strict_json_with_the_umask_mode(tmp_path):
    old = os.umask(0o022)
    try:
        path = write_json(tmp_path / "a.json", {"nan": math.nan, "inf": -math.inf, "array": np.arange(2),
                                                "scalar": np.float32(0.5)})
        png = atomic_write(tmp_path / "b.png", lambda f: f.write(b"\x89PNG"), binary=True)
    finally:
        os.umask(old)
    assert _strict_load(path) == {"nan": None, "inf": None, "array": [0, 1], "scalar": 0.5}
    assert stat.S_IMODE(path.stat().st_mode) == 0o644 == stat.S_IMODE(png.stat().st_mode)


# ------------------------------------------------------------------ inputs
def _arena_error(**changes):
    data = paper_arena().to_json()
    data.update(changes)
    with pytest.raises(ValueError) as info:
        arena_from_json(data)
    return str(info.value)


def test_arenas_that_cannot_be_mapped_are_refused_with_the_field_named():
    assert "walls[0] has zero length" in _arena_error(walls=[[0, 0, 0, 0]])
    assert "positive area" in _arena_error(walls=[[0, 0, 30, 0]])
    assert "do not enclose" in _arena_error(walls=[[0, 0, 30, 0], [30, 0, 30, 30]])
    assert "tables[0]" in _arena_error(tables=[{"x": 1e300, "y": 1.0, "theta": 0.0}])
    assert "tables[0]" in _arena_error(tables=[{"x": 45.0, "y": 5.0, "theta": 0.0}])
    assert "lies outside" in _arena_error(tables=[{"x": 3.2, "y": 15.0, "theta": 0.0}])
    partition = paper_arena().to_json()["walls"] + [[15.0, 0.0, 15.0, 10.0]]
    assert "crosses walls[4]" in _arena_error(walls=partition, tables=[{"x": 15.0, "y": 5.0, "theta": 0.0}])
    assert "tables[0] and tables[1] overlap" in _arena_error(tables=[{"x": 7.0, "y": 7.0, "theta": 0.0},
                                                                     {"x": 8.0, "y": 8.0, "theta": 0.5}])
    assert "leg_width" in _arena_error(leg_width=True)
    assert "table_size" in _arena_error(table_size=[float("nan"), 4.0])
    assert "tables[0]" in _arena_error(tables=[{"x": True, "y": 5.0, "theta": 0.0}])
    # What must stay valid: the built-in arena, random ones, a table against a wall.
    for seed in range(5):
        random_arena(seed, 6)
    arena_from_json(dict(paper_arena().to_json(), tables=[{"x": 3.26, "y": 15.0, "theta": 0.0}]))


def test_anneal_many_rejects_what_anneal_rejects():
    from tactile_bb.inference import anneal_many, domain_around

    params = tbb.ModelParams.paper()
    good = tbb.Shapelets.from_list([(3.0, 2.0, 0.0)])
    shapelets = jax.tree.map(lambda x: jnp.stack([x, x]), good)
    domains = jax.vmap(lambda s: domain_around(s, 8.0))(shapelets)
    keys = jax.random.split(jax.random.key(0), 2)
    board = tbb.Board.empty(2, 4)
    schedule = jnp.ones(5)
    cases = {
        "shapelets": dict(shapelets=tbb.Shapelets(jnp.full_like(shapelets.xy, jnp.nan), shapelets.theta,
                                                  shapelets.texture, shapelets.mask)),
        "schedule": dict(schedule=jnp.full(5, jnp.nan)),
        "schedule ": dict(schedule=-jnp.ones(5)),
        "domains": dict(domains=domains[:, jnp.array([1, 0, 2, 3])]),
        "domains ": dict(domains=domains.at[0, 0].set(jnp.nan)),
        "num_chains": dict(num_chains=0),
    }
    for name, change in cases.items():
        args = dict(keys=keys, params=params, shapelets=shapelets, domains=domains, board=board, schedule=schedule,
                    num_chains=2)
        args.update(change)
        with pytest.raises(ValueError, match=name.strip()):
            anneal_many(**args)


def test_shapelets_are_checked_in_the_precision_they_will_have():
    code = """
        import tactile_bb as tbb
        try:
            tbb.Shapelets.from_list([(1e300, 0.0, 0.0)])
        except ValueError as e:
            print("refused:", e)
    """
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True)
    assert "refused: shapelets[0].xy must be finite in float32" in out.stdout, out.stderr[-2000:]


# ------------------------------------------------------------------ the command line
def _cli(capsys, *argv):
    """Run the CLI in-process: (exit status, stderr lines)."""
    try:
        status = cli.main(list(argv))
    except SystemExit as e:  # argparse's usage errors
        status = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert not any("Traceback" in line for line in err), err
    return status, err


def test_cli_errors_are_one_line_naming_what_was_wrong(tmp_path, capsys):
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    cases = [
        (("map", "--out", str(a_file)), "--out", 2),
        (("map", "--out", str(a_file / "below")), "--out", 2),
        (("map", "--arena", str(tmp_path), "--out", str(tmp_path / "o")), "is a folder", 2),
        (("sweep", "--seeds", "0,1", "--out", str(a_file)), "--out", 2),
        (("sensing-report", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")), "--data", 2),
        (("physics-dataset", "--kind", "radial", "--out", str(a_file)), "--out", 2),
        (("arena", "--random", "--out", str(a_file / "arena.json")), "--out", 2),
        (("map", "--sizes", "6x4,big", "--out", str(tmp_path / "o")), "--sizes", 2),
        (("map", "--sizes", "6x4,0x4", "--out", str(tmp_path / "o")), "table_sizes: sizes must be finite and positive", 2),
        (("arena", "--paper", "--sizes", "6x4,8x5", "--out", str(tmp_path / "a.json")), "--sizes", 2),
    ]
    for argv, needle, want in cases:
        status, err = _cli(capsys, *argv)
        assert status == want and len(err) == 1 and needle in err[0], (argv, status, err)
    # argparse owns usage errors: exit 2, its usage block and one error line.
    status, err = _cli(capsys, "map", "--seed", str(2**64), "--out", str(tmp_path / "o"))
    assert status == 2 and err[0].startswith("usage:") and "argument --seed: must lie in" in err[-1]


def test_broken_datasets_are_named_not_tracebacks(tmp_path, capsys):
    from tactile_bb.sim.datasets import load_dataset, save_dataset

    data = {"counts": np.zeros((3, 4, 2)), "metadata": {"kind": "radial"}}
    save_dataset(data, tmp_path / "good", "radial")
    np.testing.assert_array_equal(load_dataset(tmp_path / "good" / "radial.npz")["counts"], data["counts"])
    broken = tmp_path / "broken"
    save_dataset(data, broken, "radial")
    raw = (broken / "radial.npz").read_bytes()
    (broken / "radial.npz").write_bytes(raw[: len(raw) // 2])  # truncated
    save_dataset({"t": np.zeros(3), "metadata": {}}, tmp_path / "nocounts", "radial")
    save_dataset(data, tmp_path / "nometa", "radial")
    (tmp_path / "nometa" / "radial.json").unlink()
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "radial.npz").write_bytes(b"")
    for folder, needle in (("broken", "not a readable"), ("nocounts", "no array 'counts'"),
                           ("nometa", "no metadata"), ("empty", "not a readable")):
        with pytest.raises(ValueError, match=needle):
            load_dataset(tmp_path / folder / "radial.npz")
        status, err = _cli(capsys, "sensing-report", "--data", str(tmp_path / folder), "--out", str(tmp_path / "o"))
        assert status == 2 and len(err) == 1 and str(tmp_path / folder) in err[0], err


def test_work_run_beside_gives_its_result_or_raises_its_error():
    # The command line's fused map runs on a thread beside the per-pose map: its
    # result comes back, and so does its error (a bad input is still one clear line).
    from tactile_bb.compilation import Beside

    assert Beside(lambda: 42).wait() == 42

    def bad():
        raise ValueError("FusedSettings.num_chains must be positive")

    beside = Beside(bad)
    with pytest.raises(ValueError, match="num_chains"):
        beside.wait()
