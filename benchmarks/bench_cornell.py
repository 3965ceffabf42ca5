"""Benchmark: the Cornell box, mcrender's path tracer against Mitsuba 3.

    python benchmarks/bench_cornell.py [--spp 64] [--size 128] [--repeats 3]
                                       [--mitsuba | --no-mitsuba]

Scene: ``mesh.load("cornell-box")`` (36 triangles) seen by its ``camera.json`` at
``--size`` x ``--size`` pixels, box filter; path tracer with cosine sampling and NEE
(one shadow ray per vertex, light chosen by power), throughput-driven roulette
survival min(max RGB throughput, 0.95) once L_0 ... L_5 are computed
(``ThroughputRoulette(5)``), the rule of Mitsuba's ``path`` integrator with
``rr_depth=5``.

Timing: one warm-up render (it compiles; compilation is excluded from the harness's
seconds anyway), then ``--repeats`` renders with new seeds; the medians are printed.
paths/s = pixels x spp / seconds; rays/s counts camera, extension and shadow rays, from
the estimator's own per-sample ray counts.

Mitsuba (``--mitsuba``; by default used when available): ``mitsuba_reference.py``
renders the same OBJ files with the same materials, area emitter, camera, box filter,
``path`` integrator (max_depth -1, rr_depth 5) and ``--mitsuba-threads`` threads
(default 2, the machine's cores).  It runs in this interpreter's environment when
``import mitsuba`` works, otherwise under ``--mitsuba-python`` (default
``/work/mitsuba-venv/bin/python``) as a subprocess; JAX and Mitsuba renders
alternate, so both see the same load.  Its rays/s are its paths/s times its rays per
path, counted by a replica of its loop (``count`` in ``mitsuba_reference.py``).

Image agreement: a Mitsuba reference of ``--ref-renders`` independent renders of
``--ref-spp`` spp (per-pixel standard error from their spread) against the mean of
our repeats (per-pixel standard error from the per-sample variances).  Printed: the
per-pixel z-scores of the difference (mean, sd, fraction beyond 4), the whole-image
mean RGB difference in units of its standard error, and, as negative controls, the
sd of the z-scores against the reference flipped left-right and top-bottom (an
orientation error would make the unflipped one look like these).

Dead-code guard (PERF-NOTES.md, lesson 4): every stage feeds the image and the ray
counts that are checked against Mitsuba, so nothing can be optimised away unseen.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

from mcrender import termination
from mcrender.estimators import path
from mcrender.render import render
from mcrender.scenes import mesh
from mcrender.stats import harness

HERE = Path(__file__).resolve().parent
SCENE_DIR = HERE.parent / "mcrender" / "data" / "scenes" / "cornell-box"
MITSUBA_PYTHON = "/work/mitsuba-venv/bin/python"
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


class Mitsuba:
    """``mitsuba_reference.py serve`` in a subprocess (JSON lines)."""

    def __init__(self, python: str, size: int, threads: int, variant: str):
        cmd = [
            python, str(HERE / "mitsuba_reference.py"), "serve",
            "--scene-dir", str(SCENE_DIR), "--size", str(size),
            "--threads", str(threads), "--variant", variant,
        ]  # fmt: skip
        env = dict(os.environ)
        env.pop("PYTHONPATH", None)
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        ready = self._read()
        if not ready.get("ready"):
            raise RuntimeError(f"mitsuba_reference.py did not start: {ready}")

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("mitsuba_reference.py exited (see its stderr above)")
        return json.loads(line)

    def ask(self, **msg) -> dict:
        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()
        reply = self._read()
        if "error" in reply:
            raise RuntimeError(f"mitsuba_reference.py: {reply['error']}")
        return reply

    def close(self) -> None:
        try:
            self.ask(cmd="quit")
        except Exception:
            pass
        self.proc.wait(timeout=30)


def mitsuba_python(choice: bool | None, python: str) -> str | None:
    """The interpreter that can import mitsuba, or None (raises if it was asked for)."""
    if choice is False:
        return None
    if importlib.util.find_spec("mitsuba") is not None:
        return sys.executable
    if Path(python).exists():
        probe = subprocess.run(
            [python, "-c", "import mitsuba"], capture_output=True, text=True
        )
        if probe.returncode == 0:
            return python
    if choice:
        raise SystemExit(
            f"--mitsuba: mitsuba is not importable here nor under {python}"
        )
    return None


def agreement(ours, ours_se, ref, ref_se) -> dict:
    """Per-pixel z-scores and the whole-image mean difference (units of its stderr)."""
    var = ours_se**2 + ref_se**2
    both = var > 0.0
    z = np.where(both, (ours - ref) / np.sqrt(np.where(both, var, 1.0)), 0.0)
    zv = z[both]
    n_pix = ours.shape[0] * ours.shape[1]
    diff = (ours - ref).reshape(-1, 3).mean(axis=0)
    se = np.sqrt(var.reshape(-1, 3).sum(axis=0)) / n_pix
    diff_y = float(diff @ LUMINANCE)
    se_y = float(np.sqrt((var.reshape(-1, 3) @ LUMINANCE**2).sum()) / n_pix)

    def flipped_sd(r, r_se):
        v = ours_se**2 + r_se**2
        ok = v > 0.0
        return float(np.std(((ours - r) / np.sqrt(np.where(ok, v, 1.0)))[ok]))

    def block_z(b):
        h, w = ours.shape[0] // b * b, ours.shape[1] // b * b

        def mean(x):
            return x[:h, :w].reshape(h // b, b, w // b, b, 3).mean(axis=(1, 3))

        v = mean(var) / (b * b)
        ok = v > 0.0
        zb = (mean(ours) - mean(ref))[ok] / np.sqrt(v[ok])
        return float(zb.mean()), float(zb.std()), float(np.abs(zb).max())

    zero_mismatch = int(np.sum(~both & (np.abs(ours - ref) > 0.0)))
    return {
        "block_z": {str(b): block_z(b) for b in (4, 8)},
        "z_mean": float(zv.mean()),
        "z_sd": float(zv.std()),
        "z_sd_rgb": [float(z[..., c][both[..., c]].std()) for c in range(3)],
        "frac_abs_z_gt_4": float(np.mean(np.abs(zv) > 4.0)),
        "max_abs_z": float(np.abs(zv).max()),
        "pixels_without_variance": int(np.sum(~both)),
        "zero_variance_mismatches": zero_mismatch,
        "mean_ours": ours.reshape(-1, 3).mean(axis=0).tolist(),
        "mean_ref": ref.reshape(-1, 3).mean(axis=0).tolist(),
        "mean_diff_rgb": diff.tolist(),
        "mean_diff_z_rgb": (diff / se).tolist(),
        "mean_diff_rel_rgb": (diff / ref.reshape(-1, 3).mean(axis=0)).tolist(),
        "mean_diff_z_y": diff_y / se_y,
        "z_sd_flip_lr": flipped_sd(ref[:, ::-1], ref_se[:, ::-1]),
        "z_sd_flip_tb": flipped_sd(ref[::-1], ref_se[::-1]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--mitsuba", action=argparse.BooleanOptionalAction, default=None,
        help="compare with Mitsuba 3 (default: when it is available)",
    )  # fmt: skip
    ap.add_argument("--mitsuba-python", default=MITSUBA_PYTHON)
    ap.add_argument("--mitsuba-variant", default="llvm_ad_rgb")
    ap.add_argument("--mitsuba-threads", type=int, default=2)
    ap.add_argument("--ref-spp", type=int, default=512)
    ap.add_argument("--ref-renders", type=int, default=8)
    ap.add_argument("--lanes", type=int, default=None, help="harness lanes")
    ap.add_argument(
        "--baseline-no-compaction", action="store_true",
        help="also render, interleaved, without the harness's tail compaction",
    )  # fmt: skip
    ap.add_argument(
        "--baseline-triangles", action="store_true",
        help="also render, interleaved, the same scene with every triangle tested on "
        "its own (mesh.from_arrays(pair_quads=False)): the gain of parallelograms",
    )  # fmt: skip
    ap.add_argument("--save", type=Path, help="directory for the images (.npy/.npz)")
    ap.add_argument("--json", type=Path, help="write every figure to this file")
    args = ap.parse_args(argv)

    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(args.size, args.size)
    est = path.build(path.PathOptions(nee=True))
    params = path.PathParams(termination.ThroughputRoulette(5, 0.95))
    kw = {} if args.lanes is None else {"lanes": args.lanes}

    python = mitsuba_python(args.mitsuba, args.mitsuba_python)
    mi = None
    if python is not None:
        mi = Mitsuba(python, args.size, args.mitsuba_threads, args.mitsuba_variant)
        info = mi.ask(cmd="info")
    print(
        f"Cornell box {args.size}x{args.size}, {args.spp} spp, NEE, "
        f"ThroughputRoulette(5, 0.95); jax {jax.__version__} "
        f"{jax.devices()[0].platform}, {os.cpu_count()} CPUs"
    )

    unpaired = None
    if args.baseline_triangles:
        s = loaded.scene
        unpaired = mesh.from_arrays(
            np.stack([s.v0, s.v0 + s.e1, s.v0 + s.e2], 1), s.albedo, s.emission,
            pair_quads=False,
        )  # fmt: skip
        render(est, unpaired, cam, params, args.spp, seed=args.seed, **kw)

    def uncompacted(seed):
        saved = harness._COMPACT_FROM
        harness._COMPACT_FROM = 1 << 62  # off
        try:
            return render(est, loaded.scene, cam, params, args.spp, seed=seed, **kw)
        finally:
            harness._COMPACT_FROM = saved

    if args.baseline_no_compaction:
        uncompacted(args.seed)
    warm = render(est, loaded.scene, cam, params, args.spp, seed=args.seed, **kw)
    print(f"warm-up: compile {warm.compile_seconds:.1f} s, run {warm.seconds:.2f} s")
    if mi is not None:
        mi.ask(cmd="time", spp=args.spp, seed=args.seed)  # compiles its kernels

    ours, mitsuba_s, baseline, no_compaction = [], [], [], []
    images = []
    for r in range(args.repeats):
        seed = args.seed + 1 + r
        img = render(est, loaded.scene, cam, params, args.spp, seed=seed, **kw)
        ours.append(img)
        images.append((img.rgb, img.stderr))
        line = (
            f"  repeat {r}: mcrender {img.paths_per_second / 1e6:.3f} M paths/s "
            f"{img.rays_per_second / 1e6:.3f} M rays/s"
        )
        if args.baseline_no_compaction:
            b = uncompacted(seed)
            no_compaction.append(b.paths_per_second)
            line += (
                f" | no compaction {b.paths_per_second / 1e6:.3f} M paths/s "
                f"(occupancy {b.result.lane_occupancy:.3f})"
            )
        if unpaired is not None:
            b = render(est, unpaired, cam, params, args.spp, seed=seed, **kw)
            baseline.append(b.paths_per_second)
            line += f" | triangles only {b.paths_per_second / 1e6:.3f} M paths/s"
        if mi is not None:
            sec = mi.ask(cmd="time", spp=args.spp, seed=seed)["seconds"]
            mitsuba_s.append(sec)
            mi_pps = args.size**2 * args.spp / sec
            line += (
                f" | mitsuba {mi_pps / 1e6:.3f} M paths/s "
                f"(ratio {img.paths_per_second / mi_pps:.3f})"
            )
        print(line, flush=True)

    pps = statistics.median(i.paths_per_second for i in ours)
    rps = statistics.median(i.rays_per_second for i in ours)
    rays_per_path = statistics.median(i.rays_per_sample for i in ours)
    fig = {
        "size": args.size,
        "spp": args.spp,
        "repeats": args.repeats,
        "mcrender_paths_per_second": pps,
        "mcrender_rays_per_second": rps,
        "mcrender_rays_per_path": rays_per_path,
        "mcrender_path_length": statistics.median(i.path_length for i in ours),
        "lane_occupancy": statistics.median(i.result.lane_occupancy for i in ours),
        "compile_seconds": warm.compile_seconds,
    }
    for key, label, ratio, runs in (
        ("no_compaction", "no compaction", "compaction / none", no_compaction),
        ("triangles_only", "triangles only", "parallelograms / triangles", baseline),
    ):
        if runs:
            _baseline_gain(fig, key, label, ratio, ours, runs)
    print(
        f"mcrender: {pps / 1e6:.3f} M paths/s, {rps / 1e6:.3f} M rays/s "
        f"(median of {args.repeats}; {rays_per_path:.3f} rays/path, "
        f"mean path length {fig['mcrender_path_length']:.3f}, "
        f"lane occupancy {fig['lane_occupancy']:.3f})"
    )

    if mi is not None:
        mi_pps = args.size**2 * args.spp / statistics.median(mitsuba_s)
        count = mi.ask(cmd="count", spp=min(args.spp, 16), seed=12345)
        mi_rpp = count["rays_per_path"]
        fig.update(
            mitsuba=info,
            mitsuba_paths_per_second=mi_pps,
            mitsuba_rays_per_path=mi_rpp,
            mitsuba_rays_per_second=mi_pps * mi_rpp,
            ratio_paths_per_second=pps / mi_pps,
            ratio_paths_per_second_per_repeat=statistics.median(
                i.paths_per_second * sec / args.size**2 / args.spp
                for i, sec in zip(ours, mitsuba_s, strict=True)
            ),
            ratio_rays_per_second=rps / (mi_pps * mi_rpp),
        )
        print(
            f"mitsuba {info['mitsuba']} {info['variant']} ({info['threads']} threads): "
            f"{mi_pps / 1e6:.3f} M paths/s, {mi_pps * mi_rpp / 1e6:.3f} M rays/s "
            f"({mi_rpp:.3f} rays/path)"
        )
        print(
            f"ratio mcrender / mitsuba: paths/s {pps / mi_pps:.3f} (median of "
            f"per-repeat ratios {fig['ratio_paths_per_second_per_repeat']:.3f}), "
            f"rays/s {fig['ratio_rays_per_second']:.3f}"
        )

        if args.ref_renders < 2:
            print("image agreement not checked (--ref-renders < 2)")
            mi.close()
            return _finish(args, fig, images)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "ref.npz"
            mi.ask(
                cmd="reference", spp=args.ref_spp, renders=args.ref_renders,
                seed=10_000 + args.seed, out=str(out),
            )  # fmt: skip
            ref = np.load(out)
            ref_mean, ref_se = ref["mean"], ref["stderr"]
        rgb = np.mean([m for m, _ in images], axis=0)
        se = np.sqrt(np.sum([s**2 for _, s in images], axis=0)) / len(images)
        agree = agreement(rgb, se, ref_mean, ref_se)
        fig["agreement"] = agree
        print(
            f"image vs mitsuba ({args.ref_renders} x {args.ref_spp} spp; ours "
            f"{args.repeats} x {args.spp} spp): per-pixel z mean "
            f"{agree['z_mean']:+.3f} sd {agree['z_sd']:.3f} (R/G/B "
            + "/".join(f"{v:.3f}" for v in agree["z_sd_rgb"])
            + f"), |z| > 4: {100 * agree['frac_abs_z_gt_4']:.3f} %, "
            f"max |z| {agree['max_abs_z']:.2f}"
        )
        print(
            "  block means (skewness averages out): "
            + ", ".join(
                f"{b}x{b} z mean {m:+.3f} sd {s:.3f} max |z| {x:.2f}"
                for b, (m, s, x) in agree["block_z"].items()
            )
        )
        print(
            "  whole-image mean RGB ours "
            + " ".join(f"{v:.5f}" for v in agree["mean_ours"])
            + " / mitsuba "
            + " ".join(f"{v:.5f}" for v in agree["mean_ref"])
            + ": difference in standard errors "
            + " ".join(f"{v:+.2f}" for v in agree["mean_diff_z_rgb"])
            + f" (Y {agree['mean_diff_z_y']:+.2f}); relative "
            + " ".join(f"{100 * v:+.3f}%" for v in agree["mean_diff_rel_rgb"])
        )
        print(
            f"  negative controls: z sd against the reference flipped left-right "
            f"{agree['z_sd_flip_lr']:.1f}, top-bottom {agree['z_sd_flip_tb']:.1f}; "
            f"pixels without variance {agree['pixels_without_variance']} "
            f"(mismatched {agree['zero_variance_mismatches']})"
        )
        if args.save is not None:
            args.save.mkdir(parents=True, exist_ok=True)
            np.savez(args.save / "mitsuba_reference.npz", mean=ref_mean, stderr=ref_se)
        mi.close()
    return _finish(args, fig, images)


def _baseline_gain(fig: dict, key: str, label: str, ratio: str, ours, runs) -> None:
    """Record and print a baseline's paths/s and the median per-repeat gain over it."""
    gains = [i.paths_per_second / b for i, b in zip(ours, runs, strict=True)]
    fig[f"{key}_paths_per_second"] = statistics.median(runs)
    fig[f"gain_over_{key}"] = statistics.median(gains)
    print(
        f"{label}: {statistics.median(runs) / 1e6:.3f} M paths/s; {ratio} (median of "
        f"per-repeat ratios) {fig[f'gain_over_{key}']:.3f}"
    )


def _finish(args, fig: dict, images) -> int:
    """Write the images (--save) and the figures (--json)."""
    if args.save is not None:
        args.save.mkdir(parents=True, exist_ok=True)
        np.savez(
            args.save / "mcrender.npz",
            rgb=np.mean([m for m, _ in images], axis=0),
            stderr=np.sqrt(np.sum([s**2 for _, s in images], axis=0)) / len(images),
        )
    if args.json is not None:
        args.json.write_text(json.dumps(fig, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
