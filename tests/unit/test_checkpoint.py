"""Checkpoint and resume (issue 14): a run stopped at any chunk boundary, or killed
with SIGKILL at any moment, resumes to the same bits as a run never stopped; a
corrupt or mismatched checkpoint is refused, and left as it was.

In-process: the harness's session stops a run of two calls in the middle of the
second (a fake clock), stores it in a real checkpoint file, and a new session goes
on from the file.  Subprocesses: ``mcrender run`` killed with SIGKILL, then
``--resume``; ``--time-limit``, then ``--resume``; the refusals.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time

import _jobs
import numpy as np
import pytest
from test_distributed import ESTIMATOR, PARAMS, RAYS, SCENE, assert_same_bits

from mcrender import cli
from mcrender.io import checkpoint, results
from mcrender.stats import harness, moments

IDENT = checkpoint.identity("test", "config", 5, {"samples": 3000})


class _StopAfter(harness.Session):
    """A session whose deadline passes at its ``checks``-th look at the clock."""

    def __init__(self, store, checks: int):
        super().__init__(store=store, deadline=0.0)
        self.left = checks

    def _late(self) -> bool:
        self.left -= 1
        return self.left < 0


def _two_calls():
    return [harness.run(ESTIMATOR, SCENE, RAYS, PARAMS, 3000, seed=seed,
                        record_depth=3, lanes=16) for seed in (5, 6)]  # fmt: skip


def test_a_run_stopped_between_chunks_resumes_to_the_same_bits(tmp_path):
    whole = _two_calls()
    file = tmp_path / "c.npz"
    store = checkpoint.Store(file, IDENT, resume=False)
    # the clock is read at the start of a call and after each chunk but its last:
    # T times in call 0 (T chunks), then stopped after 3 chunks of call 1
    qb, sc, _, _ = harness.grid(2, 3000, lanes=16)
    chunks = len(harness._tasks(2, 3000, qb, sc, SCENE, RAYS, 0, PARAMS))
    with harness.session(_StopAfter(store, chunks + 3)), pytest.raises(
        harness.Stopped
    ) as stop:  # fmt: skip
        _two_calls()
    assert chunks == 8 and 0 < stop.value.samples < stop.value.total
    _, manifest = checkpoint.from_bytes(file.read_bytes())
    assert manifest["state"]["current"]["done"] == 3
    assert len(manifest["state"]["calls"]) == 1
    resumed = checkpoint.Store(file, IDENT, resume=True)
    with harness.session(harness.Session(store=resumed)):
        again = _two_calls()
    for a, b in zip(whole, again, strict=True):
        assert_same_bits(a, b)


def test_a_mismatched_or_corrupt_checkpoint_is_refused_and_kept(tmp_path):
    file = tmp_path / "c.npz"
    checkpoint.Store(file, IDENT, resume=False).save({"calls": [], "current": None}, {})
    blob = file.read_bytes()
    other = checkpoint.identity("test", "config", 6, {"samples": 3000})
    with pytest.raises(checkpoint.CheckpointError, match="another run .*seed"):
        checkpoint.Store(file, other, resume=True).load()
    with pytest.raises(checkpoint.CheckpointError, match="already|interrupted"):
        checkpoint.Store(file, IDENT, resume=False).check_fresh()
    assert file.read_bytes() == blob
    file.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.Store(file, IDENT, resume=True).load()
    assert file.read_bytes() == blob[: len(blob) // 2]
    # a manifest that is JSON but not a checkpoint's: a list, nested too deeply, or
    # with a state that is not a table (tracebacks before)
    not_a_table = {"format": checkpoint.FORMAT, "state": [], "identity": {}}
    for manifest in ([1, 2], "[" * 100_000 + "]" * 100_000, not_a_table):
        text = manifest if isinstance(manifest, str) else json.dumps(manifest)
        np.savez(file, manifest=np.frombuffer(text.encode(), np.uint8))
        with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
            checkpoint.Store(file, IDENT, resume=True).load()
    # a stored call of another run (another scene, seed or plan): refused
    store = checkpoint.Store(file, IDENT, resume=False)
    file.unlink()
    with harness.session(harness.Session(store=store, every=0)):
        harness.run(ESTIMATOR, SCENE, RAYS, PARAMS, 500, seed=5, lanes=64)
    resumed = checkpoint.Store(file, IDENT, resume=True)
    with harness.session(harness.Session(store=resumed)), pytest.raises(
        harness.CheckpointMismatch, match="not of this run"
    ):  # fmt: skip
        harness.run(ESTIMATOR, SCENE, RAYS, PARAMS, 500, seed=6, lanes=64)


def _edit(arrays, name, where, value):
    """``arrays[name]`` with one value changed."""
    array = np.array(arrays[name], np.float64)
    array[where] = value
    arrays[name] = array


def test_moments_of_nan_or_infinite_samples_are_taken_as_they_are():
    """The value checks of a stored state hold for any samples: an estimator whose
    samples are NaN or infinite stores moments that are not refused."""
    for bad in (np.nan, np.inf, -np.inf):
        x = np.array([[1.0, 2.0, bad, 0.5], [1.0, 2.0, 3.0, 0.5]]).T  # two queries
        m = moments.from_samples_host(x, axis=0)
        count = harness._check_moments(np.stack([np.asarray(f) for f in m]), "m")
        np.testing.assert_array_equal(count, [4, 4])
    empty = moments.empty((3,))

    def fields(m):
        return np.stack([np.asarray(f, np.float64) for f in m])

    np.testing.assert_array_equal(harness._check_moments(fields(empty), "e"), 0)
    with pytest.raises(ValueError, match="no samples"):
        harness._check_moments(fields(empty._replace(mean=np.ones(3))), "e")


def test_a_damaged_state_of_this_run_is_refused_not_merged(tmp_path):
    """A checkpoint of this very run (its identity and fingerprint match) whose
    state was damaged or edited: chunks done beyond the grid or negative, a merge
    state that no count of chunks gives, arrays missing or of other shapes, values
    that no samples give (NaN or fractional counts, a mean outside [min, max], a
    negative m2, parts of a query with other counts, a roulette count beyond the
    walks).  Each is
    refused (CheckpointMismatch, exit 2) before any work; before, some gave
    tracebacks and ``done`` beyond the grid wrote results of a part of the run as if
    complete."""
    file = tmp_path / "c.npz"
    # a first run stopped after three of its eight chunks: the state to damage
    first = harness.Session(store=checkpoint.Store(file, IDENT, resume=False), every=0)
    merged = []

    def stop_after_three(samples):
        merged.append(samples)
        if len(merged) == 3:
            first.deadline = 0.0

    with harness.session(first), pytest.raises(harness.Stopped):
        harness.run(ESTIMATOR, SCENE, RAYS, PARAMS, 4000, seed=5, lanes=64, chunk=500,
                    on_chunk=stop_after_three)  # fmt: skip
    arrays, manifest = checkpoint.from_bytes(file.read_bytes())
    good = dict(arrays, manifest=manifest)
    assert manifest["state"]["current"]["done"] == 3

    def resume(edit_meta=None, edit_arrays=None):
        meta2 = json.loads(json.dumps(good["manifest"]))
        arrays2 = {k: v for k, v in good.items() if k != "manifest"}
        if edit_meta:
            edit_meta(meta2["state"])
        if edit_arrays:
            edit_arrays(arrays2)
        file.write_bytes(checkpoint.to_bytes(arrays2, meta2))
        resumed = checkpoint.Store(file, IDENT, resume=True)
        with harness.session(harness.Session(store=resumed, every=0)):
            return harness.run(ESTIMATOR, SCENE, RAYS, PARAMS, 4000, seed=5, lanes=64,
                               chunk=500)  # fmt: skip

    assert resume().n == 4000  # the stored state as it is resumes
    keys = sorted(k for k in good if k.startswith("current.b0.0."))
    assert keys, "the first run stored no chunk"
    cases = [
        (lambda m: m["current"].update(done=10**9), None, "chunks done of"),
        (lambda m: m["current"].update(done=-1), None, "chunks done of"),
        (lambda m: m["current"].update(seconds="x"), None, "seconds"),
        (lambda m: m.update(current="x"), None, "damaged"),
        (None, lambda a: a.update({"current.b0.0.level": np.asarray(7)}), "merge"),
        (None, lambda a: a.pop("current.b0.0.0"), "KeyError"),
        (None, lambda a: a.update({"current.b0.0.0": np.zeros((7, 3))}), "damaged"),
        (None, lambda a: a.update({"current.busy": np.zeros((2, 2))}), "occupancies"),
        # well-formed arrays with values that no samples give
        (None, lambda a: _edit(a, "current.b0.0.0", (0, 0, 0), np.nan), "whole"),
        (None, lambda a: _edit(a, "current.b0.0.0", (0, 0, 2), 2.5), "whole"),
        (None, lambda a: _edit(a, "current.b0.0.0", (0, 0, 1), 1.0), "unlike"),
        (None, lambda a: _edit(a, "current.b0.0.2", (0, 0), 1.0), "unlike"),
        (None, lambda a: _edit(a, "current.b0.0.0", (1, 0, 3), np.nan), "no finite"),
        (None, lambda a: _edit(a, "current.b0.0.0", (1, 0, 3), 1e30), "no finite"),
        (None, lambda a: _edit(a, "current.b0.0.0", (2, 0, 3), -1.0), "no finite"),
        (None, lambda a: _edit(a, "current.b0.0.1", (4, 0, 0), np.inf), "no finite"),
        (None, lambda a: _edit(a, "current.b0.0.rr", (0,), -1.0), "roulette"),
        (None, lambda a: _edit(a, "current.b0.0.rr", (0,), 1e9), "roulette"),
    ]
    for edit_meta, edit_arrays, words in cases:
        with pytest.raises(harness.CheckpointMismatch, match=words):
            resume(edit_meta, edit_arrays)


def test_sigkill_then_resume_gives_the_same_results(tmp_path):
    samples = 4_000_000  # 8 chunks, the programs of the other jobs
    base = _jobs.baseline(samples)
    out = tmp_path / "out"
    saved = checkpoint.checkpoint_path(out)
    argv = ["run", _jobs.config(tmp_path), "--samples", samples, "--out", out, "-q"]
    job = subprocess.Popen(_jobs.command(*argv, "--checkpoint-every", 0),
                           env=_jobs.env(), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + _jobs.TIMEOUT
        while not saved.exists() and job.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        job.send_signal(signal.SIGKILL)
        job.wait(timeout=30)
    finally:
        if job.poll() is None:
            job.kill()
    assert job.returncode == -signal.SIGKILL, "the run ended before it was killed"
    assert saved.exists() and not out.exists()
    done = _jobs.mcrender(*argv, "--resume")
    assert done.returncode == 0, done.stderr
    assert _jobs.rows(out / "results.csv") == base
    assert not saved.exists()


def test_time_limit_then_resume_and_the_refusals(tmp_path):
    out = tmp_path / "out"
    saved = checkpoint.checkpoint_path(out)
    argv = ["run", _jobs.config(tmp_path), "--out", out, "-q"]
    stopped = _jobs.mcrender(*argv, "--time-limit", 0)
    assert stopped.returncode == cli.EXIT_INCOMPLETE, stopped.stderr
    assert "--resume" in stopped.stderr and not out.exists()
    _, manifest = checkpoint.from_bytes(saved.read_bytes())
    assert manifest["samples_in_current_call"] == 0
    blob = saved.read_bytes()
    for extra, message in ((["--resume", "--seed", "2"], "another run"),
                           ([], "--resume")):  # fmt: skip
        refused = _jobs.mcrender(*argv, *extra)
        assert refused.returncode == cli.EXIT_BAD_INPUT
        assert message in refused.stderr and "Traceback" not in refused.stderr
        assert saved.read_bytes() == blob and not out.exists()
    done = _jobs.mcrender(*argv, "--resume")
    assert done.returncode == 0, done.stderr
    assert _jobs.rows(out / "results.csv") == _jobs.baseline()
    assert not saved.exists()


def test_time_limit_writes_partial_results_then_resume_replaces_them(
    tmp_path, monkeypatch, capsys
):
    """Two rows of several chunks each, stopped after the first chunk of the second
    row (the clock is read at the start of a call and after each chunk but its
    last): the first row is complete, the second holds one chunk of samples, the
    metadata says partial; ``--resume`` then writes the results of a run never
    stopped."""
    _, per_chunk, _, _ = harness.grid(1, 300000)
    chunks = -(-300000 // per_chunk)
    assert chunks >= 2
    text = _jobs.CONFIG.replace("q = [0.3]", "q = [0.3, 0.6]")
    conf = tmp_path / "two.toml"
    conf.write_text(text)
    whole = _jobs.mcrender("run", conf, "--out", tmp_path / "whole", "-q")
    assert whole.returncode == 0, whole.stderr
    out = tmp_path / "out"
    checks = iter(range(100))
    # row 0: looks 0 .. chunks - 1; row 1: look chunks, then one after its first chunk
    monkeypatch.setattr(harness.Session, "_late",
                        lambda self: next(checks) >= chunks + 1)  # fmt: skip
    status = cli.main(["run", str(conf), "--out", str(out), "-q",
                       "--time-limit", "1000"])  # fmt: skip
    monkeypatch.undo()
    captured = capsys.readouterr()
    assert status == cli.EXIT_INCOMPLETE, captured.err
    assert "--resume" in captured.err and "partial" in captured.err
    assert "PARTIAL" in captured.out
    rows = _jobs.rows(out / "results.csv")
    assert [int(r["n"]) for r in rows] == [300000, per_chunk]
    assert rows[0] == _jobs.rows(tmp_path / "whole" / "results.csv")[0]
    assert rows[1]["verdict"].startswith(f"PARTIAL ({per_chunk} of 300000 samples")
    meta = results.read_json(out / "results.json")["metadata"]
    assert meta["partial"] is True and meta["rows_total"] == 2
    assert [r["samples_asked"] for r in meta["rows_held"]] == [300000, 300000]
    assert [r["samples"] for r in meta["rows_held"]] == [300000, per_chunk]
    saved = checkpoint.checkpoint_path(out)
    assert saved.exists()
    done = _jobs.mcrender("run", conf, "--out", out, "-q", "--resume")
    assert done.returncode == 0, done.stderr
    assert _jobs.rows(out / "results.csv") == _jobs.rows(
        tmp_path / "whole" / "results.csv"
    )
    assert "partial" not in results.read_json(out / "results.json")["metadata"]
    assert not saved.exists()
