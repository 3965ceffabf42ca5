"""Seconds per sample of the split walk against the classic walk, in one process.

    python benchmarks/bench_split.py [--baseline REV] [--size 32] [--spp 64]
        [--repeats 3] [--scenes cornell-box,skylight-room] [--train-samples 65536]

Renders each scene (NEE) with four policies: classic throughput roulette from the
first bounce (no branch stack), the same with a branch stack that is never used
(``classic-stack``: the stack's own cost), EARS trained (4 passes), EARS untrained
(throughput roulette from a cache lookup, with a branch stack) and constant
splitting r = 1.5 truncated after 4 bounces.  With ``--baseline`` the package of
that commit (``bench_ab.import_baseline``) runs the same renders, interleaved repeat
by repeat, so a change of machine load hits both alike.  Reported per side, scene
and policy: the median render seconds per sample (compilation excluded), rays per
sample, mean pixel variance, 1/(variance x rays), the lanes' occupancy and the load
average.  EARS is normalised image-wide unless ``--per-pixel`` (a baseline from before
per-pixel normalisation then runs the same policy).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _with_stack(T, policy):  # noqa: N803
    """``policy`` declared able to split (max_factor 8): the same factors, walked
    with a branch stack that is never used."""
    split = policy.policy._replace(name="stacked", max_factor=8.0)
    return T.bind(split, policy.params)


def renders(pkg, args):
    """[(scene, policy, render() -> Image)] of one package."""
    name = pkg.__name__
    T = importlib.import_module(f"{name}.termination")  # noqa: N806
    path = importlib.import_module(f"{name}.estimators.path")
    mesh = importlib.import_module(f"{name}.scenes.mesh")
    render = importlib.import_module(f"{name}.render").render
    settings = path.PathConfig(nee=True)
    out = []
    for scene_name in args.scenes.split(","):
        loaded = mesh.load(scene_name)
        scene = loaded.scene
        cam = loaded.camera.with_resolution(args.size, args.size)
        extra = {}
        if "per_pixel" in {f.name for f in dataclasses.fields(T.EarsConfig)}:
            extra["per_pixel"] = args.per_pixel  # a baseline may predate it
        ears = T.EarsConfig(train_samples=args.train_samples, **extra)
        trained = not args.policies or "ears" in args.policies.split(",")
        policies = {
            "classic": T.ThroughputRoulette(0, 0.95),
            "ears": ears.trained(settings, scene, cam, args.seed) if trained else None,
            "ears-untrained": ears.build(scene),
            "classic-stack": _with_stack(T, T.ThroughputRoulette(0, 0.95)),
            "split-1.5-N4": T.Split(1.5, 0, 4),
        }
        for label, policy in policies.items():
            if args.policies and label not in args.policies.split(","):
                continue
            est, params = settings.build(policy)
            if args.stack:
                options = dataclasses.replace(est.options, branch_stack=args.stack)
                est = path.build(options)

            def run(est=est, params=params, scene=scene, cam=cam):
                return render(est, scene, cam, params, args.spp, seed=args.seed)

            out.append((scene_name, label, run))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=None, help="git commit to compare to")
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=15)
    parser.add_argument("--scenes", default="cornell-box,skylight-room")
    parser.add_argument("--train-samples", type=int, default=1 << 16)
    parser.add_argument("--policies", default="", help="comma-separated subset")
    parser.add_argument(
        "--per-pixel", action="store_true",
        help="EARS normalised per pixel (default: image-wide, as a baseline before "
        "per-pixel normalisation has it: the same policy on both sides)",
    )  # fmt: skip
    parser.add_argument(
        "--stack", type=int, default=0, help="branch stack (0: default)"
    )
    args = parser.parse_args(argv)
    import mcrender

    with tempfile.TemporaryDirectory() as tmp:
        sides = {"this": renders(mcrender, args)}
        if args.baseline:
            from bench_ab import import_baseline

            sides["base"] = renders(import_baseline(args.baseline, Path(tmp)), args)
        print(f"size {args.size}^2, {args.spp} spp, {args.repeats} repeats, "
              f"load {os.getloadavg()[0]:.2f}", flush=True)  # fmt: skip
        samples = args.size**2 * args.spp
        for i, (scene, label, _) in enumerate(sides["this"]):
            first = {side: rows[i][2]() for side, rows in sides.items()}  # compiles
            times = {side: [] for side in sides}
            for _ in range(args.repeats):
                for side, rows in sides.items():
                    times[side].append(rows[i][2]().seconds)
            for side in sides:
                image = first[side]
                y = image.result.per_sample_variance[:, 3]
                var = float(np.mean(y))
                sec = statistics.median(times[side]) / samples
                print(
                    f"{side:4s} {scene:14s} {label:15s} s/sample {sec:.3e} "
                    f"rays {image.rays_per_sample:.3f} variance {var:.4g} "
                    f"eff {1.0 / (var * image.rays_per_sample):.4g} "
                    f"occupancy {image.result.lane_occupancy:.2f} "
                    f"times {[round(t, 3) for t in times[side]]} "
                    f"load {os.getloadavg()[0]:.2f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
