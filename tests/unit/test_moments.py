"""Unit tests of mcrender.stats.moments (streaming, mergeable central moments)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.stats import moments as mo


def np_moments(x: np.ndarray, axis: int = 0) -> mo.Moments:
    """Reference moments in float64 numpy (two-pass, exact enough for 1e-12)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[axis]
    if n == 0:
        return mo.empty(x.shape[:axis] + x.shape[axis + 1 :])
    mean = x.mean(axis=axis, keepdims=True)
    d = x - mean
    return mo.Moments(
        count=np.full(mean.squeeze(axis).shape, float(n)),
        mean=mean.squeeze(axis),
        m2=(d**2).sum(axis),
        m3=(d**3).sum(axis),
        m4=(d**4).sum(axis),
        min=x.min(axis),
        max=x.max(axis),
    )


def assert_moments_close(a: mo.Moments, b: mo.Moments, rtol: float) -> None:
    """Compares field by field; m3 (which may be ~0) relative to the m2 scale."""
    a, b = mo.to_host(a), mo.to_host(b)
    np.testing.assert_array_equal(a.count, b.count)
    scale = float(np.max(np.sqrt(b.m2 / np.maximum(b.count, 1)), initial=0.0))
    np.testing.assert_allclose(a.mean, b.mean, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(a.m2, b.m2, rtol=rtol)
    m3_scale = float(np.max(np.sqrt(b.count), initial=0.0)) * scale**3
    np.testing.assert_allclose(a.m3, b.m3, rtol=rtol, atol=rtol * m3_scale)
    np.testing.assert_allclose(a.m4, b.m4, rtol=rtol)
    np.testing.assert_array_equal(a.min, b.min)
    np.testing.assert_array_equal(a.max, b.max)


def test_from_samples_matches_numpy_float32() -> None:
    rng = np.random.default_rng(1)
    x = rng.gamma(2.0, 3.0, size=(5000, 3)).astype(np.float32)
    m = mo.from_samples(jnp.asarray(x))
    assert m.count.dtype == jnp.float32 and m.mean.shape == (3,)
    assert_moments_close(m, np_moments(x), rtol=2e-4)


def test_from_samples_float64_is_exact() -> None:
    rng = np.random.default_rng(2)
    x = rng.standard_t(6.0, size=(3000, 2)) + 5.0
    with jax.enable_x64(True):
        m = mo.to_host(mo.from_samples(jnp.asarray(x, dtype=jnp.float64)))
    assert_moments_close(m, np_moments(x), rtol=1e-12)


def test_from_samples_batch_shape_axis() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2, 64, 4, 3)).astype(np.float32)
    m = mo.from_samples(x, axis=1)
    assert m.mean.shape == (2, 4, 3)
    assert_moments_close(m, np_moments(x, axis=1), rtol=2e-4)
    m_neg = mo.from_samples(x, axis=-3)
    assert_moments_close(m_neg, np_moments(x, axis=1), rtol=2e-4)


def test_from_samples_jit_and_vmap() -> None:
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.exponential(size=(3, 200, 2)), dtype=jnp.float32)
    eager = mo.from_samples(x, axis=1)
    jitted = jax.jit(mo.from_samples, static_argnames="axis")(x, axis=1)
    vmapped = jax.vmap(lambda v: mo.from_samples(v, axis=0))(x)
    for f_e, f_j, f_v in zip(eager, jitted, vmapped, strict=True):
        np.testing.assert_allclose(f_j, f_e, rtol=1e-6)
        np.testing.assert_allclose(f_v, f_e, rtol=1e-6)


def test_mask_excludes_samples_and_empty_batch() -> None:
    rng = np.random.default_rng(5)
    x = rng.normal(2.0, 1.5, size=(300, 3)).astype(np.float32)
    mask = rng.random((300, 3)) < 0.6
    mask[:, 2] = False  # a batch with no valid sample
    x[~mask] = np.nan  # masked-out values must not poison the result
    m = mo.to_host(mo.from_samples(x, mask=mask))
    for j in range(2):
        assert_moments_close(
            mo.Moments(*(f[j] for f in m)), np_moments(x[mask[:, j], j]), rtol=2e-4
        )
    assert m.count[2] == 0 and m.mean[2] == 0
    assert m.m2[2] == 0 and m.m3[2] == 0 and m.m4[2] == 0
    assert m.min[2] == np.inf and m.max[2] == -np.inf
    # 0/1 masks broadcast like booleans
    m01 = mo.from_samples(x[:, :2], mask=mask[:, :2].astype(np.int32))
    assert_moments_close(m01, mo.Moments(*(f[:2] for f in m)), rtol=1e-6)
    bcast = mo.from_samples(x[:, :2], mask=mask[:, :1])
    assert float(bcast.count[1]) == float(mask[:, 0].sum())


def test_empty_sample_axis() -> None:
    m = mo.to_host(mo.from_samples(jnp.zeros((0, 2))))
    assert_moments_close(m, mo.empty((2,)), rtol=0)


def test_merge_random_splits_equal_whole() -> None:
    rng = np.random.default_rng(6)
    x = rng.lognormal(0.0, 0.8, size=257) + 3.0
    whole = np_moments(x)
    for _ in range(20):
        cuts = np.sort(rng.integers(0, x.size + 1, size=rng.integers(1, 8)))
        cuts = np.concatenate([cuts, [1, 1, 2]])  # force empty and size-1 parts
        cuts.sort()
        parts = np.split(x, cuts)
        assert any(p.size == 0 for p in parts) and any(p.size == 1 for p in parts)
        merged = mo.merge_all(np_moments(p) for p in parts)
        assert_moments_close(merged, whole, rtol=1e-12)
        left = mo.empty()
        for p in parts:
            left = mo.merge(left, np_moments(p))
        assert_moments_close(left, whole, rtol=1e-12)


def test_merge_with_empty_is_identity() -> None:
    rng = np.random.default_rng(7)
    a = np_moments(rng.normal(size=50))
    for merged in (mo.merge(a, mo.empty()), mo.merge(mo.empty(), a)):
        for f_m, f_a in zip(merged, a, strict=True):
            np.testing.assert_array_equal(f_m, f_a)
    both = mo.merge(mo.empty(3), mo.empty(3))
    assert_moments_close(both, mo.empty(3), rtol=0)


def test_merge_order_invariance() -> None:
    rng = np.random.default_rng(8)
    parts = [rng.exponential(size=k) * 10 + 2 for k in (1, 7, 30, 100)]
    ms = [np_moments(p) for p in parts]
    whole = np_moments(np.concatenate(parts))
    for perm in itertools.permutations(range(4)):
        assert_moments_close(mo.merge_all(ms[i] for i in perm), whole, rtol=1e-12)
    ab = mo.merge(ms[0], ms[3])
    ba = mo.merge(ms[3], ms[0])
    assert_moments_close(ab, ba, rtol=1e-14)


def test_reduce_pools_batches() -> None:
    rng = np.random.default_rng(9)
    x = rng.normal(1.0, 2.0, size=(4, 5, 3, 40))  # [H, W, C, samples]
    m = np_moments(x, axis=3)
    pooled = mo.reduce(m, axis=(0, 1))
    ref = np_moments(np.moveaxis(x, 2, 0).reshape(3, -1), axis=1)
    assert pooled.mean.shape == (3,)
    assert_moments_close(pooled, ref, rtol=1e-12)
    everything = mo.reduce(m)
    assert_moments_close(everything, np_moments(x.ravel()), rtol=1e-12)
    one = mo.reduce(m, axis=-1)
    ref1 = np_moments(np.moveaxis(x, 2, 3).reshape(4, 5, -1), axis=2)
    assert_moments_close(one, ref1, rtol=1e-12)


def test_float32_batches_merged_in_float64_keep_variance() -> None:
    """mean 1e3, sd 1e-2: the naive float32 sum of squares loses every digit."""
    rng = np.random.default_rng(10)
    x = (1e3 + 1e-2 * rng.standard_normal((4, 100_000))).astype(np.float32)
    ref_var = np.var(x.astype(np.float64), ddof=1)
    batches = [mo.to_host(mo.from_samples(jnp.asarray(b))) for b in x]
    var = mo.variance(mo.merge_all(batches))
    assert abs(var / ref_var - 1) < 1e-3
    # contrast: naive one-pass sum of squares in float32 on the device
    xj = jnp.asarray(x.ravel())
    n = xj.size
    naive = (jnp.sum(xj * xj) - jnp.sum(xj) ** 2 / n) / (n - 1)
    assert abs(float(naive) / ref_var - 1) > 1e-3


def test_zero_variance_gives_zero_not_nan() -> None:
    x = jnp.full((1000, 2), 0.1, dtype=jnp.float32)
    m = mo.to_host(mo.from_samples(x))
    merged = mo.merge(m, m)
    for mm in (m, merged):
        np.testing.assert_array_equal(mo.variance(mm), 0.0)
        np.testing.assert_array_equal(mo.stderr(mm), 0.0)
        np.testing.assert_array_equal(mo.variance_stderr(mm), 0.0)
        assert np.all(np.isnan(mo.skewness(mm)))
    np.testing.assert_allclose(mo.max_share(m), 1e-3)


def test_small_counts() -> None:
    one = mo.to_host(mo.from_samples(jnp.array([3.0])))
    assert np.isnan(mo.variance(one)) and np.isnan(mo.stderr(one))
    assert mo.variance(one, ddof=0) == 0.0
    assert mo.max_share(one) == 1.0
    none = mo.empty()
    assert np.isnan(mo.variance(none)) and np.isnan(mo.max_share(none))


def test_derived_quantities() -> None:
    rng = np.random.default_rng(11)
    x = rng.exponential(2.0, size=4000)
    m = np_moments(x)
    n = x.size
    np.testing.assert_allclose(mo.variance(m), np.var(x, ddof=1), rtol=1e-12)
    np.testing.assert_allclose(mo.variance(m, ddof=0), np.var(x), rtol=1e-12)
    np.testing.assert_allclose(mo.stderr(m), np.std(x, ddof=1) / np.sqrt(n))
    d = x - x.mean()
    g1 = np.mean(d**3) / np.mean(d**2) ** 1.5
    g2 = np.mean(d**4) / np.mean(d**2) ** 2 - 3
    np.testing.assert_allclose(mo.skewness(m), g1, rtol=1e-10)
    np.testing.assert_allclose(mo.excess_kurtosis(m), g2, rtol=1e-10)
    np.testing.assert_allclose(mo.max_share(m), x.max() ** 2 / np.sum(x**2))
    s2 = np.var(x, ddof=1)
    expect = np.sqrt((np.mean(d**4) - (n - 3) / (n - 1) * s2**2) / n)
    np.testing.assert_allclose(mo.variance_stderr(m), expect, rtol=1e-10)
    # exponential(scale 2): sd of s^2 ~ sqrt((mu4 - sigma^4) / n) = sqrt(8*16/n)
    assert mo.variance_stderr(m) == pytest.approx(np.sqrt(128 / n), rel=0.3)


def test_variance_stderr_is_calibrated() -> None:
    """The stderr of s^2 matches the spread of s^2 across replicates."""
    rng = np.random.default_rng(12)
    x = rng.exponential(size=(400, 500))
    m = np_moments(x, axis=1)
    spread = np.std(mo.variance(m), ddof=1)
    assert np.median(mo.variance_stderr(m)) == pytest.approx(spread, rel=0.15)
