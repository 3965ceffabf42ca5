"""Russian roulette with a constant termination probability q (unbiased).

The lecture's rule: w_0 = 1, w_k = w_{k-1} for k <= N0, then w_k = w_{k-1} / (1 - q)
if u > q, else stop.  So r_k = 1 for k < N0 and 1 - q from N0 on.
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

__all__ = ["RouletteParams", "RussianRoulette", "RouletteConfig", "POLICY"]


class RouletteParams(NamedTuple):
    q: jax.Array  # float32 []: termination probability
    start_depth: jax.Array  # int32 []: N0, bounces before the first decision


def _factor(params: RouletteParams, v: base.Vertex):
    return jnp.where(v.depth < params.start_depth, 1.0, 1.0 - params.q).astype(
        jnp.float32
    )


def _describe(params: RouletteParams) -> str:
    return f"RussianRoulette(q={float(params.q):g}, start={int(params.start_depth)})"


POLICY = base.TerminationPolicy("roulette", _factor, 1.0, _describe)

#: q in (0, 1), checked in float32, the precision the estimator runs in
Q = schema.Number(0.0, 1.0, open_low=True, open_high=True)


def _check_open_unit(value, name: str) -> None:
    arr = base.concrete(value)
    if arr is None:
        return
    f32 = np.float32(arr) if np.isfinite(arr) else np.float32(np.nan)
    if arr.dtype == bool or not (0.0 < f32 < 1.0):
        rounded = ""
        if arr.dtype != bool and np.isfinite(arr) and 0.0 < arr < 1.0:
            rounded = f" (in float32, the precision of the walk, it is {float(f32):g})"
        raise ValueError(f"{name} must lie in (0, 1), got {value!r}{rounded}")


def RussianRoulette(q, start_depth=0) -> base.Termination:  # noqa: N802
    """Constant-q roulette after ``start_depth`` deterministic bounces (unbiased).

    Args:
        q: termination probability in (0, 1); survivors are weighted by 1/(1 - q).
        start_depth: N0 >= 0 bounces before the first roulette decision.
    """
    _check_open_unit(q, "q")
    _check(DEPTH, start_depth, "start_depth")
    params = RouletteParams(
        base.param(q, np.float32), base.param(start_depth, np.int32)
    )
    return base.bind(POLICY, params)


@dataclass(frozen=True)
class RouletteConfig(base.PolicyConfig):
    name = "roulette"
    summary = "constant termination probability q after N0 bounces (unbiased)"
    swept = "q"
    COLUMNS = ("q", "depth")

    q: float = schema.setting(Q, "termination probability; survivors weigh 1/(1 - q)")
    start_depth: int = schema.setting(
        DEPTH, "N0: deterministic bounces before roulette", default=0
    )

    def __post_init__(self):
        _check_open_unit(self.q, "q")

    def build(self) -> base.Termination:
        return RussianRoulette(self.q, self.start_depth)

    @property
    def label(self) -> str:
        start = f" N0={self.start_depth}" if self.start_depth else ""
        return f"q={self.q:g}{start}"

    @property
    def variant(self) -> str:
        return f"roulette N0={self.start_depth}"

    def columns(self) -> dict:
        return {"q": self.q, "depth": self.start_depth}

    def survival(self, albedo, deterministic_throughput, length=512):
        p = np.ones(length)
        p[self.start_depth:] = 1.0 - self.q
        return p
