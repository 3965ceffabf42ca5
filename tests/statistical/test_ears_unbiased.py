"""EARS and ADRRS with learned caches: unbiased, and the controls that must fail.

Each test is a hypothesis test at family-wise level α = 1e-4 (Šidák-split over the
cases of a test), seeds from the ``seed`` fixture; the caches are trained at
addresses derived from the run's seed (disjoint from it) before each run.

* Means on the spheres against the closed form L (Student t, ``stats.mean_test``):
  EARS and ADRRS, with and without NEE, splitting allowed (r_max = 8).
* The Cornell box: EARS and ADRRS images against classic throughput roulette,
  region by region (``image_tests.compare_images``, Holm over the regions).
* Negative controls, which must be rejected:
  - continuations weighted 1/n instead of 1/r (``split_weights = "count"``): EARS
    roulettes (r = ρ < 1) after the first vertex, where 1/n is biased;
  - a cache that leaks the measured samples: trained on the measurement's own
    addresses (``leak_addresses``), one pass of as many walks as are measured, on a
    64^3 grid whose cells hold about one record each (``min_count = 1``), so a
    vertex's factor depends on its own future, computed from the same uniforms as
    the coin and the continuation of the measurement (with NEE on the cap sphere:
    measured bias +0.033 = 9 standard errors).  The same setting trained at
    disjoint addresses is not rejected.
"""

from __future__ import annotations

import numpy as np
import pytest

from mcrender import termination as T
from mcrender.estimators import path
from mcrender.render import render
from mcrender.scenes import analytic, mesh
from mcrender.stats import harness, image_tests, mean_test, moments, sidak
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
N = 60_000
RAY = Ray(np.zeros(3, np.float32), np.array([0.0, 0.0, 1.0], np.float32))
SCENES = {
    "furnace": lambda: analytic.furnace_sphere(albedo=0.5),
    "cap": lambda: analytic.cap_sphere(albedo=0.6, area_fraction=0.3),
}
POLICIES = {
    "ears": lambda **kw: T.EarsConfig(train_samples=1 << 13, **kw),
    "adrrs": lambda **kw: T.AdrrsConfig(train_samples=1 << 13, **kw),
}
CASES = [
    ("furnace", "ears", False),
    ("cap", "ears", True),
    ("cap", "adrrs", False),
    ("furnace", "adrrs", True),
    ("cap", "ears", False),
]


def _truth(scene) -> float:
    return float(np.dot([0.2126, 0.7152, 0.0722], analytic.radiance(scene)))


def _measure(scene, cfg, nee, seed, n=N, leak=False, queries=1, **options):
    """The luminance moments of n samples (pooled over ``queries`` copies of the
    query ray, each with its own per-query statistics in the cache)."""
    settings = path.PathConfig(nee=nee)
    rays = Ray(*(np.tile(x, (queries, 1)) for x in RAY))
    result = cfg.train(settings, scene, rays, seed, leak_addresses=leak)
    est = path.build(path.PathOptions(nee=nee, **options))
    params = path.PathParams(cfg.bind(result.cache))
    run = harness.run(est, scene, rays, params, n // queries, seed=seed,
                      record_depth=1)  # fmt: skip
    y = moments.Moments(*(np.asarray(f)[:, 3] for f in run.estimate))
    return moments.reduce(y, axis=0)


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}-{c[1]}-nee{c[2]}")
def test_learned_policies_are_unbiased_on_the_spheres(case, seed):
    scene = SCENES[case[0]]()
    y = _measure(scene, POLICIES[case[1]](), case[2], seed)
    result = mean_test(y, _truth(scene), sidak(ALPHA, len(CASES)))
    assert not result.reject, (float(y.mean), _truth(scene))


def test_negative_control_one_over_n_weights_are_rejected(seed):
    scene = SCENES["cap"]()
    y = _measure(scene, POLICIES["ears"](), False, seed, split_weights="count")
    assert mean_test(y, _truth(scene), ALPHA).reject


LEAK_N = 20_000


def _leak_config():
    return T.EarsConfig(resolution=64, min_count=1, train_iterations=1,
                        train_samples=LEAK_N)  # fmt: skip


@pytest.mark.parametrize("queries", [1, 16])
def test_negative_control_a_cache_that_leaks_the_sample_is_rejected(queries, seed):
    """With 16 queries the cache also holds per-query I, V, C learned from the
    measured samples themselves (per-pixel normalisation): still rejected."""
    scene = SCENES["cap"]()
    y = _measure(scene, _leak_config(), True, seed, n=LEAK_N, leak=True,
                 queries=queries)  # fmt: skip
    assert mean_test(y, _truth(scene), sidak(ALPHA, 2)).reject, float(y.mean)


@pytest.mark.parametrize("queries", [1, 16])
def test_the_same_cache_at_disjoint_addresses_is_unbiased(queries, seed):
    scene = SCENES["cap"]()
    y = _measure(scene, _leak_config(), True, seed, n=LEAK_N, queries=queries)
    assert not mean_test(y, _truth(scene), sidak(ALPHA, 2)).reject, float(y.mean)


SIZE, SPP, BLOCK = 16, 32, 4


@pytest.fixture(scope="module")
def cornell():
    loaded = mesh.load("cornell-box")
    return loaded.scene, loaded.camera.with_resolution(SIZE, SIZE)


def _image(scene, cam, seed, policy):
    est, params = path.PathConfig(nee=True).build(policy)
    return render(est, scene, cam, params, SPP, seed=seed)


@pytest.mark.parametrize("name", ["ears", "adrrs"])
def test_cornell_box_learned_policies_agree_with_classic_roulette(
    name, cornell, seed_for
):
    scene, cam = cornell
    reference = _image(scene, cam, seed_for("classic"), T.ThroughputRoulette(3))
    own = seed_for(name)
    policy = POLICIES[name]().trained(path.PathConfig(nee=True), scene, cam, own, 1)
    image = _image(scene, cam, own, policy)
    result = image_tests.compare_images(
        image.rgb, image.stderr, reference.rgb, reference.stderr, block=BLOCK,
        alpha=sidak(ALPHA, 2), stderr_y_a=image.stderr_y,
        stderr_y_b=reference.stderr_y,
    )  # fmt: skip
    assert not result.reject, result.summary()
