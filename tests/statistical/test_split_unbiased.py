"""Splitting in the path walk: unbiased, and its variance and cost as derived.

Each test is a hypothesis test at family-wise level α = 1e-4 (Šidák-split over its
comparisons), with seeds from the ``seed`` fixture.

* Means on the spheres against the closed form L (Student t, ``stats.mean_test``):
  per-depth tables that split then roulette, with cosine and uniform sampling, NEE and
  MIS, and a branch stack of capacity 1 (the bound cuts most splits: still unbiased).
* Negative control: continuations weighted 1/n instead of 1/r (``split_weights =
  "count"``) must be rejected.  (1/n is biased only where n may be 0, at the roulette
  depths: at a pure split, averaging n iid continuations is unbiased whatever the law
  of n.)
* Variance and rays per sample against :func:`analytic.estimator_moments` (the
  branching-process closed forms), z-tests on their standard errors; configurations
  with finite 4th moments (last factor 0.6 > ρ², ρ = 0.5 or 0.6).
* The Cornell box: a splitting per-depth policy against classic throughput roulette,
  region by region (``image_tests.compare_images``, Holm over the regions).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as st

from mcrender import termination as T
from mcrender.estimators import path
from mcrender.render import render
from mcrender.scenes import analytic, mesh
from mcrender.stats import harness, image_tests, mean_test, moments, sidak
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
N = 120_000
RAY = Ray(np.zeros(3, np.float32), np.array([0.0, 0.0, 1.0], np.float32))
SCENES = {
    "furnace": lambda: analytic.furnace_sphere(albedo=0.5),
    "cap": lambda: analytic.cap_sphere(albedo=0.6, area_fraction=0.3),
}
# (scene, path options, factors, branch stack, closed form applies)
CASES = [
    ("furnace", dict(), "2.5,1.5,0.6", 16, True),
    ("cap", dict(nee=True), "3,0.6", 1, False),  # the bound changes the variance
    (
        "cap",
        dict(direction_sampling="uniform", nee=True, mis="power"),
        "1,2,0.6",
        16,
        False,
    ),  # fmt: skip
    ("cap", dict(), "1.5,2.5,0.6", 16, True),
]


def _run(case, seed, **extra):
    scene_name, options, factors, stack, _ = case
    scene = SCENES[scene_name]()
    est = path.build(path.PathOptions(branch_stack=stack, **options, **extra))
    params = path.PathParams(T.PerDepth(factors))
    result = harness.run(est, scene, RAY, params, N, seed=seed, record_depth=1)
    y = moments.Moments(*(np.asarray(f)[0, 3] for f in result.estimate))
    rays = moments.Moments(*(np.asarray(f)[0] for f in result.rays))
    return scene, y, rays


def _truth(scene) -> float:
    return float(np.dot([0.2126, 0.7152, 0.0722], analytic.radiance(scene)))


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}-{c[2]}-stack{c[3]}")
def test_split_walks_are_unbiased_and_cost_as_derived(case, seed):
    scene, y, rays = _run(case, seed)
    checks = 3 if case[4] else 1
    level = sidak(ALPHA, checks * len(CASES))
    result = mean_test(y, _truth(scene), level)
    assert not result.reject, (float(y.mean), _truth(scene))
    if not case[4]:
        return
    th = analytic.estimator_moments(
        scene,
        T.PerDepthConfig(case[2]).survival(0.5, True),
        case[1].get("direction_sampling", "cosine"),
        case[1].get("nee", False),
    )
    assert th.finite_variance
    for measured, se, exact in [
        (moments.variance(y), moments.variance_stderr(y), th.variance),
        (rays.mean, moments.stderr(rays), th.rays_per_sample),
    ]:
        p = 2 * st.norm.sf(abs((float(measured) - exact) / float(se)))
        assert p > level, (float(measured), exact)


def test_negative_control_one_over_n_weights_are_rejected(seed):
    scene, y, _ = _run(CASES[0], seed, split_weights="count")
    assert mean_test(y, _truth(scene), ALPHA).reject


def test_constant_split_truncated_matches_its_closed_form(seed):
    """split r = 2 from N0 = 1 to depth 4 on the cap: the truncated mean, the
    variance and the exact cost 1 + 1 + 2 + 4 + 8 = 16 rays."""
    scene = SCENES["cap"]()
    cfg = T.SplitConfig(2.0, 1, 4)
    result = harness.run(path.build(), scene, RAY, path.PathParams(cfg.build()), N,
                         seed=seed, record_depth=1)  # fmt: skip
    y = moments.Moments(*(np.asarray(f)[0, 3] for f in result.estimate))
    th = analytic.estimator_moments(scene, cfg.survival(0.6, True))
    level = sidak(ALPHA, 2)
    assert not mean_test(y, th.mean, level).reject
    z = (float(moments.variance(y)) - th.variance) / float(moments.variance_stderr(y))
    assert 2 * st.norm.sf(abs(z)) > level
    np.testing.assert_array_equal(np.asarray(result.rays.mean)[0], 16.0)
    assert th.rays_per_sample == 16.0


SIZE, SPP, BLOCK = 16, 32, 4


def _cornell(seed, policy, **options):
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(SIZE, SIZE)
    est = path.build(path.PathOptions(nee=True, **options))
    return render(est, loaded.scene, cam, path.PathParams(policy), SPP, seed=seed)


def test_cornell_box_splitting_agrees_with_classic_roulette(seed_for):
    reference = _cornell(seed_for("classic"), T.ThroughputRoulette(3))
    image = _cornell(seed_for("split"), T.PerDepth("1,2,1,0.7"))
    result = image_tests.compare_images(
        image.rgb, image.stderr, reference.rgb, reference.stderr, block=BLOCK,
        alpha=ALPHA, stderr_y_a=image.stderr_y, stderr_y_b=reference.stderr_y,
    )  # fmt: skip
    assert not result.reject, result.summary()
