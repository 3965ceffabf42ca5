"""Warm start-up: a command's wall time beyond its own work, in fresh processes.

    python benchmarks/bench_startup.py [--baseline REV] [--repeats 10]
        [--command render|quickstart]

Each repeat runs the command once in a fresh ``python -m mcrender.cli`` process for
this tree and (with ``--baseline``) for commit REV, exported with ``git archive``
into a temporary folder (``bench_ab.export_package``) and put first on
``PYTHONPATH``; the two alternate, so a change of machine load hits both alike.
Both use one compilation cache (their own entries: a program's key hashes its
sources), warmed by one run each first.

* ``render``: ``mcrender render cornell-box --spp 64`` (the issue's command); its
  own work is the render seconds it prints.
* ``quickstart``: ``mcrender run`` on the embedded quickstart, in a temporary
  folder; its own work is its harness runs' sampling time, which it does not
  print, so only the wall time is reported.

Reported per tree: the median and the minimum of the wall time, of the render
seconds and of wall minus render (the start-up: importing JAX, loading the scene and
the programs, writing the outputs, the exit), and the load average before and
after.  On a shared machine noise only adds time, so the minimum is the better
estimate of what a start costs; the median says what a user sees at that load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_ab import export_package

ROOT = Path(__file__).resolve().parents[1]


def once(tree: Path, command: str, work: Path) -> tuple[float, float | None]:
    """(wall seconds, render seconds or None) of one run of ``command``."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(tree)
    if command == "render":
        argv = ["render", "cornell-box", "--spp", "64", "-o", str(work / "c.exr")]
    else:
        argv = ["run"]
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "mcrender.cli", *argv], cwd=work,
                          env=env, capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{tree}: exit {done.returncode}\n{done.stderr[-2000:]}")
    render = None
    for line in done.stdout.splitlines():
        if "compile)" in line:  # "  0.73 s (+0.4 s compile), ..."
            render = float(line.split()[0])
    return wall, render


def summary(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    return f"median {statistics.median(values):.3f} min {min(values):.3f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", help="a commit to compare with")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--command", choices=("render", "quickstart"),
                        default="render")  # fmt: skip
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        trees = {"this": ROOT}
        if args.baseline:
            trees[args.baseline] = export_package(args.baseline, tmp / "base")
        work = tmp / "work"
        work.mkdir()
        load = os.getloadavg()[0]
        for tree in trees.values():  # warm the caches
            once(tree, args.command, work)
        runs = {name: [] for name in trees}
        for _ in range(args.repeats):
            for name, tree in trees.items():
                runs[name].append(once(tree, args.command, work))
        print(f"{args.command}, {args.repeats} alternating fresh processes, "
              f"load {load:.2f} -> {os.getloadavg()[0]:.2f}")  # fmt: skip
        for name, results in runs.items():
            walls = [w for w, _ in results]
            renders = [r for _, r in results]
            beyond = [w - r for w, r in results if r is not None]
            print(f"  {name:>10}: wall {summary(walls)}; render {summary(renders)}; "
                  f"beyond the render {summary(beyond)}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
