"""Autocorrelation, effective sample size and efficiency of Markov chains.

For a stationary chain h_1 … h_N with autocorrelation ρ(t), the variance of its mean
is Var(h̄) ≈ σ² τ / N with the integrated autocorrelation time

    τ = 1 + 2 Σ_{t >= 1} ρ(t),

so the chain is worth N_eff = N / τ independent samples (the effective sample size).
τ is estimated with emcee's :func:`emcee.autocorr.integrated_time` (FFT
autocorrelation averaged over chains, Sokal's automatic window c = 5).  An estimate
from a chain shorter than ``tol`` = 50 τ is not trusted (emcee raises
:class:`emcee.autocorr.AutocorrError`): the result then carries no error bar and no
effective sample size, and says why — 'chain too short for its autocorrelation time'.

Efficiency, as for the independent estimators (DESIGN.md §6): 1 / (variance × cost),
with the variance *per effective sample* σ² τ for a chain, so that the chains sit in
the same tables as independent-sample estimators.

References:
    A. Sokal. Monte Carlo Methods in Statistical Mechanics: Foundations and New
    Algorithms. Lecture notes, 1996 (integrated time, automatic window).
    D. Foreman-Mackey et al. emcee: The MCMC Hammer. PASP 125, 2013.
    J. Goodman, J. Weare. Ensemble samplers with affine invariance. CAMCoS 5, 2010.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mcrender._lazy import emcee
from mcrender.stats import tests as stats_tests

__all__ = [
    "TOO_SHORT",
    "TOL",
    "ChainMean",
    "chain_mean",
    "ensemble_mean",
    "integrated_time",
    "efficiency",
    "thin",
]

#: The message of a refused estimate.
TOO_SHORT = "chain too short for its autocorrelation time"
#: Chains must be at least TOL autocorrelation times long (emcee's default).
TOL = 50


class ChainMean(NamedTuple):
    """Mean of a functional over chains, with its autocorrelation-corrected error.

    ``stderr``, ``tau`` and ``ess`` are None when the estimate is refused (see
    ``message``).  A constant trace has stderr 0, tau 1 and ess = n by convention.
    """

    mean: float
    stderr: float | None
    variance: float  # σ² of one state under π (pooled sample variance)
    tau: float | None  # integrated autocorrelation time (in steps)
    ess: float | None  # n / tau
    n: int  # states recorded (chains × steps)
    steps: int  # steps per chain
    message: str | None  # why stderr/ess are missing, else None
    tau_estimate: float | None  # emcee's estimate even when refused (for reports)

    @property
    def ok(self) -> bool:
        return self.message is None


def _as_chains(trace) -> np.ndarray:
    x = np.asarray(trace, np.float64)
    if x.ndim == 1:
        x = x[None, :]
    if x.ndim != 2:
        raise ValueError(f"trace must be [steps] or [chains, steps], got {x.shape}")
    if x.shape[1] < 2:
        raise ValueError("a chain needs at least 2 steps")
    return x


def integrated_time(trace, tol: float = TOL) -> tuple[float | None, float, str | None]:
    """τ of a trace [chains, steps] (or [steps]) with emcee, refusing short chains.

    Returns:
        (tau or None when refused, emcee's estimate, message or None).
    """
    x = _as_chains(trace)
    if np.all(x == x.ravel()[0]):
        return 1.0, 1.0, None
    # emcee averages the chains' *normalized* autocorrelations: a chain constant
    # over its whole length (an indicator whose pixel it never visited) has 0/0
    # there, so the autocorrelation is estimated from the chains that vary.
    moving = np.ptp(x, axis=1) > 0.0
    if not np.any(moving):
        return None, float("nan"), f"{TOO_SHORT} (no chain moved: tau undefined)"
    y = x[moving].T[:, :, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        try:
            tau = float(emcee.autocorr.integrated_time(y, c=5, tol=tol)[0])
            message = None
            estimate = tau
        except emcee.autocorr.AutocorrError as err:
            estimate = float(np.asarray(err.tau)[0])
            tau = None
            message = (
                f"{TOO_SHORT} ({x.shape[1]} steps per chain < {tol:g} tau, "
                f"tau ≈ {estimate:.3g})"
            )
    return tau, estimate, message


def chain_mean(trace, tol: float = TOL) -> ChainMean:
    """Mean of a trace [chains, steps] with stderr sqrt(σ² τ / n) and ESS n / τ."""
    x = _as_chains(trace)
    n = x.size
    mean = float(x.mean())
    variance = float(x.var(ddof=1))
    tau, estimate, message = integrated_time(x, tol)
    if tau is None:
        return ChainMean(mean, None, variance, None, None, n, x.shape[1], message,
                         estimate)  # fmt: skip
    stderr = float(np.sqrt(variance * tau / n))
    return ChainMean(
        mean, stderr, variance, tau, n / tau, n, x.shape[1], None, estimate
    )


def ensemble_mean(trace, tol: float = TOL) -> ChainMean:
    """Mean of a trace [walkers, steps] of an *ensemble* (coupled walkers).

    The walkers of an affine-invariant ensemble (Goodman & Weare 2010) are not
    independent chains: the stretch move proposes walker k's next state from the
    other half's current states, so walkers are correlated at different times.
    σ² τ / (walkers × steps), with τ the walkers' averaged autocorrelation
    (:func:`chain_mean`), drops those cross-covariances (optimistic where they are
    positive).  The estimate is the mean over steps of the walker-averaged statistic
    h̄_t = (1/W) Σ_w h_{w,t}, a single stationary series, so

        Var(mean) = Var(h̄) τ̄ / T,   τ̄ = 1 + 2 Σ_{t >= 1} ρ_h̄(t),

    exact in the limit for any dependence between walkers (Var(h̄) holds the
    equal-time cross-covariances, τ̄ the lagged ones).  This is the autocorrelation
    of the ensemble mean that Goodman & Weare (2010) use to measure the
    sampler's performance and that emcee's autocorrelation tutorial implements as
    its ``autocorr_gw2010`` estimator; emcee's own ``get_autocorr_time`` averages
    the walkers' autocorrelation *functions* instead (Foreman-Mackey et al. 2013),
    a lower-noise estimate of the chain length needed, not of the error of the
    ensemble mean.  τ̄ is estimated on the one series with the same automatic
    window and the same refusal (T < tol · τ̄: no error bar); the price is a
    noisier τ̄ (one series instead of W, as the tutorial shows), hence a noisier
    error bar.

    Reported ``tau`` is the *effective* integrated time per walker-step,
    τ_eff = W Var(h̄) τ̄ / σ², so that stderr² = σ² τ_eff / n and ESS = n / τ_eff
    have the meaning they have for independent chains (τ_eff = τ there).
    ``tau_estimate`` is emcee's τ̄ of the series (in steps), also when refused.
    """
    x = _as_chains(trace)
    walkers, steps = x.shape
    n = x.size
    mean = float(x.mean())
    variance = float(x.var(ddof=1))
    series = x.mean(axis=0)
    tau_bar, estimate, message = integrated_time(series, tol)
    if tau_bar is None:
        return ChainMean(mean, None, variance, None, None, n, steps, message, estimate)
    var_bar = float(series.var(ddof=1))
    stderr = float(np.sqrt(var_bar * tau_bar / steps))
    if variance > 0.0:
        tau_eff = walkers * var_bar * tau_bar / variance
    else:  # constant trace: stderr 0, tau 1 by the convention of chain_mean
        tau_eff = 1.0
    ess = n / tau_eff if tau_eff > 0.0 else float(n)
    return ChainMean(mean, stderr, variance, tau_eff, ess, n, steps, None, tau_bar)


def thin(trace, tau: float) -> np.ndarray:
    """Every ceil(τ)-th state of each chain [chains, steps] (nearly independent)."""
    x = _as_chains(trace)
    step = max(1, int(np.ceil(tau)))
    return x[:, ::step]


def efficiency(variance_per_sample, cost_per_sample):
    """1 / (variance × cost): for a chain, the variance per effective sample σ² τ."""
    return stats_tests.efficiency(variance_per_sample, cost_per_sample)
