"""emcee's affine-invariant ensemble sampler on the primary-sample-space target.

A cross-check of :mod:`mcrender.estimators.chains.metropolis`: the same density π(u) ∝
f_Y(u) on [0, 1)^d (:mod:`mcrender.estimators.chains.pss`), sampled by
:class:`emcee.EnsembleSampler` with its default stretch move (Goodman & Weare 2010).
The log-probability is vectorized over walkers (``vectorize=True``): one call of a
jit-compiled JAX function maps the float64 [walkers, d] positions emcee proposes to
float64 log f_Y, which is -inf outside [0, 1)^d and where f_Y = 0 (the support of π).
The path contribution itself is computed in float32 like every estimator of the
toolkit.

The stretch move needs an even number of walkers (two halves update each other) and
at least 2·d of them to span the space; the initial walkers are drawn from the
support: uniform u from the stream (seed, query ``ENSEMBLE_QUERY``, sample i), kept
where f > 0.  emcee's own random numbers come from a NumPy ``RandomState(seed)``.

References:
    J. Goodman, J. Weare. Ensemble samplers with affine invariance. CAMCoS 5, 2010.
    D. Foreman-Mackey, D. W. Hogg, D. Lang, J. Goodman. emcee: The MCMC Hammer.
    PASP 125(925), 2013.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender._lazy import emcee
from mcrender.estimators.chains import pss
from mcrender.sampling import streams
from mcrender.stats.chains import diagnostics

__all__ = [
    "ENSEMBLE_QUERY",
    "EnsembleResult",
    "check_walkers",
    "log_prob_function",
    "initial_walkers",
    "run",
    "estimate",
]

#: Initial walkers read the stream at this query id (apart from pixels and chains).
ENSEMBLE_QUERY = (1 << 31) - 1


class EnsembleResult(NamedTuple):
    """An ensemble run: chain [steps, walkers, d] and its diagnostics."""

    chain: np.ndarray  # [T, W, d] float64
    log_prob: np.ndarray  # [T, W]
    acceptance_fraction: np.ndarray  # [W]
    tau: np.ndarray | None  # emcee's get_autocorr_time per coordinate (None: refused)
    tau_estimate: np.ndarray  # its value even when refused
    message: str | None  # why tau was refused
    seconds: float
    evaluations: int  # log-probability evaluations (walkers × steps + initial)


def check_walkers(nwalkers: int, dim: int) -> int:
    """Validate the walker count of the stretch move: even and >= 2·dim.

    Raises:
        ValueError: naming ``nwalkers`` and the rule it breaks.
    """
    if int(nwalkers) != nwalkers or nwalkers < 2:
        raise ValueError(f"nwalkers must be an even integer >= 2, got {nwalkers!r}")
    if nwalkers % 2:
        raise ValueError(
            f"nwalkers must be even (the stretch move updates two halves), "
            f"got {nwalkers}"
        )
    if nwalkers < 2 * dim:
        raise ValueError(
            f"nwalkers must be >= 2 * dim = {2 * dim} for a {dim}-dimensional "
            f"target, got {nwalkers}"
        )
    return int(nwalkers)


@functools.partial(jax.jit, static_argnums=0)
def _log_f(space: pss.PrimarySampleSpace, scene, u):
    value = pss.contributions(space, scene, u).luminance
    inside = jnp.all((u >= 0.0) & (u < 1.0), axis=-1)
    ok = inside & (value > 0.0)
    return jnp.where(ok, jnp.log(jnp.where(ok, value, 1.0)), -jnp.inf)


def log_prob_function(space: pss.PrimarySampleSpace, scene):
    """log π(u) + const = log f_Y(u) for emcee: float64 [W, d] -> float64 [W].

    Positions outside [0, 1)^d get -inf *before* the float32 conversion (a position
    just below 1 in float64 could round to 1.0 in float32).
    """

    def log_prob(u):
        u = np.asarray(u, np.float64)
        inside = np.all((u >= 0.0) & (u < 1.0), axis=-1)
        u32 = np.where(inside[:, None], u, 0.0).astype(np.float32)
        u32 = np.minimum(u32, np.float32(1.0 - 2.0**-24))
        out = np.asarray(_log_f(space, scene, jnp.asarray(u32)), np.float64)
        return np.where(inside, out, -np.inf)

    return log_prob


def initial_walkers(
    space: pss.PrimarySampleSpace, scene, nwalkers: int, seed: int, max_draws=1 << 16
) -> tuple[np.ndarray, int]:
    """nwalkers points of the support (f_Y > 0), uniform u kept where f > 0.

    Returns:
        (positions [W, d] float64, uniform draws used).

    Raises:
        ValueError: fewer than nwalkers points with f > 0 in ``max_draws`` draws.
    """
    n = max(4 * nwalkers, 1024)
    found, drawn = [], 0
    while sum(len(f) for f in found) < nwalkers and drawn < max_draws:
        idx = jnp.arange(drawn, drawn + n, dtype=jnp.uint32)
        keys = streams.make_key(
            jnp.full(n, seed, jnp.uint32), jnp.full(n, ENSEMBLE_QUERY, jnp.uint32), idx
        )
        u = jax.vmap(lambda k: pss.from_stream(space, k))(keys)
        value = np.asarray(pss.contributions(space, scene, u).luminance)
        found.append(np.asarray(u, np.float64)[value > 0.0])
        drawn += n
    pos = np.concatenate(found)
    if len(pos) < nwalkers:
        raise ValueError(
            f"only {len(pos)} of {drawn} uniform draws have f > 0: cannot place "
            f"{nwalkers} walkers on the support"
        )
    return pos[:nwalkers], drawn


def run(
    space: pss.PrimarySampleSpace,
    scene,
    *,
    nwalkers: int,
    steps: int,
    seed: int,
    burn_in: int = 0,
    tol: float = diagnostics.TOL,
) -> EnsembleResult:
    """Sample π ∝ f_Y with emcee's EnsembleSampler; burn_in steps are discarded.

    Raises:
        ValueError: a bad walker count (:func:`check_walkers`), steps < 1.
    """
    check_walkers(nwalkers, space.dim)
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    p0, drawn = initial_walkers(space, scene, nwalkers, seed)
    log_prob = log_prob_function(space, scene)
    log_prob(p0)  # compile outside the timing
    sampler = emcee.EnsembleSampler(nwalkers, space.dim, log_prob, vectorize=True)
    state = emcee.State(p0, random_state=np.random.RandomState(seed).get_state())
    started = time.perf_counter()
    sampler.run_mcmc(state, burn_in + steps, progress=False)
    seconds = time.perf_counter() - started
    chain = sampler.get_chain(discard=burn_in)
    tau: Any
    try:
        tau = sampler.get_autocorr_time(discard=burn_in, tol=tol)
        estimate, message = tau, None
    except emcee.autocorr.AutocorrError as err:
        tau, estimate = None, np.asarray(err.tau)
        message = (
            f"{diagnostics.TOO_SHORT} ({steps} steps < {tol:g} tau, "
            f"max tau ≈ {float(np.max(estimate)):.3g})"
        )
    return EnsembleResult(
        chain=chain,
        log_prob=sampler.get_log_prob(discard=burn_in),
        acceptance_fraction=np.asarray(sampler.acceptance_fraction),
        tau=tau,
        tau_estimate=np.asarray(estimate),
        message=message,
        seconds=seconds,
        evaluations=nwalkers * (burn_in + steps) + drawn,
    )


def estimate(space: pss.PrimarySampleSpace, scene, result: EnsembleResult, b,
             tol: float = diagnostics.TOL, coupled: bool = True):  # fmt: skip
    """I_j = P b E_π[h_j] from the ensemble's states, with an ensemble error model.

    The walkers of an ensemble are not independent chains: the stretch move
    (Goodman & Weare 2010) moves walker k along the line through a walker of the
    other half, so the walkers' states are correlated with each other at equal and
    at different times.  The error σ² τ / (walkers × steps) with τ the walkers'
    averaged autocorrelation (emcee's ``get_autocorr_time``, which measures how long
    a run must be, not the error of an ensemble mean) ignores those
    cross-covariances, optimistic where they are positive (on the Cornell box at
    k = 1 it understated the error bars by about 6 %).  The error of m_j is that of the
    walker-averaged series h̄_t = mean_w h_j(u_{w,t}): Var(h̄) τ̄ / steps with τ̄ the
    integrated time of that one series (Goodman & Weare 2010; emcee's
    autocorrelation tutorial, ``autocorr_gw2010``;
    :func:`mcrender.stats.chains.diagnostics.ensemble_mean`).  Batch means of h̄ over
    steps
    would estimate the same long-run variance; the integrated time is kept for the
    same 50 τ refusal rule as the Metropolis chains.  ``coupled=False`` gives the
    old independent-walkers error (a negative control in the tests).

    Returns:
        :class:`mcrender.stats.chains.estimate.PixelEstimate` (``tau``: the effective
        integrated time per walker-step, comparable with a chain's τ).
    """
    from mcrender.stats.chains import estimate as estimate_lib

    steps, walkers, dim = result.chain.shape
    u = np.minimum(result.chain.reshape(-1, dim), 1.0 - 2.0**-24).astype(np.float32)
    value = pss.contributions(space, scene, jnp.asarray(u))
    y = np.asarray(value.luminance, np.float64)
    rgb = np.asarray(value.rgb, np.float64)
    ratio = np.where(y[:, None] > 0.0, rgb / np.where(y > 0.0, y, 1.0)[:, None], 0.0)
    # emcee's layout is [steps, walkers]; the estimator's [chains, steps]
    ratio = ratio.reshape(steps, walkers, 3).transpose(1, 0, 2)
    pixel = np.asarray(value.pixel).reshape(steps, walkers).T
    return estimate_lib.combine(space, b, ratio, pixel, tol, coupled=coupled)
