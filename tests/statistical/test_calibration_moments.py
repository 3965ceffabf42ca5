"""Calibration of :func:`mcrender.stats.mean_test` on data where the truth is known.

Each test runs ``mean_test`` at level ``alpha = 0.05`` on ``R = 2000`` independent
datasets of ``n = 200`` samples (fixed seeds), reduced on the device in float32 by
``from_samples`` and tested on the host.  Under the null the number of rejections is
Binomial(R, alpha) for a calibrated test; we check it with a two-sided exact binomial
test at level 1e-4 (``scipy.stats.binomtest``), so a correct implementation fails
with probability 1e-4 per case (and never, with the fixed seeds, once it passes).
For power, the datasets are shifted by 0.3 standard deviations (4.2 standard errors
of the mean at n = 200, theoretical power ~0.99) and must be rejected at a rate
above 0.9.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as st

from mcrender.stats import from_samples, mean_test, to_host

ALPHA = 0.05
R = 2000
N = 200
CHECK_LEVEL = 1e-4

Sampler = Callable[[np.random.Generator, tuple[int, int]], np.ndarray]

CASES: dict[str, tuple[Sampler, float, float]] = {
    # name: (sampler, true mean, standard deviation)
    "normal": (lambda g, s: g.normal(2.0, 1.5, size=s), 2.0, 1.5),
    "exponential": (lambda g, s: g.exponential(0.5, size=s), 0.5, 0.5),
}


def _rejections(x: np.ndarray, reference: float) -> int:
    m = to_host(from_samples(jnp.asarray(x, dtype=jnp.float32), axis=1))
    r = mean_test(m, reference, alpha=ALPHA)
    assert r.p_value.shape == (R,) and not np.any(np.isnan(r.p_value))
    return int(np.sum(r.reject))


@pytest.mark.statistical
@pytest.mark.parametrize("name", sorted(CASES))
def test_mean_test_rejection_rate_under_null(name: str) -> None:
    sampler, mean, _ = CASES[name]
    rng = np.random.default_rng(1234 + sorted(CASES).index(name))
    k = _rejections(sampler(rng, (R, N)), mean)
    p = st.binomtest(k, R, ALPHA).pvalue
    assert p > CHECK_LEVEL, f"{name}: {k}/{R} rejections at alpha={ALPHA}"


@pytest.mark.statistical
@pytest.mark.parametrize("name", sorted(CASES))
def test_mean_test_power_against_shift(name: str) -> None:
    sampler, mean, sd = CASES[name]
    rng = np.random.default_rng(4321 + sorted(CASES).index(name))
    x = sampler(rng, (R, N))
    for shift in (0.3 * sd, -0.3 * sd):
        k = _rejections(x, mean + shift)
        assert k / R > 0.9, f"{name}: power {k / R:.3f} for shift {shift:+.3g}"
