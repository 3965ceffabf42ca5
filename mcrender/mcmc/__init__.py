"""Markov-chain estimators of light transport in primary sample space.

Modules:
    pss          -- the bounce-k path contribution f(u) as a pure JAX function of the
                    primary sample vector u in [0, 1)^d (Kelemen et al. 2002), the
                    integrand whose uniform mean is L_k.
    metropolis   -- primary-sample-space Metropolis (small torus mutations plus
                    independent large steps) with chains under ``jax.vmap``.
    ensemble     -- emcee's affine-invariant ``EnsembleSampler`` on the same target
                    (cross-check).
    estimate     -- L_k (per pixel) = normalization b (independent area samples)
                    times the chain's histogram, with the delta-method error.
    diagnostics  -- integrated autocorrelation time, effective sample size and
                    efficiency (emcee.autocorr), refusing chains that are too short.
    study        -- per-k efficiency study: independent area sampling, path tracing
                    and MCMC.
    fit          -- Bayesian fit (emcee) of the variance- and cost-versus-q model of
                    roulette to measured points, with the posterior of the optimal q.

References:
    Kelemen, Szirmay-Kalos, Antal, Csonka, "A simple and robust mutation strategy
    for the Metropolis light transport algorithm", Computer Graphics Forum 21(3), 2002.
"""

from mcrender.mcmc import diagnostics, ensemble, estimate, fit, metropolis, pss, study
from mcrender.mcmc.diagnostics import ChainMean, chain_mean, integrated_time
from mcrender.mcmc.estimate import MCMCEstimate, Normalization, normalization
from mcrender.mcmc.metropolis import ChainResult, MetropolisOptions, MetropolisParams
from mcrender.mcmc.pss import PathValue, PrimarySampleSpace, contribution

__all__ = [
    "diagnostics",
    "ensemble",
    "estimate",
    "fit",
    "metropolis",
    "pss",
    "study",
    "ChainMean",
    "chain_mean",
    "integrated_time",
    "MCMCEstimate",
    "Normalization",
    "normalization",
    "ChainResult",
    "MetropolisOptions",
    "MetropolisParams",
    "PathValue",
    "PrimarySampleSpace",
    "contribution",
]
