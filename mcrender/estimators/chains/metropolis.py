"""Primary-sample-space Metropolis (Kelemen et al. 2002), chains under ``vmap``.

A chain on the torus [0, 1)^d targets π(u) = f(u) / b for a non-negative ``f`` (the
luminance f_Y of a path contribution, :mod:`mcrender.estimators.chains.pss`).
Each step proposes

* with probability ``p_large`` a *large step*: u' ~ U[0, 1)^d, independent of u;
* otherwise a *small step*, every coordinate moved on the torus by a symmetric
  perturbation: ``"kelemen"``, u'_i = u_i ± s_2 exp(-log(s_2/s_1) v), v ~ U[0, 1),
  the sign a fair coin (Kelemen et al. 2002, eq. 9; s_1 = 1/1024, s_2 = 1/64 there),
  or ``"gaussian"``, u'_i = u_i + σ Φ⁻¹(v) mod 1 (σ = ``scale``).

Both proposals are symmetric, T(u → u') = T(u' → u) (the mixture of two symmetric
kernels is symmetric; on the torus a translation by ±δ has the same density both
ways), so the Metropolis ratio is a = min(1, f(u') / f(u)) and π is stationary.

Randomness.  Every uniform of step t of chain c is read from the counter-based stream
at address (seed, query = ``CHAIN_QUERY + c``, sample = t), bounce fields set apart by
purpose (mutation, large step, control, initial state): a chain's trajectory depends
only on (seed, c), not on how many chains run together or on the device.

Initial state: each chain draws ``candidates`` uniform points and picks one with
probability ∝ f (sampling-importance-resampling, the usual start of PSSMLT: as the
number of candidates grows it is a draw from π, so little burn-in is needed), then
runs ``burn_in`` discarded steps.

``uncorrected_proposal=True`` is a deliberate bug kept as a *negative control*: the
large steps are drawn as u' = v² (density g(u) = Π 1/(2√u_i), no longer uniform) and
accepted with f(u')/f(u) alone, dropping the Hastings factor g(u)/g(u').  The chain
then samples the wrong distribution (∝ f·g on the large steps); tests must reject it.

References:
    C. Kelemen, L. Szirmay-Kalos, G. Antal, F. Csonka. A Simple and Robust Mutation
    Strategy for the Metropolis Light Transport Algorithm. CGF 21(3), 2002.
    N. Metropolis et al. Equation of State Calculations by Fast Computing Machines.
    J. Chem. Phys. 21, 1953;  W. K. Hastings, Biometrika 57, 1970.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtri

from mcrender.sampling import streams

__all__ = [
    "MetropolisOptions",
    "MetropolisParams",
    "ChainResult",
    "CHAIN_QUERY",
    "MUTATIONS",
    "run",
    "mutate",
]

MUTATIONS = ("kelemen", "gaussian")

#: Chains read the stream at query CHAIN_QUERY + chain: far from pixel and query ids.
CHAIN_QUERY = 1 << 31

_PER_BOUNCE = 4 * streams.BLOCKS_PER_BOUNCE  # uniforms per bounce field (16)


@dataclass(frozen=True)
class MetropolisOptions:
    """Build-time (static) options of the sampler.

    Attributes:
        mutation: ``"kelemen"`` (exponential perturbation) or ``"gaussian"``.
        candidates: uniform candidates of the initial resampling (>= 1).
        uncorrected_proposal: negative control, biased on purpose (module docstring).
    """

    mutation: str = "kelemen"
    candidates: int = 64
    uncorrected_proposal: bool = False

    def __post_init__(self):
        if self.mutation not in MUTATIONS:
            raise ValueError(
                f"mutation must be one of {MUTATIONS}, got {self.mutation!r}"
            )
        if int(self.candidates) != self.candidates or self.candidates < 1:
            raise ValueError(
                f"candidates must be an integer >= 1, got {self.candidates!r}"
            )


class MetropolisParams(NamedTuple):
    """Traced parameters (a sweep over them compiles once).

    ``scale`` is s_2 (Kelemen: largest perturbation) or σ (Gaussian); ``scale_min``
    is s_1 (Kelemen only).
    """

    p_large: jax.Array  # [] probability of a large step
    scale: jax.Array  # []
    scale_min: jax.Array  # []

    @classmethod
    def make(cls, p_large=0.3, scale=1.0 / 64.0, scale_min=1.0 / 1024.0):
        checks = (("p_large", p_large, 0.0, 1.0), ("scale", scale, 0.0, 1.0),
                  ("scale_min", scale_min, 0.0, 1.0))  # fmt: skip
        for name, value, lo, hi in checks:
            v = float(value)
            if not (lo <= v <= hi) or (name != "p_large" and v <= 0.0):
                raise ValueError(f"{name} must lie in ({lo:g}, {hi:g}], got {value!r}")
        if float(scale_min) > float(scale):
            raise ValueError(
                f"scale_min ({scale_min!r}) must not exceed scale ({scale!r})"
            )
        return cls(
            jnp.asarray(p_large, jnp.float32),
            jnp.asarray(scale, jnp.float32),
            jnp.asarray(scale_min, jnp.float32),
        )


class ChainResult(NamedTuple):
    """Recorded chains (host arrays, float64 where they are statistics).

    ``values[c, t]`` is f(u) of chain c after step t (the state, accepted or not);
    ``aux`` the target's auxiliary outputs at the same states (leading axes [C, T]).
    """

    values: np.ndarray  # [C, T] float64
    aux: Any  # pytree of [C, T, ...] host arrays
    accepted: np.ndarray  # [C] accepted proposals
    large_steps: np.ndarray  # [C] large-step proposals
    large_accepted: np.ndarray  # [C] accepted large steps
    start_value: np.ndarray  # [C] f at the initial state (0: no support found)
    steps: int
    burn_in: int
    seconds: float  # wall time of the run (compilation excluded)
    evaluations: int  # f evaluations, candidates and burn-in included

    @property
    def acceptance_rate(self) -> float:
        total = self.accepted.sum() / (
            self.values.size + self.burn_in * len(self.accepted)
        )
        return float(total)

    @property
    def large_acceptance_rate(self) -> float:
        n = self.large_steps.sum()
        return float(self.large_accepted.sum() / n) if n else float("nan")

    @property
    def small_acceptance_rate(self) -> float:
        total = self.values.size + self.burn_in * len(self.accepted)
        n = total - self.large_steps.sum()
        a = self.accepted.sum() - self.large_accepted.sum()
        return float(a / n) if n else float("nan")


def _uniform_vector(key: streams.SampleKey, n: int, first_bounce) -> jax.Array:
    """n uniforms at bounce fields first_bounce, first_bounce + 1, … (16 each)."""
    blocks = []
    for i in range(-(-n // 4)):
        bounce = first_bounce + i // streams.BLOCKS_PER_BOUNCE
        blocks.append(streams.uniforms(key, bounce, i % streams.BLOCKS_PER_BOUNCE))
    return jnp.concatenate(blocks)[:n]


def _fields(dim: int) -> int:
    return -(-dim // _PER_BOUNCE)


def mutate(mutation: str, params: MetropolisParams, u, v) -> jax.Array:
    """A small step of every coordinate of u [d] on the torus, driven by v [d].

    Symmetric: the perturbation δ has an even density, so T(u → u') = T(u' → u).
    """
    if mutation == "kelemen":
        positive = v < 0.5
        w = jnp.where(positive, 2.0 * v, 2.0 * v - 1.0)
        log_ratio = jnp.log(params.scale / params.scale_min)
        delta = params.scale * jnp.exp(-log_ratio * w)
        delta = jnp.where(positive, delta, -delta)
    else:
        # keep v away from 0 so Φ⁻¹ stays finite (v = 0 has probability 2^-24)
        v = jnp.clip(v, 2.0**-25, 1.0 - 2.0**-25)
        delta = params.scale * ndtri(v)
    x = u + delta
    x = x - jnp.floor(x)
    # float32: x - floor(x) can round up to exactly 1.0 for tiny negative x
    return jnp.where(x >= 1.0, 0.0, x).astype(jnp.float32)


class _State(NamedTuple):
    u: jax.Array
    value: jax.Array
    aux: Any
    accepted: jax.Array
    large: jax.Array
    large_accepted: jax.Array


def _chain(target, options: MetropolisOptions, dim: int, steps: int, burn_in: int,
           target_args, params: MetropolisParams, seed, chain):  # fmt: skip
    nf = _fields(dim)
    mut_field, large_field, control_field, init_field = 0, nf, 2 * nf, 2 * nf + 1

    # --- initial state: resample candidates in proportion to f ------------------
    def candidate(i):
        key = streams.make_key(seed, jnp.uint32(CHAIN_QUERY) + chain, i)
        u = _uniform_vector(key, dim, init_field)
        value, aux = target(u, *target_args)
        return u, value, aux

    us, values, auxs = jax.vmap(candidate)(jnp.arange(options.candidates))
    pick_key = streams.make_key(seed, jnp.uint32(CHAIN_QUERY) + chain, 0)
    u_pick = streams.uniforms(pick_key, init_field + nf, 0)[0]
    cdf = jnp.cumsum(values)
    total = cdf[-1]
    index = jnp.searchsorted(cdf, u_pick * total, side="right")
    index = jnp.where(total > 0.0, jnp.minimum(index, options.candidates - 1), 0)
    state = _State(
        u=us[index],
        value=values[index],
        aux=jax.tree.map(lambda a: a[index], auxs),
        accepted=jnp.zeros((), jnp.int32),
        large=jnp.zeros((), jnp.int32),
        large_accepted=jnp.zeros((), jnp.int32),
    )
    start_value = state.value

    def step(state: _State, t):
        key = streams.make_key(seed, jnp.uint32(CHAIN_QUERY) + chain, t)
        control = streams.uniforms(key, control_field, 0)
        is_large = control[0] < params.p_large
        v_small = _uniform_vector(key, dim, mut_field)
        v_large = _uniform_vector(key, dim, large_field)
        small = mutate(options.mutation, params, state.u, v_small)
        large = v_large * v_large if options.uncorrected_proposal else v_large
        proposal = jnp.where(is_large, large, small)
        value, aux = target(proposal, *target_args)
        # a = min(1, f'/f); a state outside the support (f = 0) accepts anything
        ratio = jnp.where(state.value > 0.0, value / jnp.where(
            state.value > 0.0, state.value, 1.0), 1.0)  # fmt: skip
        accept = (control[1] < ratio) & (value > 0.0) | (state.value <= 0.0)
        new = _State(
            u=jnp.where(accept, proposal, state.u),
            value=jnp.where(accept, value, state.value),
            aux=jax.tree.map(lambda n, o: jnp.where(accept, n, o), aux, state.aux),
            accepted=state.accepted + accept.astype(jnp.int32),
            large=state.large + is_large.astype(jnp.int32),
            large_accepted=state.large_accepted + (accept & is_large).astype(jnp.int32),
        )
        return new, (new.value, new.aux)

    if burn_in:
        state, _ = jax.lax.scan(step, state, jnp.arange(burn_in, dtype=jnp.uint32))
    state, (trace_values, trace_aux) = jax.lax.scan(
        step, state, jnp.arange(burn_in, burn_in + steps, dtype=jnp.uint32)
    )
    return (trace_values, trace_aux, state.accepted, state.large,
            state.large_accepted, start_value)  # fmt: skip


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _run_jit(target, options, dim, steps, burn_in, target_args, params, seed, chains):
    one = functools.partial(_chain, target, options, dim, steps, burn_in, target_args,
                            params, seed)  # fmt: skip
    return jax.vmap(one)(chains)


_COMPILED: dict = {}


def _compiled(args):
    """The compiled program of ``args`` (ahead of time, so timings exclude it)."""
    static, dynamic = args[:5], args[5:]
    shapes = jax.tree.map(lambda a: (jnp.shape(a), jnp.result_type(a)), dynamic)
    key = (static, jax.tree.structure(dynamic), tuple(jax.tree.leaves(shapes)))
    if key not in _COMPILED:
        if len(_COMPILED) > 64:
            _COMPILED.clear()
        _COMPILED[key] = _run_jit.lower(*args).compile()
    return _COMPILED[key]


def run(
    target: Callable[..., tuple[jax.Array, Any]],
    dim: int,
    *,
    seed: int,
    chains: int,
    steps: int,
    params: MetropolisParams | None = None,
    options: MetropolisOptions = MetropolisOptions(),
    burn_in: int = 0,
    first_chain: int = 0,
    target_args: tuple = (),
) -> ChainResult:
    """Run ``chains`` independent Metropolis chains on π ∝ f over [0, 1)^d.

    Args:
        target: ``target(u [d], *target_args) -> (f(u) >= 0 [], aux pytree)``, pure
            jnp (static: pass the same object to reuse the compiled program).
        dim: d.
        seed: stream seed (uint32).
        chains: number of chains C (chain ids first_chain … first_chain + C - 1).
        steps: recorded steps T per chain (after burn_in discarded ones).
        params: :class:`MetropolisParams` (traced), default ``make()``.
        options: :class:`MetropolisOptions` (static).
        burn_in: steps discarded at the start of each chain.
        first_chain: id of the first chain (runs in batches give the same chains).
        target_args: traced arguments of ``target`` (e.g. the scene).

    Returns:
        :class:`ChainResult` with host arrays; ``seconds`` excludes compilation.

    Raises:
        ValueError: a non-positive dim, chains or steps, negative burn_in.
    """
    for name, value, low in (("dim", dim, 1), ("chains", chains, 1),
                             ("steps", steps, 1), ("burn_in", burn_in, 0),
                             ("first_chain", first_chain, 0)):  # fmt: skip
        if int(value) != value or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed must lie in [0, 2**32), got {seed!r}")
    if first_chain + chains > 2**31:
        raise ValueError("chain ids must stay below 2**31")
    params = MetropolisParams.make() if params is None else params
    ids = jnp.arange(first_chain, first_chain + chains, dtype=jnp.uint32)
    seed_arr = jnp.asarray(seed, jnp.uint32)
    args = (target, options, int(dim), int(steps), int(burn_in), tuple(target_args),
            params, seed_arr, ids)  # fmt: skip
    compiled = _compiled(args)
    started = time.perf_counter()
    out = jax.block_until_ready(compiled(*args[5:]))
    seconds = time.perf_counter() - started
    values, aux, accepted, large, large_acc, start = jax.tree.map(np.asarray, out)
    return ChainResult(
        values=values.astype(np.float64),
        aux=aux,
        accepted=accepted.astype(np.int64),
        large_steps=large.astype(np.int64),
        large_accepted=large_acc.astype(np.int64),
        start_value=start.astype(np.float64),
        steps=int(steps),
        burn_in=int(burn_in),
        seconds=seconds,
        evaluations=int(chains) * (options.candidates + int(burn_in) + int(steps)),
    )
