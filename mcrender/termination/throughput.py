"""Throughput-driven roulette, as Mitsuba and PBRT do: r = min(max_c β_c, p_max).

The throughput β includes the BSDF weight of the bounce about to be taken and the
earlier roulette weights; ``max_survival`` < 1 guarantees termination even where the
throughput stays at 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import schema
from mcrender.termination import base
from mcrender.termination.fixed import DEPTH, _check
from mcrender.termination.roulette import Q, _check_open_unit

__all__ = [
    "ThroughputParams",
    "ThroughputRoulette",
    "ThroughputConfig",
    "POLICY",
]


class ThroughputParams(NamedTuple):
    start_depth: jax.Array  # int32 []: N0, bounces before the first decision
    max_survival: jax.Array  # float32 []: cap on r, in (0, 1)


def _factor(params: ThroughputParams, v: base.Vertex):
    roulette = jnp.minimum(jnp.max(v.throughput, axis=-1), params.max_survival)
    return jnp.where(v.depth < params.start_depth, 1.0, roulette).astype(jnp.float32)


def _describe(params: ThroughputParams) -> str:
    return (
        f"ThroughputRoulette(start={int(params.start_depth)}, "
        f"max_survival={float(params.max_survival):g})"
    )


POLICY = base.TerminationPolicy("throughput", _factor, 1.0, _describe)


def ThroughputRoulette(start_depth=0, max_survival=0.95) -> base.Termination:  # noqa: N802
    """Roulette with survival min(max throughput, max_survival) after N0 bounces."""
    _check(DEPTH, start_depth, "start_depth")
    _check_open_unit(max_survival, "max_survival")
    params = ThroughputParams(
        base.param(start_depth, np.int32), base.param(max_survival, np.float32)
    )
    return base.bind(POLICY, params)


@dataclass(frozen=True)
class ThroughputConfig(base.PolicyConfig):
    name = "throughput"
    summary = "survival min(max throughput, max_survival) after N0 bounces (unbiased)"
    COLUMNS = ("depth", "max_survival")

    start_depth: int = schema.setting(
        DEPTH, "N0: deterministic bounces before roulette", default=0
    )
    max_survival: float = schema.setting(
        Q, "cap on the survival probability (termination stays possible)", default=0.95
    )

    def __post_init__(self):
        _check_open_unit(self.max_survival, "max_survival")

    def build(self) -> base.Termination:
        return ThroughputRoulette(self.start_depth, self.max_survival)

    @property
    def label(self) -> str:
        return f"throughput-rr N0={self.start_depth} pmax={self.max_survival:g}"

    @property
    def variant(self) -> str:
        return f"throughput-rr N0={self.start_depth}"

    def columns(self) -> dict:
        return {"depth": self.start_depth, "max_survival": self.max_survival}

    def survival(self, albedo, deterministic_throughput, length=512):
        """With cosine sampling the throughput is deterministic (ρ per bounce, times
        the roulette weights): p_k = min(ρ β_k, max_survival), β_{k+1} = ρ β_k / p_k."""
        if not deterministic_throughput:
            return None
        p = np.ones(length)
        beta = 1.0
        for k in range(length):
            candidate = beta * albedo
            p[k] = 1.0 if k < self.start_depth else min(candidate, self.max_survival)
            beta = candidate / p[k] if p[k] > 0 else 0.0
        return p
