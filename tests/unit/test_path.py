"""Unit tests of the path estimator, its single-sample runner and the harness.

Deterministic and small: shapes, determinism, independence from the batch layout,
compile-once sweeps and exact identities of the estimator (truncation, no double
counting with next-event estimation).  Unbiasedness is tested statistically in
tests/statistical/test_path_unbiased.py.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import estimators
from mcrender import termination as T
from mcrender.estimators import PathOptions, PathParams, path
from mcrender.sampling import streams
from mcrender.scenes import analytic
from mcrender.stats import harness
from mcrender.types import EstimatorInfo, Ray

DEPTH = 6  # record_depth of every run here (static: one compiled program)
N = 256  # samples per query of every harness.run here (static through the plan)

# the estimator with the most code paths: uniform sampling, NEE, MIS (power)
OPTIONS = PathOptions(direction_sampling="uniform", nee=True, mis="power")

RAYS = Ray(
    np.float32([[0.0, 0.0, 0.0], [0.2, -0.1, 0.3]]),
    np.float32([[0.0, 0.0, 1.0], [0.6, 0.0, -0.8]]),
)


def _cap():
    return analytic.cap_sphere(albedo=0.5, area_fraction=0.3)


def _furnace(rho=0.7):
    return analytic.furnace_sphere(albedo=rho)


def _params(policy=None):
    return PathParams(T.RussianRoulette(0.3) if policy is None else policy)


def _direct_samples(estimator, seed, scene, rays, params, n, first=0):
    @jax.jit
    def run(seed, scene, rays, params):
        def one(q, s):
            key = streams.make_key(seed, q, first + s)
            ray = Ray(rays.origin[q], rays.direction[q])
            return estimators.sample(estimator, key, scene, ray, params, DEPTH)

        over_samples = jax.vmap(one, in_axes=(None, 0))
        return jax.vmap(over_samples, in_axes=(0, None))(
            jnp.arange(rays.origin.shape[0]), jnp.arange(n)
        )

    return run(np.uint32(seed), scene, rays, params)


def _bits_equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)


def _assert_info_equal(a: EstimatorInfo, b: EstimatorInfo) -> None:
    for name, x, y in zip(EstimatorInfo._fields, a, b, strict=True):
        assert _bits_equal(x, y), f"info.{name} differs"


# --- shapes, dtypes, the estimate/per-bounce identity -----------------------------


def test_sample_shapes_and_dtypes_under_vmap() -> None:
    """estimators.sample under vmap (over samples, then over queries)."""
    est = path.build(OPTIONS)
    n = 64
    value, info = _direct_samples(est, 9, _cap(), RAYS, _params(), n)
    assert value.shape == (2, n, 3) and value.dtype == jnp.float32
    assert isinstance(info, EstimatorInfo)
    assert info.per_bounce.shape == (2, n, DEPTH, 3)
    assert info.per_bounce.dtype == jnp.float32
    for field in (info.path_length, info.rays):
        assert field.shape == (2, n) and field.dtype == jnp.int32
    assert info.terminated_by_rr.shape == (2, n)
    assert info.terminated_by_rr.dtype == jnp.bool_
    v = np.asarray(value, np.float64)
    rows = np.asarray(info.per_bounce, np.float64)
    assert np.all(np.isfinite(v)) and np.all(rows >= 0.0)
    # the estimate is the sum of its per-depth parts (to float32 rounding)
    np.testing.assert_allclose(v, rows.sum(axis=2), rtol=1e-6, atol=1e-7)
    # roulette from depth 0 in a closed sphere: every walk ends by roulette
    assert np.all(np.asarray(info.terminated_by_rr))
    length = np.asarray(info.path_length)
    assert np.all(length >= 0) and length.max() >= 2
    # query, extension and (with NEE) shadow rays: 1 + 2 * bounces
    np.testing.assert_array_equal(np.asarray(info.rays), 1 + 2 * length)


def test_harness_samples_shapes_and_sum() -> None:
    est = path.build(OPTIONS)
    value, info = harness.samples(
        est, _cap(), RAYS, _params(), 64, seed=5, record_depth=DEPTH
    )
    assert value.shape == (2, 64, 3) and value.dtype == jnp.float32
    assert info.per_bounce.shape == (2, 64, DEPTH, 3)
    assert info.path_length.shape == (2, 64) and info.rays.shape == (2, 64)
    np.testing.assert_allclose(
        np.asarray(value, np.float64),
        np.asarray(info.per_bounce, np.float64).sum(axis=2),
        rtol=1e-6,
        atol=1e-7,
    )


# --- determinism and independence from the layout ---------------------------------


def test_same_seed_same_bits() -> None:
    est = path.build(OPTIONS)
    a = harness.samples(est, _cap(), RAYS, _params(), 64, seed=11, record_depth=DEPTH)
    b = harness.samples(est, _cap(), RAYS, _params(), 64, seed=11, record_depth=DEPTH)
    assert _bits_equal(a[0], b[0])
    _assert_info_equal(a[1], b[1])
    c = harness.samples(est, _cap(), RAYS, _params(), 64, seed=12, record_depth=DEPTH)
    assert not np.array_equal(np.asarray(a[0]), np.asarray(c[0]))
    r1 = harness.run(est, _cap(), RAYS, _params(), N, seed=11, record_depth=DEPTH)
    r2 = harness.run(est, _cap(), RAYS, _params(), N, seed=11, record_depth=DEPTH)
    for name in ("estimate", "per_bounce", "rays", "path_length"):
        for f1, f2 in zip(getattr(r1, name), getattr(r2, name), strict=True):
            assert _bits_equal(f1, f2), name
    assert _bits_equal(r1.terminated_by_rr, r2.terminated_by_rr)


def test_samples_per_depth_values_do_not_depend_on_batch_size() -> None:
    est = path.build(OPTIONS)
    small = harness.samples(
        est, _cap(), RAYS, _params(), 64, seed=7, record_depth=DEPTH
    )
    big = harness.samples(est, _cap(), RAYS, _params(), 256, seed=7, record_depth=DEPTH)
    head = EstimatorInfo(*(np.asarray(f)[:, :64] for f in big[1]))
    _assert_info_equal(small[1], head)
    # an offset batch (first_sample) replays the same addresses
    tail = harness.samples(
        est, _cap(), RAYS, _params(), 64, seed=7, record_depth=DEPTH, first_sample=192
    )
    _assert_info_equal(
        tail[1], EstimatorInfo(*(np.asarray(f)[:, 192:] for f in big[1]))
    )


def test_samples_estimate_does_not_depend_on_batch_size() -> None:
    """The estimate of one address has the same bits whatever the batch (the
    harness's contract: a path can be replayed from its address)."""
    est = path.build(OPTIONS)
    small = harness.samples(
        est, _cap(), RAYS, _params(), 64, seed=7, record_depth=DEPTH
    )
    big = harness.samples(est, _cap(), RAYS, _params(), 256, seed=7, record_depth=DEPTH)
    a, b = np.asarray(small[0]), np.asarray(big[0])[:, :64]
    differ = np.argwhere(a != b)
    assert differ.size == 0, (
        f"{len(differ)} of {a.size} estimate values differ between n=64 and n=256, "
        f"by up to {np.max(np.abs(a - b)):.3g} (first at [query, sample, channel] = "
        f"{differ[0].tolist()})"
    )


def test_samples_equal_direct_vmap_of_sample() -> None:
    est = path.build(OPTIONS)
    scene = _cap()
    got = harness.samples(est, scene, RAYS, _params(), 64, seed=9, record_depth=DEPTH)
    want = _direct_samples(est, 9, scene, RAYS, _params(), 64)
    _assert_info_equal(got[1], want[1])
    assert _bits_equal(got[0], want[0])
    # one address replayed alone, eagerly
    key = streams.make_key(9, 1, 37)
    value, info = estimators.sample(
        est, key, scene, Ray(RAYS.origin[1], RAYS.direction[1]), _params(), DEPTH
    )
    np.testing.assert_array_equal(info.per_bounce, np.asarray(got[1].per_bounce)[1, 37])
    np.testing.assert_allclose(value, np.asarray(got[0])[1, 37], rtol=2e-7)


@pytest.mark.parametrize(
    "lanes,chunk",
    # 16 lanes, chunks of 100: one query per block, a padded last chunk
    [(16, 100), (harness.DEFAULT_LANES, harness.DEFAULT_CHUNK)],
)
def test_run_matches_samples_for_any_layout(lanes: int, chunk: int) -> None:
    """harness.run's statistics equal the float64 statistics of harness.samples
    (same addresses), whatever the lane count and chunk size."""
    est = path.build(OPTIONS)
    scene = _cap()
    value, info = harness.samples(
        est, scene, RAYS, _params(), N, seed=21, record_depth=DEPTH
    )
    v = np.asarray(value, np.float64)
    rows = np.asarray(info.per_bounce, np.float64)
    lum = np.asarray(harness.LUMINANCE)
    run = harness.run(
        est,
        scene,
        RAYS,
        _params(),
        N,
        seed=21,
        record_depth=DEPTH,
        lanes=lanes,
        chunk=chunk,
    )
    assert run.n == N
    np.testing.assert_array_equal(run.estimate.count, N)
    mean = np.concatenate([v.mean(1), (v @ lum).mean(1)[:, None]], axis=1)
    np.testing.assert_allclose(run.estimate.mean, mean, rtol=2e-6, atol=1e-7)
    var = np.concatenate([v.var(1, ddof=1), (v @ lum).var(1, ddof=1)[:, None]], axis=1)
    np.testing.assert_allclose(run.estimate.m2 / (N - 1), var, rtol=1e-4, atol=1e-9)
    # (the harness sums the per-depth rows itself: equal to float32 rounding)
    np.testing.assert_allclose(run.estimate.min[:, :3], v.min(1), rtol=3e-7)
    np.testing.assert_allclose(run.estimate.max[:, :3], v.max(1), rtol=3e-7)
    np.testing.assert_allclose(
        run.per_bounce.mean[..., :3], rows.mean(1), rtol=2e-6, atol=1e-7
    )
    np.testing.assert_allclose(
        run.path_length.mean,
        np.asarray(info.path_length, np.float64).mean(1),
        rtol=1e-7,
    )
    np.testing.assert_allclose(
        run.rays.mean, np.asarray(info.rays, np.float64).mean(1), rtol=1e-7
    )
    np.testing.assert_allclose(
        run.terminated_by_rr, np.asarray(info.terminated_by_rr, np.float64).mean(1)
    )


# --- compile once ------------------------------------------------------------------


def test_sweeps_compile_once() -> None:
    """Swept numbers (q, N0, the policy kind, albedo, emission, the cap, the seed)
    are traced: a sweep for a fixed estimator and record_depth runs one program."""
    est = path.build(OPTIONS)
    harness.run(est, _furnace(), RAYS, _params(), N, seed=0, record_depth=DEPTH)
    before = harness.trace_count()
    for q in (0.1, 0.25, 0.5, 0.9):
        harness.run(
            est, _furnace(), RAYS, _params(T.RussianRoulette(q)), N, record_depth=DEPTH
        )
        harness.run(
            est,
            _furnace(),
            RAYS,
            _params(T.RussianRoulette(q, 3)),
            N,
            record_depth=DEPTH,
        )
    for rho in (0.0, 0.3, 0.7, 0.95):
        harness.run(est, _furnace(rho), RAYS, _params(), N, record_depth=DEPTH)
    harness.run(est, _cap(), RAYS, _params(), N, record_depth=DEPTH)
    harness.run(
        est,
        analytic.cap_sphere(albedo=(0.1, 0.2, 0.3), emission=4.0),
        RAYS,
        _params(),
        N,
        record_depth=DEPTH,
    )
    for seed in (1, 2, 2**32 - 1):
        harness.run(est, _cap(), RAYS, _params(), N, seed=seed, record_depth=DEPTH)
    assert harness.trace_count() == before
    # another policy is another program, once: its own params sweep compiles no more
    for sweep in (
        (T.FixedDepth(3), T.FixedDepth(5)),
        (T.ThroughputRoulette(), T.ThroughputRoulette(2, 0.5)),
    ):
        harness.run(est, _cap(), RAYS, _params(sweep[0]), N, record_depth=DEPTH)
        before = harness.trace_count()
        harness.run(est, _cap(), RAYS, _params(sweep[1]), N, record_depth=DEPTH)
        assert harness.trace_count() == before
    # an estimator built again from equal options is the same one (memoised)
    assert path.build(PathOptions(**vars(OPTIONS))) is est
    harness.run(
        path.build(PathOptions(**vars(OPTIONS))),
        _cap(),
        RAYS,
        _params(),
        N,
        record_depth=DEPTH,
    )
    assert harness.trace_count() == before


# --- exact identities ---------------------------------------------------------------


@pytest.mark.parametrize("n_max", [0, 1, 3, 6])
def test_fixed_depth_truncates(n_max: int) -> None:
    """FixedDepth(N): at most N bounces, nothing recorded beyond row N, N+1 rays
    without NEE (2N+1 with), never a roulette termination."""
    scene = _cap()
    for options in (PathOptions(), OPTIONS):
        est = path.build(options)
        value, info = harness.samples(
            est,
            scene,
            RAYS,
            _params(T.FixedDepth(n_max)),
            64,
            seed=3,
            record_depth=DEPTH,
        )
        length = np.asarray(info.path_length)
        np.testing.assert_array_equal(length, n_max)  # a closed sphere: never escapes
        rows = np.asarray(info.per_bounce)
        assert np.all(rows[:, :, n_max + 1 :] == 0.0)
        assert not np.any(np.asarray(info.terminated_by_rr))
        rays = 1 + n_max * (2 if options.nee else 1)
        np.testing.assert_array_equal(np.asarray(info.rays), rays)
        # L_0: the emission seen by the query ray, exactly
        in_cap = [
            analytic.first_point_in_cap(scene, Ray(o, d))
            for o, d in zip(*RAYS, strict=True)
        ]
        for q, inside in enumerate(in_cap):
            np.testing.assert_array_equal(rows[q, :, 0], 1.0 if inside else 0.0)


@pytest.mark.parametrize(
    "options",
    [PathOptions(nee=True), PathOptions(nee=True, mis="balance", scoring="terminal")],
    ids=lambda o: o.label,
)
def test_nee_in_the_furnace_never_double_counts(options: PathOptions) -> None:
    """Furnace, FixedDepth(1), NEE: rows are exactly (L_0, L_1) = (1, ρ) per sample.

    NEE in the furnace is exact (f G / pdf_area = ρ/π · π), and the emission found by
    the BSDF ray at x_1 must not be added on top of it (that would give 1 + 2ρ); with
    MIS and cosine sampling the two strategies have equal solid-angle pdfs in the
    furnace, so the weights are 1/2 each and the row is again exactly ρ."""
    rho = np.float32(0.7)
    scene = _furnace(float(rho))
    value, info = harness.samples(
        path.build(options),
        scene,
        RAYS,
        _params(T.FixedDepth(1)),
        64,
        seed=4,
        record_depth=DEPTH,
    )
    rows = np.asarray(info.per_bounce, np.float64)
    np.testing.assert_array_equal(rows[:, :, 0], 1.0)
    np.testing.assert_allclose(rows[:, :, 1], float(rho), rtol=3e-6)
    np.testing.assert_array_equal(rows[:, :, 2:], 0.0)
    np.testing.assert_allclose(np.asarray(value), 1.0 + float(rho), rtol=3e-6)


def test_cosine_furnace_without_roulette_is_exact() -> None:
    """Cosine sampling in the furnace: throughput exactly ρ per bounce, so every
    sample of FixedDepth(N) is Σ_{k<=N} ρ^k (zero variance per term)."""
    scene = _furnace(0.7)
    _, info = harness.samples(
        path.build(PathOptions()),
        scene,
        RAYS,
        _params(T.FixedDepth(4)),
        64,
        seed=6,
        record_depth=DEPTH,
    )
    rows = np.asarray(info.per_bounce, np.float64)
    expect = analytic.terms(scene, DEPTH)[:, 0].copy()
    expect[5] = 0.0
    for k in range(DEPTH):
        np.testing.assert_allclose(rows[:, :, k, :], expect[k], rtol=2e-6)


def test_path_options_validation() -> None:
    with pytest.raises(ValueError, match="direction_sampling"):
        PathOptions(direction_sampling="bsdf")
    with pytest.raises(ValueError, match="scoring"):
        PathOptions(scoring="track-length")
    with pytest.raises(ValueError, match="mis"):
        PathOptions(mis="max")
    with pytest.raises(ValueError, match="nee"):
        PathOptions(mis="balance")
    assert PathOptions(roulette_reweighting=False).label == "path/cosine/unweighted-rr"


def test_harness_argument_validation() -> None:
    est = path.build(OPTIONS)
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError):
            harness.run(est, _cap(), RAYS, _params(), bad)
    with pytest.raises(ValueError):
        harness.run(est, _cap(), RAYS, _params(), 10, record_depth=0)
    mismatched = Ray(np.zeros((2, 3), np.float32), np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError):
        harness.run(est, _cap(), mismatched, _params(), 10)


def test_harness_runs_under_strict_dtype_promotion() -> None:
    """STYLE.md §5 asks for strict dtype promotion in the tests; the core must run
    under it (a unique record_depth forces a fresh trace of the harness kernel)."""
    est = path.build(OPTIONS)
    with jax.numpy_dtype_promotion("strict"):
        value, _ = harness.samples(
            est, _cap(), RAYS, _params(), 8, seed=1, record_depth=3
        )
        assert np.all(np.isfinite(np.asarray(value)))
        r = harness.run(est, _cap(), RAYS, _params(), 8, seed=1, record_depth=3)
        assert np.all(np.isfinite(r.estimate.mean))


# --- roulette on shadow rays ----------------------------------------------------------

SHADOW = PathOptions(nee=True, shadow_roulette=True)


def test_shadow_probability_and_its_domain() -> None:
    policy = T.shadow_roulette(2.0, 0.1)
    lum = jnp.float32([0.0, 0.05, 0.2, 1.0, 2.0, 7.0])
    p = np.asarray(T.shadow_probability(policy, lum))
    # c = 0: nothing to test (exact); then clip(c / T, floor, 1)
    np.testing.assert_allclose(p, [0.0, 0.1, 0.1, 0.5, 1.0, 1.0], rtol=1e-6)
    # T = 0 traces every ray with c > 0
    off = np.asarray(T.shadow_probability(T.NO_SHADOW_ROULETTE, lum))
    np.testing.assert_array_equal(off, [0.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="shadow threshold"):
            T.shadow_roulette(bad)
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="shadow floor"):
            T.shadow_roulette(1.0, bad)
    with pytest.raises(ValueError, match="shadow_roulette needs nee"):
        PathOptions(shadow_roulette=True)


def test_shadow_roulette_off_equals_plain_nee() -> None:
    """T = 0 traces every shadow ray: the same bits as NEE without shadow roulette."""
    plain = _direct_samples(
        path.build(PathOptions(nee=True)), 5, _cap(), RAYS, _params(), 64
    )
    off = _direct_samples(
        path.build(SHADOW),
        5,
        _cap(),
        RAYS,
        PathParams(T.RussianRoulette(0.3), T.shadow_roulette(0.0, 0.5)),
        64,
    )
    for a, b in zip(plain, off, strict=True):
        assert all(_bits_equal(x, y) for x, y in zip(a, b, strict=True))


def test_shadow_roulette_skips_rays_and_reweights_the_traced_ones() -> None:
    """On the cap sphere every NEE sample of L_1 has the same unoccluded contribution c
    (G / pdf is constant inside a sphere), so with T = c / P0 the shadow ray of L_1 is
    traced with probability P0 and, when traced, scores exactly c / P0."""
    scene = _cap()
    ray = Ray(RAYS.origin[:1], RAYS.direction[:1])
    fixed1 = T.FixedDepth(1)
    plain = _direct_samples(
        path.build(PathOptions(nee=True)), 3, scene, ray, PathParams(fixed1), 4096
    )
    lum = np.asarray(harness.LUMINANCE)
    c = float(np.max(np.asarray(plain[1].per_bounce)[..., 1, :] @ lum))  # L_1
    assert c > 0.0
    p0 = 0.25
    shadow = T.shadow_roulette(c / p0, 0.01)
    est, info = _direct_samples(
        path.build(SHADOW), 3, scene, ray, PathParams(fixed1, shadow), 4096
    )
    l1 = np.asarray(info.per_bounce)[0, :, 1, :] @ lum
    nonzero = l1[l1 > 0.0]
    np.testing.assert_allclose(nonzero, c / p0, rtol=1e-4)
    # the ray is traced with probability P0 and counted only then (binomial, ±5 sd:
    # a false alarm with probability 6e-7 for a correct estimator; the seed is fixed)
    rays = np.asarray(info.rays)[0] - 2  # minus the camera and extension rays
    traced = rays.mean()
    assert abs(traced - p0) < 5.0 * np.sqrt(p0 * (1 - p0) / rays.size)
    assert set(np.unique(rays)) <= {0, 1}
    # the cap is never occluded inside the sphere: traced rays all score
    visible_share = (l1 > 0.0).sum() / max(1, rays.sum())
    assert visible_share > 0.2  # in-cap light points towards x_1 (a > 0)
    del est


def test_shadow_roulette_sweep_compiles_once() -> None:
    """Threshold and floor are traced: a sweep over both runs one program."""
    est = path.build(SHADOW)
    run = functools.partial(
        harness.run, est, _cap(), RAYS, n=N, record_depth=DEPTH
    )
    run(PathParams(T.RussianRoulette(0.3), T.shadow_roulette(0.0)))
    before = harness.trace_count()
    for threshold in (0.0, 0.01, 0.3, 5.0):
        for floor in (0.02, 0.5, 1.0):
            run(PathParams(T.RussianRoulette(0.3), T.shadow_roulette(threshold, floor)))
    run(PathParams(T.RussianRoulette(0.6, 2), T.shadow_roulette(np.float64(0.3))))
    assert harness.trace_count() == before
