"""Markov-chain estimators on the primary sample space (PSSMLT).

:mod:`.pss` maps a point u of [0, 1)^d to a path and its contribution (the
integrand of the area estimator as a function of its uniforms); :mod:`.metropolis`
runs Metropolis chains on π(u) ∝ f_Y(u) with Kelemen's mutations.  Their statistics
(normalisation, autocorrelation-corrected error bars, emcee's ensemble sampler as a
cross-check) are in :mod:`mcrender.stats.chains`, and the study comparing them with
independent estimators in :mod:`mcrender.studies.mcmc`.

References:
    Kelemen, Szirmay-Kalos, Antal, Csonka, "A simple and robust mutation strategy
    for the Metropolis light transport algorithm", Computer Graphics Forum 21(3), 2002.
"""

from mcrender.estimators.chains import metropolis, pss
from mcrender.estimators.chains.metropolis import (
    ChainResult,
    MetropolisOptions,
    MetropolisParams,
)
from mcrender.estimators.chains.pss import PathValue, PrimarySampleSpace, contribution

__all__ = [
    "metropolis", "pss", "ChainResult", "MetropolisOptions", "MetropolisParams",
    "PathValue", "PrimarySampleSpace", "contribution",
]  # fmt: skip
