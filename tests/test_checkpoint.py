"""Checkpoints: a fused map stopped after a round resumes to the uninterrupted run's
state bit for bit, and a checkpoint that cannot be resumed is named, never used."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax.numpy as jnp
import numpy as np
import pytest

import tactile_bb.mapping.fused as fused_mapping
import tactile_bb.mapping.stopping as stopping
from tactile_bb.checkpoint import Checkpoint, CheckpointError, digest_of
from tactile_bb.cli import main
from tactile_bb.files import strict_json
from tactile_bb.inference.blackboard import MOVES
from tactile_bb.mapping.fused import FusedSettings, run_fused_mapping
from tactile_bb.mapping.stages import without_timings
from tactile_bb.sim.arena import random_arena

ARENA = random_arena(1, 2, width=20, height=20)
# Three rounds whatever the chains do, on 16 poses: the run's shapes stay small.
SETTINGS = FusedSettings.fast(grid=(2, 2, 4), num_samples=20, thin=10, min_rounds=3, max_rounds=3)


class Stopped(Exception):
    pass


def _stopped_after(fn, calls: int):
    """``fn``, raising ``Stopped`` at call ``calls + 1``, as a kill would after ``calls``
    pieces of work were saved."""
    done = []

    def stopping(*args, **kwargs):
        if len(done) == calls:
            raise Stopped
        done.append(1)
        return fn(*args, **kwargs)

    return stopping


def _scores(result):
    """The map and its scores as strict JSON text (NaN, for a score with no match, as null)."""
    return json.dumps(strict_json([result.tables, without_timings(result.metrics)]), sort_keys=True)


def test_a_run_stopped_after_a_round_resumes_bit_identically(tmp_path, monkeypatch):
    whole = run_fused_mapping(ARENA, "realistic", 0, SETTINGS, checkpoint=tmp_path / "whole")
    sample = fused_mapping._sample
    monkeypatch.setattr(fused_mapping, "_sample", _stopped_after(sample, 2))  # in the third round
    with pytest.raises(Stopped):
        run_fused_mapping(ARENA, "realistic", 0, SETTINGS, checkpoint=tmp_path / "cut")
    assert json.loads((tmp_path / "cut" / "fused.json").read_text())["progress"] == 2
    monkeypatch.setattr(fused_mapping, "_sample", sample)
    resumed = run_fused_mapping(ARENA, "realistic", 0, SETTINGS, checkpoint=tmp_path / "cut", resume=True)
    # The full final state (boards, caches, every sample and count) is the same file.
    assert sorted(p.name for p in (tmp_path / "cut").iterdir()) == ["fused.3.eqx", "fused.json"]
    assert (tmp_path / "cut" / "fused.3.eqx").read_bytes() == (tmp_path / "whole" / "fused.3.eqx").read_bytes()
    assert _scores(resumed) == _scores(whole)
    assert whole.metrics["rounds"] == 3
    # A finished run resumes to itself without sampling.
    monkeypatch.setattr(fused_mapping, "_sample", lambda *a, **k: pytest.fail("a finished run sampled again"))
    again = run_fused_mapping(ARENA, "realistic", 0, SETTINGS, checkpoint=tmp_path / "cut", resume=True)
    assert _scores(again) == _scores(whole)
    # Another seed's run refuses the checkpoint.
    with pytest.raises(CheckpointError, match="belongs to another run"):
        run_fused_mapping(ARENA, "realistic", 1, SETTINGS, checkpoint=tmp_path / "cut", resume=True)
    # So does one saved by a job of another number of processes, before any work.
    (tmp_path / "job").mkdir()
    (tmp_path / "job" / "fused-0-of-2.json").write_text("{}")
    with pytest.raises(CheckpointError, match="fused-0-of-2.json, saved by a run of another number of processes"):
        run_fused_mapping(ARENA, "realistic", 0, SETTINGS, checkpoint=tmp_path / "job", resume=True)


def test_rounds_stop_only_once_the_map_held_still(monkeypatch):
    # The count's rule passes at every reading here, so the map's check alone decides.
    monkeypatch.setattr(stopping, "count_rhat", lambda counts, burn_in: 1.0)
    monkeypatch.setattr(stopping, "round_drift", lambda counts, num_samples: 0.0)
    asked = []

    def still(samples, settings, now=None):  # held still once two rounds ran
        asked.append(samples.table_active.shape[:2])
        return samples.table_active.shape[0] >= 2 * settings.num_samples

    monkeypatch.setattr(fused_mapping, "map_held_still", still)
    summaries = []
    summarise = fused_mapping.summarise
    monkeypatch.setattr(fused_mapping, "summarise", lambda run, *a: summaries.append(run) or summarise(run, *a))
    settings = dataclasses.replace(SETTINGS, min_rounds=1)
    result = run_fused_mapping(ARENA, "realistic", 0, settings)
    # Every ladder's records after rounds 1 and 2; the summary takes the loop's reason.
    assert asked == [(20, SETTINGS.num_chains), (40, SETTINGS.num_chains)]
    assert result.metrics["rounds"] == 2 and result.metrics["stopped"] == "mixed"
    # Read again on the run's samples, the rule gives the same reason.
    assert summarise(summaries[0], settings)[1]["stopped"] == "mixed" and len(asked) == 3


def _saved(tmp_path):
    tree = {"a": jnp.arange(6.0).reshape(2, 3), "b": jnp.array([True, False])}
    checkpoint = Checkpoint(tmp_path, "run", digest_of({"seed": 0}, tree["a"]))
    arrays = checkpoint.save(tree, 4)
    return checkpoint, arrays, tree


def test_a_checkpoint_round_trips_and_keeps_only_its_latest_arrays(tmp_path):
    checkpoint, arrays, tree = _saved(tmp_path)
    checkpoint.save(tree, 5)
    assert not arrays.exists() and (tmp_path / "run.5.eqx").exists()
    like = {"a": jnp.zeros((2, 3)), "b": jnp.zeros(2, bool)}
    loaded, progress = checkpoint.load(like)
    assert progress == 5
    np.testing.assert_array_equal(loaded["a"], tree["a"])
    np.testing.assert_array_equal(loaded["b"], tree["b"])
    assert Checkpoint(tmp_path / "none", "run", checkpoint.digest).load(like) is None
    # A run that grows gives its shapes as a function of the progress; a misfit is named.
    grown = checkpoint.load(lambda progress: {"a": jnp.zeros((progress - 3, 3)), "b": jnp.zeros(2, bool)})
    np.testing.assert_array_equal(grown[0]["a"], tree["a"])
    with pytest.raises(CheckpointError, match="do not fit"):
        checkpoint.load({"a": jnp.zeros((1, 3)), "b": jnp.zeros(2, bool)})
    assert digest_of({"seed": 0}, tree["a"]) != digest_of({"seed": 0}, tree["a"] + 1e-12)


@pytest.mark.parametrize("damage", ["flipped byte", "truncated", "missing arrays", "bad record", "other run"])
def test_a_damaged_checkpoint_is_named_and_never_used(tmp_path, damage):
    checkpoint, arrays, tree = _saved(tmp_path)
    like = {"a": jnp.zeros((2, 3)), "b": jnp.zeros(2, bool)}
    data = arrays.read_bytes()
    if damage == "flipped byte":
        arrays.write_bytes(data[:-3] + bytes([data[-3] ^ 1]) + data[-2:])
        match = "corrupt or partial"
    elif damage == "truncated":
        arrays.write_bytes(data[: len(data) // 2])
        match = "corrupt or partial"
    elif damage == "missing arrays":
        arrays.unlink()
        match = "missing"
    elif damage == "bad record":
        checkpoint.record.write_text('{"digest": ')
        match = "unreadable"
    else:
        checkpoint = Checkpoint(tmp_path, "run", digest_of({"seed": 1}, tree["a"]))
        match = "belongs to another run"
    with pytest.raises(CheckpointError, match=match) as err:
        checkpoint.load(like)
    assert str(tmp_path) in str(err.value)


def test_resume_needs_the_fused_mode(tmp_path, capsys):
    assert main(["map", "--mode", "paper", "--resume", "--out", str(tmp_path)]) == 2
    assert "--resume" in capsys.readouterr().err


_KILLED_MAP = """
    import sys
    from tactile_bb.cli import main
    sys.exit(main(["map", "--arena", sys.argv[1], "--noise", "realistic", "--out", sys.argv[2]] + sys.argv[3:]))
"""


def _start(code: str, log_path, *args):
    """``python -c code *args`` with its output to ``log_path`` (a full pipe would stall
    the child): ``(process, log)``."""
    log = open(log_path, "w+")
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
                            stdout=log, stderr=subprocess.STDOUT, text=True)
    return proc, log


def _finish(proc, log) -> str:
    """Wait for a process of ``_start``; its output, which must follow exit status 0."""
    code = proc.wait()
    log.seek(0)
    text = log.read()
    log.close()
    assert code == 0, text[-3000:]
    return text


def _kill_once(proc, log, saved) -> None:
    """SIGKILL ``proc`` as soon as ``saved()`` says a checkpoint is on disk, while it still runs."""
    while proc.poll() is None and not saved():
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    log.close()


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_the_command_line_killed_mid_chain_resumes_to_the_same_map(tmp_path):
    """SIGKILL once the first round's checkpoint is written, then ``--resume``: the
    map and its scores are those of a run never killed."""
    arena = tmp_path / "arena.json"
    arena.write_text(json.dumps(ARENA.to_json()))

    def cli(out, *extra):
        return _start(_KILLED_MAP, tmp_path / f"{out.name}{'-resumed' if extra else ''}.log", arena, out, *extra)

    _finish(*cli(tmp_path / "whole"))
    _kill_once(*cli(tmp_path / "cut"), (tmp_path / "cut" / "checkpoint" / "fused.json").exists)
    out = _finish(*cli(tmp_path / "cut", "--resume"))
    assert "resuming the fused map" in out
    for name in ("map.json", "metrics.json"):
        whole_json, cut_json = (without_timings(json.loads((tmp_path / run / name).read_text())) for run in ("whole", "cut"))
        # Named, so that a new timing field missing from TIMING_FIELDS is seen as one.
        differing = sorted(k for k in whole_json.keys() | cut_json.keys() if whole_json.get(k) != cut_json.get(k))
        assert not differing, (name, differing)


# The checkpoints' tests run the tempering driver under the leg moves alone: what they
# check (segments, saves, resumes) is the driver's, and the program compiles in about
# half the time of all six moves' (5.5 s against 10.5 s in XLA, a fresh process each).
LEG_MOVES = tuple(0.5 if name in ("leg_birth_death", "leg_walk") else 0.0 for name in MOVES)

_KILLED_TEMPERING = """
    import hashlib, sys
    import jax
    jax.config.update("jax_enable_x64", True)  # as the suite runs: the next test loads what this compiles
    import numpy as np
    import tactile_bb as tbb
    from tactile_bb.inference import Problem, SamplerConfig, geometric_ladder, parallel_tempering
    from tactile_bb.models.synthetic import random_scene

    board, shapelets = random_scene(np.random.default_rng(3), num_tables=1, num_orphans=1, max_tables=4, max_legs=16)
    problem = Problem.around(tbb.ModelParams.paper(), shapelets)
    run = parallel_tempering(jax.random.key(5), problem, board, geometric_ladder(3, 0.3), 2, 6000, swap_every=5,
                             config=SamplerConfig(move_probs=%r), checkpoint=sys.argv[1], checkpoint_every=30,
                             resume=sys.argv[2:] == ["--resume"])
    print(hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(run))).hexdigest())
""" % (LEG_MOVES,)


@pytest.mark.timeout(600)
def test_a_tempering_process_killed_mid_chain_resumes_bit_identically(tmp_path):
    """A process killed with SIGKILL between two of its 200 checkpoints, then resumed in
    a new process: every array of the result is the uninterrupted process's, bit for
    bit. (The processes share the suite's compilation cache: one compile.)"""
    def digest(folder, *extra):
        proc, log = _start(_KILLED_TEMPERING, tmp_path / f"{folder}{'-resumed' if extra else ''}.log",
                           tmp_path / folder, *extra)
        return _finish(proc, log).strip().splitlines()[-1]

    record = tmp_path / "cut" / "tempering.json"
    whole = digest("whole")
    _kill_once(*_start(_KILLED_TEMPERING, tmp_path / "cut.log", tmp_path / "cut"),
               lambda: record.exists() and json.loads(record.read_text() or "{}").get("progress", 0) > 0)
    progress = json.loads(record.read_text())["progress"]
    assert 0 < progress < 6000, progress
    assert digest("cut", "--resume") == whole
    assert json.loads(record.read_text())["progress"] == 6000


def test_a_tempering_run_cut_between_checkpoints_resumes_bit_identically(tmp_path, monkeypatch):
    import jax

    import tactile_bb as tbb
    from tactile_bb.inference import Problem, SamplerConfig, geometric_ladder, parallel_tempering
    from tactile_bb.inference import sampler
    from tactile_bb.models.synthetic import random_scene

    board, shapelets = random_scene(np.random.default_rng(3), num_tables=1, num_orphans=1, max_tables=4, max_legs=16)
    problem = Problem.around(tbb.ModelParams.paper(), shapelets)
    run = lambda key=jax.random.key(5), **kw: parallel_tempering(key, problem, board, geometric_ladder(3, 0.3), 2, 90,
                                                                 swap_every=5, config=SamplerConfig(move_probs=LEG_MOVES),
                                                                 checkpoint_every=30, **kw)
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))
    whole = run(checkpoint=tmp_path / "whole")
    assert same(whole, run()), "checkpointing changed the run"
    segment = sampler._tempered_segment
    monkeypatch.setattr(sampler, "_tempered_segment", _stopped_after(segment, 2))  # in the third segment
    with pytest.raises(Stopped):
        run(checkpoint=tmp_path / "cut")
    monkeypatch.setattr(sampler, "_tempered_segment", segment)
    assert json.loads((tmp_path / "cut" / "tempering.json").read_text())["progress"] == 60
    assert same(run(checkpoint=tmp_path / "cut", resume=True), whole)
    with pytest.raises(CheckpointError, match="belongs to another run"):
        run(jax.random.key(6), checkpoint=tmp_path / "cut", resume=True)
    arrays = tmp_path / "cut" / "tempering.90.eqx"
    arrays.write_bytes(arrays.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt or partial"):
        run(checkpoint=tmp_path / "cut", resume=True)
    with pytest.raises(ValueError, match="resume needs a checkpoint"):
        run(resume=True)
