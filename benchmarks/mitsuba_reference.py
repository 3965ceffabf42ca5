"""Mitsuba 3 side of ``bench_cornell.py`` (runs under a Python that has ``mitsuba``).

The project's venv does not need Mitsuba: ``bench_cornell.py`` starts this script with
another interpreter (``--mitsuba-python``, default ``/work/mitsuba-venv/bin/python``)
and talks to it through JSON lines on stdin/stdout (``serve``), so that JAX and Mitsuba
renders can alternate on a shared machine.  It only needs mitsuba and numpy; it does
not import mcrender.

The scene is the Cornell box of ``mcrender/data/scenes/cornell-box``: each object's
OBJ file as an ``obj`` shape (its ``vn`` are the face normals, so Mitsuba's one-sided
diffuse BSDF and area emitter face the same way as mcrender's), a ``diffuse`` BSDF with
the ``Kd`` of its MTL material, an ``area`` emitter with radiance ``Ke`` on the light
(which also reflects with its ``Kd``), the pinhole of ``camera.json`` as a
``perspective`` sensor (``look_at``, ``fov`` = ``fov_y_deg``, ``fov_axis`` "y"), a box
pixel filter, an ``independent`` sampler and the ``path`` integrator (max_depth -1,
rr_depth 5 by default).

Commands (one JSON object per line; one JSON reply per line)::

    {"cmd": "time", "spp": 64, "seed": 3}          -> {"seconds": ...}
    {"cmd": "reference", "spp": 512, "renders": 8, "seed": 1000, "out": "ref.npz"}
        -> {"seconds": ...}; ref.npz holds "mean" and "stderr" [H, W, 3] (row 0 at
           the top; stderr from the spread of the independent renders) and "images"
    {"cmd": "count", "spp": 16, "seed": 5}
        -> {"rays_per_path": ..., "paths": ...}: the rays that the ``path`` integrator
           traces per path (camera and extension rays, plus one shadow ray per vertex
           where the sampled light point has a non-zero pdf, as its emitter sampling
           does), counted by a Python replica of its loop (same roulette rule); the
           replica is never timed
    {"cmd": "info"} -> {"variant": ..., "threads": ..., "mitsuba": version}
    {"cmd": "quit"}

One-shot use: ``python mitsuba_reference.py render --spp 64 --out img.npy``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

OBJECTS = (
    "floor",
    "ceiling",
    "back",
    "red-wall",
    "green-wall",
    "small-box",
    "large-box",
    "light",
)


def _materials(mtl: Path) -> dict[str, dict[str, list[float]]]:
    out: dict[str, dict[str, list[float]]] = {}
    name = None
    for line in mtl.read_text().splitlines():
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        if tok[0] == "newmtl":
            name = tok[1]
            out[name] = {}
        elif name is not None and tok[0] in ("Kd", "Ke"):
            out[name][tok[0]] = [float(x) for x in tok[1:4]]
    return out


def _usemtl(obj: Path) -> str:
    for line in obj.read_text().splitlines():
        tok = line.split()
        if tok and tok[0] == "usemtl":
            return tok[1]
    raise ValueError(f"{obj}: no usemtl")


def scene_dict(scene_dir: Path, size: int, rr_depth: int = 5, max_depth: int = -1):
    """The Mitsuba scene description of the Cornell box (see the module docstring)."""

    mats = _materials(scene_dir / "cornell_box.mtl")
    scene = {
        "type": "scene",
        "integrator": {
            "type": "path",
            "max_depth": max_depth,
            "rr_depth": rr_depth,
        },
        "sensor": cornell_sensor(scene_dir, size),
    }
    for name in OBJECTS:
        path = scene_dir / f"{name}.obj"
        mat = mats[_usemtl(path)]
        shape = {
            "type": "obj",
            "filename": str(path),
            "bsdf": {
                "type": "diffuse",
                "reflectance": {"type": "rgb", "value": mat["Kd"]},
            },
        }
        ke = mat.get("Ke", [0.0, 0.0, 0.0])
        if any(v > 0.0 for v in ke):
            shape["emitter"] = {
                "type": "area",
                "radiance": {"type": "rgb", "value": ke},
            }
        scene[name] = shape
    return scene


def sensor(size: int, fov_y: float, origin, target, up, near_clip: float = 0.001,
           far_clip: float = 100.0) -> dict:  # fmt: skip
    """A perspective camera with a ``size``² RGB film, box filter, independent
    sampler: the sensor of every Mitsuba scene of the benchmarks."""
    import mitsuba as mi

    return {
        "type": "perspective",
        "fov": float(fov_y),
        "fov_axis": "y",
        "near_clip": float(near_clip),
        "far_clip": float(far_clip),
        "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=target, up=up),
        "film": {
            "type": "hdrfilm",
            "width": size,
            "height": size,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent", "sample_count": 1},
    }


def cornell_sensor(scene_dir: Path, size: int) -> dict:
    """The Cornell box's camera (``camera.json`` in ``scene_dir``) as a sensor."""
    cam = json.loads((Path(scene_dir) / "camera.json").read_text())
    return sensor(size, cam["fov_y_deg"], cam["origin"], cam["target"], cam["up"],
                  cam.get("near_clip", 0.001), cam.get("far_clip", 100.0))  # fmt: skip


def timed_render(scene, spp: int, seed: int):
    """(image [H, W, channels] float64, wall seconds) of one Mitsuba render, the
    threads synchronised before and after (``mi.set_variant`` done)."""
    import drjit as dr
    import mitsuba as mi

    dr.sync_thread()
    start = time.perf_counter()
    img = mi.render(scene, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    seconds = time.perf_counter() - start
    return np.array(img, dtype=np.float64), seconds


def load_average() -> str:
    """The 1-minute load average, for the benchmarks' reports ("?" if unknown)."""
    try:
        return f"{os.getloadavg()[0]:.2f}"
    except OSError:
        return "?"


class Renderer:
    def __init__(self, scene_dir, size, threads, variant, rr_depth=5, max_depth=-1):
        import drjit as dr
        import mitsuba as mi

        mi.set_variant(variant)
        dr.set_thread_count(threads)
        self.dr, self.mi = dr, mi
        self.variant, self.threads = variant, threads
        self.rr_depth, self.max_depth = rr_depth, max_depth
        self.scene = mi.load_dict(
            scene_dict(Path(scene_dir), size, rr_depth, max_depth)
        )

    def render(self, spp: int, seed: int):
        """(image [H, W, 3] float64, seconds)."""
        img, seconds = timed_render(self.scene, spp, seed)
        return img[..., :3], seconds

    def reference(self, spp: int, renders: int, seed: int):
        images, total = [], 0.0
        for r in range(renders):
            img, sec = self.render(spp, seed + r)
            images.append(img)
            total += sec
        images = np.stack(images)
        mean = images.mean(axis=0)
        stderr = images.std(axis=0, ddof=1) / np.sqrt(renders)
        return mean, stderr, images, total

    def count_rays(self, spp: int, seed: int):
        """Rays per path of the ``path`` integrator's loop, replayed in Python."""
        dr, mi = self.dr, self.mi
        scene = self.scene
        sensor = scene.sensors()[0]
        film = sensor.film()
        sampler = sensor.sampler().clone()
        w, h = film.crop_size()
        n = w * h * spp
        sampler.set_sample_count(spp)
        sampler.seed(seed, n)
        idx = dr.arange(mi.UInt32, n) // spp
        pos = mi.Vector2f(mi.Float(idx % w), mi.Float(idx // w))
        pos += sampler.next_2d()
        ray, _ = sensor.sample_ray(
            0.0, 0.0, pos / mi.Vector2f(w, h), mi.Point2f(0.5, 0.5)
        )
        active = mi.Bool(True)
        depth = mi.UInt32(0)
        throughput = mi.Spectrum(1.0)
        rays = mi.UInt32(0)
        ctx = mi.BSDFContext()
        max_depth = self.max_depth if self.max_depth >= 0 else 2**31 - 1
        while dr.any(active):
            si = scene.ray_intersect(ray, active)
            rays += dr.select(active, 1, 0)
            active_next = active & (depth + 1 < max_depth) & si.is_valid()
            bsdf = si.bsdf(ray)
            ds, _ = scene.sample_emitter_direction(
                si, sampler.next_2d(), False, active_next
            )
            rays += dr.select(active_next & (ds.pdf != 0.0), 1, 0)
            bs, weight = bsdf.sample(
                ctx, si, sampler.next_1d(), sampler.next_2d(), active_next
            )
            throughput = dr.select(active_next, throughput * weight, throughput)
            ray = si.spawn_ray(si.to_world(bs.wo))
            depth = dr.select(active & si.is_valid(), depth + 1, depth)
            t_max = dr.max(throughput)
            rr_prob = dr.minimum(t_max, 0.95)
            rr_active = depth >= self.rr_depth
            rr_continue = sampler.next_1d() < rr_prob
            throughput = dr.select(rr_active, throughput / rr_prob, throughput)
            active = active_next & (~rr_active | rr_continue) & (t_max != 0.0)
            dr.eval(ray, active, depth, throughput, rays)
            sampler.schedule_state()
        total = dr.sum(mi.Float(rays))
        return float(total[0] if hasattr(total, "__len__") else total) / n, n


def _serve(r: Renderer) -> None:
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        msg = json.loads(line)
        cmd = msg.get("cmd")
        try:
            if cmd == "quit":
                print(json.dumps({"ok": True}), flush=True)
                return
            if cmd == "info":
                reply = {
                    "variant": r.variant,
                    "threads": r.threads,
                    "mitsuba": r.mi.__version__,
                    "rr_depth": r.rr_depth,
                    "max_depth": r.max_depth,
                }
            elif cmd == "time":
                _, sec = r.render(int(msg["spp"]), int(msg.get("seed", 0)))
                reply = {"seconds": sec}
            elif cmd == "reference":
                mean, se, images, sec = r.reference(
                    int(msg["spp"]), int(msg["renders"]), int(msg.get("seed", 0))
                )
                np.savez(msg["out"], mean=mean, stderr=se, images=images)
                reply = {"seconds": sec}
            elif cmd == "count":
                rpp, n = r.count_rays(int(msg["spp"]), int(msg.get("seed", 0)))
                reply = {"rays_per_path": rpp, "paths": n}
            else:
                reply = {"error": f"unknown command {cmd!r}"}
        except Exception as err:  # report, keep serving
            reply = {"error": f"{type(err).__name__}: {err}"}
        print(json.dumps(reply), flush=True)


def main(argv=None) -> int:
    here = Path(__file__).resolve().parent
    default_dir = here.parent / "mcrender" / "data" / "scenes" / "cornell-box"
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("serve", "render"))
    ap.add_argument("--scene-dir", type=Path, default=default_dir)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--rr-depth", type=int, default=5)
    ap.add_argument("--max-depth", type=int, default=-1)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="render: .npy file of the image")
    args = ap.parse_args(argv)
    r = Renderer(
        args.scene_dir, args.size, args.threads, args.variant, args.rr_depth,
        args.max_depth,
    )  # fmt: skip
    if args.mode == "serve":
        print(json.dumps({"ready": True}), flush=True)
        _serve(r)
        return 0
    r.render(args.spp, args.seed)  # compile the kernels
    img, sec = r.render(args.spp, args.seed)
    if args.out is not None:
        np.save(args.out, img)
    paths = args.size * args.size * args.spp
    print(json.dumps({"seconds": sec, "paths_per_second": paths / sec}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
