"""Small ``mcrender`` jobs in subprocesses, for the distributed and checkpoint tests.

Every job is a furnace config of one roulette row, run with a timeout, and its
results compared to the bit, timing columns aside.  Every sample count used here
plans the same chunk programs (4096 lanes of one query), and the jobs share a
persistent compilation cache of their own (one folder per test process, removed at
exit; the suite's processes keep theirs off, conftest.py), so only the first job
compiles on each device.
"""

from __future__ import annotations

import atexit
import csv
import functools
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from mcrender import cli

CONFIG = """
name = "job"
seed = 1
samples = 300000
record_depth = 2
alpha = 1e-4

[scene]
type = "furnace"
radius = 1.0
albedo = 0.8
emission = 1.0

[query]
origin = [0.0, 0.0, 0.0]
direction = [0.0, 0.0, 1.0]

[[estimators]]
termination = "roulette"
q = [0.3]

[plot]
kind = "mean-ci"
"""
#: Columns that are measured times (or derived from them): never compared.
TIMING = {"seconds_per_sample", "efficiency"}
TIMEOUT = 120
_CACHE = tempfile.mkdtemp(prefix="mcrender-jobs-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)


def env(**extra) -> dict:
    out = {**os.environ, "PYTHONPATH": str(Path(cli.__file__).parents[1])}
    out.pop("JAX_NUM_CPU_DEVICES", None)
    out["MCRENDER_CACHE_DIR"] = _CACHE
    out.update(extra)
    return out


def config(folder: Path) -> Path:
    path = folder / "job.toml"
    path.write_text(CONFIG)
    return path


def command(*argv) -> list[str]:
    return [sys.executable, "-m", "mcrender.cli", *map(str, argv)]


def mcrender(*argv, **extra) -> subprocess.CompletedProcess:
    """``mcrender ARGV`` in a subprocess (``extra``: environment variables)."""
    return subprocess.run(command(*argv), env=env(**extra), capture_output=True,
                          text=True, timeout=TIMEOUT)  # fmt: skip


def rows(path: Path) -> list[dict]:
    """results.csv without its timing columns."""
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING}
                for r in csv.DictReader(f)]  # fmt: skip


@functools.cache
def baseline(samples: int = 300_000) -> list[dict]:
    """results.csv of the job on one process and one device."""
    folder = Path(tempfile.mkdtemp(prefix="mcrender-baseline-"))
    done = mcrender("run", config(folder), "--samples", samples, "--out",
                    folder / "out", "-q")  # fmt: skip
    try:
        assert done.returncode == 0, done.stderr
        return rows(folder / "out" / "results.csv")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
