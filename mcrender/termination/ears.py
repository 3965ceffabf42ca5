"""Adjoint-driven roulette and splitting: ``adrrs`` (Vorba & Křivánek 2016) and
``ears`` (Rath et al. 2022), steered by a learned cache (:mod:`.cache`).

Both decide the factor r at a vertex x of throughput T (the luminance of the weight
a continuation carries before the decision, throughput × albedo) from the cell of x:
M1 = the mean radiance beyond x per unit throughput, M2 its second moment, c the mean
rays of a continuation, and the mean I, variance V and cost C of the estimate of the
vertex's own query (its pixel, ``Vertex.query``; learned per pixel by the training,
with the image-wide values as fallback: :mod:`.cache`), as in both papers.

ADRRS (weight window).  The ratio of the path's expected contribution to the
pixel's estimate, t = T M1 / I, is 1 on average at the first vertex.  With a window
[l, u] = [2/(1+s), 2s/(1+s)] of width ratio s (``window``, the paper's default 5)
around 1: r = t outside the window (roulette below it, splitting above it: the
survivors, resp. the continuations, then carry ratio 1, the window's centre, as in
the weight windows of particle transport), r = 1 inside.

EARS (efficiency).  Let the estimate be X = A + T F_r with F_r the future of the
vertex under a factor r (expected cost r c) and A the rest (variance ≈ V, cost ≈ C).
Approximating the variance added by the vertex by T² M2 / r (exact for roulette,
r <= 1: E[(D F)²] = M2/r; an upper bound for splitting, whose pair terms it drops,
as the paper does), the efficiency 1/((V + T² M2/r)(C + r c)) is largest at

    r* = T sqrt(M2 C / (V c)) = (T / I) sqrt(M2 / (V_rel c / C)),   V_rel = V / I²,

the paper's form with relative variance and the cost of a continuation relative to
the whole sample's.  Outliers: the cell statistics are winsorised (:mod:`.cache`)
and V is a clamped, robust estimate (:mod:`.training`).  r is clamped to
[r_min, r_max].

What it learns on the sphere scenes.  Every vertex of a sphere is alike, so with one
depth bin the cells agree (up to noise) and r_k = K T_k with the same K everywhere;
with cosine sampling T_{k+1} = ρ T_k / r_k, so r_{k+1} = K ρ T_k / r_k = ρ for every
k >= 1 where r_0 is not clamped: after the first vertex EARS is constant roulette
with survival ρ (the throughput stays at T_1 = ρ/K: a weight window), and the first
vertex is split or rouletted by r_0 = K ρ.  The efficiency-optimal constant
q* of the variance-vs-q study differs (see ``tests/unit/test_ears.py`` and the
report): EARS's variance model is local (one vertex, the rest fixed), the
constant-q optimum is global (the same q at every depth).

Without training.  ``build()`` gives the policy with an empty cache: every cell
counts as unknown (fewer than ``min_count`` records, or I, V, C unset), where both
policies are classic throughput roulette, r = min(max_c β_c, 0.95), as
:mod:`.throughput` (start depth 0).  So every code path works untrained.
:meth:`LearnedConfig.trained` trains a cache first (:func:`.training.train`) and
binds it.  Any cache keeps r in [r_min, r_max] (r_min > 0) or the fallback's r > 0
where the throughput is, so the policies are unbiased whatever was learned
(E[count · weight] = 1).

Config keys (both): ``resolution`` (R), ``depth_bins`` (D), ``train_iterations``,
``train_samples`` (walks per pass, over all queries), ``train_vertices`` (vertices
recorded per walk), ``min_count``, ``r_min``, ``r_max``, ``per_pixel`` (false: one
image-wide I, V, C, the earlier normalisation); ``window`` (ADRRS).
A policy with r_max > 1 may split: only the path estimator (its branch stack)
takes it.

References:
    J. Vorba, J. Křivánek. Adjoint-Driven Russian Roulette and Splitting in Light
    Transport Simulation. ACM TOG 35(4) (SIGGRAPH), 2016.
    A. Rath, P. Grittmann, S. Herholz, P. Weier, P. Slusallek. EARS: Efficiency-Aware
    Russian Roulette and Splitting. ACM TOG 41(4) (SIGGRAPH), 2022.
    T. E. Booth. A weight window/importance generator for Monte Carlo streaming
    problems. LA-9835-MS, 1983 (weight windows).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from mcrender import schema
from mcrender.termination import base, training
from mcrender.termination import cache as cache_lib
from mcrender.termination.split import R_MAX
from mcrender.types import luminance

__all__ = [
    "FALLBACK_SURVIVAL",
    "EarsParams",
    "AdrrsParams",
    "ears_factor",
    "adrrs_factor",
    "EARS",
    "ADRRS",
    "LearnedConfig",
    "EarsConfig",
    "AdrrsConfig",
    "walk_options",
]

#: the fallback's cap on the survival probability (throughput roulette)
FALLBACK_SURVIVAL = 0.95


class EarsParams(NamedTuple):
    cache: cache_lib.Cache
    r_min: jax.Array  # float32 []
    r_max: jax.Array  # float32 []


class AdrrsParams(NamedTuple):
    cache: cache_lib.Cache
    r_min: jax.Array  # float32 []
    r_max: jax.Array  # float32 []
    window: jax.Array  # float32 [] s: the window's upper / lower bound


def _fallback(v: base.Vertex):
    return jnp.minimum(jnp.max(v.throughput, axis=-1), FALLBACK_SURVIVAL)


def _throughput(v: base.Vertex):
    return jnp.maximum(luminance(v.throughput), 0.0)


def ears_factor(params: EarsParams, v: base.Vertex):
    """r = clamp(T sqrt(M2 C / (V c)), r_min, r_max) where the cell is known (V, C:
    the vertex's query's)."""
    cache = params.cache
    cell = cache_lib.lookup(cache, v.point, v.depth)
    _, variance, cost = cache_lib.query_stats(cache, v.query)
    scale = cost / jnp.maximum(variance * cell.cost, 1e-30)
    r = _throughput(v) * jnp.sqrt(jnp.maximum(cell.second, 0.0) * scale)
    r = jnp.clip(r, params.r_min, params.r_max)
    return jnp.where(cell.known, r, _fallback(v)).astype(jnp.float32)


def adrrs_factor(params: AdrrsParams, v: base.Vertex):
    """r = t = T M1 / I outside the window [2/(1+s), 2s/(1+s)], else 1; clamped (I:
    the vertex's query's)."""
    cache = params.cache
    cell = cache_lib.lookup(cache, v.point, v.depth)
    mean, _, _ = cache_lib.query_stats(cache, v.query)
    ratio = _throughput(v) * cell.mean / jnp.maximum(mean, 1e-30)
    lower = 2.0 / (1.0 + params.window)
    upper = params.window * lower
    r = jnp.where((ratio < lower) | (ratio > upper), ratio, 1.0)
    r = jnp.clip(r, params.r_min, params.r_max)
    return jnp.where(cell.known, r, _fallback(v)).astype(jnp.float32)


def _describe(name):
    def describe(params) -> str:
        s = cache_lib.summary(params.cache)
        extra = (
            f", window={float(params.window):g}" if hasattr(params, "window") else ""
        )
        return (
            f"{name}(cells={s['resolution']}^3x{s['depth_bins']}, "
            f"filled={s['filled_cells']}, records={s['records']}, "
            f"r in [{float(params.r_min):g}, {float(params.r_max):g}]{extra}, "
            f"trained {s['train_seconds']:.3g} s)"
        )

    return describe


_DESCRIBE = {"ears": _describe("EARS"), "adrrs": _describe("ADRRS")}


def _policy(name, factor, r_max) -> base.TerminationPolicy:
    """The static policy (equal for equal settings: one compiled program)."""
    top = float(r_max)
    return base.TerminationPolicy(
        name, factor, top if top > 1.0 else 1.0, _DESCRIBE[name]
    )


def _check_range(r_min, r_max) -> None:
    lo, hi = (base.concrete(x) for x in (r_min, r_max))
    if lo is None or hi is None:
        raise ValueError("r_min and r_max are static (they bound the branch stack)")
    if not (0.0 < float(lo) <= 1.0 <= float(hi) <= R_MAX):
        raise ValueError(
            f"need 0 < r_min <= 1 <= r_max <= {R_MAX:g}, got {float(lo):g}, "
            f"{float(hi):g}"
        )


def EARS(cache: cache_lib.Cache, r_min=0.05, r_max=R_MAX) -> base.Termination:  # noqa: N802
    """The EARS policy with a cache (:func:`cache.empty` for an untrained one)."""
    _check_range(r_min, r_max)
    params = EarsParams(cache, jnp.float32(r_min), jnp.float32(r_max))
    return base.bind(_policy("ears", ears_factor, r_max), params)


def ADRRS(cache: cache_lib.Cache, r_min=0.05, r_max=R_MAX, window=5.0  # noqa: N802
          ) -> base.Termination:  # fmt: skip
    """The ADRRS weight-window policy with a cache."""
    _check_range(r_min, r_max)
    if not float(window) >= 1.0:
        raise ValueError(f"window must be >= 1, got {window!r}")
    params = AdrrsParams(
        cache, jnp.float32(r_min), jnp.float32(r_max), jnp.float32(window)
    )
    return base.bind(_policy("adrrs", adrrs_factor, r_max), params)


def walk_options(estimator_settings, vertices: int) -> training.WalkOptions:
    """The recording walk's options from the estimator's settings (duck-typed: a
    ``PathConfig`` or anything with its attributes; defaults where absent)."""
    get = getattr
    return training.WalkOptions(
        nee=bool(get(estimator_settings, "nee", True)),
        direction_sampling=str(
            get(estimator_settings, "direction_sampling", "cosine")
        ),  # fmt: skip
        light_selection=str(get(estimator_settings, "light_selection", "power")),
        vertices=int(vertices),
    )


RESOLUTION = schema.Integer(1, 64)
DEPTH_BINS = schema.Integer(1, 16)
ITERATIONS = schema.Integer(1, 64)
SAMPLES = schema.Integer(2, 1 << 24)
VERTICES = schema.Integer(1, 64)
COUNT = schema.Integer(1, 1 << 20)
R_LOW = schema.Number(0.0, 1.0, open_low=True)
R_HIGH = schema.Number(1.0, R_MAX)


@dataclass(frozen=True)
class LearnedConfig(base.PolicyConfig):
    """Settings shared by the cache-driven policies, and their training."""

    COLUMNS: ClassVar[tuple[str, ...]] = (
        "resolution", "depth_bins", "train_iterations", "train_samples", "r_min",
        "r_max",
    )  # fmt: skip

    resolution: int = schema.setting(
        RESOLUTION, "cache cells along each axis of the scene's box", default=8
    )
    depth_bins: int = schema.setting(
        DEPTH_BINS, "cache bins of the vertex depth (the last gathers the deeper)",
        default=1,
    )  # fmt: skip
    train_iterations: int = schema.setting(
        ITERATIONS, "training passes before the run", default=4
    )
    train_samples: int = schema.setting(
        SAMPLES, "walks per training pass, over all the queries", default=1 << 16
    )
    train_vertices: int = schema.setting(
        VERTICES, "vertices recorded per training walk", default=8
    )
    min_count: int = schema.setting(
        COUNT, "records a cell needs before it is trusted", default=4
    )
    r_min: float = schema.setting(R_LOW, "smallest factor (roulette)", default=0.05)
    r_max: float = schema.setting(
        R_HIGH, "largest factor (splitting; 1: roulette only)", default=R_MAX
    )
    per_pixel: bool = schema.setting(
        schema.Boolean(),
        "normalise by each pixel's (query's) estimate; false: one image-wide value",
        default=True,
    )  # fmt: skip

    def __post_init__(self):
        if self.resolution**3 * self.depth_bins > cache_lib.MAX_CELLS:
            raise schema.SettingError(
                "resolution", f"resolution^3 x depth_bins exceeds {cache_lib.MAX_CELLS}"
            )

    @abc.abstractmethod
    def _bind(self, cache: cache_lib.Cache) -> base.Termination:
        """The policy with ``cache``."""

    def empty_cache(self, scene=None) -> cache_lib.Cache:
        """An empty cache over ``scene``'s box (the unit cube without a scene)."""
        bounds = (
            cache_lib.scene_bounds(scene) if scene is not None
            else ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
        )  # fmt: skip
        return cache_lib.empty(
            tuple(bounds), self.resolution, self.depth_bins, self.min_count
        )

    def build(self, scene=None) -> base.Termination:
        """The policy with an empty cache: throughput roulette until trained."""
        return self._bind(self.empty_cache(scene))

    def bind(self, cache: cache_lib.Cache) -> base.Termination:
        """The policy with a given cache."""
        return self._bind(cache)

    def train(self, estimator_settings, scene, rays, seed: int, on_progress=None,
              leak_addresses: bool = False) -> training.TrainResult:  # fmt: skip
        """Train a cache for these settings (:func:`.training.train`)."""
        return training.train(
            self._bind, scene, rays, int(seed),
            resolution=self.resolution, depth_bins=self.depth_bins,
            iterations=self.train_iterations, samples=self.train_samples,
            options=walk_options(estimator_settings, self.train_vertices),
            min_count=self.min_count, leak_addresses=leak_addresses,
            per_query=self.per_pixel, on_progress=on_progress,
        )  # fmt: skip

    def trained(
        self, estimator_settings, scene, rays, seed: int, record_depth: int = 8,
        on_progress=None,
    ) -> base.Termination:  # fmt: skip
        """The policy bound to a cache trained on ``scene`` for the query ``rays``
        (a :class:`~mcrender.types.Ray` or the image's
        :class:`~mcrender.scenes.camera.Camera`) at training addresses derived from
        the run's ``seed`` (disjoint from the run's).  ``record_depth`` (the run's)
        does not change the training, which records ``train_vertices`` vertices per
        walk; the training time is ``termination.params.cache.train_seconds``."""
        del record_depth
        result = self.train(estimator_settings, scene, rays, seed, on_progress)
        return self._bind(result.cache)

    def describe(self) -> str:
        return base.describe(self.build())

    @property
    def label(self) -> str:
        return (
            f"{self.name} {self.resolution}^3x{self.depth_bins} "
            f"r=[{self.r_min:g},{self.r_max:g}]"
        ) + ("" if self.per_pixel else " image-norm")

    @property
    def variant(self) -> str:
        return self.name

    def columns(self) -> dict:
        return {k: getattr(self, k) for k in LearnedConfig.COLUMNS}


@dataclass(frozen=True)
class EarsConfig(LearnedConfig):
    name = "ears"
    summary = (
        "EARS (Rath et al. 2022): r = T sqrt(M2 C / (V c)) from a learned cache, "
        "clamped to [r_min, r_max]; throughput roulette until trained"
    )

    def _bind(self, cache):
        return EARS(cache, self.r_min, self.r_max)


@dataclass(frozen=True)
class AdrrsConfig(LearnedConfig):
    name = "adrrs"
    summary = (
        "ADRRS (Vorba & Krivanek 2016): weight window of width s around the ratio "
        "of expected contribution to the estimate; throughput roulette until trained"
    )
    COLUMNS: ClassVar[tuple[str, ...]] = LearnedConfig.COLUMNS + ("window",)

    window: float = schema.setting(
        schema.Number(1.0, 1e3), "weight window width s (upper / lower bound)",
        default=5.0,
    )  # fmt: skip

    def _bind(self, cache):
        return ADRRS(cache, self.r_min, self.r_max, self.window)

    @property
    def label(self) -> str:
        return super().label + f" s={self.window:g}"

    def columns(self) -> dict:
        return {**super().columns(), "window": self.window}
