"""Roulette on the NEE shadow ray: trace it with a probability that grows with what
it can bring (a termination policy whose vertex is a light sample).

Next-event estimation knows the *unoccluded* contribution c of its light sample
before it traces the shadow ray; only the visibility V in {0, 1} is unknown.  The
ray is traced with probability

    r = 0                          if c = 0   (nothing to test: exact)
    r = clip(lum(c) / threshold, floor, 1)    otherwise

and a traced ray's contribution is divided by r, so E[traced · V · c / r] = V c:
unbiased for every threshold, and the floor > 0 keeps every light with c > 0
tested (a zero floor would silently drop the small contributions: a bias).  With
threshold = 0 every ray is traced (r = 1): the plain estimator.

The decision's :class:`~mcrender.termination.base.Vertex` carries c as its
``throughput``.  The threshold is in the units of the estimate (luminance of c, the
contribution to the pixel with the path's throughput and roulette weights included),
so a natural choice is a fraction of the expected pixel value.  The price: where a
ray is skipped the estimate is 0 and where it is traced it is c/r, which adds
variance V c² (1/r − 1) per decision; the saving is 1 − r rays.

References:
    J. Arvo, D. Kirk. Particle Transport and Image Synthesis. SIGGRAPH 1990 (§4).
    G. Ward. Adaptive Shadow Testing for Ray Tracing. EGWR 1991.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import schema
from mcrender.termination import base
from mcrender.types import luminance

__all__ = [
    "ShadowParams",
    "shadow_roulette",
    "shadow_probability",
    "NO_SHADOW_ROULETTE",
    "ShadowRouletteConfig",
    "POLICY",
]


class ShadowParams(NamedTuple):
    threshold: jax.Array  # float32 >= 0: luminance at or above which r = 1
    floor: jax.Array  # float32 in (0, 1]: smallest r of a light sample with c > 0


def _probability(params: ShadowParams, lum):
    threshold = jnp.asarray(params.threshold, jnp.float32)
    ratio = lum / jnp.where(threshold > 0.0, threshold, 1.0)
    p = jnp.where(threshold > 0.0, jnp.clip(ratio, params.floor, 1.0), 1.0)
    return jnp.where(lum > 0.0, p, 0.0).astype(jnp.float32)


def _factor(params: ShadowParams, v: base.Vertex):
    return _probability(params, luminance(v.throughput))


def _describe(params: ShadowParams) -> str:
    return (
        f"ShadowRoulette(threshold={float(params.threshold):g}, "
        f"floor={float(params.floor):g})"
    )


POLICY = base.TerminationPolicy("shadow-roulette", _factor, 1.0, _describe)

THRESHOLD = schema.Number(0.0)
FLOOR = schema.Number(0.0, 1.0, open_low=True)


def shadow_roulette(threshold, floor=0.1) -> base.Termination:
    """Shadow-ray roulette (checked: threshold >= 0, floor in (0, 1])."""
    t = base.concrete(threshold)
    if t is not None and not (np.isfinite(t) and t >= 0.0 and t.dtype != bool):
        raise ValueError(f"shadow threshold must be a number >= 0, got {threshold!r}")
    f = base.concrete(floor)
    if f is not None and not (np.isfinite(f) and 0.0 < np.float32(f) <= 1.0):
        raise ValueError(f"shadow floor must lie in (0, 1], got {floor!r}")
    params = ShadowParams(
        base.param(threshold, np.float32), base.param(floor, np.float32)
    )
    return base.bind(POLICY, params)


#: Every shadow ray traced (the default of the path estimator's parameters).
NO_SHADOW_ROULETTE = base.bind(
    POLICY, ShadowParams(np.float32(0.0), np.float32(1.0))
)


def shadow_probability(policy: base.Termination, lum):
    """r = P(trace the shadow ray) for an unoccluded contribution of luminance
    ``lum``."""
    return _probability(policy.params, lum)


@dataclass(frozen=True)
class ShadowRouletteConfig(base.PolicyConfig):
    """Settings of shadow-ray roulette; in configs and on the command line its keys
    carry the prefix ``shadow_`` (``shadow_threshold``, ``shadow_floor``)."""

    name = "shadow-roulette"
    summary = "trace NEE shadow rays with probability clip(lum(c)/T, floor, 1)"
    COLUMNS = ("shadow_threshold", "shadow_floor")

    threshold: float = schema.setting(
        THRESHOLD, "luminance of the unoccluded contribution at which every ray is "
        "traced"
    )  # fmt: skip
    floor: float = schema.setting(
        FLOOR, "smallest probability of tracing a shadow ray (a zero floor never "
        "tests some lights)", default=0.1,
    )  # fmt: skip

    def build(self) -> base.Termination:
        return shadow_roulette(self.threshold, self.floor)

    @property
    def label(self) -> str:
        return f"(t={self.threshold:g},floor={self.floor:g})"

    def columns(self) -> dict:
        return {"shadow_threshold": self.threshold, "shadow_floor": self.floor}
