"""A/B in one process: this tree's mcrender against another commit's.

    python benchmarks/bench_ab.py --baseline 8871a17 [--repeats 7] [--furnace N]
        [--cornell SIZE --spp S]

The baseline commit is exported with ``git archive`` into a temporary folder and
imported as the package ``mcrender_base`` (its imports rewritten), beside this tree's
``mcrender``.  Two workloads, each run by both, interleaved repeat by repeat (so a
change of machine load hits both alike), after a warm-up run that compiles:

* furnace: the path estimator, cosine sampling, constant roulette q = 0.2, through
  ``harness.run`` (vertices per second);
* Cornell box: ``render`` at SIZE², S spp, NEE, throughput roulette from depth 5
  (paths per second).

Reported: the median time of each side, the median of the per-repeat ratios
(this / baseline, > 1 is faster), the load average, and whether both sides give the
same estimate to the bit (they must, where a refactoring changes no arithmetic).
"""

from __future__ import annotations

import argparse
import importlib
import io
import os
import re
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def export_package(rev: str, folder: Path) -> Path:
    """The ``mcrender`` package of commit ``rev``, extracted under ``folder``
    (returned: put it first on the path to import that commit's package)."""
    data = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", rev, "mcrender"],
        capture_output=True, check=True,
    ).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(folder, filter="data")
    return folder


def import_baseline(rev: str, folder: Path):
    """The package of commit ``rev`` as ``mcrender_base``."""
    export_package(rev, folder)
    (folder / "mcrender").rename(folder / "mcrender_base")
    name = re.compile(r"\bmcrender\b(?!_)")  # imports, resources.files("mcrender")
    for path in (folder / "mcrender_base").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        path.write_text(name.sub("mcrender_base", text), encoding="utf-8")
    sys.path.insert(0, str(folder))
    return importlib.import_module("mcrender_base")


def workloads(pkg, args):
    """(name, unit, run() -> (seconds, estimate, count)) of one package."""
    name = pkg.__name__
    termination = importlib.import_module(f"{name}.termination")
    path = importlib.import_module(f"{name}.estimators.path")
    analytic = importlib.import_module(f"{name}.scenes.analytic")
    harness = importlib.import_module(f"{name}.stats.harness")
    mesh = importlib.import_module(f"{name}.scenes.mesh")
    render = importlib.import_module(f"{name}.render").render
    types = importlib.import_module(f"{name}.types")

    scene = analytic.furnace_sphere(1.0, 0.8)
    ray = types.Ray(np.zeros(3, np.float32), np.array([0, 0, 1], np.float32))
    est = path.build(path.PathOptions())
    params = path.PathParams(termination.RussianRoulette(0.2))

    def furnace():
        start = time.perf_counter()
        r = harness.run(est, scene, ray, params, args.furnace, seed=1)
        seconds = time.perf_counter() - start
        vertices = args.furnace * (float(r.path_length.mean[0]) + 1.0)
        return seconds, np.asarray(r.estimate.mean), vertices

    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(args.cornell, args.cornell)
    nee = path.build(path.PathOptions(nee=True))
    tp = path.PathParams(termination.ThroughputRoulette(5, 0.95))

    def cornell():
        image = render(nee, loaded.scene, cam, tp, args.spp, seed=2)
        return image.seconds, np.asarray(image.rgb), args.cornell**2 * args.spp

    return [("furnace", "M vertices/s", furnace), ("cornell", "M paths/s", cornell)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="git commit to compare to")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--furnace", type=int, default=1 << 20, help="paths")
    parser.add_argument("--cornell", type=int, default=128, help="image size")
    parser.add_argument("--spp", type=int, default=64)
    args = parser.parse_args(argv)
    import mcrender

    with tempfile.TemporaryDirectory() as tmp:
        base = import_baseline(args.baseline, Path(tmp))
        sides = {"this": workloads(mcrender, args), "base": workloads(base, args)}
        print(f"A/B: this tree against {args.baseline}, {args.repeats} repeats, "
              f"load {os.getloadavg()[0]:.2f}")  # fmt: skip
        for i, (name, unit, _) in enumerate(sides["this"]):
            runs = {side: sides[side][i][2] for side in sides}
            first = {side: run() for side, run in runs.items()}  # warm-up: compiles
            same = np.array_equal(first["this"][1], first["base"][1])
            times = {side: [] for side in sides}
            for _ in range(args.repeats):
                for side, run in runs.items():
                    times[side].append(run()[0])
            count = first["this"][2]
            ratios = [b / t for t, b in zip(times["this"], times["base"], strict=True)]
            med = {side: statistics.median(v) for side, v in times.items()}
            print(
                f"{name}: this {count / med['this'] / 1e6:.3f} {unit}, baseline "
                f"{count / med['base'] / 1e6:.3f}; ratio this/baseline (median of "
                f"per-repeat) {statistics.median(ratios):.3f} "
                f"[{min(ratios):.3f}, {max(ratios):.3f}]; same estimate to the "
                f"bit: {same}"
            )
        print(f"load after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
