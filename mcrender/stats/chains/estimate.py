"""L_k from a Markov chain: the normalization b times the chain's histogram.

With π(u) = f_Y(u) / b on the primary sample space
(:mod:`mcrender.estimators.chains.pss`),

    I_j = P · b · E_π[h_j(u)],     h_j(u) = 1{pixel(u) = j} f(u) / f_Y(u)   (RGB),

for pixel j of P (P = 1 for one query: L_k = b · E_π[f / f_Y]).  Two estimates enter:

* b = ∫ f_Y du, estimated *independently* by the per-term area estimator itself, i.e.
  f at uniform u read from the area estimator's own stream addresses
  (:func:`normalization`; sample i of query q is the area estimator's sample
  (seed, q, i)), with its standard error s_b;
* m_j = E_π[h_j], the mean over all chains and steps, with the autocorrelation-
  corrected error s_m = sqrt(σ_j² τ_j / N)
  (:func:`mcrender.stats.chains.diagnostics.chain_mean`); for the coupled walkers of an
  ensemble, s_m² = Var(h̄) τ̄ / T of the walker-averaged series h̄_t
  (:func:`mcrender.stats.chains.diagnostics.ensemble_mean`, ``combine(coupled=True)``).

They are independent (disjoint stream addresses), so by the delta method

    (s_I / I)² = (s_b / b)² + (s_m / m)².

Where emcee refuses τ (a chain shorter than 50 τ) the estimate carries no error bar
and says so.  Cost: every evaluation of f traces 1 + k rays (the query ray and k
visibility rays, :func:`mcrender.estimators.area.term_cost`): chain steps, burn-in,
initial candidates and the normalization's samples all count.

References:
    E. Veach, L. Guibas. Metropolis Light Transport. SIGGRAPH 1997 (normalization).
    C. Kelemen et al. CGF 21(3), 2002 (primary sample space, b from large steps).
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender.estimators import area
from mcrender.estimators.chains import metropolis, pss
from mcrender.sampling import streams
from mcrender.stats import moments as mom
from mcrender.stats import tests as stats_tests
from mcrender.stats.chains import diagnostics

__all__ = [
    "Normalization",
    "PixelEstimate",
    "MCMCEstimate",
    "target",
    "normalization",
    "combine",
    "run",
]

_BATCH = 1 << 15


class Normalization(NamedTuple):
    """b = ∫ f_Y du from independent uniform samples, and its error."""

    b: float  # mean of f_Y
    stderr: float
    variance: float  # per sample
    rgb: np.ndarray  # [3] mean of f (an independent estimate of L_k itself)
    n: int
    seconds: float  # compilation excluded
    #: tail diagnostics of the samples of f_Y (stats.tests.diagnose): an
    #: infinite-variance integrand makes s_b, hence every error bar, unreliable
    diagnostics: stats_tests.Diagnostics | None = None

    @property
    def reliable(self) -> bool:
        return self.diagnostics is None or bool(self.diagnostics.reliable)


class PixelEstimate(NamedTuple):
    luminance: np.ndarray  # [P] I_j (Y)
    rgb: np.ndarray  # [P, 3]
    stderr: np.ndarray  # [P] of Y; nan where refused
    tau: np.ndarray  # [P] integrated time of h_j (Y); nan where refused
    messages: dict  # pixel -> why its error is missing (refused)
    #: pixels no chain ever visited: estimate 0, no error bar (a pixel whose L_k is
    #: 0, e.g. one seeing only the black back of the light, or an unexplored one)
    unvisited: tuple[int, ...] = ()


class MCMCEstimate(NamedTuple):
    pixels: PixelEstimate
    b: Normalization
    chains: metropolis.ChainResult
    evaluations: int  # f evaluations in all (chains and normalization)
    rays: int  # rays traced in all
    seconds: float  # chains and normalization, compilation excluded


def _target(space: pss.PrimarySampleSpace, u, scene):
    value = pss.contribution(space, scene, u)
    y = value.luminance
    ratio = value.rgb / jnp.where(y > 0.0, y, 1.0)
    ratio = jnp.where(y > 0.0, ratio, 0.0)
    return y, (ratio, value.pixel)


@functools.cache
def target(space: pss.PrimarySampleSpace):
    """``target(u, scene) -> (f_Y(u), (f(u)/f_Y(u), pixel(u)))`` for the samplers."""
    return functools.partial(_target, space)


def normalization(
    space: pss.PrimarySampleSpace, scene, n: int, seed: int, query: int | None = None
) -> Normalization:
    """b from n samples of the area estimator (f at its own uniforms), float64 sums.

    Sample i reads the stream at (seed, query, i); the default query is the pixel in
    pixel mode, else 0 (the harness's id of a single query ray).
    """
    if int(n) != n or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    if query is None:
        query = space.pixel if space.pixel is not None else 0
    ys, rgbs = [], []
    _f_batch(space, scene, seed, query, 0)  # compile outside the timing
    started = time.perf_counter()
    for first in range(0, n, _BATCH):
        y, rgb = _f_batch(space, scene, seed, query, first)
        take = min(_BATCH, n - first)
        ys.append(np.asarray(y, np.float64)[:take])
        rgbs.append(np.asarray(rgb, np.float64)[:take])
    seconds = time.perf_counter() - started
    y = np.concatenate(ys)
    variance = float(np.var(y, ddof=1))  # two-pass, float64 on the host
    d = y - y.mean()
    m = mom.Moments(float(n), float(y.mean()), float(np.sum(d**2)),
                    float(np.sum(d**3)), float(np.sum(d**4)), float(y.min()),
                    float(y.max()))  # fmt: skip
    diag = stats_tests.diagnose(m, samples=y)
    return Normalization(
        b=float(np.mean(y)),
        stderr=math.sqrt(variance / n),
        variance=variance,
        rgb=np.concatenate(rgbs).mean(0),
        n=int(n),
        seconds=seconds,
        diagnostics=diag,
    )


@functools.partial(jax.jit, static_argnums=0)
def _f_batch_jit(space, scene, seed, query, first):
    idx = first + jnp.arange(_BATCH, dtype=jnp.uint32)
    keys = streams.make_key(
        jnp.full(_BATCH, seed, jnp.uint32), jnp.full(_BATCH, query, jnp.uint32), idx
    )
    value = jax.vmap(
        lambda k: pss.contribution(space, scene, pss.from_stream(space, k))
    )(keys)
    return value.luminance, value.rgb


def _f_batch(space, scene, seed, query, first):
    return _f_batch_jit(space, scene, jnp.uint32(seed), jnp.uint32(query),
                        jnp.uint32(first))  # fmt: skip


def combine(
    space: pss.PrimarySampleSpace,
    b: Normalization,
    ratio,
    pixel,
    tol: float = diagnostics.TOL,
    coupled: bool = False,
) -> PixelEstimate:
    """I_j = P b m_j per pixel, with the delta-method error (module docstring).

    Args:
        space: the primary sample space the chains ran on.
        b: the independent normalization.
        ratio: f/f_Y at the chain states, [chains, steps, 3].
        pixel: pixel(u) at the chain states, [chains, steps] int.
        tol: chains shorter than tol·τ get no error bar.
        coupled: the chains are the walkers of one ensemble (not independent):
            s_m from the walker-averaged series
            (:func:`mcrender.stats.chains.diagnostics.ensemble_mean`), and ``tau`` is
            the
            effective time per walker-step.  False: independent chains
            (:func:`mcrender.stats.chains.diagnostics.chain_mean`).
    """
    mean_of = diagnostics.ensemble_mean if coupled else diagnostics.chain_mean
    ratio = np.asarray(ratio, np.float64)
    pixel = np.asarray(pixel)
    p = space.n_pixels
    lum_ratio = ratio @ np.asarray(pss.LUMINANCE_WEIGHTS)
    lum = np.zeros(p)
    rgb = np.zeros((p, 3))
    stderr = np.full(p, np.nan)
    tau = np.full(p, np.nan)
    messages, unvisited = {}, []
    rel_b2 = (b.stderr / b.b) ** 2 if b.b > 0 else math.inf
    for j in range(p):
        hit = pixel == j
        h = np.where(hit, lum_ratio, 0.0)
        cm = mean_of(h, tol)
        lum[j] = p * b.b * cm.mean
        rgb[j] = p * b.b * (ratio * hit[..., None]).reshape(-1, 3).mean(0)
        if cm.message is not None:
            messages[j] = cm.message
            continue
        if cm.mean <= 0.0:
            unvisited.append(j)
            continue
        tau[j] = cm.tau
        stderr[j] = abs(lum[j]) * math.sqrt(rel_b2 + (cm.stderr / cm.mean) ** 2)
    return PixelEstimate(lum, rgb, stderr, tau, messages, tuple(unvisited))


def run(
    space: pss.PrimarySampleSpace,
    scene,
    *,
    seed: int,
    chains: int,
    steps: int,
    normalization_samples: int,
    params: metropolis.MetropolisParams | None = None,
    options: metropolis.MetropolisOptions | None = None,
    burn_in: int = 0,
    tol: float = diagnostics.TOL,
) -> MCMCEstimate:
    """Primary-sample-space Metropolis estimate of L_k (per pixel), with its error."""
    options = metropolis.MetropolisOptions() if options is None else options
    b = normalization(space, scene, normalization_samples, seed)
    result = metropolis.run(
        target(space),
        space.dim,
        seed=seed,
        chains=chains,
        steps=steps,
        params=params,
        options=options,
        burn_in=burn_in,
        target_args=(scene,),
    )
    pixels = combine(space, b, *result.aux, tol)
    evaluations = result.evaluations + b.n
    return MCMCEstimate(
        pixels=pixels,
        b=b,
        chains=result,
        evaluations=evaluations,
        rays=evaluations * area.term_cost(space.k),
        seconds=result.seconds + b.seconds,
    )
