"""Statistical tests of the Markov-chain estimators (mcrender/mcmc), alpha stated.

(a) Cap sphere, bounce-k image through a camera inside the sphere: every pixel of
    the primary-sample-space Metropolis estimate I_j = P b E_π[1{pixel = j}] agrees
    with the closed form L_k = a ρ^k L_e within its autocorrelation-corrected error
    (delta method: b's error and the chain mean's, with emcee's tau): a two-sided
    z-test per pixel, Sidak over the pixels, family-wise alpha = 1e-4.  Negative
    control: the chain whose large steps are drawn from a non-uniform density and
    accepted without the Hastings factor (``uncorrected_proposal``) samples the wrong
    distribution; the same test must reject it.
(b) A 1-D target with a known density p(u) ∝ 1 + 0.9 cos 2πu on the torus: the
    chains' states, thinned by the integrated autocorrelation time (so that they
    are nearly independent), pass a chi² goodness-of-fit test on 20 equal bins at
    alpha = 1e-4.  Negative controls: the same states against a wrong density
    (1 + 0.6 cos 2πu), and the uncorrected chain against the right one, are both
    rejected.
(a') The cross-check: emcee's EnsembleSampler on the same cap-sphere target (k = 1),
    the same per-pixel test (emcee's own get_autocorr_time must accept the chain
    length: >= 50 tau).  Negative control: the chains with the normalization of
    the wrong term (b of L_2) must be rejected.  The ensemble's error is that of the
    walker-averaged series (``ensemble.estimate``: its walkers are coupled).
(c) Calibration of that error model: 3 ensembles (own seeds, own b) × 4 × 4 pixels
    on the cap sphere, k = 1; Σ z² against χ² (one degree of freedom per run less:
    the pixel histogram sums to 1), two-sided, alpha = 1e-4, and sd of z in
    (0.7, 1.3).  Negative control: the same z's with the error that ignores the
    autocorrelation (τ := 1) must be rejected.  (The independent-walkers error is
    not a usable control here: on this target it gives sd 0.99 against 0.97, the
    coupling of the stretch move being negligible.)

Seeds are fixed by the ``seed`` fixture (tests/conftest.py).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from mcrender.estimators.chains import metropolis, pss
from mcrender.scenes import analytic
from mcrender.scenes.camera import Camera
from mcrender.stats import tests as stats_tests
from mcrender.stats.chains import diagnostics, ensemble, estimate

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
K = 2
CHAINS, STEPS, N_B = 32, 6000, 100_000

SCENE = analytic.cap_sphere(albedo=[0.7, 0.5, 0.3], area_fraction=0.2)
# inside the sphere, looking at the cap; 2 x 2 pixels (P = 4)
CAMERA = Camera((0.0, 0.0, -0.3), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 60.0, 2, 2)


def _cap_estimate(seed, uncorrected: bool):
    # every vertex uniform by area: f = const · 1{y_k in the cap}, a target with a
    # support the chain has to find and keep (acceptance < 1)
    space = pss.build(SCENE, K, camera=CAMERA, emitter_weight=0.0,
                      last_emitter_weight=0.0)  # fmt: skip
    return estimate.run(
        space, SCENE, seed=seed, chains=CHAINS, steps=STEPS, normalization_samples=N_B,
        params=metropolis.MetropolisParams.make(0.3),
        options=metropolis.MetropolisOptions(uncorrected_proposal=uncorrected),
    )  # fmt: skip


def _pixel_test(result):
    exact = float(analytic.term(SCENE, K) @ np.asarray(pss.LUMINANCE_WEIGHTS))
    pix = result.pixels
    assert not pix.messages, pix.messages  # every pixel has an error bar
    z = (pix.luminance - exact) / pix.stderr
    p = scipy.stats.norm.sf(np.abs(z)) * 2.0
    level = stats_tests.sidak(ALPHA, len(z))
    return p < level, z


def test_metropolis_agrees_with_the_closed_form_on_the_cap_sphere(seed_for):
    result = _cap_estimate(seed_for("cap-mcmc"), uncorrected=False)
    reject, z = _pixel_test(result)
    assert not reject.any(), f"z = {z}"
    assert 0.3 < result.chains.acceptance_rate < 0.99
    assert np.all(result.pixels.tau > 1.0)  # correlated: tau matters


def test_negative_control_uncorrected_proposal_is_rejected(seed_for):
    result = _cap_estimate(seed_for("cap-mcmc-uncorrected"), uncorrected=True)
    reject, z = _pixel_test(result)
    assert reject.any(), f"the biased chain passed: z = {z}"


# --- (b) histogram of a chain on a known 1-D density -------------------------------

BINS = 20


def _density(amplitude):
    def target(u):
        return 1.0 + amplitude * jnp.cos(2.0 * jnp.pi * u[0]), u[0]

    return target


_TRUE = _density(0.9)


def _bin_probabilities(amplitude):
    edges = np.linspace(0.0, 1.0, BINS + 1)
    # ∫ (1 + A cos 2πu) du = u + A sin(2πu) / 2π
    cdf = edges + amplitude * np.sin(2.0 * np.pi * edges) / (2.0 * np.pi)
    return np.diff(cdf)


def _thinned(seed, uncorrected=False):
    chains = metropolis.run(
        _TRUE, 1, seed=seed, chains=16, steps=20_000, burn_in=200,
        params=metropolis.MetropolisParams.make(0.1, 0.05, 0.001),
        options=metropolis.MetropolisOptions(uncorrected_proposal=uncorrected),
    )  # fmt: skip
    x = chains.aux
    # tau of the bin indicators and of u itself: thin by the largest
    taus = [diagnostics.integrated_time(x)[0]]
    for lo in np.linspace(0.0, 1.0, 5, endpoint=False):
        taus.append(diagnostics.integrated_time((x >= lo) & (x < lo + 0.2))[0])
    assert all(t is not None for t in taus), "chain too short"
    return diagnostics.thin(x, max(taus)).ravel()


def _chi2_p(samples, probabilities):
    counts = np.histogram(samples, bins=BINS, range=(0.0, 1.0))[0]
    expected = probabilities * samples.size
    return scipy.stats.chisquare(counts, expected).pvalue


def test_chain_histogram_matches_the_known_density(seed_for):
    samples = _thinned(seed_for("hist-1d"))
    assert samples.size > 2000
    assert _chi2_p(samples, _bin_probabilities(0.9)) > ALPHA


def test_negative_control_wrong_density_is_rejected(seed_for):
    samples = _thinned(seed_for("hist-1d"))  # the same chains as above
    assert _chi2_p(samples, _bin_probabilities(0.6)) < ALPHA


def test_negative_control_uncorrected_chain_is_rejected(seed_for):
    samples = _thinned(seed_for("hist-1d-uncorrected"), uncorrected=True)
    assert _chi2_p(samples, _bin_probabilities(0.9)) < ALPHA


# --- (a') emcee's ensemble sampler on the same target: a cross-check -------------

ENSEMBLE_K = 1


@pytest.fixture(scope="module")
def ensemble_run(seed_for):
    space = pss.build(SCENE, ENSEMBLE_K, camera=CAMERA, emitter_weight=0.0,
                      last_emitter_weight=0.0)  # fmt: skip
    result = ensemble.run(space, SCENE, nwalkers=16, steps=10_000, burn_in=500,
                          seed=seed_for("cap-ensemble"))  # fmt: skip
    return space, result


def _ensemble_test(space, result, b, k):
    exact = float(analytic.term(SCENE, k) @ np.asarray(pss.LUMINANCE_WEIGHTS))
    pix = ensemble.estimate(space, SCENE, result, b)
    assert not pix.messages and not pix.unvisited, pix.messages
    z = (pix.luminance - exact) / pix.stderr
    p = scipy.stats.norm.sf(np.abs(z)) * 2.0
    return p < stats_tests.sidak(ALPHA, len(z)), z


def test_ensemble_agrees_with_the_closed_form_on_the_cap_sphere(ensemble_run, seed_for):
    space, result = ensemble_run
    assert result.tau is not None, result.message  # >= 50 tau: emcee's own check
    b = estimate.normalization(space, SCENE, N_B, seed_for("cap-ensemble-b"))
    reject, z = _ensemble_test(space, result, b, ENSEMBLE_K)
    assert not reject.any(), f"z = {z}"


def test_negative_control_ensemble_with_a_wrong_normalization_is_rejected(
    ensemble_run, seed_for
):
    # b of L_2 (a factor rho smaller) with the chains of L_1: the wrong normalization
    space, result = ensemble_run
    wrong = pss.build(SCENE, ENSEMBLE_K + 1, camera=CAMERA, emitter_weight=0.0,
                      last_emitter_weight=0.0)  # fmt: skip
    b = estimate.normalization(wrong, SCENE, N_B, seed_for("cap-ensemble-b"))
    reject, z = _ensemble_test(space, result, b, ENSEMBLE_K)
    assert reject.any(), f"the wrong normalization passed: z = {z}"


# --- (c) calibration of the ensemble's error model over many pixels and seeds -----
#
# Cap sphere, k = 1, 4 x 4 pixels, CALIBRATION_SEEDS independent ensembles (their own
# b each).  Under a calibrated error every z = (I_j - L_1) / s_j is ~N(0, 1), so
# S = Σ z² over the R·P z's is ~χ² up to the within-run correlations: Σ_j m_j = 1
# exactly here (the pixel indicators partition the support), which removes one
# degree of freedom per run and scales S by P / (P - 1); b's shared error is ~1 % of
# each pixel's variance (neglected).  Test: S (P - 1) / P ~ χ²(R (P - 1)), two-sided,
# alpha = 1e-4.  Negative control, same z's: the error without the autocorrelation
# (τ := 1, states taken as independent) must be rejected as too small.

CALIBRATION_CAMERA = Camera((0.0, 0.0, -0.3), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 60.0,
                            4, 4)  # fmt: skip
CALIBRATION_SEEDS = 3


@pytest.fixture(scope="module")
def calibration_runs(seed_for):
    space = pss.build(SCENE, ENSEMBLE_K, camera=CALIBRATION_CAMERA, emitter_weight=0.0,
                      last_emitter_weight=0.0)  # fmt: skip
    exact = float(analytic.term(SCENE, ENSEMBLE_K) @ np.asarray(pss.LUMINANCE_WEIGHTS))
    runs = []
    for r in range(CALIBRATION_SEEDS):
        res = ensemble.run(space, SCENE, nwalkers=16, steps=10_000, burn_in=300,
                           seed=seed_for(f"cap-ensemble-calibration-{r}"))  # fmt: skip
        b_seed = seed_for(f"cap-ensemble-calibration-b-{r}")
        b = estimate.normalization(space, SCENE, N_B, b_seed)
        pix = ensemble.estimate(space, SCENE, res, b)
        assert not pix.messages and not pix.unvisited, pix.messages
        runs.append((pix, b))
    return runs, exact, space.n_pixels


def _calibration_p(z, p):
    """Two-sided p of S (P - 1) / P against χ²(R (P - 1)) (see above)."""
    dof = z.size * (p - 1) // p
    s = float(np.sum(z**2)) * (p - 1) / p
    return 2.0 * min(scipy.stats.chi2.sf(s, dof), scipy.stats.chi2.cdf(s, dof))


def test_ensemble_error_is_calibrated_over_pixels_and_seeds(calibration_runs):
    runs, exact, p = calibration_runs
    z = np.concatenate([(pix.luminance - exact) / pix.stderr for pix, _ in runs])
    sd = float(np.sqrt(np.mean(z**2)))
    assert _calibration_p(z, p) > ALPHA, f"sd of z = {sd:.3f}"
    assert 0.7 < sd < 1.3, f"sd of z = {sd:.3f}"


def test_negative_control_ensemble_error_without_autocorrelation_is_rejected(
    calibration_runs,
):
    # the same estimates with s_m² / τ (independent states): too small by √τ
    runs, exact, p = calibration_runs
    z = []
    for pix, b in runs:
        rel_b2 = (b.stderr / b.b) ** 2
        rel_m2 = (pix.stderr / pix.luminance) ** 2 - rel_b2
        se = np.abs(pix.luminance) * np.sqrt(rel_b2 + rel_m2 / pix.tau)
        z.append((pix.luminance - exact) / se)
    z = np.concatenate(z)
    sd = float(np.sqrt(np.mean(z**2)))
    assert _calibration_p(z, p) < ALPHA, f"the uncorrected error passed: sd = {sd:.3f}"
    assert sd > 1.3
