"""Roulette on NEE shadow rays stays unbiased (issue 5, §4).

Two families, each at family-wise level α = 1e-4 (Šidák-split over its comparisons):

* Cap sphere (ρ = 0.5, a = 0.3; both query rays, in and out of the cap): the mean of
  the path estimator with NEE and shadow roulette, for thresholds that put P(trace)
  strictly between the floor and 1 and floors of 0.02 and 0.1, under FixedDepth(3)
  (expected: L_0 + … + L_3) and constant / throughput roulette (expected: L), against
  the closed forms (t-test, ``stats.mean_test``).  Every tested quantity is bounded
  (weights at most 1/floor per bounce), so the t-approximation holds.
* Cornell box and the 36-light scene (24 × 24, 48 spp, FixedDepth(6) so that the only
  roulette weight is the shadow ray's): shadow roulette against every ray traced, with
  different seeds, on 4 × 4-pixel blocks (z-test, Holm over the blocks).

Negative controls, the same tests, which must reject: the traced shadow rays *not*
reweighted by 1/P (``roulette_reweighting=False`` under FixedDepth, where it drops
only the shadow weight), on the sphere and on both triangle scenes.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from _queries import RAYS  # the two off-centre query rays

from mcrender import termination as T
from mcrender.estimators import PathOptions, PathParams, path
from mcrender.render import render
from mcrender.scenes import analytic, mesh
from mcrender.stats import harness, image_tests, mean_test, sidak
from mcrender.stats.moments import Moments
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
N = 60_000
SHADOWS = ((0.3, 0.1), (1.0, 0.02), (3.0, 0.1))
POLICIES = {
    "fixed3": (T.FixedDepth(3), 3),
    "rr0.3": (T.RussianRoulette(0.3), None),
    "throughput": (T.ThroughputRoulette(1), None),
}
SPHERE_TESTS = len(SHADOWS) * len(POLICIES) * len(RAYS.origin)


@functools.cache
def _cap():
    return analytic.cap_sphere(albedo=0.5, area_fraction=0.3)


def _expected(in_cap: bool, depth: int | None) -> float:
    lum = np.asarray(harness.LUMINANCE)
    if depth is None:
        return float(analytic.radiance(_cap(), in_cap) @ lum)
    return float(sum(analytic.term(_cap(), k, in_cap) @ lum for k in range(depth + 1)))


def _sphere_tests(seed: int, reweight: bool):
    options = PathOptions(nee=True, shadow_roulette=True, roulette_reweighting=reweight)
    out = []
    for (threshold, floor), (name, (policy, depth)) in (
        (s, p) for s in SHADOWS for p in POLICIES.items()
    ):
        if not reweight and depth is None:
            continue  # the control drops only the shadow weight: FixedDepth only
        result = harness.run(
            path.build(options),
            _cap(),
            RAYS,
            PathParams(policy, T.shadow_roulette(threshold, floor)),
            N,
            seed=seed,
            record_depth=2,
        )
        for q, origin in enumerate(RAYS.origin):
            ray = Ray(origin, RAYS.direction[q])
            in_cap = analytic.first_point_in_cap(_cap(), ray)
            m = Moments(*(np.asarray(f)[q, 3] for f in result.estimate))
            label = f"{name} T={threshold:g} floor={floor:g} ray {q}"
            out.append((label, m, _expected(in_cap, depth)))
    return out


def test_shadow_roulette_is_unbiased_on_the_cap_sphere(seed) -> None:
    alpha = sidak(ALPHA, SPHERE_TESTS)
    failures = []
    for label, m, expected in _sphere_tests(seed, reweight=True):
        t = mean_test(m, expected, alpha=alpha)
        if t.reject:
            failures.append(f"{label}: {t.summary() if hasattr(t, 'summary') else t}")
    assert not failures, failures


def test_negative_control_unweighted_shadow_rays_are_rejected(seed) -> None:
    alpha = sidak(ALPHA, SPHERE_TESTS)
    tested = _sphere_tests(seed, reweight=False)
    rejected = [mean_test(m, e, alpha=alpha).reject for _, m, e in tested]
    assert all(rejected), [t[0] for t, r in zip(tested, rejected, strict=True) if not r]


# --- triangle scenes --------------------------------------------------------------

SIZE, SPP, BLOCK = 24, 48, 4
SCENES = ("cornell-box", "many-lights")
DEPTH = T.FixedDepth(6)


@functools.cache
def _loaded(name):
    return mesh.load(name)


def _render(name, seed, shadow=None, reweight=True):
    loaded = _loaded(name)
    cam = loaded.camera.with_resolution(SIZE, SIZE)
    options = PathOptions(
        nee=True, shadow_roulette=shadow is not None, roulette_reweighting=reweight
    )
    params = PathParams(DEPTH, shadow or T.NO_SHADOW_ROULETTE)
    return render(path.build(options), loaded.scene, cam, params, SPP, seed=seed)


@functools.cache
def _reference(name, seed):
    return _render(name, seed)


def _compare(a, b, alpha):
    return image_tests.compare_images(
        a.rgb, a.stderr, b.rgb, b.stderr, block=BLOCK, alpha=alpha,
        stderr_y_a=a.stderr_y, stderr_y_b=b.stderr_y,
    )  # fmt: skip


@pytest.mark.parametrize("name", SCENES)
def test_shadow_roulette_images_agree_with_every_ray_traced(name, seed_for) -> None:
    reference = _reference(name, seed_for(f"reference-{name}"))
    image = _render(name, seed_for(f"shadow-{name}"), T.shadow_roulette(0.5, 0.02))
    assert image.rays_per_sample < 0.9 * reference.rays_per_sample  # rays were saved
    result = _compare(image, reference, sidak(ALPHA, len(SCENES)))
    assert not result.reject, result.summary()


@pytest.mark.parametrize("name", SCENES)
def test_negative_control_unweighted_images_are_rejected(name, seed_for) -> None:
    reference = _reference(name, seed_for(f"reference-{name}"))
    image = _render(
        name, seed_for(f"shadow-{name}"), T.shadow_roulette(0.5, 0.02), reweight=False
    )
    result = _compare(image, reference, sidak(ALPHA, len(SCENES)))
    assert result.reject, result.summary()
