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

import math
from typing import Any, NamedTuple

import numpy as np

from . import distributions as _dist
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
    "TailIndex",
    "tail_index",
    "heavier_than",
    "batch_means_test",
    "paired_test",
    "Chi2Result",
    "chi2_gof",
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

    def __repr__(self) -> str:
        """Plain Python numbers (``0.5``, ``False``, lists for arrays), not
        ``np.float64(0.5)`` and ``np.False_``: the repr is read by people."""
        fields = ", ".join(f"{k}={_plain(v)!r}" for k, v in self._asdict().items())
        return f"TestResult({fields})"

    __str__ = __repr__


def _plain(value):
    """numpy scalars and arrays as Python scalars and (nested) lists."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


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
        tail_index: Hill estimate of the tail index of the samples (see
            :func:`tail_index`); NaN when :func:`diagnose` was given moments only.
        tail_index_stderr: Its asymptotic standard error (NaN without samples).
    """

    n: Any
    kurtosis: Any
    max_share: Any
    variance_rel_stderr: Any
    reliable: Any
    reasons: tuple[str, ...]
    tail_index: Any = float("nan")
    tail_index_stderr: Any = float("nan")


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
        p = 2.0 * _dist.t_sf(np.abs(t), dof)  # dof <= 0: NaN (no test)
        half = _dist.t_isf(alpha / 2.0, dof) * se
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
        diff = a.mean - b.mean
        t = diff / se
        p = 2.0 * _dist.t_sf(np.abs(t), dof)
        half = _dist.t_isf(alpha / 2.0, dof) * se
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
    samples: Any | None = None,
    tail_index_threshold: float = 4.0,
    tail_index_level: float = 0.95,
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

    * (only when ``samples`` are given) the Hill tail index of the samples
      (:func:`tail_index`) is significantly below ``tail_index_threshold``
      (default 4): the upper end of its two-sided ``tail_index_level`` (95%)
      confidence interval, ``alpha_hat + z * se``, lies below 4, so the fourth
      moment is infinite (below 2: the variance too).  Then the sample variance
      converges slower than ``1/sqrt(n)`` (or not at all) and the t statistic is not
      t-distributed at any practical ``n``.  A light tail (Gaussian, exponential,
      bounded) gives a large or infinite estimate and never trips this check;
      nor does a lattice tail (:attr:`TailIndex.discrete`), where Hill's estimator
      is biased.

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
        samples: Optional raw samples, the sample axis last and the batch shape of
            ``m`` before it; enables the tail-index check (moments alone have no
            order statistics).
        tail_index_threshold: The tail index below which (significantly) the
            samples count as too heavy-tailed for a t-test (4: infinite kurtosis).
        tail_index_level: Confidence level of the tail index's interval.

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
    index = se_index = np.full(np.shape(n), np.nan)
    fat = np.zeros(np.shape(n), dtype=bool)
    if samples is not None:
        ti = tail_index(samples)
        index = np.broadcast_to(np.asarray(ti.index, np.float64), np.shape(n))
        se_index = np.broadcast_to(np.asarray(ti.stderr, np.float64), np.shape(n))
        fat = checked & heavier_than(ti, tail_index_threshold, tail_index_level)
    reliable = ~(few | nonfinite | heavy | noisy | fat)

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
    if fat.any():
        i = _where_worst(-index, fat) if batch else ()
        z = _dist.norm_isf((1.0 - _check_alpha(tail_index_level)) / 2.0)
        what = (
            "the variance is infinite"
            if index[i] + z * se_index[i] < 2.0
            else "the fourth moment is infinite"
        )
        where = f"{int(fat.sum())} of {total} entries: " if batch else ""
        at = f" (entry {i})" if batch else ""
        reasons.append(
            f"{where}Hill tail index {index[i]:.3g} ± {se_index[i]:.2g}{at}, "
            f"significantly below {tail_index_threshold:g}: {what} (heavy tail), "
            "the t-test is not calibrated"
        )
    return Diagnostics(
        n=_out(n),
        kurtosis=_out(kurt),
        max_share=_out(share),
        variance_rel_stderr=_out(rse),
        reliable=_out(reliable),
        reasons=tuple(reasons),
        tail_index=_out(index),
        tail_index_stderr=_out(se_index),
    )


class TailIndex(NamedTuple):
    """Hill estimate of a tail index (see :func:`tail_index`).

    Attributes:
        index: ``alpha_hat``; ``inf`` for a tail with no spread among the largest
            deviations (bounded data), NaN when too few samples deviate at all.
        stderr: Asymptotic standard error ``alpha_hat / sqrt(k)``.
        k: Number of order statistics used.
        discrete: True where fewer than half of the ``k + 1`` largest deviations
            are distinct values (a lattice tail, e.g. integer counts or one value
            per path length): Hill's estimator assumes a continuous tail and is
            biased low there (a geometric count reads ~1.4), so :func:`diagnose`
            does not use it.
    """

    index: Any
    stderr: Any
    k: Any
    discrete: Any = False


#: Fewest order statistics a tail-index estimate is made from.
MIN_TAIL_K = 10


def tail_k(n: int) -> int:
    """Order statistics :func:`tail_index` uses by default: ``ceil(sqrt(n))``, at
    least :data:`MIN_TAIL_K` (k = 100 of 1e4 samples, 1000 of 1e6)."""
    return max(MIN_TAIL_K, math.ceil(math.sqrt(n)))


def tail_index(samples: Any, k: int | None = None) -> TailIndex:
    """Estimates the tail index of samples with the Hill estimator.

    A distribution has tail index ``alpha`` when ``P(|X| > x) ~ C x^-alpha``: its
    moments of order below ``alpha`` are finite, those above infinite (the variance
    is finite iff ``alpha > 2``, the fourth moment iff ``alpha > 4``).  With
    ``y = |x - median(x)|`` (both tails, centred: a shift does not move the tail but
    biases the estimate at finite ``n``) and ``y_(1) >= ... >= y_(n)`` its order
    statistics, Hill's estimator is

        1 / alpha_hat = (1/k) sum_{i=1}^{k} ln(y_(i) / y_(k+1)),

    asymptotically normal with standard error ``alpha_hat / sqrt(k)`` (Hill 1975;
    Hall 1982) when ``k -> inf`` and ``k / n -> 0``.  The default
    ``k = ceil(sqrt(n))`` (:func:`tail_k`) is the usual compromise between the
    variance (small k) and the bias from the body of the distribution (large k).

    For a light tail the estimate is large and grows with ``n`` (about ``u**2`` for
    a Gaussian, ``u`` for an exponential, ``u`` the threshold ``y_(k+1)`` in units of
    the scale: ~7 and ~5 at ``n = 1e4``); a bounded or discrete tail whose ``k + 1``
    largest deviations are all equal gives ``inf``.  Where fewer than ``k + 1``
    deviations are positive (a mostly constant sample), ``k`` is reduced to the
    positive ones less one; below :data:`MIN_TAIL_K` the estimate is NaN.

    Args:
        samples: Array ``[..., n]``, the sample axis last (vectorised over the rest).
        k: Order statistics to use (default :func:`tail_k` of ``n``).

    Returns:
        :class:`TailIndex` with the batch shape.

    References:
        B. M. Hill, "A simple general approach to inference about the tail of a
        distribution", Annals of Statistics 3(5), 1163-1174, 1975.
        P. Hall, "On some simple estimates of an exponent of regular variation",
        J. Royal Statistical Society B 44(1), 37-42, 1982.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 0 or x.shape[-1] < 2:
        raise ValueError("tail_index: samples need a sample axis (last) of length >= 2")
    n = x.shape[-1]
    k_max = tail_k(n) if k is None else int(k)
    if not 1 <= k_max < n:
        raise ValueError(f"tail_index: k must lie in [1, n), got {k_max} for n = {n}")
    y = np.abs(x - np.median(x, axis=-1, keepdims=True))
    top = -np.sort(-np.partition(y, n - k_max - 1, axis=-1)[..., n - k_max - 1 :])
    positive = np.sum(y > 0, axis=-1)
    kk = np.minimum(k_max, positive - 1)
    ok = kk >= min(MIN_TAIL_K, k_max)
    kk_safe = np.where(ok, kk, 1)
    threshold = np.take_along_axis(top, kk_safe[..., None], axis=-1)
    rank = np.arange(k_max + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        logs = np.log(top[..., :-1] / threshold)
        logs = np.where(rank[:-1] < kk_safe[..., None], logs, 0.0)
        h = np.sum(logs, axis=-1) / kk_safe
        alpha = np.where(h > 0, 1.0 / h, np.inf)
        se = alpha / np.sqrt(kk_safe)
    alpha = np.where(ok, alpha, np.nan)
    se = np.where(ok, se, np.nan)
    distinct = 1 + np.sum(np.diff(top, axis=-1) != 0, axis=-1)
    return TailIndex(
        index=_out(alpha),
        stderr=_out(se),
        k=_out(np.where(ok, kk, 0)),
        discrete=_out(2 * distinct < k_max + 1),
    )


def _sample_moments(x: np.ndarray) -> Moments:
    """Float64 moments of samples along the last axis, on the host (numpy)."""
    x = np.asarray(x, dtype=np.float64)
    mean = x.mean(axis=-1)
    d = x - mean[..., None]
    d2 = d * d
    return Moments(
        count=np.full(mean.shape, float(x.shape[-1])),
        mean=mean,
        m2=d2.sum(-1),
        m3=(d2 * d).sum(-1),
        m4=(d2 * d2).sum(-1),
        min=x.min(-1),
        max=x.max(-1),
    )


def batch_means_test(
    samples: Any,
    reference: Any,
    batches: int = 32,
    alpha: float = 1e-4,
    *,
    rtol: float = 1e-5,
    atol: float = 0.0,
) -> TestResult:
    """Tests the mean of a *correlated* sequence against a reference (batch means).

    The sequence ``x_1 .. x_n`` (e.g. a Markov chain) is cut into ``B`` contiguous
    batches of ``b = n // B`` samples (the last ``n - B b`` are dropped); when ``b``
    is much longer than the correlation time the batch means are nearly independent
    and nearly normal, and a Student t-test on them with ``B - 1`` degrees of
    freedom is calibrated.  The plain t-test on correlated samples is not: for an
    AR(1) chain with coefficient ``phi`` its standard error is too small by
    ``sqrt((1 + phi) / (1 - phi))`` (4.4 at ``phi = 0.9``).  Few batches cost
    power (``B - 1`` degrees of freedom), too few samples per batch cost
    calibration; ``B`` of 20-50 is the usual choice (Schmeiser 1982).  Zero-variance
    batch means are handled as in :func:`mean_test`.

    Args:
        samples: Array ``[..., n]``, the sequence along the last axis.
        reference: Known expected value, broadcastable to the batch shape.
        batches: ``B``, at least 2 and at most ``n``.
        alpha: Level of the test.
        rtol, atol: Tolerances of the zero-variance comparison.

    Returns:
        :class:`TestResult` with method ``"batch-means-t"``.

    References:
        B. Schmeiser, "Batch size effects in the analysis of simulation output",
        Operations Research 30(3), 556-568, 1982.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 0:
        raise ValueError("batch_means_test: samples need a sample axis (last)")
    n = x.shape[-1]
    if int(batches) != batches or not 2 <= batches <= n:
        raise ValueError(
            f"batch_means_test: batches must be an integer in [2, n = {n}], got "
            f"{batches}"
        )
    b = n // int(batches)
    means = x[..., : b * int(batches)].reshape(x.shape[:-1] + (int(batches), b))
    result = mean_test(
        _sample_moments(means.mean(axis=-1)), reference, alpha, rtol=rtol, atol=atol
    )
    return result._replace(method=result.method.replace("student-t", "batch-means-t"))


def paired_test(
    x: Any,
    y: Any,
    alpha: float = 1e-4,
    *,
    rtol: float = 1e-5,
    atol: float = 0.0,
) -> TestResult:
    """Tests whether two estimators run on *shared random numbers* have equal means.

    Samples ``x_i`` and ``y_i`` are paired: they used the same random numbers (our
    estimators given the same seed read the same stream addresses (seed, query,
    sample, bounce), so sample ``i`` of two configurations starts from the same
    uniforms).  The test is a one-sample t-test of ``d_i = x_i - y_i`` against 0, with
    ``n - 1`` degrees of freedom.  Its standard error is
    ``sqrt((var x + var y - 2 cov(x, y)) / n)``: when the estimators are strongly
    positively correlated it is far smaller than Welch's ``sqrt((var x + var y) /
    n)``, so a small difference of means is detected with far fewer samples.  It is
    only valid for paired samples (independent ones lose ``n - 1`` degrees of freedom
    of Welch for nothing).  Where every difference is (nearly) the same the pair is
    reported ``exact`` as in :func:`mean_test`.

    Args:
        x: Samples ``[..., n]`` of the first estimator (sample axis last).
        y: Samples of the second, same shape, paired with ``x`` element by element.
        alpha: Level of the test.
        rtol, atol: Tolerances of the zero-variance comparison (relative to the
            larger mean of ``x`` and ``y``).

    Returns:
        :class:`TestResult` whose ``estimate`` is ``mean(x) - mean(y)``, method
        ``"paired-t"``.
    """
    a = np.asarray(x, dtype=np.float64)
    b = np.asarray(y, dtype=np.float64)
    if a.shape != b.shape or a.ndim == 0:
        raise ValueError(
            f"paired_test: x and y must have the same shape with a sample axis, got "
            f"{a.shape} and {b.shape}"
        )
    scale = np.maximum(np.abs(a.mean(-1)), np.abs(b.mean(-1)))
    result = mean_test(
        _sample_moments(a - b), 0.0, alpha, rtol=0.0, atol=atol + rtol * scale
    )
    return result._replace(method=result.method.replace("student-t", "paired-t"))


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


class Chi2Result(NamedTuple):
    """Outcome of :func:`chi2_gof`."""

    statistic: float
    dof: int
    p_value: float  # upper tail; 0 when a sample fell in a cell of zero probability
    pooled: int  # cells pooled because their expected count was below ``min_expected``

    def reject(self, alpha: float) -> bool:
        return self.p_value <= alpha


def chi2_gof(observed, expected, min_expected: float = 5.0) -> Chi2Result:
    """Pearson's χ² goodness of fit of counts against expected counts.

    The design of the sampler tests of Mitsuba and PBRT: ``expected`` is N times the
    pdf integrated over each cell (not renormalised, so a pdf that does not integrate
    to 1 fails too); cells whose expected count is below ``min_expected`` are pooled
    into one; a sample in a cell of zero probability gives χ² = inf (p = 0: immediate
    failure, pooled or not).  Degrees of freedom: the cells after pooling, minus one.
    """
    observed = np.asarray(observed, np.float64).ravel()
    expected = np.asarray(expected, np.float64).ravel()
    if observed.shape != expected.shape:
        raise ValueError(
            f"observed and expected must have the same size, got {observed.size} "
            f"and {expected.size}"
        )
    if np.any(expected < 0) or np.any(observed < 0):
        raise ValueError("counts and expected counts must be >= 0")
    small = expected < min_expected
    if np.any((expected == 0.0) & (observed > 0.0)):  # an impossible sample
        return Chi2Result(math.inf, max(int((~small).sum()), 1), 0.0, int(small.sum()))
    obs = np.r_[observed[~small], observed[small].sum()]
    exp = np.r_[expected[~small], expected[small].sum()]
    if exp[-1] == 0.0 and obs[-1] == 0.0:
        obs, exp = obs[:-1], exp[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(
            exp > 0, (obs - exp) ** 2 / exp, np.where(obs > 0, np.inf, 0.0)
        )
    stat = float(np.sum(terms))
    dof = max(obs.size - 1, 1)
    return Chi2Result(stat, dof, float(_dist.chi2_sf(stat, dof)), int(small.sum()))


def heavier_than(tail: TailIndex, threshold: float = 4.0, level: float = 0.95):
    """Whether a tail index is *significantly* below ``threshold``: the upper end of
    its two-sided ``level`` interval (normal, ``index ± z stderr``) is below it, and
    the tail is not a lattice (where Hill's estimator means nothing).  With
    ``threshold = 4`` the fourth moment is infinite, so a t-test is unreliable; with 2,
    the variance.  The rule of :func:`diagnose` and of ``mcrender calibrate``."""
    z = _dist.norm_isf((1.0 - _check_alpha(level)) / 2.0)
    index = np.asarray(tail.index, np.float64)
    with np.errstate(invalid="ignore"):
        upper = index + z * np.asarray(tail.stderr, np.float64)
    return _out((upper < threshold) & ~np.asarray(tail.discrete))
