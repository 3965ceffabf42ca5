"""Statistics of Markov-chain estimators: autocorrelation-corrected means
(:mod:`.diagnostics`), the normalised image estimate of PSSMLT (:mod:`.estimate`) and
emcee's ensemble sampler as a cross-check (:mod:`.ensemble`)."""

from mcrender.stats.chains import diagnostics, ensemble, estimate
from mcrender.stats.chains.diagnostics import ChainMean, chain_mean, integrated_time
from mcrender.stats.chains.estimate import MCMCEstimate, Normalization, normalization

__all__ = [
    "diagnostics", "ensemble", "estimate", "ChainMean", "chain_mean",
    "integrated_time", "MCMCEstimate", "Normalization", "normalization",
]  # fmt: skip
