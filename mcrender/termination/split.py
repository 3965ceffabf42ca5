"""Splitting with a factor fixed by the depth: ``split`` (constant) and ``per-depth``.

A factor r_k >= 0 at vertex k (the decision whether to compute term k + 1,
:mod:`mcrender.termination.base`): r < 1 is roulette (go on with probability r,
weight 1/r), r > 1 splitting (floor(r) or floor(r) + 1 continuations, E = r, each
weighted 1/r).  Both policies here depend on the depth only, so in the sphere scenes
their moments have closed forms (:func:`mcrender.scenes.analytic.estimator_moments`).

* ``split``: r_k = 1 for k < N0 (``start_depth``), r (``factor``) from N0 on, and 0 from
  ``max_depth`` on when it is given (> 0: a truncation, biased like FixedDepth).  With
  r < 1 and no max_depth it is roulette with q = 1 - r (the same bits as
  ``RussianRoulette(1 - r, N0)`` wherever 1 - (1 - r) == r in float32).
* ``per-depth``: r_k = factors[min(k, K - 1)]: a table r_0 … r_{K-1} whose last entry
  repeats at every deeper vertex: the oracle baseline (e.g. split the first bounce
  into 4, then roulette with 0.6: ``factors = "4, 1, 0.6"``).

Where the cost is finite.  A walk's continuations form a branching process: in a
closed scene (every continuation finds a surface, as in the spheres) the expected
number of vertices at depth k is N_k = r_0 r_1 … r_{k-1}, so the expected cost
Σ_k N_k is finite iff the factor that repeats for ever (the *tail* factor) is < 1.
(Where a continuation escapes with probability 1 - h, N_k ~ (h r)^k: finite iff
h r < 1.)
A constant factor r >= 1 from N0 on therefore never ends a walk in a closed scene:
``split`` refuses it unless ``max_depth`` bounds the walk, and ``per-depth`` refuses a
last factor >= 1.  Both refuse settings whose expected cost in a closed scene (an
upper bound of the cost in any scene) exceeds ``MAX_EXPECTED_VERTICES`` vertices per
sample.  The factor itself lies in (0, R_MAX].

Config keys: ``factor``, ``start_depth``, ``max_depth`` (``split``); ``factors``
(``per-depth``): a number (a table of one factor), a string of comma-separated numbers
(``"4, 1, 0.6"``; the command line's ``--factors 4,1,0.6``) or, in a TOML config, a
list inside the sweep list (``factors = [[4, 1, 0.6]]``: a plain list is a sweep over
one-factor tables, as every list in an ``[[estimators]]`` entry is).

References:
    J. Arvo, D. Kirk. Particle Transport and Image Synthesis. SIGGRAPH 1990.
    T. E. Harris. The Theory of Branching Processes. Springer 1963 (mean growth r^k).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import schema
from mcrender.termination import base
from mcrender.termination.fixed import DEPTH, _check

__all__ = [
    "R_MAX",
    "MAX_FACTORS",
    "MAX_EXPECTED_VERTICES",
    "SplitParams",
    "Split",
    "SplitConfig",
    "PerDepthParams",
    "PerDepth",
    "PerDepthConfig",
    "Factors",
    "expected_vertices",
]

#: The largest split factor: at most ceil(R_MAX) = 8 continuations at one vertex.
R_MAX = 8.0
#: The most entries of a per-depth table.
MAX_FACTORS = 64
#: The most expected vertices per sample a setting may cost in a closed scene.
MAX_EXPECTED_VERTICES = 2**16

FACTOR = schema.Number(0.0, R_MAX, open_low=True)


def expected_vertices(factors, tail: float | None = None) -> float:
    """Σ_k N_k, N_k = r_0 … r_{k-1}: the expected vertices of one sample in a closed
    scene for the factors r_0 … r_{K-1}, followed by ``tail`` for ever (None: the
    last factor repeats); inf where the tail factor is >= 1."""
    r = [float(x) for x in factors]
    tail = r[-1] if tail is None else float(tail)
    total, n = 0.0, 1.0
    for x in r:
        total += n
        n *= x
    if n == 0.0:
        return total
    if tail >= 1.0:
        return math.inf
    return total + n / (1.0 - tail)


def _policy(name, factor, describe, concrete_max):
    """The static policy: without a branch stack where every factor is <= 1."""
    max_factor = R_MAX if concrete_max is None or concrete_max > 1.0 else 1.0
    return base.TerminationPolicy(name, factor, max_factor, describe)


# --- split: a constant factor ---------------------------------------------------


class SplitParams(NamedTuple):
    factor: jax.Array  # float32 []: r from N0 on
    start_depth: jax.Array  # int32 []: N0
    max_depth: jax.Array  # int32 []: r = 0 from there on; 0: no bound


def _split_factor(params: SplitParams, v: base.Vertex):
    r = jnp.where(v.depth < params.start_depth, 1.0, params.factor)
    stop = (params.max_depth > 0) & (v.depth >= params.max_depth)
    return jnp.where(stop, 0.0, r).astype(jnp.float32)


def _split_describe(params: SplitParams) -> str:
    bound = int(params.max_depth)
    tail = f", max_depth={bound}" if bound else ""
    return (
        f"Split(factor={float(params.factor):g}, start={int(params.start_depth)}"
        f"{tail})"
    )


def _check_split(factor, start_depth, max_depth) -> None:
    """Refuse a setting whose walk never ends, or costs too much, in a closed scene."""
    r = float(factor)
    n0, bound = int(start_depth), int(max_depth)
    if r >= 1.0 and bound == 0:
        raise schema.SettingError(
            "factor",
            f"{r:g} >= 1 at every depth from start_depth on never ends a walk in a "
            "closed scene (expected vertices sum of r^k: infinite); give max_depth "
            "(a truncation, biased) or use termination = 'per-depth' with a last "
            "factor < 1",
        )
    if bound:
        table = [1.0] * min(n0, bound) + [r] * max(bound - n0, 0) + [0.0]
        cost = expected_vertices(table)
    else:
        cost = expected_vertices([1.0] * n0 + [r])
    if cost > MAX_EXPECTED_VERTICES:
        raise schema.SettingError(
            "factor",
            f"{r:g} up to max_depth {bound} costs {cost:.3g} expected vertices per "
            f"sample in a closed scene, more than {MAX_EXPECTED_VERTICES}: lower the "
            "factor or max_depth",
        )


def Split(factor, start_depth=0, max_depth=0) -> base.Termination:  # noqa: N802
    """Constant factor r from depth N0 on: roulette (r < 1) or splitting (r > 1).

    Args:
        factor: r in (0, R_MAX]; r >= 1 needs ``max_depth``.
        start_depth: N0 >= 0 deterministic bounces first (r_k = 1 for k < N0).
        max_depth: N > 0 stops every walk at depth N (terms L_0 … L_N only: biased);
            0 for no bound.

    Raises:
        ValueError: a value outside its domain, r >= 1 without max_depth, or an
            expected cost above MAX_EXPECTED_VERTICES in a closed scene.
    """
    _check_factor(factor, "factor")
    _check(DEPTH, start_depth, "start_depth")
    _check(DEPTH, max_depth, "max_depth")
    values = [base.concrete(x) for x in (factor, start_depth, max_depth)]
    if all(v is not None for v in values):
        _check_split(*values)
    params = SplitParams(
        jnp.asarray(factor, jnp.float32),
        jnp.asarray(start_depth, jnp.int32),
        jnp.asarray(max_depth, jnp.int32),
    )
    top = None if values[0] is None else float(np.float32(values[0]))
    return base.bind(_policy("split", _split_factor, _split_describe, top), params)


def _check_factor(value, name: str) -> None:
    arr = base.concrete(value)
    if arr is None:
        return
    f32 = np.float32(arr) if np.isfinite(arr) else np.float32(np.nan)
    if arr.dtype == bool or not (0.0 < f32 <= R_MAX):
        raise ValueError(f"{name} must lie in (0, {R_MAX:g}], got {value!r}")


@dataclass(frozen=True)
class SplitConfig(base.PolicyConfig):
    name = "split"
    summary = (
        "constant factor r after N0 bounces: roulette (r < 1) or splitting into "
        "floor(r) or floor(r)+1 continuations weighted 1/r (r >= 1 needs max_depth)"
    )
    swept = "factor"
    COLUMNS = ("factor", "depth", "max_depth")

    factor: float = schema.setting(
        FACTOR, "r: expected continuations per vertex from N0 on, each weighs 1/r"
    )
    start_depth: int = schema.setting(
        DEPTH, "N0: deterministic bounces before roulette", default=0
    )
    max_depth: int = schema.setting(
        DEPTH, "stop every walk at this depth (a truncation, biased); 0: none",
        default=0,
    )  # fmt: skip

    def __post_init__(self):
        _check_split(self.factor, self.start_depth, self.max_depth)

    def build(self) -> base.Termination:
        return Split(self.factor, self.start_depth, self.max_depth)

    @property
    def label(self) -> str:
        start = f" N0={self.start_depth}" if self.start_depth else ""
        bound = f" N={self.max_depth}" if self.max_depth else ""
        return f"r={self.factor:g}{start}{bound}"

    @property
    def variant(self) -> str:
        bound = f" N={self.max_depth}" if self.max_depth else ""
        return f"split N0={self.start_depth}{bound}"

    def columns(self) -> dict:
        return {
            "factor": self.factor,
            "depth": self.start_depth,
            "max_depth": self.max_depth or None,
        }

    @property
    def truncation_depth(self) -> int | None:
        return self.max_depth or None

    def survival(self, albedo, deterministic_throughput, length=512):
        """The factors r_k (> 1 where the walk splits); the last one repeats."""
        p = np.ones(max(length, self.max_depth + 1))
        p[self.start_depth:] = self.factor
        if self.max_depth:
            p[self.max_depth:] = 0.0
        return p


# --- per-depth: a table of factors ------------------------------------------------


@dataclass(frozen=True)
class Factors(schema.Domain):
    """A table of factors r_0 … r_{K-1} in (0, R_MAX], the last one < 1, as its
    canonical string ``"4.0,1.0,0.6"`` (hashable, and a config writes it back as a
    string that reads as the same table)."""

    def validate(self, value) -> str:
        if isinstance(value, str):
            parts = [p.strip() for p in value.split(",")]
            try:
                numbers = [float(p) for p in parts]
            except ValueError:
                raise ValueError(
                    f"must be numbers separated by commas, got {value!r}"
                ) from None
        elif isinstance(value, list | tuple):
            numbers = value
        else:
            numbers = [value]
        out = []
        for x in numbers:
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise ValueError(f"must be numbers, got {schema.kind_of(x)} {x!r}")
            out.append(float(x))
        if not 1 <= len(out) <= MAX_FACTORS:
            raise ValueError(f"must have 1 to {MAX_FACTORS} factors, got {len(out)}")
        for i, x in enumerate(out):
            if not (math.isfinite(x) and 0.0 < np.float32(x) <= R_MAX):
                raise ValueError(f"r_{i} must lie in (0, {R_MAX:g}], got {x:g}")
        if not np.float32(out[-1]) < 1.0:
            raise ValueError(
                f"the last factor repeats at every deeper vertex: {out[-1]:g} >= 1 "
                "never ends a walk in a closed scene (expected cost infinite); it "
                "must be < 1"
            )
        return ",".join(repr(x) for x in out)

    def describe(self) -> str:
        return (
            f"factors r_0,r_1,... in (0, {R_MAX:g}] separated by commas, the last "
            "(< 1) repeating"
        )


FACTORS = Factors()


def _table(factors) -> list[float]:
    return [float(x) for x in FACTORS.validate(factors).split(",")]


class PerDepthParams(NamedTuple):
    factors: jax.Array  # float32 [K]: r_k, the last repeating


def _table_factor(params: PerDepthParams, v: base.Vertex):
    last = params.factors.shape[-1] - 1
    return params.factors[jnp.minimum(v.depth, last)].astype(jnp.float32)


def _table_describe(params: PerDepthParams) -> str:
    return "PerDepth(" + ", ".join(f"{float(x):g}" for x in params.factors) + ")"


def _check_cost(table) -> None:
    cost = expected_vertices(table)
    if cost > MAX_EXPECTED_VERTICES:
        raise schema.SettingError(
            "factors",
            f"cost {cost:.3g} expected vertices per sample in a closed scene, more "
            f"than {MAX_EXPECTED_VERTICES}: lower the factors",
        )


def PerDepth(factors) -> base.Termination:  # noqa: N802
    """Factor r_k = factors[min(k, K - 1)] at vertex k (the oracle baseline).

    Args:
        factors: r_0 … r_{K-1} in (0, R_MAX], the last < 1 (a sequence, an array, or
            a string of comma-separated numbers).

    Raises:
        ValueError: a factor outside (0, R_MAX], a last factor >= 1, or an expected
            cost above MAX_EXPECTED_VERTICES in a closed scene.
    """
    if isinstance(factors, jax.core.Tracer):
        table = jnp.asarray(factors, jnp.float32).reshape(-1)
        top = None
    else:
        try:
            values = _table(
                factors if isinstance(factors, str) else np.asarray(factors).tolist()
            )
        except ValueError as err:
            raise ValueError(f"factors {err}") from None
        _check_cost(values)
        table = jnp.asarray(values, jnp.float32)
        top = float(np.max(np.asarray(values, np.float32)))
    policy = _policy("per-depth", _table_factor, _table_describe, top)
    return base.bind(policy, PerDepthParams(table))


@dataclass(frozen=True)
class PerDepthConfig(base.PolicyConfig):
    name = "per-depth"
    summary = (
        "a factor per depth r_0,r_1,... (the last, < 1, repeating): roulette where "
        "r < 1, splitting where r > 1 (the oracle baseline)"
    )
    COLUMNS = ("factors",)

    factors: str = schema.setting(
        FACTORS, "factors r_k, e.g. 4,1,0.6: split the first bounce into 4, then "
        "roulette with survival 0.6",
    )  # fmt: skip

    def __post_init__(self):
        _check_cost(self.table)

    @property
    def table(self) -> list[float]:
        return _table(self.factors)

    def build(self) -> base.Termination:
        return PerDepth(self.table)

    @property
    def label(self) -> str:
        return "r_k=" + ",".join(f"{x:g}" for x in self.table)

    @property
    def variant(self) -> str:
        return "per-depth"

    def columns(self) -> dict:
        return {"factors": ",".join(f"{x:g}" for x in self.table)}

    def survival(self, albedo, deterministic_throughput, length=512):
        """The factors r_k (> 1 where the walk splits); the last one repeats."""
        table = self.table
        p = np.full(max(length, len(table)), table[-1])
        p[: len(table)] = table
        return p
