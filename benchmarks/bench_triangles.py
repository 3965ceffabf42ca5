"""Ray-primitive tests on the Cornell box: parallelograms against triangles.

Times ``triangles.intersect`` and ``triangles.occluded`` under ``vmap`` for random rays
(and segments) inside the Cornell box, on the scene as loaded (its 36 triangles
tested as 18 parallelograms, ``tables.intersection_table``) and on the same triangles
tested one by one (``pair_quads=False``), interleaved in one process: compilation
excluded (warm-up), ``block_until_ready``, medians of ``--repeats``.

    python benchmarks/bench_triangles.py [--rays 262144] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

from mcrender.scenes import mesh, triangles
from mcrender.types import Ray


def _kernels(scene, calls: int):
    """Jitted loops of ``calls`` intersections / visibility tests of every ray."""

    def intersect(o, d):
        def body(i, acc):
            hit = jax.vmap(lambda a, b: triangles.intersect(scene, Ray(a, b)))(
                o + 1e-6 * i, d
            )
            return acc + hit.t.sum()

        return jax.lax.fori_loop(0, calls, body, 0.0)

    def occluded(p, q):
        def body(i, acc):
            blocked = jax.vmap(lambda a, b: triangles.occluded(scene, a, b))(
                p + 1e-6 * i, q
            )
            return acc + blocked.sum()

        return jax.lax.fori_loop(0, calls, body, 0)

    return jax.jit(intersect), jax.jit(occluded)


def _time(fn, *args) -> float:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=1 << 18)
    parser.add_argument("--calls", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    loaded = mesh.load("cornell-box").scene
    v = np.stack([loaded.v0, loaded.v0 + loaded.e1, loaded.v0 + loaded.e2], 1)
    scenes = {
        "parallelograms (18)": loaded,
        "triangles (36)": mesh.from_arrays(
            v, loaded.albedo, loaded.emission, pair_quads=False
        ),
    }
    rng = np.random.default_rng(0)
    o = rng.uniform(-0.98, 0.98, (args.rays, 3)).astype(np.float32)
    d = rng.normal(size=(args.rays, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = rng.uniform(-0.98, 0.98, (args.rays, 3)).astype(np.float32)
    kernels = {name: _kernels(s, args.calls) for name, s in scenes.items()}
    results = {}
    for name, (inter, occ) in kernels.items():  # warm-up: compile, check agreement
        results[name] = (float(inter(o, d)), int(occ(o, q)))
    times = {name: ([], []) for name in kernels}
    for _ in range(args.repeats):
        for name, (inter, occ) in kernels.items():
            times[name][0].append(_time(inter, o, d))
            times[name][1].append(_time(occ, o, q))
    n = args.rays * args.calls
    print(f"{args.rays} rays x {args.calls} calls, median of {args.repeats}, "
          f"{jax.devices()[0].device_kind}")  # fmt: skip
    base = None
    for name, (ti, to) in times.items():
        mi, mo = n / statistics.median(ti) / 1e6, n / statistics.median(to) / 1e6
        base = base or (mi, mo)
        print(f"  {name:22s} intersect {mi:6.2f} M rays/s ({mi / base[0]:.2f}x)   "
              f"occluded {mo:6.2f} M rays/s ({mo / base[1]:.2f}x)   "
              f"checksums {results[name][0]:.6g} {results[name][1]}")  # fmt: skip


if __name__ == "__main__":
    main()
