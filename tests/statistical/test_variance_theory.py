"""The closed-form variance and cost of the path estimator against simulation.

:func:`mcrender.scenes.analytic.estimator_moments` gives the exact variance, rays per
sample and path length of the path estimator on the spheres.  For configurations whose
4th moment is finite (so the sample variance has a normal limit with the standard error
of :func:`mcrender.stats.moments.variance_stderr`), the measured variance must agree:
two-sided z-test, family-wise α = 1e-4 Sidak-split over all comparisons.  The mean
path length is compared the same way.  Negative control: the variance formula with
the wrong second moment of the bounce weight (κ = 1 instead of 4/3 for uniform
sampling) must be rejected.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as st

from mcrender import termination
from mcrender.estimators import path
from mcrender.scenes import analytic
from mcrender.stats import harness, moments, tests
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
RAY = Ray(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
N = 400_000
# (scene, direction sampling, nee, scoring, kind, q, N0): all with finite 4th moments
CASES = [
    ("furnace", 0.5, "uniform", False, "collision", "roulette", 0.1, 0),
    ("furnace", 0.5, "uniform", True, "collision", "roulette", 0.3, 2),
    ("furnace", 0.5, "cosine", False, "terminal", "roulette", 0.2, 0),
    ("cap", 0.5, "cosine", False, "collision", "roulette", 0.2, 1),
    ("cap", 0.5, "cosine", True, "terminal", "roulette", 0.15, 0),
    ("cap", 0.5, "uniform", True, "collision", "fixed", None, 3),
    ("cap", 0.5, "cosine", False, "collision", "throughput", None, 1),
]


def _scene(kind, rho):
    if kind == "furnace":
        return analytic.furnace_sphere(albedo=rho)
    return analytic.cap_sphere(albedo=rho, area_fraction=0.3)


def _policy(kind, q, n0):
    if kind == "fixed":
        return termination.FixedDepth(n0)
    if kind == "throughput":
        return termination.ThroughputRoulette(n0)
    return termination.RussianRoulette(q, n0)


def _measure(case, seed):
    kind, rho, ds, nee, scoring, pol, q, n0 = case
    scene = _scene(kind, rho)
    est = path.build(path.PathOptions(direction_sampling=ds, nee=nee, scoring=scoring))
    result = harness.run(est, scene, RAY, path.PathParams(_policy(pol, q, n0)), N,
                         seed=seed, record_depth=1)  # fmt: skip
    y = moments.Moments(*(np.asarray(f)[0, 3] for f in result.estimate))
    settings = {
        "fixed": lambda: termination.FixedDepthConfig(n0),
        "throughput": lambda: termination.ThroughputConfig(n0),
    }.get(pol, lambda: termination.RouletteConfig(q, n0))()
    survival = settings.survival(rho, ds == "cosine")
    return scene, y, result, survival


def _z_p(measured, se, exact):
    if se == 0.0:  # deterministic quantity (e.g. the length of a fixed-depth walk)
        close = abs(measured - exact) <= 1e-6 * max(1.0, abs(exact))
        return 0.0, 1.0 if close else 0.0
    z = (measured - exact) / se
    return z, 2 * st.norm.sf(abs(z))


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(map(str, c)))
def test_variance_and_cost_match_the_closed_form(case, seed):
    level = tests.sidak(ALPHA, 2 * len(CASES))
    scene, y, result, survival = _measure(case, seed)
    th = analytic.estimator_moments(scene, survival, case[2], case[3], case[4])
    assert th.finite_variance
    _, p_var = _z_p(
        float(moments.variance(y)), float(moments.variance_stderr(y)), th.variance
    )
    length = moments.Moments(*(np.asarray(f)[0] for f in result.path_length))
    _, p_len = _z_p(float(length.mean), float(moments.stderr(length)), th.path_length)
    assert p_var > level, (float(moments.variance(y)), th.variance)
    assert p_len > level, (float(length.mean), th.path_length)
    # rays: exact function of the path length (1 + bounces, x2 with NEE)
    np.testing.assert_allclose(
        th.rays_per_sample, 1 + th.path_length * (2 if case[3] else 1)
    )


def test_negative_control_wrong_weight_moment_is_rejected(seed):
    case = CASES[0]  # furnace, uniform sampling: kappa = 4/3 matters
    scene, y, _, survival = _measure(case, seed)
    wrong = analytic.estimator_moments(scene, survival, "cosine", False, "collision")
    _, p = _z_p(
        float(moments.variance(y)), float(moments.variance_stderr(y)), wrong.variance
    )
    assert p < ALPHA
