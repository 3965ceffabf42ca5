"""Unbiasedness of the path estimator on the spheres with closed forms (DESIGN §5).

Family (a) of STYLE §5: the mean of ``harness.run`` against the closed form, by
``mcrender.stats.mean_test`` (Student t on the standard error; zero-variance results are
compared exactly, to float32 rounding).  Every test states its level α = 1e-4, split by
Šidák over its m comparisons (α_i = 1 - (1 - α)^(1/m)); seeds come from the ``seed``
fixture, so the suite is repeatable and, under ``MCRENDER_TEST_SEED=random``, fails
with probability 1 - (1 - 1e-4)^(number of tests).

Scenes: the furnace (ρ = 0.7, L_k = ρ^k) and the cap sphere (ρ = 0.5, a = 0.3,
L_0 = [x_0 in cap], L_k = a ρ^k), each seen by two query rays from off-centre points:
one whose first point is in the cap (L_0 = 1) and one looking away from it (L_0 = 0).
Each run records ``RECORD_DEPTH = 6`` rows: L_0 … L_4 and the tail Σ_{k>=5} L_k.

What a t-test can honestly check.  With constant roulette survival s and a per-bounce
weight w (cosine: w = ρ; uniform: w = 2ρ cos θ, E[w^j] = (2ρ)^j / (j + 1)), the j-th
moment of an estimate is finite iff g_j = E[w^j] / s^(j-1) < 1.  Where g_2 >= 1
(furnace, uniform sampling, q = 0.5: g_2 = 1.31) the variance is infinite and no
t-test means anything: that configuration is not tested (DESIGN §3, §5: the
harness's diagnostics, not an unbiasedness test, must deal with it).  Where g_2 < 1 but
g_3 or g_4 >= 1 (furnace cosine q = 0.5, furnace uniform q = 0.2, cap uniform q = 0.5)
the standard error itself is too noisy for a level of ~1e-6, so only the rows
L_0 … L_4 (bounded random variables) are tested, not the total and the tail.

The t-approximation at α_i ~ 4e-6 is slightly liberal for rare-event rows (a row that is
non-zero with probability p behaves like a Bernoulli(p) mean): the exact level of the
t-test on Bernoulli data at α_i = 3.6e-6 is ×1.3 for n p ~ 1500 and ×2 for n p ~ 500.
The sample sizes below give every tested row n p >~ 900 (worst: q = 0.5 or throughput
roulette on the cap, N0 = 0, terminal scoring without NEE, rows 4 and 5: ×1.6), so the
actual level of a test is within ~10% of its stated α.

Negative controls (the same checks, which must reject): roulette without the 1/(1-q)
reweighting, and FixedDepth(N) tested against the full L.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from _queries import RAYS  # the two off-centre query rays

from mcrender import termination as T
from mcrender.estimators import PathOptions, PathParams, path
from mcrender.scenes import analytic
from mcrender.stats import harness, mean_test, sidak
from mcrender.stats.moments import Moments
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
RECORD_DEPTH = 6
LANES = 2048  # fastest layout on a small CPU; values do not depend on it
STEPS = 200_000  # walk steps (vertices) per query and run: n = STEPS / (1 + E[len])
# Float32 floor: a deviation below this is rounding, not bias (cosine furnace + NEE
# has a "zero" variance of ~1e-6 from rounding, whose t-test would otherwise
# resolve a 1e-8 systematic rounding error).
RTOL32, ATOL32 = 2e-5, 1e-7



@dataclass(frozen=True)
class SceneCase:
    name: str
    rho: float
    make: object

    @functools.cached_property
    def scene(self):
        return self.make()

    @functools.cached_property
    def in_cap(self) -> tuple[bool, ...]:
        return tuple(
            analytic.first_point_in_cap(self.scene, Ray(o, d))
            for o, d in zip(RAYS.origin, RAYS.direction, strict=True)
        )


FURNACE = SceneCase("furnace", 0.7, lambda: analytic.furnace_sphere(albedo=0.7))
CAP = SceneCase("cap", 0.5, lambda: analytic.cap_sphere(albedo=0.5, area_fraction=0.3))
SCENES = (FURNACE, CAP)


@dataclass(frozen=True)
class Policy:
    name: str
    kind: str  # roulette | throughput | fixed
    q: float = 0.0
    start: int = 0
    depth: int = 0

    def termination(self):
        if self.kind == "roulette":
            return T.RussianRoulette(self.q, self.start)
        if self.kind == "throughput":
            return T.ThroughputRoulette(self.start)
        return T.FixedDepth(self.depth)

    def mean_length(self, rho: float) -> float:
        if self.kind == "roulette":
            return self.start + (1 - self.q) / self.q
        if self.kind == "throughput":  # cosine: p = ρ from depth 0 (ρ < 0.95)
            return rho / (1 - rho)
        return float(self.depth)

    def moment_growth(self, sampling: str, rho: float, j: int) -> float:
        """g_j = E[w^j] / s^(j-1) of the stationary tail (< 1: moment j finite)."""
        if self.kind != "roulette":
            return 0.0  # bounded: throughput roulette renormalises, truncation stops
        s = 1.0 - self.q
        w_j = rho**j if sampling == "cosine" else (2 * rho) ** j / (j + 1)
        return w_j / s ** (j - 1)


ROULETTE = (
    Policy("rr0.2", "roulette", q=0.2),
    Policy("rr0.2-n3", "roulette", q=0.2, start=3),
    Policy("rr0.5", "roulette", q=0.5),
    Policy("rr0.5-n3", "roulette", q=0.5, start=3),
    Policy("throughput", "throughput"),
)

OPTIONS = tuple(
    PathOptions(direction_sampling=d, nee=nee, mis=mis, scoring=scoring)
    for d in ("cosine", "uniform")
    for nee, mis in (
        (False, "none"),
        (True, "none"),
        (True, "balance"),
        (True, "power"),
    )
    for scoring in ("collision", "terminal")
)


def _samples_for(policy: Policy, rho: float) -> int:
    return int(math.ceil(STEPS / (1.0 + policy.mean_length(rho)) / 1000.0)) * 1000


@functools.cache
def _run(options: PathOptions, policy: Policy, case: SceneCase, n: int, seed: int):
    return harness.run(
        path.build(options),
        case.scene,
        RAYS,
        PathParams(policy.termination()),
        n,
        seed=seed,
        record_depth=RECORD_DEPTH,
        lanes=LANES,
    )


def _expected_rows(case: SceneCase, in_cap: bool, max_depth: int | None) -> np.ndarray:
    """Closed forms of the RECORD_DEPTH rows (channel 0); FixedDepth(N): L_0..L_N."""
    if max_depth is None:
        return analytic.terms(case.scene, RECORD_DEPTH, in_cap)[:, 0]
    rows = np.zeros(RECORD_DEPTH)
    for k in range(max_depth + 1):
        rows[min(k, RECORD_DEPTH - 1)] += analytic.term(case.scene, k, in_cap)[0]
    return rows


@dataclass
class Comparison:
    label: str
    moments: Moments  # scalar moments
    reference: float


def _select(m: Moments, index) -> Moments:
    return Moments(*(np.asarray(f)[index] for f in m))


def _comparisons(
    run,
    case: SceneCase,
    label: str,
    max_depth=None,
    rows=None,
    total=True,
    reference_total=None,
) -> list[Comparison]:
    """The comparisons of one run: total estimate and per-depth rows, channel 0."""
    rows = range(RECORD_DEPTH) if rows is None else rows
    out = []
    for q, in_cap in enumerate(case.in_cap):
        expect = _expected_rows(case, in_cap, max_depth)
        tag = f"{label}/{case.name}/q{q}{'(in cap)' if in_cap else ''}"
        if total:
            ref = expect.sum() if reference_total is None else reference_total(in_cap)
            out.append(Comparison(f"{tag}/total", _select(run.estimate, (q, 0)), ref))
        for k in rows:
            out.append(
                Comparison(
                    f"{tag}/row{k}", _select(run.per_bounce, (q, k, 0)), expect[k]
                )
            )
    return out


def _rejections(comparisons: list[Comparison], alpha: float) -> list[str]:
    """Labels (with numbers) of the comparisons whose test rejects at level alpha,
    where the deviation also exceeds the float32 floor."""
    bad = []
    for c in comparisons:
        r = mean_test(c.moments, c.reference, alpha=alpha, rtol=RTOL32, atol=ATOL32)
        beyond_rounding = abs(float(r.estimate) - c.reference) > (
            ATOL32 + RTOL32 * abs(c.reference)
        )
        if bool(r.reject) and beyond_rounding:
            bad.append(
                f"{c.label}: mean {float(r.estimate):.6g} vs {c.reference:.6g} "
                f"(t = {float(r.statistic):.3g}, p = {float(r.p_value):.3g}, "
                f"{r.method})"
            )
    return bad


def _check_channels_equal(run) -> None:
    """Scalar albedo and emission: R, G and B are the same estimate (deterministic)."""
    for m in (run.estimate, run.per_bounce):
        mean = np.asarray(m.mean)
        np.testing.assert_allclose(mean[..., 1], mean[..., 0], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(mean[..., 2], mean[..., 0], rtol=1e-5, atol=1e-9)


def _roulette_comparisons(options, policy, seed, label) -> list[Comparison]:
    # the cap queries see L_0 = 1 and L_0 = 0 (a setup check)
    assert CAP.in_cap == (True, False) and FURNACE.in_cap == (True, True)
    comparisons = []
    for i, case in enumerate(SCENES):
        growth = [
            policy.moment_growth(options.direction_sampling, case.rho, j)
            for j in (2, 3, 4)
        ]
        if growth[0] >= 1.0:
            continue  # infinite variance: not testable (module docstring)
        light = max(growth) < 1.0
        n = _samples_for(policy, case.rho)
        run = _run(options, policy, case, n, (seed + 7919 * i) % 2**32)
        assert run.n == n and np.all(run.estimate.count == n)
        _check_channels_equal(run)
        comparisons += _comparisons(
            run,
            case,
            label,
            rows=None if light else range(RECORD_DEPTH - 1),
            total=light,
        )
    return comparisons


# --- (a) roulette: unbiased for L and for every L_k ---------------------------------


@pytest.mark.parametrize("policy", ROULETTE, ids=lambda p: p.name)
@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: o.label)
def test_roulette_is_unbiased(options: PathOptions, policy: Policy, seed: int) -> None:
    """α = 1e-4, Šidák-split over its m <= 28 comparisons (2 scenes × 2 queries ×
    (total + 6 rows), fewer where a moment is infinite, see the module docstring).

    The mean of every row equals the closed-form L_k (last row: Σ_{k>=5} L_k) and the
    mean of the estimate equals L, on the furnace and on the cap sphere."""
    comparisons = _roulette_comparisons(
        options, policy, seed, f"{options.label}/{policy.name}"
    )
    assert len(comparisons) >= 10
    alpha = sidak(ALPHA, len(comparisons))
    bad = _rejections(comparisons, alpha)
    assert not bad, (
        f"seed {seed}, alpha_i = {alpha:.3g}, m = {len(comparisons)}:\n"
        + "\n".join(bad)
    )


# --- (a) truncation: bias = -Σ_{k>N} L_k --------------------------------------------

FIXED_OPTIONS = (
    PathOptions(),
    PathOptions(direction_sampling="uniform"),
    PathOptions(nee=True, mis="power"),
    PathOptions(direction_sampling="uniform", nee=True, scoring="terminal"),
)
FIXED_N = 40_000


def _fixed_depth_seed(n_max: int, seed_for) -> int:
    # shared by the test and its negative control: the control reuses the same runs
    seed = seed_for(f"test_path_unbiased::fixed_depth::{n_max}")
    print(f"[seed] fixed_depth N={n_max}: {seed}")
    return seed


def _fixed_depth_runs(seed: int, n_max: int):
    policy = Policy(f"fixed{n_max}", "fixed", depth=n_max)
    for j, options in enumerate(FIXED_OPTIONS):
        for i, case in enumerate(SCENES):
            run_seed = (seed + 7919 * (2 * j + i)) % 2**32
            yield options, case, _run(options, policy, case, FIXED_N, run_seed)


@pytest.mark.parametrize("n_max", [0, 1, 3, 6])
def test_fixed_depth_bias_is_the_missing_tail(n_max: int, seed_for) -> None:
    """α = 1e-4, Šidák-split over m = 4 estimators × 2 scenes × 2 queries × 7 = 112.

    FixedDepth(N) estimates L + truncation_bias = Σ_{k<=N} L_k: its measured bias is
    -Σ_{k>N} L_k within its error bar, and every row is L_k up to N and 0 beyond."""
    seed = _fixed_depth_seed(n_max, seed_for)
    comparisons = []
    for options, case, run in _fixed_depth_runs(seed, n_max):
        _check_channels_equal(run)
        np.testing.assert_array_equal(run.path_length.mean, n_max)
        comparisons += _comparisons(
            run,
            case,
            f"{options.label}/fixed{n_max}",
            max_depth=n_max,
            reference_total=lambda inside, case=case: float(
                analytic.radiance(case.scene, inside)[0]
                + analytic.truncation_bias(case.scene, n_max, inside)[0]
            ),
        )
    assert len(comparisons) == 112
    alpha = sidak(ALPHA, len(comparisons))
    bad = _rejections(comparisons, alpha)
    assert not bad, f"seed {seed}, alpha_i = {alpha:.3g}:\n" + "\n".join(bad)


@pytest.mark.parametrize("n_max", [0, 1, 3, 6])
def test_negative_control_fixed_depth_against_full_radiance(
    n_max: int, seed_for
) -> None:
    """Negative control (must reject; same runs and level as the test above).

    FixedDepth(N) tested against the full L is biased by a ρ^{N+1} L_e / (1 - ρ): on the
    furnace 0.27 or more (≥ 50 standard errors with uniform sampling; the cosine
    estimators are exact, so the rejection is certain), on the cap 0.0375 or more for
    N <= 3 (≥ 20 standard errors).  Every such comparison must reject; for the cap at
    N = 6 (bias 0.0047, ~3 standard errors) rejection is not required."""
    seed = _fixed_depth_seed(n_max, seed_for)
    missed = []
    for options, case, run in _fixed_depth_runs(seed, n_max):
        if case is CAP and n_max > 3:
            continue
        comparisons = _comparisons(
            run,
            case,
            f"{options.label}/fixed{n_max}",
            rows=(),
            reference_total=lambda inside, case=case: float(
                analytic.radiance(case.scene, inside)[0]
            ),
        )
        alpha = sidak(ALPHA, 112)
        rejected = _rejections(comparisons, alpha)
        missed += [
            c.label
            for c in comparisons
            if not any(r.startswith(c.label + ":") for r in rejected)
        ]
    assert not missed, f"seed {seed}: the truncation bias was not detected in {missed}"


# --- negative control: roulette without 1/(1 - q) ----------------------------------

UNWEIGHTED = (
    PathOptions(roulette_reweighting=False),
    PathOptions(
        direction_sampling="uniform",
        nee=True,
        mis="balance",
        scoring="terminal",
        roulette_reweighting=False,
    ),
)


@pytest.mark.parametrize(
    "policy", [ROULETTE[0], ROULETTE[3], ROULETTE[4]], ids=lambda p: p.name
)
@pytest.mark.parametrize("options", UNWEIGHTED, ids=lambda o: o.label)
def test_negative_control_roulette_without_reweighting(options, policy, seed) -> None:
    """Negative control (must reject; the same comparisons and level as
    ``test_roulette_is_unbiased``): survivors not divided by their survival
    probability estimate Σ_k L_k Π p_j instead of L.  The bias of the estimate is
    ≥ 0.43 on the furnace (≥ 30 standard errors) and 0.0125–0.2 on the cap, that of
    a row L_k after the first decision (k > N0) ρ^k (1 - s^(k-N0)) L_e, resp. a times
    that (≥ 50 standard errors).  Every furnace comparison of the estimate or of a row
    after the first decision must reject, and the test as a whole must reject on each
    scene it checks (the furnace is not checked with uniform sampling and q = 0.5:
    infinite variance)."""
    label = f"{options.label}/{policy.name}"
    comparisons = _roulette_comparisons(options, policy, seed, label)
    alpha = sidak(ALPHA, len(comparisons))
    rejected = _rejections(comparisons, alpha)
    tested = {
        case.name
        for case in SCENES
        if any(f"/{case.name}/" in c.label for c in comparisons)
    }
    assert CAP.name in tested
    for name in tested:
        assert any(f"/{name}/" in r for r in rejected), (
            f"seed {seed}: no comparison rejected on the {name}"
        )

    def biased_in_furnace(c: Comparison) -> bool:
        if "/furnace/" not in c.label:
            return False
        if c.label.endswith("/total"):
            return True
        return int(c.label.rsplit("row", 1)[1]) > policy.start  # after a decision

    must = [c.label for c in comparisons if biased_in_furnace(c)]
    missed = [m for m in must if not any(r.startswith(m + ":") for r in rejected)]
    assert not missed, f"seed {seed}: bias not detected in {missed}"


# --- RGB: the closed forms hold channel by channel -----------------------------------

RGB_SCENES = (
    SceneCase(
        "furnace-rgb",
        0.7,
        lambda: analytic.furnace_sphere(
            albedo=(0.2, 0.5, 0.7), emission=(1.0, 2.0, 0.5)
        ),
    ),
    SceneCase(
        "cap-rgb",
        0.6,
        lambda: analytic.cap_sphere(
            albedo=(0.6, 0.3, 0.45), emission=(0.5, 1.0, 3.0), area_fraction=0.3
        ),
    ),
)


@pytest.mark.parametrize(
    "options",
    [PathOptions(nee=True, mis="power"), PathOptions(scoring="terminal")],
    ids=lambda o: o.label,
)
def test_rgb_channels_unbiased(options: PathOptions, seed: int) -> None:
    """α = 1e-4, Šidák-split over m = 2 policies × 2 scenes × 2 queries × 7 × 3
    channels = 168.

    RGB albedo and emission (throughput roulette decides on the largest channel):
    every channel of every row has its own closed form L_k = a ρ_c^k L_e,c."""
    comparisons = []
    for j, policy in enumerate((ROULETTE[0], ROULETTE[4])):
        for i, case in enumerate(RGB_SCENES):
            n = _samples_for(policy, case.rho)
            run = _run(options, policy, case, n, (seed + 7919 * (2 * j + i)) % 2**32)
            for q, in_cap in enumerate(case.in_cap):
                expect = analytic.terms(case.scene, RECORD_DEPTH, in_cap)
                total = analytic.radiance(case.scene, in_cap)
                tag = f"{options.label}/{policy.name}/{case.name}/q{q}"
                for c in range(3):
                    comparisons.append(
                        Comparison(
                            f"{tag}/total/ch{c}",
                            _select(run.estimate, (q, c)),
                            total[c],
                        )
                    )
                    for k in range(RECORD_DEPTH):
                        comparisons.append(
                            Comparison(
                                f"{tag}/row{k}/ch{c}",
                                _select(run.per_bounce, (q, k, c)),
                                expect[k, c],
                            )
                        )
    assert len(comparisons) == 168
    alpha = sidak(ALPHA, len(comparisons))
    bad = _rejections(comparisons, alpha)
    assert not bad, f"seed {seed}, alpha_i = {alpha:.3g}:\n" + "\n".join(bad)
