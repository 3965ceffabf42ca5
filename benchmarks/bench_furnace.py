"""White-furnace throughput: the path estimator through ``harness.run`` vs NumPy.

    python benchmarks/bench_furnace.py [--paths N] [--repeats R]

Scene: the inside of a sphere of radius 1 and albedo 0.8 emitting L_e = 1 everywhere,
one query ray from the centre.  Estimator: path tracing, cosine-weighted directions,
no NEE, constant-q roulette (q = 0.2 from the first bounce, survivors weighted by
1/0.8).  Exact answer L = L_e / (1 - 0.8) = 5; a path has 1 + B vertices (the query
ray's hit and B bounces), 5 on average.

Both implementations are timed in this process after a warm-up run (compilation
excluded), as the median of ``--repeats`` runs; ``harness.run`` blocks until the
device is done.  Vertices are counted, not assumed: from the harness's mean path
length (+1) and from the NumPy loop.  The mean and its standard error are printed
next to the exact value, so a broken estimator cannot pass for a fast one.

Dead-code elimination (PERF-NOTES lesson 4).  In the furnace the estimate does not
depend on the geometry, so XLA could in principle drop the intersection.  It cannot
here, and the script checks it: the emission of a ``SphereScene`` depends on the hit
point through the *traced* cap bound (``cap_cos``, -1 for the furnace), the hit's
validity gates the roulette and the hit point and normal are the next ray, so the
compiled program has to compute them.  To make sure, the *same compiled program*
(``harness.trace_count()`` unchanged, so no new trace or compilation) is run on a
sphere whose cap covers 30 % of it: only a program that intersects the sphere finds
that sample mean, L = 1 + 0.3 * 0.8 / 0.2 = 2.2, and the script fails if it does
not.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from mcrender import termination  # noqa: E402
from mcrender.estimators import path  # noqa: E402
from mcrender.scenes import analytic  # noqa: E402
from mcrender.stats import harness  # noqa: E402
from mcrender.stats import moments as mom  # noqa: E402
from mcrender.types import Ray  # noqa: E402

ALBEDO = 0.8
Q = 0.2
EXACT = 1.0 / (1.0 - ALBEDO)
CAP_FRACTION = 0.3
CAP_EXACT = 1.0 + CAP_FRACTION * ALBEDO / (1.0 - ALBEDO)


def _setup():
    estimator = path.build(path.PathOptions(direction_sampling="cosine", nee=False))
    params = path.PathParams(termination.RussianRoulette(Q, start_depth=0))
    ray = Ray(jnp.zeros(3, jnp.float32), jnp.array([0.0, 0.0, 1.0], jnp.float32))
    return estimator, params, ray


def time_jax(n: int, repeats: int, record_depth: int, lanes: int, chunk: int):
    """Median wall seconds of ``harness.run`` (host merging included)."""
    estimator, params, ray = _setup()
    scene = analytic.furnace_sphere(radius=1.0, albedo=ALBEDO, emission=1.0)

    def go(seed: int):
        start = time.perf_counter()
        result = harness.run(
            estimator, scene, ray, params, n, seed=seed,
            record_depth=record_depth, lanes=lanes, chunk=chunk,
        )  # fmt: skip
        return time.perf_counter() - start, result

    _, warm = go(0)  # warm-up: traces and compiles
    runs = [go(seed) for seed in range(1, repeats + 1)]
    seconds = statistics.median(t for t, _ in runs)
    result = runs[-1][1]
    vertices = n * (float(result.path_length.mean[0]) + 1.0)
    estimate = float(result.estimate.mean[0, 3])
    stderr = float(mom.stderr(result.estimate)[0, 3])
    return seconds, vertices, estimate, stderr, [t for t, _ in runs], result, warm


def check_geometry_is_computed(n: int, record_depth: int, lanes: int, chunk: int):
    """Run the timed program on a cap sphere: its mean needs the intersection."""
    estimator, params, ray = _setup()
    before = harness.trace_count()
    cap = analytic.cap_sphere(
        radius=1.0, albedo=ALBEDO, emission=1.0, area_fraction=CAP_FRACTION
    )
    result = harness.run(
        estimator, cap, ray, params, n, seed=12345,
        record_depth=record_depth, lanes=lanes, chunk=chunk,
    )  # fmt: skip
    same_program = harness.trace_count() == before
    mean = float(result.estimate.mean[0, 3])
    stderr = float(mom.stderr(result.estimate)[0, 3])
    return same_program, mean, stderr


def numpy_furnace(n: int, rng: np.random.Generator):
    """The same estimator in plain vectorised NumPy (float32, RGB throughput).

    All paths advance together; the paths that end are dropped after each bounce.
    Returns the per-path estimates [n, 3] and the number of vertices.  (A rare
    grazing bounce leaves float32 round-off that can overflow a few bounces later; as
    in the JAX code the comparisons then fail and the path ends: warnings silenced.)
    """
    with np.errstate(all="ignore"):
        return _numpy_walk(n, rng)


def _numpy_walk(n: int, rng: np.random.Generator):
    f32 = np.float32
    radius, center = f32(1.0), np.zeros(3, f32)
    albedo = np.full(3, ALBEDO, f32)
    emission = np.ones(3, f32)
    survival = f32(1.0 - Q)
    estimate = np.zeros((n, 3), f32)
    alive = np.arange(n)
    origin = np.zeros((n, 3), f32)
    direction = np.tile(np.array([0.0, 0.0, 1.0], f32), (n, 1))
    throughput = np.ones((n, 3), f32)
    vertices = 0
    while alive.size:
        # --- far intersection with the sphere, seen from inside ---
        oc = origin - center
        b = np.einsum("ij,ij->i", oc, direction)
        c = np.einsum("ij,ij->i", oc, oc) - radius * radius
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, f32(0.0)))
        denom = -b - root
        t = np.where(b < 0, -b + root, c / np.where(denom != 0, denom, f32(-1.0)))
        valid = (disc >= -1e-5 * radius * radius) & (t > 0)
        point = origin + t[:, None] * direction
        normal = (center - point) / radius
        vertices += alive.size
        # --- emission found at this vertex ---
        estimate[alive] += throughput * (valid[:, None] * emission)
        # --- cosine-weighted direction in the frame of the normal (Duff et al.) ---
        u = rng.random((3, alive.size), dtype=f32)
        z = np.sqrt(np.maximum(f32(0.0), f32(1.0) - u[0]))
        r = np.sqrt(np.maximum(f32(0.0), f32(1.0) - z * z))
        phi = f32(2.0 * np.pi) * u[1]
        lx, ly = r * np.cos(phi), r * np.sin(phi)
        nx, ny, nz = normal[:, 0], normal[:, 1], normal[:, 2]
        sign = np.where(nz >= 0, f32(1.0), f32(-1.0))
        a = f32(-1.0) / (sign + nz)
        bb = nx * ny * a
        tangent = np.stack([1 + sign * nx * nx * a, sign * bb, -sign * nx], axis=1)
        bitangent = np.stack([bb, sign + ny * ny * a, -ny], axis=1)
        wi = lx[:, None] * tangent + ly[:, None] * bitangent + z[:, None] * normal
        # --- roulette: survive with p = 0.8, weight 1/p ---
        survive = (u[2] < survival) & valid
        keep = np.nonzero(survive)[0]
        alive = alive[keep]
        origin = point[keep]
        direction = wi[keep]
        throughput = throughput[keep] * (albedo / survival)
    return estimate, vertices


def time_numpy(n: int, repeats: int):
    rng = np.random.default_rng(0)
    numpy_furnace(min(n, 10_000), rng)  # warm-up
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        estimate, vertices = numpy_furnace(n, rng)
        runs.append((time.perf_counter() - start, estimate, vertices))
    seconds = statistics.median(t for t, _, _ in runs)
    _, estimate, vertices = runs[-1]
    y = estimate.astype(np.float64) @ np.asarray(harness.LUMINANCE)
    stderr = float(y.std(ddof=1) / np.sqrt(n))
    return seconds, float(vertices), float(y.mean()), stderr, [t for t, _, _ in runs]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--paths", type=float, default=4e6, help="paths per run (JAX)")
    parser.add_argument("--numpy-paths", type=float, default=None,
                        help="paths per NumPy run (default: --paths)")  # fmt: skip
    parser.add_argument("--repeats", type=int, default=5, help="timed runs (median)")
    parser.add_argument("--record-depth", type=int, default=1)
    parser.add_argument("--lanes", type=int, default=harness.DEFAULT_LANES)
    parser.add_argument("--chunk", type=int, default=harness.DEFAULT_CHUNK)
    parser.add_argument("--skip-numpy", action="store_true")
    args = parser.parse_args(argv)
    n = int(args.paths)
    n_np = int(args.numpy_paths or args.paths)
    if n < 1_000_000 or (not args.skip_numpy and n_np < 1_000_000):
        parser.error("time at least 1e6 paths")
    if args.repeats < 5:
        parser.error("at least 5 repeats (the figure is their median)")

    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}, "
        f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, "
        f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    print(
        f"furnace: radius 1, albedo {ALBEDO}, cosine sampling, no NEE, "
        f"roulette q = {Q} from the first bounce; record_depth={args.record_depth}, "
        f"lanes={args.lanes}, chunk={args.chunk}"
    )
    rows = []
    t, vertices, mean, se, runs, result, warm = time_jax(
        n, args.repeats, args.record_depth, args.lanes, args.chunk
    )
    rows.append(("JAX harness.run", n, t, vertices, mean, se, runs))
    print(
        f"  harness: compile {warm.compile_seconds:.2f} s (warm-up run), "
        f"lane occupancy {result.lane_occupancy:.3f}"
    )
    same, cap_mean, cap_se = check_geometry_is_computed(
        1_000_000, args.record_depth, args.lanes, args.chunk
    )
    cap_z = (cap_mean - CAP_EXACT) / cap_se
    print(
        f"  geometry check (same compiled program: {same}): cap sphere "
        f"a = {CAP_FRACTION}: {cap_mean:.4f} +- {cap_se:.4f}, exact {CAP_EXACT:.4f} "
        f"(z = {cap_z:+.2f})"
    )
    if not args.skip_numpy:
        t, vertices, mean, se, runs = time_numpy(n_np, args.repeats)
        rows.append(("NumPy (1 thread)", n_np, t, vertices, mean, se, runs))

    print()
    header = (
        f"{'implementation':18s} {'paths':>9s} {'median s':>9s} {'paths/s':>10s} "
        f"{'vertices/s':>11s} {'vert/path':>9s} {'estimate +- stderr':>20s} "
        f"{'z vs 5':>7s}"
    )
    print(header)
    print("-" * len(header))
    for name, count, seconds, verts, m, s, _ in rows:
        print(
            f"{name:18s} {count:9.3g} {seconds:9.3f} {count / seconds / 1e6:9.2f}M "
            f"{verts / seconds / 1e6:10.2f}M {verts / count:9.3f} "
            f"{m:10.4f} +- {s:.4f} {(m - EXACT) / s:+7.2f}"
        )
    for name, _, _, _, _, _, runs in rows:
        print(f"  {name} runs (s): {' '.join(f'{x:.3f}' for x in runs)}")
    if len(rows) == 2:
        jax_rate = rows[0][3] / rows[0][2]
        np_rate = rows[1][3] / rows[1][2]
        print(f"\nJAX / NumPy (vertices/s): {jax_rate / np_rate:.2f}x")

    ok = same and abs(cap_z) < 5.0 and all(abs(r[4] - EXACT) < 5.0 * r[5] for r in rows)
    if not ok:
        print("FAILED: an estimate is off its exact value (or the program changed)")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
