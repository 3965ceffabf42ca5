"""Termination policies: fixed-depth truncation and Russian roulette.

A policy decides, before a walk extends from depth k to k + 1 (i.e. before term
L_{k+1} is computed), whether to go on.  Every policy is one pytree,
:class:`Termination`, whose fields are *arrays*: the survival probability at depth k is

    p_k = 0                                    if k >= max_depth       (truncation)
    p_k = 1                                    if k <  rr_start         (deterministic)
    p_k = 1 - q                                constant roulette
    p_k = min(max_c throughput_c, max_survival)   throughput-driven roulette

and a surviving walk multiplies its weight by 1/p_k, so that E[survive · weight] = 1
whenever p_k > 0 (Arvo & Kirk 1990).  This is the lecture's rule: w_0 = 1,
w_k = w_{k-1} for k <= N0, then w_k = w_{k-1} / (1 - q) if u > q, else stop.

Because the fields are traced, a sweep over q, N0, N or the kind of policy reuses one
compiled program: only the values change.

References:
    J. Arvo, D. Kirk. Particle Transport and Image Synthesis. SIGGRAPH 1990.
    M. Pharr, W. Jakob, G. Humphreys. PBRT, 4th ed., §13.1.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Termination",
    "FixedDepth",
    "RussianRoulette",
    "ThroughputRoulette",
    "survival_probability",
    "decide",
    "describe",
    "UNBOUNDED",
    "ShadowRoulette",
    "shadow_roulette",
    "NO_SHADOW_ROULETTE",
    "shadow_probability",
]

#: Depth used for "no truncation" (int32 large enough never to be reached).
UNBOUNDED = 2**30


class Termination(NamedTuple):
    """Unified termination policy (all fields are arrays, hence traced)."""

    max_depth: jnp.ndarray  # int32: no term beyond this depth (UNBOUNDED: none)
    rr_start: jnp.ndarray  # int32: roulette decides from this depth on
    q: jnp.ndarray  # float32: constant termination probability (when not throughput)
    throughput_driven: jnp.ndarray  # bool: p from the throughput instead of 1 - q
    max_survival: jnp.ndarray  # float32: cap on p for throughput-driven roulette


def _make(max_depth, rr_start, q, throughput_driven, max_survival) -> Termination:
    return Termination(
        max_depth=jnp.asarray(max_depth, jnp.int32),
        rr_start=jnp.asarray(rr_start, jnp.int32),
        q=jnp.asarray(q, jnp.float32),
        throughput_driven=jnp.asarray(throughput_driven, bool),
        max_survival=jnp.asarray(max_survival, jnp.float32),
    )


def _concrete(value):
    """The value as a NumPy scalar, or None when it is traced (checked at build time
    only: a traced value cannot be inspected)."""
    if isinstance(value, jax.core.Tracer):
        return None
    arr = np.asarray(value)
    return arr if arr.ndim == 0 else None


def _check_depth(value, name: str) -> None:
    arr = _concrete(value)
    if arr is None:
        return
    if arr.dtype == bool or not np.isfinite(arr) or arr < 0 or arr != np.floor(arr):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    if arr >= UNBOUNDED:
        raise ValueError(f"{name} must be < {UNBOUNDED}, got {value!r}")


def _check_open_unit(value, name: str) -> None:
    arr = _concrete(value)
    if arr is None:
        return
    # checked in float32, the precision the estimator runs in
    f32 = np.float32(arr) if np.isfinite(arr) else np.float32(np.nan)
    if not (0.0 < f32 < 1.0):
        raise ValueError(f"{name} must lie in (0, 1), got {value!r}")


def FixedDepth(max_depth) -> Termination:  # noqa: N802 (reads as a type)
    """Truncation after N bounces: terms L_0 … L_N only (biased by -Σ_{k>N} L_k)."""
    _check_depth(max_depth, "max_depth")
    return _make(max_depth, UNBOUNDED, 0.0, False, 1.0)


def RussianRoulette(q, start_depth=0) -> Termination:  # noqa: N802
    """Constant-q roulette after ``start_depth`` deterministic bounces (unbiased).

    Args:
        q: termination probability in (0, 1); survivors are weighted by 1/(1 - q).
        start_depth: N0 >= 0 bounces before the first roulette decision.
    """
    _check_open_unit(q, "q")
    _check_depth(start_depth, "start_depth")
    return _make(UNBOUNDED, start_depth, q, False, 1.0)


def ThroughputRoulette(start_depth=0, max_survival=0.95) -> Termination:  # noqa: N802
    """Roulette with survival min(max throughput, max_survival), as Mitsuba and PBRT do.

    The throughput includes the BSDF weight of the bounce about to be taken and the
    earlier roulette weights; ``max_survival`` < 1 guarantees termination even where
    the throughput stays at 1.
    """
    _check_depth(start_depth, "start_depth")
    _check_open_unit(max_survival, "max_survival")
    return _make(UNBOUNDED, start_depth, 0.0, True, max_survival)


def survival_probability(policy: Termination, throughput, depth):
    """p_k: probability that a walk at depth ``depth`` computes term depth + 1."""
    roulette = jnp.where(
        policy.throughput_driven,
        jnp.minimum(jnp.max(throughput, axis=-1), policy.max_survival),
        1.0 - policy.q,
    )
    p = jnp.where(depth < policy.rr_start, 1.0, roulette)
    return jnp.where(depth >= policy.max_depth, 0.0, p).astype(jnp.float32)


def decide(policy: Termination, throughput, depth, u):
    """``(survive, weight, p)`` for one decision from a uniform ``u`` in [0, 1).

    E[survive * weight] = 1 whenever p > 0.
    """
    p = survival_probability(policy, throughput, depth)
    survive = u < p
    weight = jnp.where(p > 0.0, 1.0 / jnp.where(p > 0.0, p, 1.0), 0.0)
    return survive, weight, p


def describe(policy: Termination) -> str:
    """Readable one-line description of a concrete policy."""
    max_depth = int(policy.max_depth)
    rr_start = int(policy.rr_start)
    if rr_start >= UNBOUNDED or max_depth < UNBOUNDED and rr_start >= max_depth:
        return f"FixedDepth({max_depth})"
    if bool(policy.throughput_driven):
        cap = float(policy.max_survival)
        return f"ThroughputRoulette(start={rr_start}, max_survival={cap:g})"
    return f"RussianRoulette(q={float(policy.q):g}, start={rr_start})"


# --- roulette on shadow rays --------------------------------------------------------


class ShadowRoulette(NamedTuple):
    """Roulette on the NEE shadow ray (traced fields: a sweep compiles once).

    Next-event estimation knows the *unoccluded* contribution c of its light sample
    before it traces the shadow ray; only the visibility V in {0, 1} is unknown.  The
    ray is traced with probability

        P = 0                          if c = 0   (nothing to test: exact)
        P = clip(lum(c) / threshold, floor, 1)    otherwise

    and a traced ray's contribution is weighted by 1/P, so E[traced · V · c / P] = V c:
    unbiased for every threshold, and the floor > 0 keeps every light with c > 0
    tested (a zero floor would silently drop the small contributions: a bias).  With
    threshold = 0 every ray is traced (P = 1): the plain estimator.

    The threshold is in the units of the estimate (luminance of c, the contribution
    to the pixel with the path's throughput and roulette weights included), so a
    natural choice is a fraction of the expected pixel value.  The price: where a ray
    is skipped the estimate is 0 and where it is traced it is c/P, which adds variance
    V c² (1/P − 1) per decision; the saving is 1 − P rays.

    References:
        J. Arvo, D. Kirk. Particle Transport and Image Synthesis. SIGGRAPH 1990 (§4).
        G. Ward. Adaptive Shadow Testing for Ray Tracing. EGWR 1991.
    """

    threshold: jnp.ndarray  # float32 >= 0: luminance at or above which P = 1
    floor: jnp.ndarray  # float32 in (0, 1]: smallest P of a light sample with c > 0


def shadow_roulette(threshold, floor=0.1) -> ShadowRoulette:
    """A :class:`ShadowRoulette` (checked: threshold >= 0, floor in (0, 1])."""
    t = _concrete(threshold)
    if t is not None and not (np.isfinite(t) and t >= 0.0 and t.dtype != bool):
        raise ValueError(f"shadow threshold must be a number >= 0, got {threshold!r}")
    f = _concrete(floor)
    if f is not None and not (np.isfinite(f) and 0.0 < np.float32(f) <= 1.0):
        raise ValueError(f"shadow floor must lie in (0, 1], got {floor!r}")
    return ShadowRoulette(
        threshold=np.float32(threshold) if t is not None else threshold,
        floor=np.float32(floor) if f is not None else floor,
    )


#: Every shadow ray traced (the default of the path estimator's parameters).
NO_SHADOW_ROULETTE = ShadowRoulette(np.float32(0.0), np.float32(1.0))


def shadow_probability(policy: ShadowRoulette, luminance):
    """P(trace the shadow ray) for an unoccluded contribution of ``luminance``."""
    threshold = jnp.asarray(policy.threshold, jnp.float32)
    ratio = luminance / jnp.where(threshold > 0.0, threshold, 1.0)
    p = jnp.where(threshold > 0.0, jnp.clip(ratio, policy.floor, 1.0), 1.0)
    return jnp.where(luminance > 0.0, p, 0.0).astype(jnp.float32)
