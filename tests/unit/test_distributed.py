"""Distributed runs (issue 14): the same bits for any number of threads, devices and
processes.

In-process: the chunk grid is a fixed function of the run, and a run on 1 or 2
worker threads merges to the same bits.  Subprocesses, over loopback: ``mcrender
run`` on 2 processes, and on 2 CPU devices in one process, writes the results.csv
of 1 process (timing columns aside); ``mcrender render`` on 2 processes of 2
devices each writes the EXR pixels of 1; a worker killed with SIGKILL fails the
job at once, nothing written.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import _jobs
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import termination
from mcrender.estimators import path
from mcrender.io import exr
from mcrender.scenes.analytic import cap_sphere
from mcrender.stats import harness
from mcrender.types import Ray

SCENE = cap_sphere(albedo=0.5, area_fraction=0.3)
RAYS = Ray(jnp.zeros((2, 3)), jnp.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]))
ESTIMATOR = path.build(path.PathOptions(direction_sampling="cosine", nee=True))
PARAMS = path.PathParams(termination.RussianRoulette(q=0.3, start_depth=2))


def _run(workers: int, monkeypatch):
    monkeypatch.setattr(harness, "_workers", lambda: workers)
    return harness.run(ESTIMATOR, SCENE, RAYS, PARAMS, 3000, seed=5,
                       record_depth=3, lanes=64)  # fmt: skip


def assert_same_bits(a: harness.RunResult, b: harness.RunResult) -> None:
    for name in ("estimate", "per_bounce", "rays", "path_length"):
        for x, y in zip(getattr(a, name), getattr(b, name), strict=True):
            np.testing.assert_array_equal(x, y, err_msg=name)
    np.testing.assert_array_equal(a.terminated_by_rr, b.terminated_by_rr)
    assert a.n == b.n and a.lane_occupancy == b.lane_occupancy


def test_the_grid_is_a_function_of_the_run_only(monkeypatch):
    plans = set()
    for workers in (1, 2, 8):
        monkeypatch.setattr(harness, "_workers", lambda w=workers: w)
        plans.add(harness.grid(2, 3000, lanes=64))
    assert len(plans) == 1
    qb, sc, _, _ = plans.pop()
    assert -(-2 // qb) * -(-3000 // sc) >= 2  # split towards GRID chunks


def test_one_and_two_worker_threads_merge_to_the_same_bits(monkeypatch):
    assert_same_bits(_run(1, monkeypatch), _run(2, monkeypatch))


def test_the_merge_tree_is_fixed_and_its_state_is_data():
    """Folding chunks one by one, or restoring the fold from its arrays halfway,
    gives the same bits."""
    rng = np.random.default_rng(0)
    from mcrender.stats import moments as mom

    def part():
        x = rng.exponential(size=(50, 2, 1))
        m = mom.to_host(mom.from_samples(x, axis=0))
        return (m, m, mom.Moments(*(f[:, 0] for f in m)),
                mom.Moments(*(f[:, 0] for f in m)), np.ones(2))  # fmt: skip

    parts = [part() for _ in range(11)]
    whole = harness._Fold(1)
    for p in parts:
        whole.add(0, p)
    half = harness._Fold(1)
    for p in parts[:6]:
        half.add(0, p)
    half = harness._Fold.from_arrays(1, half.arrays("x."), "x.")
    for p in parts[6:]:
        half.add(0, p)
    for a, b in zip(whole.result(0)[:4], half.result(0)[:4], strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_two_processes_and_two_devices_write_the_results_of_one(tmp_path):
    cfg = _jobs.config(tmp_path)
    base = _jobs.baseline()
    procs = _jobs.mcrender("run", cfg, "--out", tmp_path / "p2", "-q",
                           "--processes", 2)  # fmt: skip
    assert procs.returncode == 0, procs.stderr
    assert _jobs.rows(tmp_path / "p2" / "results.csv") == base
    devices = _jobs.mcrender("run", cfg, "--out", tmp_path / "d2", "-q",
                             JAX_NUM_CPU_DEVICES="2")  # fmt: skip
    assert devices.returncode == 0, devices.stderr
    assert _jobs.rows(tmp_path / "d2" / "results.csv") == base
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d2", "job.toml", "p2"]


def test_render_on_two_processes_of_two_devices_writes_the_pixels_of_one(tmp_path):
    argv = ["render", "cornell-box", "--spp", 16, "--width", 8, "--height", 8, "-q"]
    one = _jobs.mcrender(*argv, "-o", tmp_path / "one.exr")
    assert one.returncode == 0, one.stderr
    four = _jobs.mcrender(*argv, "-o", tmp_path / "four.exr", "--processes", 2,
                          JAX_NUM_CPU_DEVICES="2")  # fmt: skip
    assert four.returncode == 0, four.stderr
    a, b = exr.read_exr(tmp_path / "one.exr"), exr.read_exr(tmp_path / "four.exr")
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.stderr, b.stderr)
    assert sorted(a.channels) == sorted(b.channels)
    for name in a.channels:
        np.testing.assert_array_equal(a.channels[name], b.channels[name])


def _worker_pids(marker: str) -> dict[int, int]:
    """process id -> pid of the workers whose command line holds ``marker``."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [w.decode(errors="replace") for w in argv]
        if marker in words and "--process-id" in words:
            out[int(words[words.index("--process-id") + 1])] = int(entry.name)
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds workers in /proc")
def _long_job_on_two_workers(tmp_path, out, pipe):
    """A long ``run --processes 2`` and its workers' pids, once both have started."""
    job = subprocess.Popen(
        _jobs.command("run", _jobs.config(tmp_path), "--samples", 200_000_000,
                      "--out", out, "-q", "--processes", 2),
        env=_jobs.env(), stdout=pipe, stderr=pipe, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    pids = {}
    while len(pids) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
        pids = _worker_pids(str(out))
    if len(pids) < 2:
        job.kill()
    assert len(pids) == 2, "the workers did not start"
    return job, pids


def test_a_killed_worker_fails_the_job_at_once(tmp_path):
    out = tmp_path / "out"
    job, pids = _long_job_on_two_workers(tmp_path, out, subprocess.PIPE)
    try:
        time.sleep(3)  # into the run
        killed = time.monotonic()
        os.kill(pids[1], signal.SIGKILL)
        _, err = job.communicate(timeout=30)
        assert time.monotonic() - killed < 15
    finally:
        if job.poll() is None:
            job.kill()
    assert job.returncode != 0
    assert "worker 1 of 2 was killed by SIGKILL" in err and "nothing was written" in err
    assert not out.exists()
    assert not any(_worker_pids(str(out)))


def test_workers_do_not_outlive_a_killed_launcher(tmp_path):
    """SIGKILL of the ``--processes`` launcher (a test's timeout, a user's kill -9)
    takes its workers with it: none is left waiting for the others forever."""
    out = tmp_path / "out"
    job, _ = _long_job_on_two_workers(tmp_path, out, subprocess.DEVNULL)
    try:
        job.kill()
        job.wait(timeout=10)
        deadline = time.monotonic() + 15
        while _worker_pids(str(out)) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = _worker_pids(str(out))
    finally:
        for pid in _worker_pids(str(out)).values():
            os.kill(pid, signal.SIGKILL)
    assert not left, f"workers {sorted(left)} outlived their launcher"
    assert not out.exists()
