"""Unit tests of mcrender.termination: survival probabilities, weights, validation."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import termination as T

DEPTHS = np.arange(0, 12, dtype=np.int32)
GRID = 2**24  # the stream's uniforms are the multiples of 2^-24 in [0, 1)


def _survival(policy, throughput, depths=DEPTHS):
    f = jax.vmap(T.survival_probability, in_axes=(None, None, 0))
    p = np.asarray(f(policy, jnp.asarray(throughput, jnp.float32), jnp.asarray(depths)))
    assert p.dtype == np.float32 and p.shape == depths.shape
    return p.astype(np.float64)


@pytest.mark.parametrize("n", [0, 1, 3, 6])
def test_fixed_depth(n: int) -> None:
    for beta in ([1.0, 1.0, 1.0], [0.01, 0.0, 0.0], [5.0, 2.0, 1.0]):
        p = _survival(T.FixedDepth(n), beta)
        np.testing.assert_array_equal(p, np.where(DEPTHS < n, 1.0, 0.0))


@pytest.mark.parametrize("q", [0.2, 0.5, 0.9])
@pytest.mark.parametrize("start", [0, 3])
def test_russian_roulette(q: float, start: int) -> None:
    for beta in ([1.0, 1.0, 1.0], [1e-3, 0.5, 0.0], [7.0, 7.0, 7.0]):
        p = _survival(T.RussianRoulette(q, start), beta)
        expect = np.where(DEPTHS < start, 1.0, float(np.float32(1.0) - np.float32(q)))
        np.testing.assert_array_equal(p, expect)


@pytest.mark.parametrize("start", [0, 2])
def test_throughput_roulette(start: int) -> None:
    cap = 0.95
    policy = T.ThroughputRoulette(start, cap)
    cases = [
        ([0.2, 0.5, 0.1], 0.5),  # max over channels
        ([0.7, 0.7, 0.7], 0.7),
        ([2.0, 0.1, 0.1], cap),  # capped: termination stays possible
        ([0.96, 0.0, 0.0], cap),
        ([0.0, 0.0, 0.0], 0.0),
    ]
    for beta, roulette in cases:
        p = _survival(policy, beta)
        expect = np.where(DEPTHS < start, 1.0, roulette)
        np.testing.assert_allclose(p, expect, rtol=1e-7, err_msg=str(beta))


def _expected_survive_weight(policy, beta, depth) -> tuple[float, float, float]:
    """E_u[survive · weight] with u uniform on the stream's 2^-24 grid, computed
    exactly: survive iff u < p, so P(survive) = ceil(p 2^24) / 2^24."""
    u_probe = jnp.float32(0.0)
    d = T.decide(policy, T.vertex(depth, jnp.asarray(beta, jnp.float32)), u_probe)
    p, weight = float(d.factor), float(d.weight)
    return np.ceil(p * GRID) / GRID * weight, p, weight


@pytest.mark.parametrize(
    "policy",
    [
        T.RussianRoulette(0.2),
        T.RussianRoulette(0.5, 3),
        T.RussianRoulette(0.77, 1),
        T.ThroughputRoulette(),
        T.ThroughputRoulette(2, 0.8),
        T.FixedDepth(4),
    ],
    ids=["rr0.2", "rr0.5n3", "rr0.77n1", "tp", "tp2cap0.8", "fixed4"],
)
def test_expected_survive_weight_is_one(policy) -> None:
    """E[survive · weight] = 1 wherever p > 0 (to float32 rounding of 1/p and the
    2^-24 grid of u); p = 0 (truncation) gives weight 0."""
    for beta in ([1.0, 1.0, 1.0], [0.3, 0.6, 0.2], [0.013, 0.0, 0.0], [3.0, 3.0, 3.0]):
        for depth in range(8):
            e, p, weight = _expected_survive_weight(policy, beta, depth)
            if p > 0.0:
                assert p * weight == pytest.approx(1.0, rel=1.2e-7)
                assert e == pytest.approx(1.0, rel=1.2e-7 + 1.0 / (p * GRID))
            else:
                assert weight == 0.0 and e == 0.0


def _decide(policy, depth, u, beta=None):
    beta = jnp.ones(3, jnp.float32) if beta is None else beta
    d = T.decide(policy, T.vertex(depth, beta), u)
    return d.count > 0, d.weight, d.factor


def test_decide_threshold_and_weight() -> None:
    policy = T.RussianRoulette(0.25)
    p = np.float32(0.75)
    below = np.nextafter(p, np.float32(0.0))
    for u, survive in ((0.0, True), (below, True), (p, False), (0.9999999, False)):
        s, w, pp = _decide(policy, 0, jnp.float32(u))
        assert bool(s) is survive and float(pp) == p
        assert float(w) == pytest.approx(1.0 / 0.75, rel=1e-7)
    s, w, pp = _decide(T.FixedDepth(2), 2, jnp.float32(0.0))
    assert not bool(s) and float(w) == 0.0 and float(pp) == 0.0
    # the fraction of a grid of uniforms that survives is p
    u = (np.arange(GRID // 256) * 256).astype(np.float32) / GRID
    s, w, _ = jax.vmap(_decide, in_axes=(None, None, 0))(policy, 5, u)
    assert float(np.mean(np.asarray(s))) == 0.75
    assert float(np.mean(np.asarray(s) * np.asarray(w))) == pytest.approx(1.0, rel=1e-7)


def test_a_sweep_over_params_compiles_once_per_policy() -> None:
    """A policy's params are leaves and the policy is static: a sweep over q, N0, N
    or the cap compiles once per policy; another policy is another program."""
    sweeps = {
        "fixed": [T.FixedDepth(3), T.FixedDepth(7), T.FixedDepth(0)],
        "roulette": [T.RussianRoulette(0.3), T.RussianRoulette(0.6, 2)],
        "throughput": [T.ThroughputRoulette(), T.ThroughputRoulette(4, 0.5)],
    }
    traces = []

    @jax.jit
    def f(policy, beta, depth):
        traces.append(policy.policy.name)
        return T.survival_probability(policy, beta, depth)

    for name, policies in sweeps.items():
        assert len({jax.tree.structure(p) for p in policies}) == 1
        for p in policies:
            f(p, jnp.ones(3), jnp.int32(4))
        assert traces.count(name) == 1
    assert len(traces) == 3
    # traced q: RussianRoulette built inside jit from an array
    g = jax.jit(lambda q: T.survival_probability(T.RussianRoulette(q), jnp.ones(3), 1))
    np.testing.assert_allclose(g(jnp.float32(0.4)), 0.6, rtol=1e-7)


class _SplitParams(NamedTuple):
    factor: jax.Array


SPLIT = T.TerminationPolicy("test-split", lambda params, v: params.factor, 4.0)


@pytest.mark.parametrize("r", [0.3, 1.0, 1.25, 2.5, 3.0])
def test_decide_draws_count_with_mean_r_and_weight_one_over_r(r: float) -> None:
    """A splitting factor r > 1: count is floor(r) or floor(r) + 1 with E[count] = r,
    each continuation weighs 1/r, so E[count · weight] = 1 (exactly on the u grid)."""
    policy = T.bind(SPLIT, _SplitParams(jnp.float32(r)))
    u = (np.arange(GRID // 256) * 256).astype(np.float32) / GRID
    d = jax.vmap(lambda x: T.decide(policy, T.vertex(0, jnp.ones(3)), x))(u)
    count = np.asarray(d.count)
    assert set(np.unique(count)) <= {int(np.floor(r)), int(np.floor(r)) + 1}
    assert np.mean(count) == pytest.approx(r, abs=1.0 / len(u))
    assert float(d.weight[0]) == pytest.approx(1.0 / r, rel=1e-7)


def test_walks_without_a_branch_stack_refuse_a_splitting_policy() -> None:
    from mcrender.estimators import path
    from mcrender.scenes import analytic
    from mcrender.stats import harness
    from mcrender.types import Ray

    policy = T.bind(SPLIT, _SplitParams(jnp.float32(1.5)))
    ray = Ray(np.zeros(3, np.float32), np.array([0, 0, 1], np.float32))
    from mcrender.estimators import area

    scene = analytic.furnace_sphere(1.0, 0.5)
    params = area.AreaParams(policy, jnp.float32(0.5), jnp.float32(0.5))
    with pytest.raises(ValueError, match="may split"):
        harness.samples(area.build(), scene, ray, params, 4)
    # the path estimator has a branch stack: it takes a splitting policy (one whose
    # walks end: T.Split refuses this test policy's r = 1.5 at every depth)
    split = path.PathParams(T.PerDepth([1.5, 0.5]))
    est, _ = harness.samples(path.build(), scene, ray, split, 4)
    assert np.all(np.isfinite(np.asarray(est)))


def test_describe() -> None:
    assert T.describe(T.FixedDepth(5)) == "FixedDepth(5)"
    assert T.describe(T.RussianRoulette(0.25, 3)) == "RussianRoulette(q=0.25, start=3)"
    assert T.describe(T.ThroughputRoulette(1, 0.9)).startswith("ThroughputRoulette(")


@pytest.mark.parametrize(
    "make",
    [
        lambda: T.RussianRoulette(0.0),
        lambda: T.RussianRoulette(1.0),
        lambda: T.RussianRoulette(-0.1),
        lambda: T.RussianRoulette(1.5),
        lambda: T.RussianRoulette(float("nan")),
        lambda: T.RussianRoulette(0.5, -1),
        lambda: T.RussianRoulette(0.5, 1.5),
        lambda: T.ThroughputRoulette(max_survival=0.0),
        lambda: T.ThroughputRoulette(max_survival=1.0),
        lambda: T.ThroughputRoulette(max_survival=1.2),
        lambda: T.ThroughputRoulette(max_survival=float("nan")),
        lambda: T.ThroughputRoulette(start_depth=-2),
        lambda: T.FixedDepth(-1),
        lambda: T.FixedDepth(2.5),
    ],
    ids=[
        "q0",
        "q1",
        "q-",
        "q>1",
        "qnan",
        "start-",
        "start-frac",
        "cap0",
        "cap1",
        "cap>1",
        "capnan",
        "tpstart-",
        "depth-",
        "depth-frac",
    ],
)
def test_bad_parameters_raise(make) -> None:
    with pytest.raises(ValueError):
        make()


@pytest.mark.parametrize("q, rounded", [(1e-300, "0"), (0.9999999999, "1")])
def test_a_q_inside_the_interval_that_rounds_out_of_it_says_so(q, rounded) -> None:
    # in (0, 1) as a float64, not in the float32 the walk runs in: the message
    # must not read "must lie in (0, 1), got 1e-300" alone
    with pytest.raises(ValueError, match=rf"in float32.* it is {rounded}\)"):
        T.RussianRoulette(q)


def test_bad_concrete_array_parameters_raise() -> None:
    """Only traced values (inside jit) cannot be checked: concrete NumPy scalars and
    concrete JAX arrays, as a sweep over np.linspace or a config produces them, must be
    validated like Python numbers (q = 1.5 gives p = -0.5 and weight -2)."""
    cases = {
        "RussianRoulette(np.float32(1.5))": lambda: T.RussianRoulette(np.float32(1.5)),
        "RussianRoulette(np.asarray(0.0))": lambda: T.RussianRoulette(np.asarray(0.0)),
        "RussianRoulette(jnp.float32(-0.5))": lambda: T.RussianRoulette(
            jnp.float32(-0.5)
        ),
        "RussianRoulette(0.5, np.int64(-1))": lambda: T.RussianRoulette(
            0.5, np.int64(-1)
        ),
        "FixedDepth(np.int32(-3))": lambda: T.FixedDepth(np.int32(-3)),
        "ThroughputRoulette(max_survival=np.float32(2))": lambda: T.ThroughputRoulette(
            max_survival=np.float32(2.0)
        ),
        "ThroughputRoulette(start_depth=jnp.int32(-1))": lambda: T.ThroughputRoulette(
            start_depth=jnp.int32(-1)
        ),
    }
    accepted = []
    for name, make in cases.items():
        try:
            make()
        except ValueError:
            continue
        accepted.append(name)
    assert not accepted, f"accepted without error: {accepted}"


def test_a_policy_config_without_its_hooks_cannot_be_made() -> None:
    """build and label are abstract: a plugin that forgets one fails at once."""
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Incomplete(T.PolicyConfig):
        name = "incomplete"

        def build(self):
            return T.FixedDepth(1)

    with pytest.raises(TypeError, match="label"):
        Incomplete()
