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


# --- tail index, batch means, paired test -------------------------------------------


@pytest.mark.parametrize("index", [1.5, 3.0])
def test_tail_index_recovers_pareto(index: float) -> None:
    # Lomax (Pareto II) samples: P(X > x) = (1 + x)^-index; centred at the median
    # the Hill estimate is slightly low at n = 1e5 (k = 317); within 3 stderr + 15%.
    rng = np.random.default_rng(41)
    x = rng.pareto(index, size=100_000)
    ti = T.tail_index(x)
    assert ti.k == 317 and not ti.discrete
    assert ti.stderr == pytest.approx(ti.index / np.sqrt(317))
    assert abs(ti.index - index) < 3 * ti.stderr + 0.15 * index, ti
    # negative control: a tail index 3 sample must not be read as index 1.5
    other = T.tail_index(rng.pareto(3.0 if index == 1.5 else 1.5, size=100_000))
    assert abs(other.index - index) > 3 * other.stderr + 0.15 * index


def test_tail_index_light_and_degenerate() -> None:
    rng = np.random.default_rng(42)
    g = T.tail_index(rng.normal(size=(20, 10_000)))
    assert np.all(g.index > 6.0) and not np.any(g.discrete)  # ~9 at n = 1e4
    e = T.tail_index(rng.exponential(size=(20, 10_000)))
    assert np.all(e.index - 1.96 * e.stderr > 2.5)
    assert np.isnan(T.tail_index(np.full(1000, 3.0)).index)  # no deviation at all
    bounded = T.tail_index(np.r_[np.zeros(500), np.ones(500)])
    assert bounded.index == np.inf and bounded.discrete
    geometric = T.tail_index(rng.geometric(0.9, size=10_000).astype(float))
    assert geometric.discrete
    with pytest.raises(ValueError, match="k must lie"):
        T.tail_index(np.arange(10.0), k=10)


def test_diagnose_tail_index_check() -> None:
    rng = np.random.default_rng(43)
    x = rng.pareto(3.0, size=(8, 10_000))  # finite variance, infinite kurtosis
    m = np_moments(x, axis=1)
    with_samples = T.diagnose(m, samples=x)
    assert not np.any(with_samples.reliable)
    assert any("Hill tail index" in r for r in with_samples.reasons)
    assert np.all(with_samples.tail_index < 4.0)
    moments_only = T.diagnose(m)  # old callers: no tail index, same other fields
    assert np.all(np.isnan(moments_only.tail_index))
    assert not any("Hill" in r for r in moments_only.reasons)
    # negative control: light tails pass with the tail-index check on
    y = rng.normal(size=(8, 10_000))
    light = T.diagnose(np_moments(y, axis=1), samples=y)
    assert np.all(light.reliable) and np.all(light.tail_index > 4.0)


def _ar1(rng, phi: float, shape: tuple[int, int]) -> np.ndarray:
    """AR(1) chains x_t = phi x_{t-1} + e_t started in the stationary law (mean 0)."""
    e = rng.normal(size=shape)
    x = np.empty(shape)
    x[:, 0] = e[:, 0] / np.sqrt(1.0 - phi * phi)
    for t in range(1, shape[1]):
        x[:, t] = phi * x[:, t - 1] + e[:, t]
    return x


def test_batch_means_calibrated_on_ar1_where_plain_t_is_not() -> None:
    # 400 AR(1) chains (phi = 0.9, correlation time ~19) of 10^4 steps, alpha = 0.05:
    # the batch-means test (20 batches of 500) must reject at a rate consistent with
    # alpha (exact binomial test at level 1e-3); the plain t-test, whose standard
    # error is sqrt(19) too small, rejects most chains (negative control).
    rng = np.random.default_rng(44)
    x = _ar1(rng, 0.9, (400, 10_000))
    bm = T.batch_means_test(x, 0.0, batches=20, alpha=0.05)
    assert bm.method == "batch-means-t" and bm.p_value.shape == (400,)
    k = int(np.sum(bm.reject))
    assert st.binomtest(k, 400, 0.05).pvalue > 1e-3, k
    plain = T.mean_test(np_moments(x, axis=1), 0.0, alpha=0.05)
    assert np.mean(plain.reject) > 0.5
    # on iid data it matches the t-test on the batch means themselves
    z = rng.normal(size=1000)
    r = T.batch_means_test(z, 0.0, batches=10, alpha=0.05)
    ref = st.ttest_1samp(z.reshape(10, 100).mean(axis=1), 0.0)
    assert r.p_value == pytest.approx(ref.pvalue, rel=1e-8)
    with pytest.raises(ValueError, match="batches"):
        T.batch_means_test(z, 0.0, batches=1)


def test_paired_test_far_more_powerful_with_shared_random_numbers() -> None:
    # Two "estimators" of the same uniforms u: f(u) = exp(u) and f(u) + 0.01 u;
    # means differ by 0.005, var f ~ 0.24.  Welch at n = 2000 has power ~ 0.07 at
    # alpha = 0.01; the paired test, on differences of variance ~ 8e-6, ~1.
    rng = np.random.default_rng(45)
    u = rng.random((200, 2000))
    x, y = np.exp(u), np.exp(u) + 0.01 * u
    paired = T.paired_test(x, y, alpha=0.01)
    welch = T.welch_test(np_moments(x, axis=1), np_moments(y, axis=1), alpha=0.01)
    assert paired.method == "paired-t"
    assert np.mean(paired.reject) > 0.99
    assert np.mean(welch.reject) < 0.2
    np.testing.assert_allclose(paired.estimate, x.mean(1) - y.mean(1))
    ref = st.ttest_rel(x[0], y[0])
    assert paired.p_value[0] == pytest.approx(ref.pvalue, rel=1e-6)
    # negative control under the null: equal means, shared numbers -> calibrated
    null = T.paired_test(np.exp(u), np.exp(u) + 0.01 * (u - 0.5), alpha=0.05)
    assert st.binomtest(int(np.sum(null.reject)), 200, 0.05).pvalue > 1e-3
    # identical samples are exact and not rejected; a constant offset is rejected
    same = T.paired_test(x[0], x[0])
    assert same.exact and not same.reject
    off = T.paired_test(x[0], x[0] + 1.0)
    assert off.exact and off.reject
    with pytest.raises(ValueError, match="same shape"):
        T.paired_test(x[0], y[0, :10])


def test_chi2_gof_pools_small_cells_and_fails_on_impossible_samples():
    from mcrender.stats import chi2_gof

    exp = np.array([100.0, 100.0, 2.0, 2.0, 0.0])
    ok = chi2_gof([100, 100, 2, 2, 0], exp)
    assert ok.statistic == 0.0 and ok.dof == 2 and ok.pooled == 3 and ok.p_value == 1.0
    impossible = chi2_gof([100, 100, 0, 0, 0, 1], np.r_[exp, 0.0][[0, 1, 2, 3, 5, 4]])
    assert impossible.p_value == 0.0  # a sample where p = 0 fails, though pooled
    alone = chi2_gof([100, 100, 1], [100.0, 100.0, 0.0], min_expected=0.0)
    assert alone.statistic == np.inf and alone.p_value == 0.0 and alone.reject(1e-9)
    assert chi2_gof([150, 50], [100.0, 100.0]).reject(1e-4)
    with pytest.raises(ValueError, match="same size"):
        chi2_gof([1, 2], [1.0])
