"""Benchmark: the path estimator in the white furnace, JAX against plain NumPy.

    python benchmarks/furnace.py [--paths 4000000] [--repeats 5]

Scene: furnace sphere, radius 1, albedo 0.8, emission 1 (L = 5), query ray from the
centre; cosine sampling, no NEE, constant roulette q = 0.2 from the first bounce
(5 vertices per path on average).  Both implementations run in this process:

* JAX: :func:`mcrender.stats.harness.run` (path regeneration, counter-hash streams,
  statistics merged in float64), after a warm-up run that compiles; median of
  ``--repeats`` runs, each blocked until ready (the harness blocks).
* NumPy: the same estimator vectorised over paths, dropping finished paths each
  bounce (the best NumPy layout of PERF-NOTES.md), numpy's PCG64 for random numbers.

Dead-code elimination guard (PERF-NOTES.md, lesson 4): the furnace's estimate does not
depend on geometry, so a compiler could drop the intersection.  Here it cannot: the
scene's fields (albedo, radius, cap) are *traced* arguments, the emission test
``z >= R cos α`` uses the intersected point, and the reported estimate, its standard
error and the mean path length are checked against the closed forms (L = 5,
4 bounces), so a broken or skipped stage shows up as a wrong value.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax.numpy as jnp
import numpy as np

from mcrender import termination
from mcrender.estimators import path
from mcrender.scenes import furnace_sphere
from mcrender.stats import harness, moments
from mcrender.types import Ray

ALBEDO, Q = 0.8, 0.2


def jax_run(n: int, seed: int):
    scene = furnace_sphere(albedo=ALBEDO)
    ray = Ray(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
    est = path.build(path.PathOptions())
    params = path.PathParams(termination.RussianRoulette(Q))
    return harness.run(est, scene, ray, params, n, seed=seed, record_depth=1)


def numpy_run(n: int, seed: int):
    """Vectorised NumPy path tracer: (sum, sum of squares, vertices)."""
    rng = np.random.default_rng(seed)
    origin = np.zeros((n, 3))
    direction = np.tile([0.0, 0.0, 1.0], (n, 1))
    throughput = np.ones(n)
    value = np.zeros(n)
    alive = np.arange(n)
    vertices = 0
    while alive.size:
        o, d = origin[alive], direction[alive]
        b = np.einsum("ij,ij->i", o, d)
        c = np.einsum("ij,ij->i", o, o) - 1.0
        t = -b + np.sqrt(np.maximum(b * b - c, 0.0))
        p = o + t[:, None] * d
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        vertices += alive.size
        value[alive] += throughput[alive] * (p[:, 2] >= -1.0)  # emission 1 everywhere
        # cosine-weighted direction about the inward normal n = -p
        u = rng.random((alive.size, 3))
        r, phi = np.sqrt(u[:, 0]), 2 * np.pi * u[:, 1]
        local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - u[:, 0])], 1)
        n_ = -p
        sign = np.where(n_[:, 2] >= 0, 1.0, -1.0)
        a = -1.0 / (sign + n_[:, 2])
        bb = n_[:, 0] * n_[:, 1] * a
        t1 = np.stack([1 + sign * n_[:, 0] ** 2 * a, sign * bb, -sign * n_[:, 0]], 1)
        t2 = np.stack([bb, sign + n_[:, 1] ** 2 * a, -n_[:, 1]], 1)
        new_d = local[:, :1] * t1 + local[:, 1:2] * t2 + local[:, 2:3] * n_
        survive = u[:, 2] >= Q
        throughput[alive] *= ALBEDO / (1 - Q)
        origin[alive], direction[alive] = p, new_d
        alive = alive[survive]
    return value.sum(), (value * value).sum(), vertices


def median_time(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--paths", type=int, default=4_000_000)
    parser.add_argument("--numpy-paths", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    jax_run(min(args.paths, 1 << 18), 0)  # compile (excluded)
    runs = [jax_run(args.paths, 1 + i) for i in range(args.repeats)]
    seconds = statistics.median(r.seconds for r in runs)
    r = runs[0]
    y = moments.Moments(*(np.asarray(f)[0, 3] for f in r.estimate))
    verts = float(r.path_length.mean[0]) + 1.0
    jax_paths = args.paths / seconds

    np_seconds, (s1, s2, np_verts) = median_time(
        lambda: numpy_run(args.numpy_paths, 7), max(1, args.repeats // 2)
    )
    np_mean = s1 / args.numpy_paths
    np_se = np.sqrt((s2 / args.numpy_paths - np_mean**2) / args.numpy_paths)
    np_paths = args.numpy_paths / np_seconds
    np_vpp = np_verts / args.numpy_paths

    print(f"white furnace, albedo {ALBEDO}, roulette q = {Q}: exact L = 5, 4 bounces")
    print(f"{'':8} {'paths':>10} {'paths/s':>12} {'vertices/s':>12}  estimate")
    print(
        f"{'JAX':8} {args.paths:>10} {jax_paths / 1e6:>10.2f} M "
        f"{jax_paths * verts / 1e6:>10.2f} M"
        f"  {float(y.mean):.4f} ± {float(moments.stderr(y)):.4f}, "
        f"{verts - 1:.3f} bounces (median of {args.repeats}, compile excluded)"
    )
    print(
        f"{'NumPy':8} {args.numpy_paths:>10} {np_paths / 1e6:>10.2f} M "
        f"{np_paths * np_vpp / 1e6:>10.2f} M  {np_mean:.4f} ± {np_se:.4f}, "
        f"{np_vpp - 1:.3f} bounces"
    )
    print(f"ratio JAX / NumPy (paths/s): {jax_paths / np_paths:.2f}")
    print(f"lane occupancy {r.lane_occupancy:.2f}")


if __name__ == "__main__":
    main()
