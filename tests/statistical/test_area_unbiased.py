"""Unbiasedness of the per-term estimator L̂_k, area formulation (estimators/area.py).

Three families (STYLE.md §5), each with a stated level and a negative control.

(a) Every term against its closed form on the spheres (DESIGN.md §5).  FixedDepth(5),
    record depth 6, so row k is L̂_k alone for k = 0..5.  Furnace ρ = 0.7 (L_k = ρ^k)
    and cap sphere ρ = 0.6, a = 0.3 (L_0 = [x_0 in cap], L_k = a ρ^k), seen by two
    query rays (into the cap and away from it), for every vertex sampler of the module:
    (a) uniform by area (0, 0); (b) last vertex on the lights (0, 1), by power,
    uniformly and by area; (c) the hybrid (0.3, 0.6).  ``mean_test`` (Student t on
    the standard error; zero-variance rows compared exactly).  In the furnace every
    sampler is exact (every mixture pdf is 1/A there), and so is (b) on the cap
    (f_r G / pdf = ρ for an area vertex, ρ a for a cap vertex): those rows are checked
    to be constant, and only (a) and (c) on the cap are really random.  Float32
    floor: a deviation below 2e-5 relative (+1e-7) is rounding, not bias.  An "exact"
    row is not exactly constant in float32: the points and normals of the sphere are
    rounded, which puts a relative error ~1e-7 (2R/r)^2 on G(y, y') at distance r (a
    few samples in 1e5 off by 1e-3 to 3e-2, always low), so ``mean_test`` often falls
    back to the t-test, which would resolve the ~2e-7 systematic rounding of a product
    of five factors.

(b) The per-term sum with roulette on the term index is unbiased for L (and each row
    for its L_k).  Policies RussianRoulette(q, N0), q in {0.3, 0.6}, N0 in {0, 2},
    samplers (b) and (c).  With survival s = 1 - q, term k is weighted by s^-(k-N0), so
    the j-th moment of the total is finite iff g_j = κ_j ρ^j / s^(j-1) < 1 (κ_j the
    j-th moment of one vertex's f_r G / pdf over ρ^j: 1 for (b), 1.18, 1.53, 2.1 for
    j = 2, 3, 4 with the hybrid (0.3, 0.6) on a = 0.3).  Rows 0..4 are bounded (0 or a
    weighted bounded term) and always tested.  The total and the tail row are tested
    only where g_2, g_3, g_4 < 1, as in test_path_unbiased.py: on the cap ρ = 0.6 with
    q = 0.6, g_3 = 1.35 (third moment infinite, the total is Pareto-tailed with index
    2.26); an exact simulation of that total (sampler (b): its value is a function of
    the number of terms only) gives the two-sided t-test at nominal 6.8e-6 an actual
    level of 5.7e-5 at n = 1e5 and 3.3e-5 at n = 1e6, almost all from the lower tail.
    So q = 0.6 is also run on a cap sphere with ρ = 0.4 (a = 0.3), where
    g_2 = g_3 = g_4 = 0.4 and the same simulation gives a conservative level.

(c) Cornell box: per-term (sampler (b), lights by power) against the path estimator
    (NEE, cosine sampling), L_0..L_4 (FixedDepth(4), record depth 5), at the centre ray
    of a directly lit floor pixel and of a red-wall pixel; Welch test per term and RGB
    channel, Šidák over the 15 comparisons.  Independent seeds: with equal seeds the
    two estimators of L_1 are the same function of the same uniforms.

    Infinite variance.  For k >= 3 two consecutive vertices y_j, y_{j+1} are drawn
    uniformly by area, and near a concave edge (wall/floor, box/floor, ...)
    G(y_j, y_{j+1}) ~ d_1 d_2 / r^4 (d_i the distances to the edge): its second moment
    diverges (∫ ρ^-2 dρ in the 3 dimensions transverse to the edge), the tail of L̂_3 and
    L̂_4 is Pareto with index 3/2 (a Hill estimate from 8e5 samples gives 1.2-2.2; the
    largest of 1e5 samples holds 20-80% of the sum of squares).  No sampler of the
    module avoids it (the defensive mixture keeps the uniform-area part).  A t-test is
    then not a level-α test on the lower side: the mean of positive Pareto(3/2) samples
    is usually low and so is their sample variance (simulation, n = 1000: the one-sided
    P(t < -4.5) is 0.03 instead of 3.4e-6; for L̂_4 at the red-wall pixel t = -3.1 was
    observed at n = 1e5 with the estimator unbiased).  No test without a tail bound can
    reject "mean too low" at a stated level for such data; the upper side stays valid
    (a large sample raises the standard error with the mean: in the same simulation
    P(t > 2) = 1.3e-4).  So L_3 and L_4 are tested one-sided (area mean too high:
    reject when t > 0 and the two-sided p <= α_i), L_0..L_2 (bounded) two-sided.
    Too-low errors of the longer terms are the spheres' job (family (a), exact rows).

Negative controls, the same comparisons at the same levels, which must reject:
``mismatched_measure=True`` (area integrand over a solid-angle pdf) on the cap sphere
against the closed forms (samplers (a), (b), (c); on the sphere it multiplies every
vertex factor by 1/(2 R r), which halves it on average for an area vertex: the rows
k >= 1 are off by 11 to thousands of standard errors), and on the Cornell box against
the path estimator (L_1 too small by a factor 1.8 to 5: hundreds to thousands of
standard errors).  Each requires the rejection of comparisons off by >= 50 standard
errors, so a miss is practically impossible; they do not add to the false-positive
rate.

Levels.  Every positive test has α = 1e-4, Šidák-split over its m comparisons
(α_i = 1 - (1 - α)^(1/m)); seeds come from the ``seed`` / ``seed_for`` fixtures.  The
file holds 20 positive tests: its false-positive rate is 1 - (1 - 1e-4)^20 = 2.0e-3
under ``MCRENDER_TEST_SEED=random`` (the t-approximation for rows that are non-zero with
probability p is liberal by ~1.3x at n p ~ 1500, see test_path_unbiased.py; the upper
one-sided Cornell comparisons of L_3, L_4 are conservative).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
import pytest
from _queries import RAYS  # the two off-centre query rays

from mcrender import termination as T
from mcrender.estimators import area, path
from mcrender.scenes import analytic, base, camera, mesh
from mcrender.stats import harness, mean_test, sidak, welch_test
from mcrender.stats.moments import Moments, stderr
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
LANES = 2048  # fastest layout on a small CPU; values do not depend on it
RTOL32, ATOL32 = 2e-5, 1e-7  # float32 floor (module docstring)

TERM_DEPTH = 5  # FixedDepth(5): L_0 .. L_5
RECORD = TERM_DEPTH + 1  # row k = L̂_k alone
N_TERMS = 100_000  # samples per query, family (a) (cap)
N_FURNACE = 20_000  # family (a) in the furnace, where every row is exact
N_RR = 40_000  # samples per query, family (b)



# --- scenes, samplers, policies -------------------------------------------------------


@dataclass(frozen=True)
class SceneCase:
    name: str
    rho: float
    fraction: float  # a (1 for the furnace)

    @functools.cached_property
    def scene(self):
        return analytic.cap_sphere(albedo=self.rho, area_fraction=self.fraction)

    @functools.cached_property
    def in_cap(self) -> tuple[bool, ...]:
        return tuple(
            analytic.first_point_in_cap(self.scene, Ray(o, d))
            for o, d in zip(RAYS.origin, RAYS.direction, strict=True)
        )


FURNACE = SceneCase("furnace", 0.7, 1.0)
CAP = SceneCase("cap", 0.6, 0.3)
CAP_DIM = SceneCase("cap-rho0.4", 0.4, 0.3)


@dataclass(frozen=True)
class Sampler:
    name: str
    emitter_weight: float
    last_emitter_weight: float
    light_selection: str = "power"

    def estimator(self, mismatched: bool = False):
        return area.build(
            area.AreaOptions(
                light_selection=self.light_selection, mismatched_measure=mismatched
            )
        )

    def params(self, policy):
        return area.AreaParams.make(
            policy, self.emitter_weight, self.last_emitter_weight
        )

    def exact_on(self, case: SceneCase) -> bool:
        """Zero variance (module docstring): every mixture in the furnace, (b) on
        the cap."""
        last_on_lights = self.emitter_weight == 0.0 and self.last_emitter_weight == 1.0
        return case.fraction == 1.0 or last_on_lights

    def kappa(self, case: SceneCase, j: int) -> float:
        """E[(f_r G / pdf)^j] / ρ^j for an intermediate vertex on the sphere."""
        w, a = self.emitter_weight, case.fraction
        inside = w + (1.0 - w) * a  # P(vertex in the cap)
        k_in = inside * (1.0 / (w / a + 1.0 - w)) ** j
        k_out = 0.0 if w == 1.0 else (1.0 - inside) * (1.0 / (1.0 - w)) ** j
        return k_in + k_out


UNIFORM_AREA = Sampler("uniform-area", 0.0, 0.0)
LIGHTS = tuple(
    Sampler(f"lights-by-{sel}", 0.0, 1.0, sel) for sel in ("power", "uniform", "area")
)
HYBRID = Sampler("hybrid-0.3-0.6", 0.3, 0.6)
SAMPLERS = (UNIFORM_AREA, *LIGHTS, HYBRID)


@dataclass(frozen=True)
class Policy:
    name: str
    q: float = 0.0  # 0: FixedDepth(TERM_DEPTH)
    start: int = 0

    def termination(self):
        if self.q == 0.0:
            return T.FixedDepth(TERM_DEPTH)
        return T.RussianRoulette(self.q, self.start)

    def growth(self, sampler: Sampler, case: SceneCase, j: int) -> float:
        """g_j = κ_j ρ^j / s^(j-1) (< 1: the j-th moment of the total is finite)."""
        s = 1.0 - self.q
        return sampler.kappa(case, j) * case.rho**j / s ** (j - 1)


FIXED = Policy("fixed5")
ROULETTE = (
    Policy("rr0.3", 0.3),
    Policy("rr0.3-n2", 0.3, 2),
    Policy("rr0.6", 0.6),
    Policy("rr0.6-n2", 0.6, 2),
)


@functools.cache
def _run(sampler: Sampler, mismatched: bool, case: SceneCase, policy: Policy, n, seed):
    return harness.run(
        sampler.estimator(mismatched),
        case.scene,
        RAYS,
        sampler.params(policy.termination()),
        n,
        seed=seed % 2**32,
        record_depth=RECORD,
        lanes=LANES,
    )


# --- comparisons ----------------------------------------------------------------------


@dataclass
class Comparison:
    label: str
    moments: Moments  # scalar moments
    reference: float


def _select(m: Moments, index) -> Moments:
    return Moments(*(np.asarray(f)[index] for f in m))


def _beyond_rounding(diff: float, reference: float) -> bool:
    return abs(diff) > ATOL32 + RTOL32 * abs(reference)


def _rejections(comparisons: list[Comparison], alpha: float) -> list[str]:
    """Labels (with numbers) of the comparisons that reject at level ``alpha``
    beyond the float32 floor."""
    bad = []
    for c in comparisons:
        r = mean_test(c.moments, c.reference, alpha=alpha, rtol=RTOL32, atol=ATOL32)
        if bool(r.reject) and _beyond_rounding(
            float(r.estimate) - c.reference, c.reference
        ):
            bad.append(
                f"{c.label}: mean {float(r.estimate):.6g} vs {c.reference:.6g} "
                f"(t = {float(r.statistic):.3g}, p = {float(r.p_value):.3g}, "
                f"{r.method})"
            )
    return bad


def _check_channels_equal(run) -> None:
    """Scalar albedo and emission: R, G and B are the same estimate."""
    for m in (run.estimate, run.per_bounce):
        mean = np.asarray(m.mean)
        np.testing.assert_allclose(mean[..., 1], mean[..., 0], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(mean[..., 2], mean[..., 0], rtol=1e-5, atol=1e-9)


def _term_comparisons(run, case: SceneCase, label: str) -> list[Comparison]:
    """FixedDepth(5): row k of each query against the closed form of L_k."""
    out = []
    for q, in_cap in enumerate(case.in_cap):
        for k in range(RECORD):
            out.append(
                Comparison(
                    f"{label}/{case.name}/q{q}{'(in cap)' if in_cap else ''}/L{k}",
                    _select(run.per_bounce, (q, k, 0)),
                    float(analytic.term(case.scene, k, in_cap)[0]),
                )
            )
    return out


def _term_seed(seed_for, case: SceneCase, sampler: Sampler) -> int:
    # shared by the test and the negative control of the same (scene, sampler)
    return seed_for(f"test_area_unbiased::terms::{case.name}::{sampler.name}")


# --- (a) every term against its closed form -------------------------------------------


@pytest.mark.parametrize("sampler", SAMPLERS, ids=lambda s: s.name)
@pytest.mark.parametrize("case", (FURNACE, CAP), ids=lambda c: c.name)
def test_every_term_is_unbiased(case: SceneCase, sampler: Sampler, seed_for) -> None:
    """α = 1e-4, Šidák-split over m = 2 queries × 6 terms = 12 comparisons.

    E[L̂_k] = L_k in closed form for k = 0..5 (FixedDepth(5), row k = term k alone),
    for every vertex sampler; zero-variance configurations are checked constant."""
    assert CAP.in_cap == (True, False) and FURNACE.in_cap == (True, True)
    seed = _term_seed(seed_for, case, sampler)
    print(f"[seed] terms {case.name}/{sampler.name}: {seed}")
    n = N_FURNACE if case is FURNACE else N_TERMS
    run = _run(sampler, False, case, FIXED, n, seed)
    assert run.n == n and np.all(run.per_bounce.count == n)
    np.testing.assert_array_equal(run.path_length.mean, TERM_DEPTH)
    _check_channels_equal(run)
    if sampler.exact_on(case):
        # A constant but for float32: the relative error of G for two vertices at
        # distance r is ~1e-7 (2R/r)^2, so a few samples in 1e5 are off by 1e-3..3e-2
        # and one in ~1e7 loses its term (cos <= 0).  A random row has sd/mean >= 0.3.
        mean = np.asarray(run.per_bounce.mean)[..., 0]
        sd = stderr(run.per_bounce)[..., 0] * np.sqrt(n)
        assert np.all(sd <= 1e-2 * mean + 1e-12), (case.name, sampler.name, sd / mean)
    comparisons = _term_comparisons(run, case, sampler.name)
    assert len(comparisons) == 12
    alpha = sidak(ALPHA, len(comparisons))
    bad = _rejections(comparisons, alpha)
    assert not bad, f"seed {seed}, alpha_i = {alpha:.3g}:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    "sampler", (UNIFORM_AREA, LIGHTS[0], HYBRID), ids=lambda s: s.name
)
def test_negative_control_mismatched_measure_on_the_cap(sampler: Sampler, seed_for):
    """Negative control (must reject; same comparisons and level as
    ``test_every_term_is_unbiased``, whose seed it shares).

    The solid-angle pdf with the area integrand: on the sphere (R = 1) every vertex
    factor is multiplied by 1/(2 r), r = |y_j - y_{j-1}|, which halves the mean of
    every area-sampled vertex factor (E[1/r] = 1).  L_0 (no vertex) is unaffected.
    Required: every term k >= 2 of both queries and L_1 of the query looking away from
    the cap is rejected (at n = 1e5: 50 to thousands of standard errors; these rows
    have a finite or only log-divergent variance, so one large sample cannot hide
    that).  L_1 of the query into the cap (x_0 in the cap, y_1 near it: 1/(2r)
    unbounded) deviates by only ~12 standard errors with sampler (a) (0.160 instead of
    0.18) and is not required."""
    seed = _term_seed(seed_for, CAP, sampler)
    run = _run(sampler, True, CAP, FIXED, N_TERMS, seed)
    comparisons = _term_comparisons(run, CAP, f"{sampler.name}/mismatched")
    alpha = sidak(ALPHA, len(comparisons))
    rejected = _rejections(comparisons, alpha)
    must = [
        c.label
        for c in comparisons
        if not c.label.endswith("/L0") and not c.label.endswith("(in cap)/L1")
    ]
    assert len(must) == 9
    missed = [m for m in must if not any(r.startswith(m + ":") for r in rejected)]
    assert not missed, (
        f"seed {seed}: the mismatched measure was not detected in {missed}"
    )
    assert not any(r.split(":")[0].endswith("/L0") for r in rejected)


# --- (b) roulette on the term index: unbiased for L ---------------------------------


def _roulette_comparisons(sampler: Sampler, policy: Policy, seed: int):
    comparisons = []
    cases = (CAP, CAP_DIM) if policy.q > 0.5 else (CAP,)
    for i, case in enumerate(cases):
        light = max(policy.growth(sampler, case, j) for j in (2, 3, 4)) < 1.0
        if case is CAP_DIM:
            assert light  # the reason it is here (module docstring)
        run = _run(sampler, False, case, policy, N_RR, seed + 7919 * i)
        assert run.n == N_RR and np.all(run.estimate.count == N_RR)
        _check_channels_equal(run)
        if policy.start:
            assert np.all(run.path_length.min >= policy.start)
        for q, in_cap in enumerate(case.in_cap):
            tag = f"{sampler.name}/{policy.name}/{case.name}/q{q}"
            expect = analytic.terms(case.scene, RECORD, in_cap)[:, 0]  # tail: Σ_{k>=5}
            if light:
                total = float(analytic.radiance(case.scene, in_cap)[0])
                comparisons.append(
                    Comparison(f"{tag}/total", _select(run.estimate, (q, 0)), total)
                )
            for k in range(RECORD if light else RECORD - 1):
                label = f"{tag}/{'tail' if k == RECORD - 1 else 'L'}{k}"
                comparisons.append(
                    Comparison(label, _select(run.per_bounce, (q, k, 0)), expect[k])
                )
    return comparisons


@pytest.mark.parametrize("policy", ROULETTE, ids=lambda p: p.name)
@pytest.mark.parametrize("sampler", (LIGHTS[0], HYBRID), ids=lambda s: s.name)
def test_roulette_on_the_term_index_is_unbiased(
    sampler: Sampler, policy: Policy, seed: int
) -> None:
    """α = 1e-4, Šidák-split over its m comparisons: 2 queries × (total + 5 terms +
    tail) on the cap sphere ρ = 0.6 (total and tail only where g_2..g_4 < 1, i.e. for
    q = 0.3), and for q = 0.6 also on the cap ρ = 0.4 (all of it): m = 14 or 24.

    The per-term sum with a random number of terms, each weighted by 1/P(computed),
    has mean L = L_e [x_0 in cap] + a L_e ρ / (1 - ρ); each row has mean L_k."""
    comparisons = _roulette_comparisons(sampler, policy, seed)
    assert len(comparisons) in (14, 24)
    assert any(c.label.endswith("/total") for c in comparisons)
    alpha = sidak(ALPHA, len(comparisons))
    bad = _rejections(comparisons, alpha)
    assert not bad, (
        f"seed {seed}, alpha_i = {alpha:.3g}, m = {len(comparisons)}:\n"
        + "\n".join(bad)
    )


# --- (c) Cornell box: per-term against path tracing ---------------------------------

CORNELL_DEPTH = 4  # FixedDepth(4): L_0 .. L_4
CORNELL_RECORD = CORNELL_DEPTH + 1
N_CORNELL = 1 << 18  # samples per pixel and estimator
PIXELS = {"floor": 15135, "red-wall": 6418}  # (row 118, col 31) and (row 50, col 18)
ONE_SIDED_FROM = 3  # L_3, L_4: infinite variance, tested on the upper side only


@functools.cache
def _cornell():
    loaded = mesh.load("cornell-box")
    index = jnp.asarray(list(PIXELS.values()), jnp.int32)
    rays = camera.ray(loaded.camera, index, jnp.full((len(PIXELS), 2), 0.5))
    return loaded.scene, Ray(np.asarray(rays.origin), np.asarray(rays.direction))


@functools.cache
def _cornell_run(kind: str, seed: int):
    scene, rays = _cornell()
    if kind == "path":
        estimator = path.build(path.PathOptions(nee=True, direction_sampling="cosine"))
        params = path.PathParams(T.FixedDepth(CORNELL_DEPTH))
    else:
        estimator = LIGHTS[0].estimator(mismatched=kind == "mismatched")
        params = LIGHTS[0].params(T.FixedDepth(CORNELL_DEPTH))
    return harness.run(
        estimator, scene, rays, params, N_CORNELL, seed=seed % 2**32,
        record_depth=CORNELL_RECORD, lanes=LANES,
    )  # fmt: skip


def _cornell_seeds(seed_for) -> dict[str, int]:
    seeds = {
        kind: seed_for(f"test_area_unbiased::cornell::{kind}")
        for kind in ("area", "path", "mismatched")
    }
    assert len(set(seeds.values())) == 3  # independent runs (module docstring)
    print(f"[seed] cornell runs: {seeds}")
    return seeds


def _cornell_rejections(area_run, path_run, q: int, label: str):
    """Welch per term and RGB channel (m = 15): two-sided for L_0..L_2, upper side
    only for L_3, L_4.  Returns (labels of all comparisons, rejections, alpha_i)."""
    m = CORNELL_RECORD * 3
    alpha = sidak(ALPHA, m)
    labels, bad = [], []
    for k in range(CORNELL_RECORD):
        for c in range(3):
            tag = f"{label}/L{k}/{'RGB'[c]}"
            labels.append(tag)
            a = _select(area_run.per_bounce, (q, k, c))
            p = _select(path_run.per_bounce, (q, k, c))
            r = welch_test(a, p, alpha=alpha, rtol=RTOL32, atol=ATOL32)
            t, pv, diff = float(r.statistic), float(r.p_value), float(r.estimate)
            reject = bool(r.reject)
            if k >= ONE_SIDED_FROM:
                reject = reject and t > 0.0
            if reject and _beyond_rounding(diff, float(p.mean)):
                bad.append(
                    f"{tag}: area {float(a.mean):.6g} vs path {float(p.mean):.6g} "
                    f"(t = {t:.3g}, p = {pv:.3g}, {r.method})"
                )
    return labels, bad, alpha


def _check_pixel(name: str, q: int, path_run) -> None:
    """Setup: the floor pixel sees the floor (normal +y), the red-wall pixel the
    red wall (normal +x), both lit directly (L_1 > 0)."""
    scene, rays = _cornell()
    hit = base.ops(scene).intersect(scene, Ray(rays.origin[q], rays.direction[q]))
    normal = np.asarray(hit.normal)
    expected = {"floor": [0.0, 1.0, 0.0], "red-wall": [1.0, 0.0, 0.0]}[name]
    np.testing.assert_allclose(normal, expected, atol=1e-6)
    assert float(path_run.per_bounce.mean[q, 1, 3]) > 0.01


@pytest.mark.parametrize("pixel", PIXELS, ids=str)
def test_cornell_terms_agree_with_path_tracing(pixel: str, seed_for) -> None:
    """α = 1e-4, Šidák-split over m = 5 terms × 3 channels = 15 Welch tests.

    Per-term (sampler (b)) and path (NEE, cosine) estimates of L_0..L_4 at the
    pixel's centre ray agree: two-sided for L_0..L_2, upper side only for L_3, L_4
    (infinite variance of the per-term estimator, module docstring)."""
    seeds = _cornell_seeds(seed_for)
    q = list(PIXELS).index(pixel)
    area_run = _cornell_run("area", seeds["area"])
    path_run = _cornell_run("path", seeds["path"])
    _check_pixel(pixel, q, path_run)
    np.testing.assert_array_equal(area_run.path_length.mean, CORNELL_DEPTH)
    # a path ends early where it leaves the box through its open front
    assert np.all(path_run.path_length.max <= CORNELL_DEPTH)
    labels, bad, alpha = _cornell_rejections(area_run, path_run, q, pixel)
    assert len(labels) == 15
    assert not bad, f"seeds {seeds}, alpha_i = {alpha:.3g}:\n" + "\n".join(bad)


@pytest.mark.parametrize("pixel", PIXELS, ids=str)
def test_negative_control_mismatched_measure_on_the_cornell_box(pixel: str, seed_for):
    """Negative control (must reject; the same comparisons, level and path run as
    ``test_cornell_terms_agree_with_path_tracing``).

    The mismatched measure multiplies each vertex's area pdf by r² / cos θ without
    the matching G conversion of the integrand (the cosine is taken at the previous
    vertex, x_0 for L_1): L_1 comes out 5x too small at the floor pixel (R: 0.032
    instead of 0.163) and 1.8x at the red wall (0.105 instead of 0.185), thousands
    and hundreds of standard errors.  L_1 must be rejected in every channel."""
    seeds = _cornell_seeds(seed_for)
    q = list(PIXELS).index(pixel)
    wrong = _cornell_run("mismatched", seeds["mismatched"])
    path_run = _cornell_run("path", seeds["path"])
    _, bad, _ = _cornell_rejections(wrong, path_run, q, f"{pixel}/mismatched")
    must = [f"{pixel}/mismatched/L1/{c}" for c in "RGB"]
    missed = [m for m in must if not any(b.startswith(m + ":") for b in bad)]
    assert not missed, (
        f"seeds {seeds}: the mismatched measure was not detected in {missed}"
    )
