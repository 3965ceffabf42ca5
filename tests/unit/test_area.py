"""Unit tests of the per-term estimator in the area formulation (estimators/area.py).

Deterministic and small: shapes under vmap, the estimate/per-term identity, the ray
count of each term, truncation, the declared cost and dimension, the validation of the
vertex-mixture weights, compile-once sweeps over the traced parameters, and the exact
(zero-variance) furnace case of DESIGN.md §5.  Unbiasedness is tested statistically in
tests/statistical/test_area_unbiased.py.

Every harness call here uses the same estimator, scene type, record depth and sample
count, so the file compiles a handful of programs only (it must stay under ~20 s).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import termination as T
from mcrender.estimators import area
from mcrender.estimators.core import sum_rows
from mcrender.sampling import streams
from mcrender.scenes import analytic
from mcrender.stats import harness, mean_test
from mcrender.stats import moments as mom
from mcrender.stats import tests as stats_tests
from mcrender.types import EstimatorInfo, Ray

DEPTH = 6  # record_depth of every call (static: one compiled program)
N = 128  # samples per query of every harness.run and harness.samples call

EST = area.build(area.AreaOptions())

# two queries from off-centre points: the first sees the cap (L_0 = 1 on the cap
# sphere), the second looks away from it (L_0 = 0)
RAYS = Ray(
    np.float32([[0.3, -0.2, -0.4], [0.0, 0.1, 0.2]]),
    np.float32(
        [
            np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0]),
            np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0]),
        ]
    ),
)

# the three kinds of vertex sampler of the module docstring: (a), (b), (c)
SAMPLERS = {
    "uniform-area": (0.0, 0.0),
    "last-on-lights": (0.0, 1.0),
    "hybrid": (0.3, 0.6),
}


def _cap(rho=0.6):
    return analytic.cap_sphere(albedo=rho, area_fraction=0.3)


def _furnace(rho=0.7):
    return analytic.furnace_sphere(albedo=rho)


def _params(policy=None, weights=(0.0, 1.0)):
    return area.AreaParams.make(
        T.RussianRoulette(0.3) if policy is None else policy, *weights
    )


def _samples(params, scene=None, seed=3):
    return harness.samples(
        EST, _cap() if scene is None else scene, RAYS, params, N, seed=seed,
        record_depth=DEPTH,
    )  # fmt: skip


def _run(params, scene=None, seed=0):
    return harness.run(
        EST, _cap() if scene is None else scene, RAYS, params, N, seed=seed,
        record_depth=DEPTH,
    )  # fmt: skip


def test_queries_see_the_cap_and_away_from_it() -> None:
    cap = _cap()
    assert [
        analytic.first_point_in_cap(cap, Ray(o, d))
        for o, d in zip(RAYS.origin, RAYS.direction, strict=True)
    ] == [True, False]


# --- shapes under vmap; the estimate is the sum of its terms ------------------------


def test_sample_shapes_and_dtypes_under_vmap() -> None:
    """harness.samples is estimators.sample under jit(vmap) over (query, sample) pairs:
    shapes and dtypes of the estimate and of every EstimatorInfo field; the same
    addresses give the same bits; another seed gives other values."""
    params = _params()
    value, info = _samples(params)
    assert value.shape == (2, N, 3) and value.dtype == jnp.float32
    assert isinstance(info, EstimatorInfo)
    assert info.per_bounce.shape == (2, N, DEPTH, 3)
    assert info.per_bounce.dtype == jnp.float32
    for field in (info.path_length, info.rays):
        assert field.shape == (2, N) and field.dtype == jnp.int32
    assert info.terminated_by_rr.shape == (2, N)
    assert info.terminated_by_rr.dtype == jnp.bool_
    again = _samples(params)
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(value))
    for name, a, b in zip(EstimatorInfo._fields, again[1], info, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    other = _samples(params, seed=4)
    assert not np.array_equal(
        np.asarray(other[1].per_bounce), np.asarray(info.per_bounce)
    )


@pytest.mark.parametrize(
    "policy",
    [T.RussianRoulette(0.3), T.RussianRoulette(0.6, 2), T.FixedDepth(5)],
    ids=["rr0.3", "rr0.6-n2", "fixed5"],
)
@pytest.mark.parametrize("sampler", SAMPLERS, ids=str)
def test_estimate_is_the_sum_of_the_terms(policy, sampler: str) -> None:
    """estimate == Σ_k per_bounce[k] per sample (the harness sums the rows in the
    same fixed order, so the bits agree), rows are finite and >= 0, and the
    harness's mean of the estimate is the sum of its per-term means."""
    params = _params(policy, SAMPLERS[sampler])
    value, info = _samples(params)
    rows = np.asarray(info.per_bounce)
    assert np.all(np.isfinite(rows)) and np.all(rows >= 0.0)
    np.testing.assert_array_equal(np.asarray(value), np.asarray(sum_rows(rows)))
    np.testing.assert_allclose(
        np.asarray(value, np.float64),
        rows.astype(np.float64).sum(axis=2),
        rtol=1e-6,
        atol=1e-7,
    )
    run = _run(params)
    np.testing.assert_allclose(
        run.estimate.mean, run.per_bounce.mean.sum(axis=1), rtol=1e-6, atol=1e-7
    )


def test_run_averages_the_values_of_samples() -> None:
    """harness.run's statistics are those of harness.samples' values (same
    addresses, float64 on the host)."""
    params = _params(T.RussianRoulette(0.3), SAMPLERS["hybrid"])
    value, info = _samples(params, seed=21)
    run = _run(params, seed=21)
    rows = np.asarray(info.per_bounce, np.float64)
    np.testing.assert_array_equal(run.per_bounce.count, N)
    np.testing.assert_allclose(
        run.per_bounce.mean[..., :3], rows.mean(1), rtol=2e-6, atol=1e-7
    )
    np.testing.assert_allclose(
        run.estimate.mean[:, :3], np.asarray(value, np.float64).mean(1), rtol=2e-6
    )
    np.testing.assert_allclose(
        run.rays.mean, np.asarray(info.rays, np.float64).mean(1), rtol=1e-7
    )


# --- rays, truncation, cost and dimension ------------------------------------------


@pytest.mark.parametrize("n_max", [0, 1, 2, 3, 4, 5])
def test_fixed_depth_rays_and_rows(n_max: int) -> None:
    """FixedDepth(N): terms 0..N exactly.  Term k traces k visibility rays (term 0 the
    query ray), so a walk traces 1 + N(N+1)/2 rays; rows > N are exactly zero, the
    walk has length N and never ends by roulette.  With the last vertex on the cap
    (sampler (b)) every term k >= 1 is a ρ^k L_e > 0."""
    value, info = _samples(_params(T.FixedDepth(n_max)))
    rays = np.asarray(info.rays)
    np.testing.assert_array_equal(rays, 1 + n_max * (n_max + 1) // 2)
    np.testing.assert_array_equal(
        rays,
        area.term_cost(0) + sum(area.term_cost(k) - 1 for k in range(1, n_max + 1)),
    )
    np.testing.assert_array_equal(np.asarray(info.path_length), n_max)
    assert not np.any(np.asarray(info.terminated_by_rr))
    rows = np.asarray(info.per_bounce)
    np.testing.assert_array_equal(rows[:, :, n_max + 1 :], 0.0)
    assert np.all(rows[:, :, 1 : n_max + 1] > 0.0)
    np.testing.assert_array_equal(rows[0, :, 0], 1.0)  # query 0 sees the cap
    np.testing.assert_array_equal(rows[1, :, 0], 0.0)
    del value


def test_roulette_rays_follow_the_number_of_terms() -> None:
    """Roulette on the term index: a walk that computed terms 0..K traced
    1 + K(K+1)/2 rays, and ends by roulette (the query ray always hits)."""
    _, info = _samples(_params(T.RussianRoulette(0.3)))
    length = np.asarray(info.path_length)
    assert length.min() == 0 and length.max() >= 4  # the draw covers several K
    np.testing.assert_array_equal(np.asarray(info.rays), 1 + length * (length + 1) // 2)
    assert np.all(np.asarray(info.terminated_by_rr))
    # with N0 = 2 deterministic terms first
    _, info = _samples(_params(T.RussianRoulette(0.6, 2)))
    length = np.asarray(info.path_length)
    assert length.min() == 2
    np.testing.assert_array_equal(np.asarray(info.rays), 1 + length * (length + 1) // 2)


def test_each_step_traces_the_rays_of_its_term() -> None:
    """One step per term: step k reports depth k and k rays (k >= 1), step 0 the
    query ray; FixedDepth(5) is done after step 5."""
    params = _params(T.FixedDepth(5))
    key = streams.make_key(1, 0, 0)

    @jax.jit
    def walk(scene, ray, params):
        def body(state, _):
            return EST.step(state, scene, params)

        return jax.lax.scan(body, EST.init(key, scene, ray, params), length=6)[1]

    outs = walk(_cap(), Ray(RAYS.origin[0], RAYS.direction[0]), params)
    np.testing.assert_array_equal(np.asarray(outs.depth), np.arange(6))
    np.testing.assert_array_equal(np.asarray(outs.rays), [1, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(np.asarray(outs.done), [0, 0, 0, 0, 0, 1])


def test_term_dimension_and_cost() -> None:
    for k in range(12):
        assert area.term_dimension(k) == 2 * k
        assert area.term_cost(k) == 1 + k


# --- options and parameters ---------------------------------------------------------


@pytest.mark.parametrize("bad", [-0.1, -1e-9, 1.0 + 1e-6, 1.5, 2, -1, float("nan"),
                                 float("inf"), -float("inf")])  # fmt: skip
@pytest.mark.parametrize("which", ["emitter_weight", "last_emitter_weight"])
def test_make_rejects_weights_outside_the_unit_interval(which: str, bad) -> None:
    kwargs = {"emitter_weight": 0.0, "last_emitter_weight": 1.0, which: bad}
    with pytest.raises(ValueError, match=which):
        area.AreaParams.make(T.FixedDepth(3), **kwargs)


@pytest.mark.parametrize(
    "bad",
    [np.float32(1.5), np.float32(-0.25), np.array(1.5), jnp.asarray(-0.5)],
    ids=["np.float32(1.5)", "np.float32(-0.25)", "np.array(1.5)", "jnp(-0.5)"],
)
@pytest.mark.parametrize("which", ["emitter_weight", "last_emitter_weight"])
def test_make_rejects_concrete_array_weights_outside_the_unit_interval(
    which: str, bad
) -> None:
    """A concrete (non-traced) NumPy or JAX scalar is checked like a Python float,
    as termination.RussianRoulette does for q.  (Only a traced value cannot be
    checked.)  An unchecked weight of 1.5 makes the mixture pdf 1.5 p_light - 0.5/A
    and silently biases every term."""
    kwargs = {"emitter_weight": 0.0, "last_emitter_weight": 1.0, which: bad}
    with pytest.raises(ValueError, match=which):
        area.AreaParams.make(T.FixedDepth(3), **kwargs)


def test_make_accepts_the_unit_interval_and_traced_weights() -> None:
    for w in (0.0, 1.0, 0, 1, 0.5, np.float64(0.25)):
        p = area.AreaParams.make(T.FixedDepth(2), w, w)
        assert p.emitter_weight.dtype == jnp.float32 and p.emitter_weight.shape == ()
        assert float(p.last_emitter_weight) == pytest.approx(float(w))
    # traced weights cannot be checked and must not raise
    made = jax.jit(lambda w: area.AreaParams.make(T.FixedDepth(2), w, 1.0 - w))(
        jnp.float32(0.25)
    )
    assert float(made.last_emitter_weight) == pytest.approx(0.75)


def test_options_validate_and_label() -> None:
    with pytest.raises(ValueError, match="light_selection"):
        area.AreaOptions(light_selection="nearest")
    assert area.AreaOptions().label == "area"
    assert area.AreaOptions(light_selection="area").label == "area/lights-by-area"
    assert "mismatched-measure" in area.AreaOptions(mismatched_measure=True).label
    # memoised: equal options, the same estimator (hence the same compiled programs)
    assert area.build(area.AreaOptions()) is EST


# --- compile once -------------------------------------------------------------------


def test_sweeps_compile_once() -> None:
    """q, N0, the two mixture weights, albedo, cap and seed are traced: a sweep over
    them for one estimator, policy and record depth runs one program (another
    policy is one more program, whose own sweep compiles no more)."""
    _run(_params(T.FixedDepth(0)))
    _run(_params())
    before = harness.trace_count()
    for q, start in ((0.05, 0), (0.6, 0), (0.95, 0), (0.3, 2), (0.6, 2)):
        _run(_params(T.RussianRoulette(q, start)))
    for policy in (T.FixedDepth(0), T.FixedDepth(5)):
        _run(_params(policy))
    for weights in ((0.0, 0.0), (0.3, 0.6), (1.0, 1.0), (0.9, 0.1)):
        _run(_params(T.RussianRoulette(0.5), weights))
    _run(_params(), _cap(0.9))
    _run(_params(), _furnace())
    _run(_params(), analytic.cap_sphere(albedo=(0.1, 0.5, 0.8), emission=3.0))
    _run(_params(), seed=2**32 - 1)
    assert harness.trace_count() == before


# --- the furnace: every sampler is exact -------------------------------------------


@pytest.mark.parametrize("sampler", SAMPLERS, ids=str)
def test_furnace_terms_are_exact(sampler: str) -> None:
    """Furnace (ρ = 0.7, L_e = 1 everywhere): f_r G / pdf_area = ρ for every vertex
    and every mixture (the lights are the whole sphere, so every mixture pdf is 1/A),
    so each L̂_k is the constant ρ^k: a zero-variance estimator up to float32 rounding
    (DESIGN.md §5).  mean_test must call every row exact, never NaN, never reject."""
    rho = 0.7
    run = _run(_params(T.FixedDepth(5), SAMPLERS[sampler]), _furnace(rho), seed=4)
    rows = mom.Moments(*(np.asarray(f)[..., :3] for f in run.per_bounce))
    want = np.broadcast_to((rho ** np.arange(DEPTH))[None, :, None], rows.mean.shape)
    np.testing.assert_allclose(rows.mean, want, rtol=2e-6)
    var = mom.variance(rows)
    assert not np.any(np.isnan(var))
    # zero spread but for float32 rounding (what tests.mean_test calls exact)
    assert np.all(np.sqrt(var) <= stats_tests.EXACT_SPREAD * want)
    assert np.all(rows.max - rows.min <= 1e-5 * want)
    np.testing.assert_array_equal(var[:, 0], 0.0)  # L_0 = L_e: exactly one value
    result = mean_test(rows, want)
    assert result.method == "exact"
    assert np.all(result.exact)
    assert not np.any(result.reject)
    assert not np.any(np.isnan(result.statistic)) and not np.any(
        np.isnan(result.p_value)
    )
    np.testing.assert_array_equal(result.p_value, 1.0)
    np.testing.assert_array_equal(run.path_length.mean, 5.0)
