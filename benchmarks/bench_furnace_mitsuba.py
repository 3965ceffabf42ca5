"""Benchmark: the white furnace, mcrender's harness against a Mitsuba 3 furnace, in one
process, at equal settings (issue 13, item 3).

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so \\
        python benchmarks/bench_furnace_mitsuba.py [--paths 4e6] [--repeats 5]
            [--variant llvm_ad_rgb] [--threads 2]

The furnace: a sphere of radius 1, diffuse albedo 0.8, emitting 1 everywhere, seen
from its centre (L = 1 / (1 - 0.8) = 5).  The estimator on both sides: cosine
sampling of the BSDF, no next-event estimation, Russian roulette with a constant
q = 0.2 from the first bounce (weight 1/(1 - q)), so a path makes on average
1/q = 5 intersections ("vertices", as ``bench_furnace.py`` counts them).

Mitsuba's ``path`` cannot be matched (it always does NEE with MIS and its roulette
is throughput-driven), so Mitsuba runs a small integrator of our own,
``FurnaceIntegrator`` (a ``mi.SamplingIntegrator`` with a Dr.Jit symbolic loop):
intersect, add the emission, sample the BSDF, roulette.  Its paths start at a
perspective camera at the centre (every direction sees L = 5), ``--paths`` of them
as a square film times its spp.  mcrender runs ``harness.run`` on the centre ray, as
``bench_furnace.py``.

Timing: one warm-up of each (compiles), then ``--repeats`` rounds, each timing both
in turn with new seeds; medians.  vertices/s: mcrender's counted (``n x (mean path
length + 1)``), Mitsuba's from the same geometric law (1/q per path; its estimate is
checked against 5, and its mean intersections are counted by an AOV in one extra
render).  Printed: both rates, their ratio, both estimates with their z against 5.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import jax.numpy as jnp
import numpy as np
from mitsuba_reference import load_average, sensor, timed_render  # beside this script

from mcrender import termination
from mcrender.estimators import path
from mcrender.scenes import analytic
from mcrender.stats import harness
from mcrender.stats import moments as mom
from mcrender.types import Ray

ALBEDO, Q = 0.8, 0.2
EXACT = 1.0 / (1.0 - ALBEDO)
mi = dr = None  # mitsuba and drjit, imported by mitsuba_furnace


def mitsuba_furnace(variant: str, threads: int, side: int, count_aov: bool):
    """A Mitsuba scene of the furnace with the furnace integrator; (mi, dr, scene).

    ``mi`` and ``dr`` are module globals: ``dr.syntax`` rewrites the integrator's
    loop and resolves names in the module, not in this function's closure."""
    global mi, dr
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(variant)
    dr.set_thread_count(threads)

    class FurnaceIntegrator(mi.SamplingIntegrator):
        def __init__(self, props):
            super().__init__(props)
            self.q = props.get("q", Q)
            self.count = props.get("count", False)

        @dr.syntax
        def sample(self, scene, sampler, ray, medium=None, active=True):
            ctx = mi.BSDFContext()
            result = mi.Spectrum(0.0)
            beta = mi.Spectrum(1.0)
            hits = mi.Float(0.0)
            ray = mi.Ray3f(ray)
            active = mi.Bool(active)
            survive = mi.Float(1.0 / (1.0 - self.q))
            while active:
                si = scene.ray_intersect(ray, active)
                active &= si.is_valid()
                hits += dr.select(active, 1.0, 0.0)
                result += dr.select(active, beta * si.emitter(scene).eval(si), 0.0)
                bsdf = si.bsdf(ray)
                bs, weight = bsdf.sample(
                    ctx, si, sampler.next_1d(active), sampler.next_2d(active), active
                )
                beta *= weight * survive
                ray = si.spawn_ray(si.to_world(bs.wo))
                active &= sampler.next_1d(active) >= self.q
            aovs = [hits] if self.count else []
            return result, mi.Bool(True), aovs

        def aov_names(self):
            return ["hits"] if self.count else []

    mi.register_integrator("mcrender_furnace", lambda props: FurnaceIntegrator(props))
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "mcrender_furnace", "q": Q, "count": count_aov},
            "sensor": sensor(side, 60.0, [0, 0, 0], [0, 0, 1], [0, 1, 0]),
            "sphere": {
                "type": "sphere",
                "radius": 1.0,
                "flip_normals": True,  # the inside faces the camera
                "bsdf": {
                    "type": "diffuse",
                    "reflectance": {"type": "rgb", "value": [ALBEDO] * 3},
                },
                "emitter": {
                    "type": "area",
                    "radiance": {"type": "rgb", "value": [1.0] * 3},
                },
            },
        }
    )
    return mi, dr, scene


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=float, default=4e6)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    side = 256
    spp = max(1, round(args.paths / side**2))
    n = side * side * spp
    print(
        f"load at start {load_average()}; furnace albedo {ALBEDO}, q = {Q}, {n} paths "
        f"({side}^2 x {spp} spp on Mitsuba's side), {args.repeats} rounds"
    )

    estimator = path.build(path.PathOptions(direction_sampling="cosine", nee=False))
    params = path.PathParams(termination.RussianRoulette(Q, start_depth=0))
    ray = Ray(jnp.zeros(3, jnp.float32), jnp.array([0.0, 0.0, 1.0], jnp.float32))
    scene = analytic.furnace_sphere(radius=1.0, albedo=ALBEDO, emission=1.0)

    def ours(seed):
        start = time.perf_counter()
        res = harness.run(estimator, scene, ray, params, n, seed=seed, record_depth=1)
        return time.perf_counter() - start, res

    _, _, mscene = mitsuba_furnace(args.variant, args.threads, side, False)

    def theirs(seed):
        img, seconds = timed_render(mscene, spp, seed)
        return seconds, img

    ours(0)
    theirs(0)
    t_ours, t_theirs, ratios = [], [], []
    for r in range(1, args.repeats + 1):
        a, res = ours(r)
        b, img = theirs(r)
        t_ours.append(a)
        t_theirs.append(b)
        ratios.append(b / a)
    v_ours = n * (float(res.path_length.mean[0]) + 1.0)
    est = float(res.estimate.mean[0, 3])
    se = float(mom.stderr(res.estimate)[0, 3])
    # Mitsuba: the pixel means of the last render (spp samples each), their spread
    y = img[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    m_est, m_se = float(y.mean()), float(y.std(ddof=1) / math.sqrt(y.size))
    # its intersections per path, counted by an AOV in one more render
    _, _, counting = mitsuba_furnace(args.variant, args.threads, side, True)
    hits = np.asarray(mi.render(counting, spp=spp, seed=999), np.float64)[..., 3]
    per_path = float(hits.mean())
    v_theirs = n * per_path
    med_o, med_t = statistics.median(t_ours), statistics.median(t_theirs)
    print(
        f"\n{'implementation':<34} {'median s':>9} {'M vertices/s':>13} "
        f"{'vert/path':>10} {'estimate':>22} {'z vs 5':>7}"
    )
    print(
        f"{'mcrender harness.run':<34} {med_o:>9.3f} {v_ours / med_o / 1e6:>13.2f} "
        f"{v_ours / n:>10.3f} {est:>13.4f} +- {se:.4f} {(est - EXACT) / se:>7.2f}"
    )
    label = f"Mitsuba {mi.__version__} {args.variant}"
    print(
        f"{label:<34} {med_t:>9.3f} {v_theirs / med_t / 1e6:>13.2f} "
        f"{per_path:>10.3f} {m_est:>13.4f} +- {m_se:.4f} "
        f"{(m_est - EXACT) / m_se:>7.2f}"
    )
    print(
        "\nratio mcrender / Mitsuba, vertices/s: "
        f"{v_ours / med_o / (v_theirs / med_t):.3f}"
        f" (median of per-round time ratios {statistics.median(ratios):.3f})"
    )
    print(
        "seconds per round: mcrender "
        + ", ".join(f"{t:.3f}" for t in t_ours)
        + "; Mitsuba "
        + ", ".join(f"{t:.3f}" for t in t_theirs)
    )
    print(
        f"load at end {load_average()}; jax devices: cpu; "
        f"Mitsuba threads {args.threads}"
        f"{'' if 'DRJIT_LIBLLVM_PATH' in os.environ else ' (no DRJIT_LIBLLVM_PATH)'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
