"""Hypothesis tests and reliability diagnostics computed from :class:`Moments`.

Everything here runs on the host (numpy float64, scipy) and vectorises over batch
shapes: pass moments whose fields are arrays and get arrays of statistics back (0-d
inputs give numpy scalars).

The tests are built for checking Monte Carlo estimators against references:
zero-variance estimators (every sample equal, e.g. an exact analytic branch) are
handled explicitly instead of producing ``0 / 0``: they are reported ``exact`` and
compared to the reference with a relative tolerance meant for float32 estimators.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from scipy import stats as _st

from .moments import (
    Moments,
    excess_kurtosis,
    max_share,
    stderr,
    to_host,
    variance,
    variance_stderr,
)

__all__ = [
    "TestResult",
    "mean_test",
    "welch_test",
    "sidak",
    "holm",
    "Diagnostics",
    "diagnose",
    "bias",
    "mse",
    "efficiency",
]


class TestResult(NamedTuple):
    """Outcome of a two-sided test on a mean (or a difference of means).

    Attributes:
        statistic: t statistic; for exact entries 0 (within tolerance) or ``±inf``.
        p_value: Two-sided p-value; for exact entries 1.0 or 0.0.
        estimate: The estimated mean (or difference of means).
        ci_low: Lower end of the confidence interval at level ``1 - alpha``.
        ci_high: Upper end of the confidence interval at level ``1 - alpha``.
        alpha: The level of the test.
        reject: True where the null hypothesis is rejected at level ``alpha``.
        exact: True where the estimator(s) had zero sample variance.
        method: Short name of the test.
    """

    __test__ = False  # not a pytest test class

    statistic: Any
    p_value: Any
    estimate: Any
    ci_low: Any
    ci_high: Any
    alpha: float
    reject: Any
    exact: Any
    method: str


class Diagnostics(NamedTuple):
    """Whether the error bars of an estimate can be trusted.

    Attributes:
        n: Number of samples.
        kurtosis: Excess kurtosis (NaN for zero variance).
        max_share: Share of the largest sample in the sum of squares.
        variance_rel_stderr: Standard error of the sample variance over the sample
            variance (0 for zero variance).
        reliable: True where no check failed.
        reasons: Human-readable sentences, one per failed check (for a batch, one
            per check summarising the failing entries); empty when reliable.
    """

    n: Any
    kurtosis: Any
    max_share: Any
    variance_rel_stderr: Any
    reliable: Any
    reasons: tuple[str, ...]


def _out(x: Any) -> Any:
    """Numpy scalar for 0-d results, array otherwise."""
    x = np.asarray(x)
    return x[()] if x.ndim == 0 else x


def _check_alpha(alpha: float) -> float:
    alpha = float(alpha)
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    return alpha


def _method(exact: np.ndarray, name: str) -> str:
    if exact.size and exact.all():
        return "exact"
    if exact.any():
        return f"{name}/exact"
    return name


#: Samples whose standard deviation is below this fraction of their mean differ only
#: by float32 rounding (about 8 ulps): the estimator is deterministic, "exact".
EXACT_SPREAD = 1e-6


def negligible_variance(var, mean):
    """Variance zero, or at the float32 rounding level of the samples (the "exact"
    criterion of the tests, shared with the plots)."""
    with np.errstate(invalid="ignore"):
        return (var == 0) | (var <= (EXACT_SPREAD * np.abs(mean)) ** 2)


def mean_test(
    m: Moments,
    reference: Any,
    alpha: float = 1e-4,
    *,
    rtol: float = 1e-5,
    atol: float = 0.0,
) -> TestResult:
    """Tests whether the mean of the sample distribution equals a known reference.

    Two-sided one-sample Student t-test with ``n - 1`` degrees of freedom and the
    matching confidence interval at level ``1 - alpha``.  Where the sample variance
    is zero, or the samples differ only by float32 rounding (standard deviation below
    :data:`EXACT_SPREAD` times the mean; ``n >= 2``), the estimator is reported
    ``exact``: the
    test rejects iff ``|mean - reference| > atol + rtol * |reference|``, with
    p-value 0.0 or 1.0, statistic ``±inf`` or 0 and a degenerate interval at the
    mean (never NaN).  Entries with ``n < 2`` give NaN statistics and never reject.

    Args:
        m: Moments of the estimator's samples (any batch shape).
        reference: The known expected value, broadcastable to the batch shape.
        alpha: Level of the test (and ``1 - alpha`` of the interval).
        rtol: Relative tolerance of the exact comparison (float32 round-off).
        atol: Absolute tolerance of the exact comparison.

    Returns:
        A :class:`TestResult`.
    """
    alpha = _check_alpha(alpha)
    h = to_host(m)
    ref = np.asarray(reference, dtype=np.float64)
    n = h.count
    var = variance(h)
    se = stderr(h)
    exact = (n >= 2) & negligible_variance(var, h.mean)
    diff = h.mean - ref
    dof = n - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        t = diff / se
        p = 2.0 * _st.t.sf(np.abs(t), np.where(dof > 0, dof, np.nan))
        half = _st.t.isf(alpha / 2.0, np.where(dof > 0, dof, np.nan)) * se
    close = np.abs(diff) <= atol + rtol * np.abs(ref)
    t = np.where(exact, np.where(close, 0.0, np.copysign(np.inf, diff)), t)
    p = np.where(exact, np.where(close, 1.0, 0.0), p)
    half = np.where(exact, 0.0, half)
    reject = np.where(exact, ~close, p <= alpha)
    est = h.mean + np.zeros_like(t)
    return TestResult(
        statistic=_out(t),
        p_value=_out(p),
        estimate=_out(est),
        ci_low=_out(est - half),
        ci_high=_out(est + half),
        alpha=alpha,
        reject=_out(reject.astype(bool)),
        exact=_out(exact & np.ones_like(reject, dtype=bool)),
        method=_method(np.asarray(exact), "student-t"),
    )


def welch_test(
    m1: Moments,
    m2: Moments,
    alpha: float = 1e-4,
    *,
    rtol: float = 1e-5,
    atol: float = 0.0,
) -> TestResult:
    """Tests whether two sample distributions have equal means (Welch's t-test).

    Two-sided test of ``mean1 - mean2 = 0`` with the unpooled standard error
    ``sqrt(s1**2 / n1 + s2**2 / n2)`` and the Welch-Satterthwaite degrees of freedom;
    the confidence interval is for the difference.  If one side has zero variance
    the formula reduces to a one-sample test against it.  Where *both* have zero
    variance they are reported ``exact`` and the test rejects iff
    ``|mean1 - mean2| > atol + rtol * max(|mean1|, |mean2|)`` (p-value 0.0 or 1.0).

    Args:
        m1: Moments of the first estimator's samples.
        m2: Moments of the second estimator's samples (broadcastable with ``m1``).
        alpha: Level of the test (and ``1 - alpha`` of the interval).
        rtol: Relative tolerance of the exact comparison.
        atol: Absolute tolerance of the exact comparison.

    Returns:
        A :class:`TestResult` whose ``estimate`` is ``mean1 - mean2``.
    """
    alpha = _check_alpha(alpha)
    a = to_host(m1)
    b = to_host(m2)
    va = variance(a)
    vb = variance(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        qa = va / a.count
        qb = vb / b.count
        se2 = qa + qb
        se = np.sqrt(se2)
        dof = se2 * se2 / (qa * qa / (a.count - 1.0) + qb * qb / (b.count - 1.0))
        dof = np.where(dof > 0, dof, np.nan)
        diff = a.mean - b.mean
        t = diff / se
        p = 2.0 * _st.t.sf(np.abs(t), dof)
        half = _st.t.isf(alpha / 2.0, dof) * se
    exact = (
        (a.count >= 2)
        & (b.count >= 2)
        & negligible_variance(va, a.mean)
        & negligible_variance(vb, b.mean)
    )
    scale = np.maximum(np.abs(a.mean), np.abs(b.mean))
    close = np.abs(diff) <= atol + rtol * scale
    t = np.where(exact, np.where(close, 0.0, np.copysign(np.inf, diff)), t)
    p = np.where(exact, np.where(close, 1.0, 0.0), p)
    half = np.where(exact, 0.0, half)
    reject = np.where(exact, ~close, p <= alpha)
    est = diff + np.zeros_like(t)
    return TestResult(
        statistic=_out(t),
        p_value=_out(p),
        estimate=_out(est),
        ci_low=_out(est - half),
        ci_high=_out(est + half),
        alpha=alpha,
        reject=_out(reject.astype(bool)),
        exact=_out(exact & np.ones_like(reject, dtype=bool)),
        method=_method(np.asarray(exact), "welch-t"),
    )


def sidak(alpha: float, m: Any) -> Any:
    """Returns the per-test level that keeps the family-wise error rate at ``alpha``.

    Šidák correction for ``m`` independent tests: ``1 - (1 - alpha)**(1 / m)``,
    computed as ``-expm1(log1p(-alpha) / m)`` to stay accurate for tiny levels.

    Args:
        alpha: Family-wise level, in (0, 1).
        m: Number of tests (>= 1), scalar or array.

    Returns:
        The per-test level (float, or array for array ``m``).
    """
    alpha = _check_alpha(alpha)
    m = np.asarray(m, dtype=np.float64)
    if np.any(m < 1):
        raise ValueError("sidak: the number of tests must be >= 1")
    return _out(-np.expm1(np.log1p(-alpha) / m))


def holm(p_values: Any, alpha: float = 0.05) -> np.ndarray:
    """Decides which hypotheses to reject, controlling the family-wise rate (Holm).

    Holm's step-down procedure: sort the ``m`` p-values ascending and reject
    ``H_(1), ..., H_(k-1)`` where ``k`` is the first rank with
    ``p_(k) > alpha / (m - k + 1)``.  NaN p-values count towards ``m`` and are never
    rejected.

    Args:
        p_values: Array of p-values, any shape.
        alpha: Family-wise level, in (0, 1).

    Returns:
        Boolean reject mask of the shape of ``p_values``.
    """
    alpha = _check_alpha(alpha)
    p = np.asarray(p_values, dtype=np.float64)
    flat = p.ravel()
    m = flat.size
    if m == 0:
        return np.zeros(p.shape, dtype=bool)
    order = np.argsort(flat, kind="stable")  # NaN sorts last
    thresholds = alpha / (m - np.arange(m, dtype=np.float64))
    passed = np.minimum.accumulate(flat[order] <= thresholds)
    reject = np.empty(m, dtype=bool)
    reject[order] = passed
    return reject.reshape(p.shape)


def _where_worst(values: np.ndarray, bad: np.ndarray) -> tuple[int, ...]:
    """Index of the worst (largest, NaN counting as worst) failing entry."""
    v = np.where(bad, np.nan_to_num(values, nan=np.inf), -np.inf)
    return tuple(int(i) for i in np.unravel_index(int(np.argmax(v)), values.shape))


def diagnose(
    m: Moments,
    *,
    min_count: int = 100,
    max_share_threshold: float = 0.05,
    variance_rse_threshold: float = 0.1,
) -> Diagnostics:
    """Judges whether the variance (hence the error bars) of an estimate is reliable.

    Moments alone cannot prove a variance finite; these checks catch the usual
    symptom of an infinite-variance (heavy-tailed) estimator, a few samples that
    dominate the second (and fourth) moment, and too-small sample counts.  An entry
    is unreliable if any of these holds:

    * ``n < min_count`` (default 100): too few samples to judge the tails.
    * Non-finite moments (an inf or NaN sample).
    * ``max_share > max_share_threshold`` (default 0.05): one sample holds more than
      5% of ``sum(x**2)``.  For a finite-variance estimator the largest of ``n``
      squares grows like a logarithm (light tails) while the sum grows like ``n``:
      at ``n = 1e4`` a unit exponential would need a sample above 31 to reach 5%
      (probability ~ ``1e4 * exp(-31.6)`` ~ 2e-10); a Gaussian, Bernoulli(0.1) or
      geometric sample stays below 0.5%, 0.2% and ~3% (geometric with p = 0.9)
      respectively.  For a Pareto tail of index 1.5 the ratio does not shrink with
      ``n`` (its mean tends to ``1 - 1.5 / 2 = 0.25``); at ``n = 1e5`` it is below
      5% in ~0.2% of the runs (simulation, 3000 runs).
    * ``variance_rel_stderr > variance_rse_threshold`` (default 0.1): the sample
      variance is known to worse than 10% (the standard error to worse than ~5%).
      For light tails this is ``~ sqrt((kurtosis + 2) / n)``: at ``n = 1e4``
      0.014 (Gaussian), 0.027 (Bernoulli(0.1)), 0.028 (exponential), 0.04
      (geometric, p = 0.9), with the largest of 400 simulated runs at most 0.052.
      It is shift invariant, so it also catches a heavy tail hidden by a large mean.
      For Pareto(1.5) at ``n = 1e5`` the smallest of 3000 simulated runs was 0.11.

    Zero-variance data are considered reliable (an exact estimator), with NaN
    kurtosis and ``variance_rel_stderr == 0``.  These thresholds assume ``n >= 1e4``
    for typical estimators: a Gaussian needs ``n >~ 200`` and an exponential
    ``n >~ 800`` to meet the variance criterion at all.

    Args:
        m: Moments (any batch shape).
        min_count: Smallest acceptable number of samples.
        max_share_threshold: Largest acceptable share of one sample in
            ``sum(x**2)``.
        variance_rse_threshold: Largest acceptable relative standard error of the
            sample variance.

    Returns:
        :class:`Diagnostics`; for a batch, ``reliable`` is an array and ``reasons``
        has one sentence per failed check, counting the failing entries and naming
        the worst.
    """
    h = to_host(m)
    n = h.count
    kurt = excess_kurtosis(h)
    share = max_share(h)
    var = variance(h)
    with np.errstate(divide="ignore", invalid="ignore"):
        rse = np.where(var == 0, 0.0, variance_stderr(h) / var)
    finite = np.isfinite(h.mean) & np.isfinite(h.m2) & np.isfinite(h.m4)
    finite &= (n == 0) | (np.isfinite(h.min) & np.isfinite(h.max))
    few = ~(n >= min_count)
    nonfinite = ~few & ~finite
    checked = ~few & finite
    heavy = checked & ~(share <= max_share_threshold)
    noisy = checked & ~(rse <= variance_rse_threshold)
    reliable = ~(few | nonfinite | heavy | noisy)

    batch = n.ndim > 0
    total = n.size
    reasons: list[str] = []
    if few.any():
        if batch:
            lo = float(np.min(np.where(few, n, np.inf)))
            reasons.append(
                f"{int(few.sum())} of {total} entries have fewer than {min_count} "
                f"samples (as few as {lo:.0f}): too few to judge the tails"
            )
        else:
            reasons.append(
                f"only {float(n):.0f} samples (fewer than {min_count}): too few to "
                "judge the tails"
            )
    if nonfinite.any():
        reasons.append(
            f"{int(nonfinite.sum())} of {total} entries have non-finite moments (an "
            "inf or NaN sample): estimates unusable"
            if batch
            else "non-finite moments (an inf or NaN sample): estimate unusable"
        )
    if heavy.any():
        if batch:
            i = _where_worst(share, heavy)
            reasons.append(
                f"{int(heavy.sum())} of {total} entries: the largest sample holds up "
                f"to {share[i]:.0%} of the sum of squares (entry {i}): variance may "
                "be infinite (heavy tail)"
            )
        else:
            reasons.append(
                f"largest sample holds {float(share):.0%} of the sum of squares: "
                "variance may be infinite (heavy tail)"
            )
    if noisy.any():
        if batch:
            i = _where_worst(rse, noisy)
            reasons.append(
                f"{int(noisy.sum())} of {total} entries: the sample variance has up "
                f"to {rse[i]:.0%} relative standard error (entry {i}, excess "
                f"kurtosis {kurt[i]:.3g}): error bars are unreliable"
            )
        else:
            reasons.append(
                f"sample variance has {float(rse):.0%} relative standard error "
                f"(excess kurtosis {float(kurt):.3g}): error bars are unreliable"
            )
    return Diagnostics(
        n=_out(n),
        kurtosis=_out(kurt),
        max_share=_out(share),
        variance_rel_stderr=_out(rse),
        reliable=_out(reliable),
        reasons=tuple(reasons),
    )


def bias(m: Moments, reference: Any) -> Any:
    """Estimates the bias of the estimator: ``mean - reference``.

    Args:
        m: Moments of the estimator's samples.
        reference: The true value, broadcastable to the batch shape.

    Returns:
        Float64 array (numpy scalar for 0-d) of the broadcast shape.
    """
    h = to_host(m)
    return _out(h.mean - np.asarray(reference, dtype=np.float64))


def mse(m: Moments, reference: Any) -> Any:
    """Estimates the per-sample mean squared error: ``variance + bias**2``.

    This is the MSE of a single sample of the estimator (the MSE of the mean of
    ``n`` samples is ``variance / n + bias**2``).

    Args:
        m: Moments of the estimator's samples.
        reference: The true value, broadcastable to the batch shape.

    Returns:
        Float64 array (numpy scalar for 0-d); NaN for ``n < 2``.
    """
    b = np.asarray(bias(m, reference))
    return _out(variance(m) + b * b)


def efficiency(variance: Any, cost: Any) -> Any:
    """Estimates the efficiency of an estimator: ``1 / (variance * cost)``.

    Args:
        variance: Per-sample variance (or MSE).
        cost: Per-sample cost (time, rays, ...), broadcastable with ``variance``.

    Returns:
        Float64 array (numpy scalar for 0-d); ``inf`` where the variance is 0 and
        the cost positive.
    """
    v = np.asarray(variance, dtype=np.float64)
    c = np.asarray(cost, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        e = 1.0 / (v * c)
    return _out(np.where((v == 0) & (c > 0), np.inf, e))
