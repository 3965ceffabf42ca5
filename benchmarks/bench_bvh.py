"""Ray casting against scene size: every primitive tested (dense) against the BVH.

Scenes: the Cornell box with tessellated objects and lights (``tessellated.SIZES``:
about 36, 1k, 10k and 100k triangles, and 10k with 64 small lights), each built with
``accel="dense"`` and ``accel="bvh"``.

``--micro``: ``triangles.intersect`` and ``triangles.occluded`` under ``vmap`` for
``--rays`` random rays from random points in the room (and segments between two
such points), ``--calls`` per timed call, the scene a jit argument (as in the
harness); compilation excluded, ``block_until_ready``, the two layouts interleaved,
medians of ``--repeats``.  Checksums of both layouts are printed (they agree).

``--render``: ``render`` of the room seen by the Cornell box's camera at
``--size``², ``--spp``, path tracer with NEE and ``ThroughputRoulette(5, 0.95)``
(as ``bench_cornell.py``); rays/s counts camera, extension and shadow rays.

    python benchmarks/bench_bvh.py --micro [--sizes 36,1k,10k,100k] [--rays 4096]
    python benchmarks/bench_bvh.py --render [--size 64] [--spp 16]
        [--dense-sizes 36,1k,10k]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.tessellated import SIZES, triangles  # noqa: E402
from mcrender import termination  # noqa: E402
from mcrender.estimators import path  # noqa: E402
from mcrender.render import render  # noqa: E402
from mcrender.scenes import mesh  # noqa: E402
from mcrender.scenes import triangles as tri_ops  # noqa: E402
from mcrender.types import Ray  # noqa: E402


def _load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def _kernels(calls: int):
    def intersect(scene, o, d):
        def body(i, acc):
            hit = jax.vmap(lambda a, b: tri_ops.intersect(scene, Ray(a, b)))(
                o + 1e-6 * i, d
            )
            return acc + hit.t.sum() + 1e-6 * hit.prim.sum()

        return jax.lax.fori_loop(0, calls, body, 0.0)

    def occluded(scene, p, q):
        def body(i, acc):
            blocked = jax.vmap(lambda a, b: tri_ops.occluded(scene, a, b))(
                p + 1e-6 * i, q
            )
            return acc + blocked.sum()

        return jax.lax.fori_loop(0, calls, body, 0)

    return jax.jit(intersect), jax.jit(occluded)


def _seconds(fn, *args) -> float:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def _scenes(sizes, accels):
    out = {}
    for name in sizes:
        v, albedo, emission = triangles(**SIZES[name])
        for accel in accels:
            start = time.perf_counter()
            scene = mesh.from_arrays(v, albedo, emission, accel=accel)
            jax.block_until_ready(scene)
            build = time.perf_counter() - start
            out[name, accel] = scene
            print(f"  {name:>10s} {accel:5s}: {len(v):7d} triangles, "
                  f"{scene.rows.shape[1]:6d} primitives, {scene.bvh.shape[0]:7d} "
                  f"BVH items, built in {build:.2f} s", flush=True)  # fmt: skip
    return out


def micro(args) -> None:
    rng = np.random.default_rng(0)
    o = rng.uniform(-0.95, 0.95, (args.rays, 3)).astype(np.float32)
    d = rng.normal(size=(args.rays, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    q = rng.uniform(-0.95, 0.95, (args.rays, 3)).astype(np.float32)
    scenes = _scenes(args.sizes.split(","), ("dense", "bvh"))
    inter, occ = _kernels(args.calls)
    for key, s in scenes.items():  # warm-up: compile; checksums
        print(f"  checksums {key}: {float(inter(s, o, d)):.6g} {int(occ(s, o, q))}")
    times = {key: ([], []) for key in scenes}
    print(_load())
    for _ in range(args.repeats):
        for key, s in scenes.items():
            if key[1] == "dense" and key[0] in args.skip_dense.split(","):
                continue
            times[key][0].append(_seconds(inter, s, o, d))
            times[key][1].append(_seconds(occ, s, o, q))
    print(f"{_load()}; {args.rays} rays x {args.calls} calls, median of "
          f"{args.repeats}, M rays/s")  # fmt: skip
    n = args.rays * args.calls
    for (name, accel), (ti, to) in times.items():
        if ti:
            mi, mo = n / statistics.median(ti) / 1e6, n / statistics.median(to) / 1e6
            print(f"  {name:>10s} {accel:5s} intersect {mi:8.3f}  occluded {mo:8.3f}")


def render_sizes(args) -> None:
    est = path.build(path.PathOptions(nee=True))
    params = path.PathParams(termination.ThroughputRoulette(5, 0.95))
    cam = mesh.load("cornell-box").camera.with_resolution(args.size, args.size)
    sizes = args.sizes.split(",")
    dense = set(args.dense_sizes.split(","))
    scenes = {k: s for k, s in _scenes(sizes, ("dense", "bvh")).items()
              if k[1] == "bvh" or k[0] in dense}  # fmt: skip
    for key, s in scenes.items():
        img = render(est, s, cam, params, args.spp, seed=1)
        print(f"  warm-up {key}: compile {img.compile_seconds:.1f} s, "
              f"mean {img.rgb.mean():.5f}", flush=True)  # fmt: skip
    rates = {key: [] for key in scenes}
    print(_load())
    for r in range(args.repeats):
        for key, s in scenes.items():
            img = render(est, s, cam, params, args.spp, seed=2 + r)
            rates[key].append((img.rays_per_second, img.paths_per_second))
    print(f"{_load()}; {args.size}x{args.size}, {args.spp} spp, median of "
          f"{args.repeats}")  # fmt: skip
    for (name, accel), rr in rates.items():
        rays = statistics.median(x for x, _ in rr) / 1e6
        paths = statistics.median(y for _, y in rr) / 1e6
        print(f"  {name:>10s} {accel:5s} {rays:8.3f} M rays/s {paths:8.3f} M paths/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--micro", action="store_true")
    ap.add_argument("--render", action="store_true")
    ap.add_argument("--sizes", default="36,1k,10k,100k")
    ap.add_argument("--skip-dense", default="100k", help="sizes not timed dense")
    ap.add_argument("--dense-sizes", default="36,1k,10k")
    ap.add_argument("--rays", type=int, default=4096)
    ap.add_argument("--calls", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=16)
    args = ap.parse_args()
    print(f"jax {jax.__version__} {jax.devices()[0].platform}, {os.cpu_count()} CPUs")
    if args.micro:
        micro(args)
    if args.render:
        render_sizes(args)


if __name__ == "__main__":
    main()
