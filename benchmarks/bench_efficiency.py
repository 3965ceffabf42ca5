"""Benchmark: the Cornell box's efficiency, mcrender (NEE, NEE + MIS) against Mitsuba 3.

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so \\
        python benchmarks/bench_efficiency.py [--size 128] [--spp 64] [--repeats 5]
            [--variance-spp 256] [--variant llvm_ad_rgb] [--threads 2]

Paths per second alone flatter an estimator that is cheap and noisy: Mitsuba's
``path`` integrator always combines next-event estimation with BSDF sampling by
multiple importance sampling (power heuristic), where mcrender's default render is
NEE only.  So this script compares the *efficiency* of a pixel,

    efficiency = 1 / (mean over pixels of the per-sample luminance variance
                      x seconds per path),

the inverse of the time a pixel needs to reach unit variance, for three estimators
of the same image: mcrender with NEE (its default), mcrender with NEE + MIS (``mis
= "power"``, the combination Mitsuba makes), and Mitsuba's ``path``.  All three use
cosine / BSDF sampling, one shadow ray per vertex with the light chosen by power,
and throughput roulette from depth 5 (survival min(max throughput, 0.95)).

Variance: mcrender's per-pixel per-sample variance comes from the harness's moments
(float64 merge).  Mitsuba's from its ``moment`` integrator wrapped around ``path``,
whose AOVs are the per-pixel first and second moments of the samples *in XYZ*: the
Y channel is the luminance (the CIE Y of linear sRGB, the weights mcrender's
luminance uses), so the per-sample variance of the luminance is m2_Y - m1_Y^2 with
no colour conversion (a variance of R, G or B could not be had from XYZ moments
without their covariances).  The moment renders are separate from the timed ones
(``--variance-renders`` of ``--variance-spp`` spp each, their per-pixel variances
averaged), since the wrapper costs time.

Timing: one warm-up render of each (compiles), then ``--repeats`` rounds, each
rendering the three in turn with new seeds (interleaved: the same load for all);
medians of seconds.  Printed: M paths/s, mean per-sample luminance variance,
efficiency, and each efficiency's ratio to Mitsuba's (median of per-round ratios),
plus the whole-image mean luminance of each against Mitsuba's moment renders, in
standard errors (a check that the three estimate the same image).  The load average
is printed at the start and the end.

Mitsuba runs in this interpreter: ``pip install mitsuba``; its LLVM variant needs a
libLLVM (Debian: ``apt-get install libllvm19`` and ``DRJIT_LIBLLVM_PATH`` set to
the ``libLLVM-19.so`` it installs); ``--variant scalar_rgb`` needs none.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import jax
import numpy as np
from mitsuba_reference import Renderer, load_average, scene_dict  # beside this

from mcrender import termination
from mcrender.estimators import path
from mcrender.render import render
from mcrender.scenes import mesh

HERE = Path(__file__).resolve().parent
SCENE_DIR = HERE.parent / "mcrender" / "data" / "scenes" / "cornell-box"
Y = 3  # the luminance channel of the harness's (R, G, B, Y)


class Ours:
    """An mcrender estimator of the image: timed renders and per-pixel variances."""

    def __init__(self, label: str, options: path.PathOptions, size: int):
        loaded = mesh.load("cornell-box")
        self.label, self.scene = label, loaded.scene
        self.cam = loaded.camera.with_resolution(size, size)
        self.estimator = path.build(options)
        self.params = path.PathParams(termination.ThroughputRoulette(5, 0.95))
        self.seconds, self.variances, self.means = [], [], []

    def render(self, spp: int, seed: int):
        img = render(self.estimator, self.scene, self.cam, self.params, spp, seed=seed)
        y_var = np.asarray(img.result.per_sample_variance)[:, Y]
        y_mean = np.asarray(img.result.estimate.mean)[:, Y]
        return img.seconds / (y_var.size * spp), y_var, y_mean


class Theirs:
    """Mitsuba's ``path`` (timed) and ``moment(path)`` (variances) on the same scene."""

    def __init__(self, size: int, variant: str, threads: int):
        import drjit as dr
        import mitsuba as mi

        mi.set_variant(variant)
        dr.set_thread_count(threads)
        self.label = f"Mitsuba {mi.__version__} {variant} path"
        self.timed = Renderer(SCENE_DIR, size, threads, variant)
        desc = scene_dict(SCENE_DIR, size)
        desc["integrator"] = {"type": "moment", "nested": desc["integrator"]}
        self.moment = mi.load_dict(desc)
        names = list(self.moment.integrator().aov_names())
        self.m1 = 3 + names.index("nested.Y")  # after R, G, B
        self.m2 = 3 + names.index("m2_nested.Y")
        self.mi, self.dr, self.size = mi, dr, size
        self.seconds = []

    def time(self, spp: int, seed: int) -> float:
        _, seconds = self.timed.render(spp, seed)
        return seconds / (self.size * self.size * spp)

    def variance(self, spp: int, seed: int):
        img = np.asarray(self.mi.render(self.moment, spp=spp, seed=seed), np.float64)
        m1, m2 = img[..., self.m1].ravel(), img[..., self.m2].ravel()
        # the film averages the samples: E[Y], E[Y^2]; n/(n-1) for the sample variance
        return np.maximum(m2 - m1**2, 0.0) * spp / (spp - 1), m1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64, help="spp of the timed renders")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--variance-spp", type=int, default=256)
    ap.add_argument("--variance-renders", type=int, default=4)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.spp < 1 or args.variance_spp < 2:
        ap.error("--repeats and --spp must be >= 1, --variance-spp >= 2")

    print(
        f"load at start {load_average()}; jax {jax.__version__}, "
        f"{jax.devices()[0]}; "
        f"{args.size}^2 pixels, {args.spp} spp timed, {args.repeats} rounds"
    )
    ours = [
        Ours("mcrender NEE", path.PathOptions(nee=True), args.size),
        Ours("mcrender NEE + MIS (power)",
             path.PathOptions(nee=True, mis="power"), args.size),
    ]  # fmt: skip
    theirs = Theirs(args.size, args.variant, args.threads)
    print(theirs.label)
    # warm-up (compiles), then the variances at variance_spp, then timed rounds
    for est in ours:
        est.render(args.spp, 999)
    theirs.time(args.spp, 999)
    ref_var, ref_means = [], []
    for r in range(args.variance_renders):
        v, m = theirs.variance(args.variance_spp, 100 + r)
        ref_var.append(v)
        ref_means.append(m)
        for est in ours:
            _, v, m = est.render(args.variance_spp, 100 + r)
            est.variances.append(v)
            est.means.append(m)
    for r in range(args.repeats):
        t_theirs = theirs.time(args.spp, r)
        theirs.seconds.append(t_theirs)
        for est in ours:
            t, _, _ = est.render(args.spp, r)
            est.seconds.append(t)
    var_theirs = float(np.mean(ref_var))
    eff_theirs = 1.0 / (var_theirs * statistics.median(theirs.seconds))
    # whole-image mean luminance of Mitsuba's moment renders, and its standard error
    pixels = args.size * args.size
    n_ref = args.variance_spp * args.variance_renders
    mean_theirs = float(np.mean(ref_means))
    se_theirs = float(np.sqrt(np.sum(np.mean(ref_var, axis=0)) / n_ref) / pixels)
    print(
        f"\n{'estimator':<34} {'M paths/s':>10} {'var/sample (Y)':>15} "
        f"{'efficiency':>12} {'x Mitsuba':>10} {'mean Y':>9} {'z vs Mitsuba':>12}"
    )
    print(
        f"{theirs.label:<34} {1e-6 / statistics.median(theirs.seconds):>10.3f} "
        f"{var_theirs:>15.5g} {eff_theirs:>12.4g} {1.0:>10.3f} {mean_theirs:>9.5f} "
        f"{'-':>12}"
    )
    for est in ours:
        var = float(np.mean(est.variances))
        sec = statistics.median(est.seconds)
        eff = 1.0 / (var * sec)
        per_round = [
            (var_theirs * t_th) / (var * t_us)
            for t_th, t_us in zip(theirs.seconds, est.seconds, strict=True)
        ]
        mean = float(np.mean(est.means))
        se = float(np.sqrt(np.sum(np.mean(est.variances, axis=0)) / n_ref) / pixels)
        z = (mean - mean_theirs) / np.hypot(se, se_theirs)
        print(
            f"{est.label:<34} {1e-6 / sec:>10.3f} {var:>15.5g} {eff:>12.4g} "
            f"{statistics.median(per_round):>10.3f} {mean:>9.5f} {z:>12.2f}"
        )
    print("\nseconds per path, per round:")
    print(
        f"  {theirs.label}: " + ", ".join(f"{t * 1e6:.3f} us" for t in theirs.seconds)
    )
    for est in ours:
        print(f"  {est.label}: " + ", ".join(f"{t * 1e6:.3f} us" for t in est.seconds))
    print(
        f"load at end {load_average()}; variance from {args.variance_renders} "
        "renders of "
        f"{args.variance_spp} spp each (Mitsuba: its moment integrator, Y channel)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
