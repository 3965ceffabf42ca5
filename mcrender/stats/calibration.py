"""Measured error rates of the bias test: calibration under the null, power against
a known bias.

A test is only worth its stated error rates, so they are measured here.  For an
estimator known to be unbiased on an analytic scene (exact reference from the closed
forms of :mod:`mcrender.scenes.analytic`) the test the toolkit runs
(:func:`~mcrender.stats.tests.mean_test` on ``n`` samples) is repeated on ``R``
independent replications:

* the number of rejections ``K`` is Binomial(R, alpha) for a calibrated test; the
  report gives the rate ``K / R`` with its exact Clopper-Pearson interval
  (:func:`clopper_pearson`), which must cover alpha;
* the ``R`` p-values must be uniform on (0, 1): Kolmogorov-Smirnov test
  (``scipy.stats.kstest``); a t-test that is calibrated at one alpha only, or whose
  p-values pile up near 0 or 1, fails it.

For FixedDepth(N), whose bias ``-sum_{k>N} L_k`` is exact
(:func:`~mcrender.scenes.analytic.truncation_bias`), the rejection rate against the
*unbiased* reference is the test's power; it is measured on a grid of sample counts
and compared with the power of the two-sided t-test at the exact standard deviation
(:func:`t_test_power`, noncentral t).  Heavy-tailed rows (closed form says infinite
variance, or :func:`~mcrender.stats.tests.diagnose` flags them) get the same
measurement, which shows why they are reported "not testable": their rejection rate
and p-values are off.

Replications are independent because sample ``s`` of query ``q`` reads stream
address ``(seed, q, s, ...)``: :func:`replicate` runs ``R`` copies of the query ray
as ``R`` queries in **one** compiled :func:`~mcrender.stats.harness.run` and gets
``R`` independent sets of moments.  The power grid ``n_0 2^j`` (``j = 0..J``) is one
run too: ``R 2^J`` queries of ``n_0`` samples, replication ``r`` at ``n_0 2^j`` the
exact merge of its first ``2^j`` queries (nested: the grid points of one replication
share samples, so they are correlated, but each is exactly a replication of the test
at its ``n``).

The pure functions (:func:`clopper_pearson`, :func:`rejection_summary`,
:func:`t_test_power`, :func:`power_from_blocks`) work on numpy arrays; the study
that runs a config (:func:`mcrender.studies.calibration.calibrate`) is one floor up.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from mcrender import limits
from mcrender._lazy import scipy_stats as _st
from mcrender.stats import harness, tests
from mcrender.stats import moments as mom
from mcrender.types import Ray

__all__ = [
    "RateSummary",
    "clopper_pearson",
    "rejection_summary",
    "t_test_power",
    "power_from_blocks",
    "replicate",
    "check_arguments",
    "DEFAULT_REPLICATIONS",
    "DEFAULT_ALPHA",
    "POWER_POINTS",
]

#: Replications the issue asks for (at least); fewer only draw a warning.
DEFAULT_REPLICATIONS = 1000
#: Level of the calibrated test: the config's family-wise 1e-4 would give 0.1
#: expected rejections in 1000 replications, too few to measure a rate.
DEFAULT_ALPHA = 0.05
#: Grid of the power curve: n / 2^(POWER_POINTS - 1) ... n, doubling.
POWER_POINTS = 7
#: Samples of the pooled tail-index estimate of each row (harness.samples; at most
#: R x n).
TAIL_SAMPLES = 100_000
#: Level of the KS test of the p-values in a row's verdict.
KS_LEVEL = 1e-3
#: Channel of the luminance in harness statistics.
_Y = 3


class RateSummary(NamedTuple):
    """Rejections of ``R`` replications: count, rate and its exact interval."""

    rejections: int
    replications: int
    rate: float
    ci_low: float
    ci_high: float


def clopper_pearson(k: Any, n: Any, level: float = 0.95) -> tuple[Any, Any]:
    """Exact (Clopper-Pearson) confidence interval of a binomial proportion.

    The interval ``[B(a/2; k, n - k + 1), B(1 - a/2; k + 1, n - k)]`` with ``B`` the
    Beta quantile and ``a = 1 - level``; the lower end is 0 for ``k = 0`` and the
    upper 1 for ``k = n``.  It covers the true proportion with probability at least
    ``level`` for every proportion (Clopper & Pearson 1934).

    Args:
        k: Successes (array or scalar), ``0 <= k <= n``.
        n: Trials, ``n >= 1``.
        level: Confidence level in (0, 1).

    Returns:
        ``(low, high)``, float arrays (numpy scalars for scalar input).

    References:
        C. J. Clopper, E. S. Pearson, "The use of confidence or fiducial limits
        illustrated in the case of the binomial", Biometrika 26(4), 404-413, 1934.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    k = np.asarray(k, np.float64)
    n = np.asarray(n, np.float64)
    if np.any(n < 1) or np.any((k < 0) | (k > n)):
        raise ValueError("clopper_pearson: need 0 <= k <= n and n >= 1")
    a = 1.0 - level
    with np.errstate(invalid="ignore"):
        low = np.where(k > 0, _st.beta.ppf(a / 2, k, n - k + 1), 0.0)
        high = np.where(k < n, _st.beta.ppf(1 - a / 2, k + 1, n - k), 1.0)
    return low[()] if low.ndim == 0 else low, high[()] if high.ndim == 0 else high


def rejection_summary(reject: Any, level: float = 0.95) -> RateSummary:
    """The rejection rate of a boolean array of replications with its interval."""
    r = np.asarray(reject, bool).ravel()
    if r.size < 1:
        raise ValueError("rejection_summary: no replication")
    k = int(r.sum())
    low, high = clopper_pearson(k, r.size, level)
    return RateSummary(k, int(r.size), k / r.size, float(low), float(high))


def t_test_power(bias: float, sd: float, n: Any, alpha: float) -> Any:
    """Power of the two-sided one-sample t-test against a true shift ``bias``.

    With normal samples of standard deviation ``sd``, ``T = (mean - ref) / (s /
    sqrt(n))`` is noncentral t with ``n - 1`` degrees of freedom and noncentrality
    ``delta = bias sqrt(n) / sd``; the test rejects when ``|T| > t_{1-alpha/2, n-1}``:

        power = P(T > t_crit) + P(T < -t_crit).

    For non-normal samples this is the large-``n`` approximation (the CLT makes the
    mean normal; the skewness of the samples moves the two tails by O(1/sqrt(n))).
    ``sd = 0`` gives power 1 for any non-zero bias (the exact comparison).

    Args:
        bias: True mean minus the tested reference.
        sd: Standard deviation of one sample.
        n: Sample counts (array), ``>= 2``.
        alpha: Level of the test.

    Returns:
        Power at each ``n`` (float array; numpy scalar for scalar ``n``).
    """
    n = np.asarray(n, np.float64)
    if sd == 0.0:
        out = np.full(n.shape, 1.0 if bias != 0.0 else alpha)
    else:
        df = n - 1.0
        delta = abs(bias) * np.sqrt(n) / sd
        crit = _st.t.isf(alpha / 2.0, df)
        out = _st.nct.sf(crit, df, delta) + _st.nct.cdf(-crit, df, delta)
    return out[()] if out.ndim == 0 else out


def power_from_blocks(
    blocks: mom.Moments, reference: float, alpha: float, level: float = 0.95
) -> list[tuple[float, RateSummary]]:
    """Rejection rates at doubling sample counts from ``[R, 2^J]`` block moments.

    Replication ``r`` at grid point ``j`` pools blocks ``[0, 2^j)`` of row ``r``
    (exact merge), and is tested against ``reference`` at level ``alpha``.

    Returns:
        ``[(n_j, RateSummary), ...]`` for ``j = 0..J``.
    """
    h = mom.to_host(blocks)
    r, width = h.count.shape
    if width & (width - 1):
        raise ValueError(f"power_from_blocks: {width} blocks is not a power of 2")
    out = []
    j = 1
    while j <= width:
        pooled = mom.reduce(mom.Moments(*(f[:, :j] for f in h)), axis=1)
        test = tests.mean_test(pooled, reference, alpha)
        out.append((float(pooled.count[0]), rejection_summary(test.reject, level)))
        j *= 2
    return out


def replicate(
    estimator,
    scene,
    ray: Ray,
    params,
    n: int,
    replications: int,
    seed: int,
    on_chunk: Callable[[int], None] | None = None,
) -> mom.Moments:
    """Luminance moments ``[replications]`` of ``replications`` independent runs of
    ``n`` samples: query ``r`` (stream address ``(seed, r, ...)``) is replication
    ``r``; one compiled harness run for all of them."""
    origin = np.broadcast_to(np.asarray(ray.origin, np.float32), (replications, 3))
    direction = np.broadcast_to(
        np.asarray(ray.direction, np.float32), (replications, 3)
    )
    res = harness.run(
        estimator, scene, Ray(np.array(origin), np.array(direction)), params, n,
        seed=seed, record_depth=1, on_chunk=on_chunk,
    )  # fmt: skip
    return mom.Moments(*(np.asarray(f, np.float64)[:, _Y] for f in res.estimate))


def check_arguments(replications: int, samples: int, alpha: float) -> list[str]:
    """Validates the arguments; returns warnings (ValueError names a bad one)."""
    if int(replications) != replications or replications < 2:
        raise ValueError(f"--replications must be an integer >= 2, got {replications}")
    if int(samples) != samples or samples < 2:
        raise ValueError(f"--samples must be an integer >= 2, got {samples}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"--alpha must lie in (0, 1), got {alpha:g}")
    # a fixed-depth row runs its replications as this many queries each (the power
    # grid's blocks); like the pixels of an image, each holds its statistics
    blocks = 2 ** (POWER_POINTS - 1)
    limits.check_memory(
        limits.image_bytes(replications * blocks, 1),
        f"--replications: {replications} replications ({blocks} queries each for a "
        "fixed-depth row) need",
    )
    warnings = []
    if replications < DEFAULT_REPLICATIONS:
        warnings.append(
            f"{replications} replications: below {DEFAULT_REPLICATIONS} the rejection "
            "rate is measured to worse than ±1.4% (at alpha = 0.05)"
        )
    if alpha * replications < 5:
        warnings.append(
            f"alpha x replications = {alpha * replications:.3g}: fewer than 5 "
            "rejections expected, the rate's interval is wide"
        )
    if samples < 100:
        warnings.append(f"{samples} samples: too few for the tail diagnostics")
    return warnings
