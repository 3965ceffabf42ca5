"""Fixed-depth truncation: the terms L_0 … L_N only, biased by -Σ_{k>N} L_k.

r_k = 1 for k < N and 0 from N on: a walk at depth N never computes term N + 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import schema
from mcrender.termination import base

__all__ = ["FixedDepthParams", "FixedDepth", "FixedDepthConfig", "POLICY"]


class FixedDepthParams(NamedTuple):
    max_depth: jax.Array  # int32 []: N, no term beyond it


def _factor(params: FixedDepthParams, v: base.Vertex):
    return jnp.where(v.depth >= params.max_depth, 0.0, 1.0).astype(jnp.float32)


def _describe(params: FixedDepthParams) -> str:
    return f"FixedDepth({int(params.max_depth)})"


POLICY = base.TerminationPolicy("fixed", _factor, 1.0, _describe)

DEPTH = schema.Integer(0, schema.MAX_DEPTH)


def FixedDepth(max_depth) -> base.Termination:  # noqa: N802 (reads as a type)
    """Truncation after N bounces: terms L_0 … L_N only (biased by -Σ_{k>N} L_k)."""
    _check(DEPTH, max_depth, "max_depth")
    return base.bind(POLICY, FixedDepthParams(base.param(max_depth, np.int32)))


def _check(domain, value, name: str) -> None:
    """Check a concrete value (numpy scalars included) against ``domain``."""
    arr = base.concrete(value)
    if arr is None:
        return
    item = arr.item()
    if isinstance(domain, schema.Integer) and isinstance(item, float):
        if not (np.isfinite(item) and item == np.floor(item)):
            raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        item = int(item)
    try:
        domain.validate(item)
    except ValueError as err:
        raise ValueError(f"{name} {err}") from None


@dataclass(frozen=True)
class FixedDepthConfig(base.PolicyConfig):
    name = "fixed"
    summary = "truncation after N bounces (biased by the missing terms)"
    swept = "depth"
    COLUMNS = ("depth",)

    depth: int = schema.setting(DEPTH, "N: compute the terms L_0 … L_N only")

    def build(self) -> base.Termination:
        return FixedDepth(self.depth)

    @property
    def label(self) -> str:
        return f"N={self.depth}"

    @property
    def variant(self) -> str:
        return "fixed depth"

    def columns(self) -> dict:
        return {"depth": self.depth}

    @property
    def truncation_depth(self) -> int:
        return self.depth

    def survival(self, albedo, deterministic_throughput, length=512):
        p = np.ones(length)
        p[self.depth:] = 0.0
        return p
