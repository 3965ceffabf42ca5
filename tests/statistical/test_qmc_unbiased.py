"""Randomised QMC estimates are unbiased on the spheres; the unpadded control is not.

Each case runs R = 32 randomisations of N = 256 points and t-tests the mean of the R
replicate means (R - 1 = 31 degrees of freedom) against the closed form.  Family-wise
level alpha = 1e-4 over the cases of each test (Sidak), fixed seeds.  The negative
control, ``Sobol("none")`` (every block reads the same point: the walk's bounces are
dependent), must be rejected on a multi-bounce integrand.
"""

from __future__ import annotations

import numpy as np
import pytest

from mcrender import termination
from mcrender.estimators import path
from mcrender.sampling import sequences, streams
from mcrender.scenes import analytic
from mcrender.stats import harness, moments, tests
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
RAY = Ray(np.zeros(3, np.float32), np.array([0.0, 0.0, 1.0], np.float32))
STREAMS = [streams.INDEPENDENT, sequences.Stratified(), sequences.Sobol("owen"),
           sequences.Sobol("xor")]  # fmt: skip
CASES = [
    # furnace, uniform sampling (the throughput varies), roulette
    (analytic.cap_sphere(1.0, 0.7, 1.0, 1.0), path.PathOptions("uniform"),
     termination.RussianRoulette(0.5)),
    # cap sphere, NEE, throughput roulette from depth 1
    (analytic.cap_sphere(1.0, 0.6, 1.0, 0.3), path.PathOptions(nee=True),
     termination.ThroughputRoulette(1)),
]  # fmt: skip


def _y(rgb) -> float:
    return float(np.dot(harness.LUMINANCE, np.asarray(rgb, np.float64)))


def _reference(scene, truncation=None) -> float:
    in_cap = analytic.first_point_in_cap(scene, RAY)
    ref = _y(analytic.radiance(scene, in_cap))
    if truncation is not None:
        ref += _y(analytic.truncation_bias(scene, truncation, in_cap))
    return ref


def _run(scene, options, policy, stream, seed):
    res = harness.run(path.build(options), scene, RAY, path.PathParams(policy), 256,
                      seed=seed, replicates=32, stream=stream, record_depth=1)
    return moments.Moments(*(np.asarray(f)[0, 3] for f in res.estimate))


def test_every_stream_is_unbiased_on_the_spheres(seed):
    level = float(tests.sidak(ALPHA, len(CASES) * len(STREAMS)))
    for i, (scene, options, policy) in enumerate(CASES):
        for j, stream in enumerate(STREAMS):
            est = _run(scene, options, policy, stream, (seed + 7 * i + j) % 2**32)
            assert est.count == 32
            result = tests.mean_test(est, _reference(scene), alpha=level)
            assert not result.reject, (i, stream, float(est.mean), result.p_value)


def test_the_unpadded_control_is_rejected(seed):
    scene = analytic.cap_sphere(1.0, 0.7, 1.0, 1.0)
    options = path.PathOptions("uniform")
    fixed = termination.FixedDepth(3)
    reference = _reference(scene, truncation=3)
    level = float(tests.sidak(ALPHA, 2))
    good = _run(scene, options, fixed, sequences.Sobol("owen"), seed)
    assert not tests.mean_test(good, reference, alpha=level).reject
    bad = _run(scene, options, fixed, sequences.Sobol("none"), seed)
    assert tests.mean_test(bad, reference, alpha=level).reject
