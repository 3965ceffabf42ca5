"""Unit tests of mcrender.stats.tests (hypothesis tests and diagnostics)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as st

from mcrender.stats import moments as mo
from mcrender.stats import tests as T


def np_moments(x: np.ndarray, axis: int = 0) -> mo.Moments:
    """Float64 moments computed directly with numpy."""
    x = np.asarray(x, dtype=np.float64)
    mean = x.mean(axis=axis, keepdims=True)
    d = x - mean
    return mo.Moments(
        count=np.full(mean.squeeze(axis).shape, float(x.shape[axis])),
        mean=mean.squeeze(axis),
        m2=(d**2).sum(axis),
        m3=(d**3).sum(axis),
        m4=(d**4).sum(axis),
        min=x.min(axis),
        max=x.max(axis),
    )


def test_mean_test_matches_scipy() -> None:
    rng = np.random.default_rng(20)
    x = rng.normal(0.3, 1.0, size=50)
    r = T.mean_test(np_moments(x), 0.0, alpha=0.05)
    ref = st.ttest_1samp(x, 0.0)
    assert r.statistic == pytest.approx(ref.statistic, rel=1e-10)
    assert r.p_value == pytest.approx(ref.pvalue, rel=1e-8)
    lo, hi = ref.confidence_interval(0.95)
    assert (r.ci_low, r.ci_high) == pytest.approx((lo, hi), rel=1e-10)
    assert r.reject == (ref.pvalue <= 0.05)
    assert not r.exact and r.method == "student-t"


def test_mean_test_accepts_truth_rejects_shift() -> None:
    rng = np.random.default_rng(21)
    x = rng.exponential(2.0, size=(100_000, 2))
    m = np_moments(x)
    ok = T.mean_test(m, 2.0)
    assert not np.any(ok.reject)
    assert np.all((ok.ci_low < 2.0) & (2.0 < ok.ci_high))
    bad = T.mean_test(m, 2.05)  # shift of ~8 standard errors
    assert np.all(bad.reject) and np.all(bad.p_value < 1e-10)
    per_entry = T.mean_test(m, np.array([2.0, 2.05]))
    np.testing.assert_array_equal(per_entry.reject, [False, True])


def test_ci_coverage() -> None:
    rng = np.random.default_rng(22)
    x = rng.normal(1.0, 3.0, size=(400, 100))
    r = T.mean_test(np_moments(x, axis=1), 1.0, alpha=0.1)
    covered = np.mean((r.ci_low <= 1.0) & (1.0 <= r.ci_high))
    assert covered == pytest.approx(0.9, abs=0.05)
    np.testing.assert_array_equal(~r.reject, (r.ci_low <= 1.0) & (1.0 <= r.ci_high))


def test_mean_test_exact_zero_variance() -> None:
    const = mo.to_host(mo.from_samples(np.full((1000, 3), 0.3, np.float32)))
    r = T.mean_test(const, 0.3)
    assert np.all(r.exact) and not np.any(r.reject) and r.method == "exact"
    for f in (r.statistic, r.p_value, r.estimate, r.ci_low, r.ci_high):
        assert not np.any(np.isnan(f))
    np.testing.assert_array_equal(r.p_value, 1.0)
    wrong = T.mean_test(const, np.array([0.3, 0.31, 0.0]))
    np.testing.assert_array_equal(wrong.reject, [False, True, True])
    np.testing.assert_array_equal(wrong.p_value, [1.0, 0.0, 0.0])
    assert not np.any(np.isnan(wrong.statistic))
    zero = T.mean_test(mo.to_host(mo.from_samples(np.zeros(10))), 0.0)
    assert zero.exact and not zero.reject and zero.p_value == 1.0


def test_mean_test_mixed_and_degenerate() -> None:
    rng = np.random.default_rng(23)
    x = np.stack([np.full(500, 1.0), rng.normal(1.0, 1.0, 500)], axis=1)
    r = T.mean_test(np_moments(x), 1.0)
    np.testing.assert_array_equal(r.exact, [True, False])
    assert r.method == "student-t/exact" and not np.any(r.reject)
    single = T.mean_test(np_moments(np.array([2.0])), 0.0)
    assert np.isnan(single.p_value) and not single.reject and not single.exact


def test_welch_test() -> None:
    rng = np.random.default_rng(24)
    a = rng.normal(1.0, 1.0, size=300)
    b = rng.normal(1.5, 3.0, size=120)
    r = T.welch_test(np_moments(a), np_moments(b), alpha=0.01)
    ref = st.ttest_ind(a, b, equal_var=False)
    assert r.statistic == pytest.approx(ref.statistic, rel=1e-10)
    assert r.p_value == pytest.approx(ref.pvalue, rel=1e-8)
    lo, hi = ref.confidence_interval(0.99)
    assert (r.ci_low, r.ci_high) == pytest.approx((lo, hi), rel=1e-10)
    same = rng.normal(0.0, 1.0, size=(2, 50_000, 2))
    r_same = T.welch_test(np_moments(same[0]), np_moments(same[1]))
    assert not np.any(r_same.reject)
    r_diff = T.welch_test(np_moments(same[0] + 0.05), np_moments(same[1]))
    assert np.all(r_diff.reject)


def test_welch_test_zero_variance() -> None:
    c1 = np_moments(np.full(100, 0.5))
    c2 = np_moments(np.full(80, np.float32(0.5)))
    c3 = np_moments(np.full(80, 0.6))
    r = T.welch_test(c1, c2)
    assert r.exact and not r.reject and r.p_value == 1.0
    r = T.welch_test(c1, c3)
    assert r.exact and r.reject and r.p_value == 0.0 and not np.isnan(r.statistic)
    # one side exact: a one-sample test against its value
    rng = np.random.default_rng(25)
    x = rng.normal(0.5, 1.0, size=200)
    half = T.welch_test(np_moments(x), c1)
    one = T.mean_test(np_moments(x), 0.5)
    assert not half.exact
    assert half.p_value == pytest.approx(one.p_value, rel=1e-10)


def test_sidak_and_holm() -> None:
    assert T.sidak(0.05, 1) == pytest.approx(0.05)
    assert T.sidak(0.05, 10) == pytest.approx(1 - 0.95**0.1, rel=1e-12)
    assert T.sidak(1e-4, 1000) == pytest.approx(1.0000500e-7, rel=1e-6)
    np.testing.assert_allclose(T.sidak(0.05, np.array([1, 2])), [0.05, 1 - 0.95**0.5])
    p = np.array([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_array_equal(T.holm(p, 0.05), [True, False, False, True])
    np.testing.assert_array_equal(T.holm(p, 0.2), [True, True, True, True])
    p2 = np.array([[0.001, 0.02], [np.nan, 0.5]])
    np.testing.assert_array_equal(T.holm(p2, 0.05), [[True, False], [False, False]])
    assert T.holm(np.array([]), 0.05).shape == (0,)
    with pytest.raises(ValueError):
        T.sidak(1.5, 3)


def test_diagnose_flags_pareto_and_passes_light_tails() -> None:
    rng = np.random.default_rng(26)
    n = 100_000
    pareto = (1.0 - rng.random(n)) ** (-1.0 / 1.5)
    d = T.diagnose(np_moments(pareto))
    assert not d.reliable and d.reasons
    assert any("heavy tail" in r or "error bars" in r for r in d.reasons)
    light = {
        "normal": rng.normal(0.0, 1.0, n),
        "exponential": rng.exponential(1.0, n),
        "exponential-1": rng.exponential(1.0, n) - 1.0,
        "bernoulli": (rng.random(n) < 0.1).astype(float),
        "geometric": rng.geometric(0.5, n).astype(float),
    }
    for name, x in light.items():
        d = T.diagnose(np_moments(x))
        assert d.reliable, (name, d.reasons)
        assert d.reasons == ()


def test_diagnose_batch_and_edge_cases() -> None:
    rng = np.random.default_rng(27)
    x = np.stack(
        [rng.normal(size=20_000), (1.0 - rng.random(20_000)) ** (-1.0 / 1.5)], axis=1
    )
    d = T.diagnose(np_moments(x))
    np.testing.assert_array_equal(d.reliable, [True, False])
    assert d.kurtosis.shape == (2,) and len(d.reasons) >= 1
    assert all("1 of 2 entries" in r for r in d.reasons)
    few = T.diagnose(np_moments(rng.normal(size=50)))
    assert not few.reliable and "too few" in few.reasons[0]
    const = T.diagnose(np_moments(np.full(1000, 2.0)))
    assert const.reliable and const.variance_rel_stderr == 0.0
    with np.errstate(invalid="ignore"):
        m_inf = np_moments(np.r_[np.ones(999), np.inf])
    inf = T.diagnose(m_inf)
    assert not inf.reliable and "non-finite" in inf.reasons[0]
    strict = T.diagnose(np_moments(rng.normal(size=1000)), variance_rse_threshold=0.01)
    assert not strict.reliable


def test_bias_mse_efficiency() -> None:
    rng = np.random.default_rng(28)
    x = rng.normal(1.1, 2.0, size=1000)
    m = np_moments(x)
    assert T.bias(m, 1.0) == pytest.approx(x.mean() - 1.0)
    assert T.mse(m, 1.0) == pytest.approx(np.var(x, ddof=1) + (x.mean() - 1.0) ** 2)
    np.testing.assert_allclose(T.bias(m, np.array([0.0, 1.0])), x.mean() - [0, 1])
    assert T.efficiency(4.0, 0.5) == 0.5
    assert T.efficiency(0.0, 2.0) == np.inf
    np.testing.assert_array_equal(
        T.efficiency(np.array([1.0, 0.0]), np.array([2.0, 1.0])), [0.5, np.inf]
    )
