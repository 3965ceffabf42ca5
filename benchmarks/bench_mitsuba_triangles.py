"""Benchmark: mcrender against Mitsuba 3 on the tessellated Cornell rooms (issue 13,
item 2: at least 1.0x Mitsuba's paths/s at 1k and 10k triangles).

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so \\
        python benchmarks/bench_mitsuba_triangles.py [--sizes 36,1k,10k]
            [--size 64] [--spp 16] [--repeats 3] [--variant llvm_ad_rgb]

Scenes: ``tessellated.cornell_objects`` (the shipped room plus trimesh objects; the
generator, no meshes shipped).  mcrender renders them with the acceleration it
chooses (``accel = "auto"``: the dense loop below ``tables.BVH_FROM`` primitives, the
BVH above), the path tracer with NEE and ``ThroughputRoulette(5, 0.95)``, box filter,
the room's camera at ``--size``².  Mitsuba gets the same triangles, grouped by
material and written as PLY files to a temporary folder (flat shading), diffuse
BSDFs one-sided as mcrender's (black seen from the back, as Mitsuba's ``diffuse``;
the tessellated objects are closed and the room is seen from inside), area emitters
on the emitting triangles, the same camera and filter, and its ``path``
integrator (max_depth -1, rr_depth 5: NEE with MIS, throughput roulette), with its
own BVH (Embree-like, built by Dr.Jit).  Both run in this process: a warm-up each,
then ``--repeats`` interleaved rounds; medians of paths/s and their ratio, and the
whole-image mean luminance of each (a check that they render the same scene).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchmarks.mitsuba_reference import (  # noqa: E402
    cornell_sensor,
    load_average,
    timed_render,
)
from benchmarks.tessellated import SIZES, triangles  # noqa: E402
from mcrender import termination  # noqa: E402
from mcrender.estimators import path  # noqa: E402
from mcrender.render import render  # noqa: E402
from mcrender.scenes import mesh  # noqa: E402

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def mitsuba_scene(mi, v, albedo, emission, folder: Path, size: int):
    """Mitsuba's description of the triangles: one PLY shape per material."""
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": -1, "rr_depth": 5},
        "sensor": cornell_sensor(Path(mesh.load("cornell-box").source).parent, size),
    }
    keys = np.concatenate([albedo, emission], axis=1)
    groups, inverse = np.unique(keys, axis=0, return_inverse=True)
    for g, key in enumerate(groups):
        tri = v[inverse.ravel() == g]
        points = tri.reshape(-1, 3)
        faces = np.arange(len(points)).reshape(-1, 3)
        file = folder / f"group{g}.ply"
        trimesh.Trimesh(points, faces, process=False).export(file)
        shape = {"type": "ply", "filename": str(file), "face_normals": True}
        rho, e = key[:3], key[3:]
        shape["bsdf"] = {
            "type": "diffuse",  # one-sided, as mcrender's Lambertian surfaces
            "reflectance": {"type": "rgb", "value": rho.tolist()},
        }
        if np.any(e > 0):
            shape["emitter"] = {
                "type": "area",
                "radiance": {"type": "rgb", "value": e.tolist()},
            }
        scene[f"group{g}"] = shape
    return mi.load_dict(scene)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="36,1k,10k")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(args.variant)
    dr.set_thread_count(args.threads)
    est = path.build(path.PathOptions(nee=True))
    params = path.PathParams(termination.ThroughputRoulette(5, 0.95))
    cam = mesh.load("cornell-box").camera.with_resolution(args.size, args.size)
    paths = args.size * args.size * args.spp
    print(
        f"load at start {load_average()}; {args.size}^2 x {args.spp} spp; Mitsuba "
        f"{mi.__version__} {args.variant}, {args.threads} threads"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sizes.split(","):
            v, albedo, emission = triangles(**SIZES[name])
            ours = mesh.from_arrays(v, albedo, emission)
            theirs = mitsuba_scene(mi, v, albedo, emission, Path(tmp), args.size)
            render(est, ours, cam, params, args.spp, seed=1)  # compiles
            mi.render(theirs, spp=args.spp, seed=1)
            t_o, t_t, y_o, y_t = [], [], [], []
            for r in range(args.repeats):
                img = render(est, ours, cam, params, args.spp, seed=2 + r)
                t_o.append(img.seconds)
                y_o.append(float(img.rgb.reshape(-1, 3).mean(0) @ LUMINANCE))
                out, seconds = timed_render(theirs, args.spp, 2 + r)
                t_t.append(seconds)
                pix = out[..., :3]
                y_t.append(float(pix.reshape(-1, 3).mean(0) @ LUMINANCE))
            ratio = statistics.median(b / a for a, b in zip(t_o, t_t, strict=True))
            rows.append(
                (
                    name,
                    len(v),
                    paths / statistics.median(t_o) / 1e6,
                    paths / statistics.median(t_t) / 1e6,
                    ratio,
                    float(np.mean(y_o)),
                    float(np.mean(y_t)),
                )
            )
            print(f"  {name}: done ({len(v)} triangles)", flush=True)
    print(
        f"\n{'scene':>6} {'triangles':>9} {'mcrender M paths/s':>19} "
        f"{'Mitsuba M paths/s':>18} {'ratio':>7} {'mean Y ours':>12} "
        f"{'mean Y Mitsuba':>15}"
    )
    for name, t, a, b, ratio, yo, yt in rows:
        print(
            f"{name:>6} {t:>9} {a:>19.3f} {b:>18.3f} {ratio:>7.3f} {yo:>12.5f} "
            f"{yt:>15.5f}"
        )
    print(f"load at end {load_average()}; ratio: median of per-round paths/s ratios")
    return 0


if __name__ == "__main__":
    sys.exit(main())
