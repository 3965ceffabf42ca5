"""A learned cache of what lies beyond a vertex: per-cell statistics on a grid.

The adjoint-driven policies (:mod:`mcrender.termination.ears`: ADRRS and EARS) need,
at a vertex x of a walk, estimates of what the walk would still gather if it went on.
:class:`Cache` holds them as *sums* over a uniform grid of cells laid over the
scene's bounding box (R^3 cells, optionally times D depth bins), in float32 arrays:
a pytree, passed as the policy's traced params, so a cache trained again with the
same shape reuses the compiled program.

What a cell records.  At a vertex x_k where a training walk goes on (continuation
weight w_k = 1/r_k), let T_k = Y(β_k ρ(x_k)) w_k be the luminance of the weight the
continuation carries (β_k the path throughput, ρ the albedo: the throughput a policy
is shown, times the decision's weight), S_k the luminance of everything the walk
scores after the decision (the NEE term of x_k, the emission found at x_{k+1}, ...)
and c_k the rays it traces after the decision.  The cell of x_k adds

    n += 1,   s1 += F,   s2 += F²,   sc += c_k,        F = S_k / T_k,

so s1/n estimates the mean radiance beyond the vertex per unit of throughput (for
cosine sampling exactly the expected reflected radiance divided by ρ; the "adjoint"
estimate of Vorba & Křivánek 2016), s2/n its second moment and sc/n the mean cost of
a continuation (the quantities of Rath et al. 2022).  Only walks that go on are
recorded: their futures are samples of the continuation (the coin is independent of
them), so s1/n is unbiased for the mean whatever the training policy was.

Beside the cells the cache holds the *query-level* normalisation, per query (the
pixel of an image, as the papers have it; the one query of a sphere row): the mean
I_q, the per-sample variance V_q and the mean cost C_q (rays per sample) of the
query's estimate, read at a vertex through its ``query`` (:class:`~.base.Vertex`).
The training (:mod:`.training`) fills them robustly (shrunk towards the image-wide
relative variance where a pixel has few samples); beside them it keeps the
image-wide scalars I, V, C, which a query outside the arrays (or one the training
left at 0) falls back to.  ``per_query = False`` (:func:`with_query_stats`) keeps
one entry: every query reads the image-wide values (the earlier behaviour).

Robustness.  :func:`accumulate` winsorises each new record F at ``outlier`` times
the provisional mean of its cell (the cell's previous sums plus the new batch, after
a global clamp at the batch's ``quantile``): one firefly cannot dominate a cell's
second moment.  Sums over iterations are merged by adding them (statistics weighted
by their sample counts).

An empty cache (:func:`empty`) has n = 0 everywhere, I = V = C = 0 and one query: the
policies
then fall back to classic throughput roulette (see :mod:`.ears`).

References:
    J. Vorba, J. Křivánek. Adjoint-Driven Russian Roulette and Splitting in Light
    Transport Simulation. ACM TOG 35(4) (SIGGRAPH), 2016.
    A. Rath, P. Grittmann, S. Herholz, P. Weier, P. Slusallek. EARS: Efficiency-Aware
    Russian Roulette and Splitting. ACM TOG 41(4) (SIGGRAPH), 2022.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender.scenes.analytic import SphereScene
from mcrender.scenes.triangles import TriangleScene

__all__ = [
    "Cache",
    "CellStats",
    "MAX_CELLS",
    "empty",
    "scene_bounds",
    "cell_index",
    "lookup",
    "accumulate",
    "with_query_stats",
    "query_stats",
    "is_trained",
    "summary",
]

#: The most cells (R^3 D) a cache may have: 4 float32 arrays of 4 MiB each.
MAX_CELLS = 1 << 20


class Cache(NamedTuple):
    """Per-cell sums over a grid of the scene's bounding box (see the module doc).

    The grid's shape [D, R, R, R] is static (it is the arrays' shape); every value
    is traced.
    """

    lo: jax.Array  # [3] the box's low corner
    scale: jax.Array  # [3] R / extent: cells per unit length along each axis
    count: jax.Array  # [D, R, R, R] records n
    sum_value: jax.Array  # [D, R, R, R] Σ F
    sum_square: jax.Array  # [D, R, R, R] Σ F²
    sum_cost: jax.Array  # [D, R, R, R] Σ c (rays beyond the vertex)
    query_mean: jax.Array  # [] I, luminance (0: untrained), image-wide
    query_variance: jax.Array  # [] V, per-sample variance of the estimate
    query_cost: jax.Array  # [] C, rays per sample
    pixel_mean: jax.Array  # [Q] I_q of each query (0: use I)
    pixel_variance: jax.Array  # [Q] V_q
    pixel_cost: jax.Array  # [Q] C_q
    min_count: jax.Array  # [] a cell with fewer records counts as empty
    train_seconds: jax.Array  # [] wall time of the training that filled it


class CellStats(NamedTuple):
    """What :func:`lookup` reads at a vertex."""

    known: jax.Array  # bool []: the cell has >= min_count records and I, V, C > 0
    mean: jax.Array  # [] s1/n: mean radiance beyond, per unit throughput
    second: jax.Array  # [] s2/n
    cost: jax.Array  # [] sc/n: rays per continuation


def scene_bounds(scene) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the scene's bounding box, padded by 1e-3 of its extent (host)."""
    if isinstance(scene, SphereScene):
        c = np.asarray(scene.center, np.float64)
        r = float(scene.radius)
        lo, hi = c - r, c + r
    elif isinstance(scene, TriangleScene):
        v0 = np.asarray(scene.v0, np.float64)
        pts = np.concatenate(
            [v0, v0 + np.asarray(scene.e1), v0 + np.asarray(scene.e2)], axis=0
        )
        lo, hi = pts.min(0), pts.max(0)
    else:
        raise TypeError(f"no bounding box for scene type {type(scene).__name__}")
    pad = 1e-3 * max(float(np.max(hi - lo)), 1e-6)
    return lo - pad, hi + pad


def empty(scene_or_bounds, resolution: int = 8, depth_bins: int = 1,
          min_count: int = 4) -> Cache:  # fmt: skip
    """A cache with no record: the policies behave as throughput roulette.

    Args:
        scene_or_bounds: a scene (its :func:`scene_bounds`) or a (lo, hi) pair.
        resolution: R cells along each axis.
        depth_bins: D bins of the vertex depth (the last gathers every deeper one).
        min_count: records a cell needs before the policies trust it.
    """
    if isinstance(scene_or_bounds, SphereScene | TriangleScene):
        lo, hi = scene_bounds(scene_or_bounds)
    else:
        lo, hi = (np.asarray(x, np.float64) for x in scene_or_bounds)
    resolution, depth_bins = int(resolution), int(depth_bins)
    if resolution < 1 or depth_bins < 1 or resolution**3 * depth_bins > MAX_CELLS:
        raise ValueError(
            f"a cache has 1 to {MAX_CELLS} cells, got resolution {resolution} and "
            f"{depth_bins} depth bins"
        )
    extent = np.maximum(hi - lo, 1e-6)
    zeros = jnp.zeros((depth_bins, resolution, resolution, resolution), jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    return Cache(
        lo=jnp.asarray(lo, jnp.float32),
        scale=jnp.asarray(resolution / extent, jnp.float32),
        count=zeros,
        sum_value=zeros,
        sum_square=zeros,
        sum_cost=zeros,
        query_mean=zero,
        query_variance=zero,
        query_cost=zero,
        pixel_mean=zero[None],
        pixel_variance=zero[None],
        pixel_cost=zero[None],
        min_count=jnp.asarray(float(min_count), jnp.float32),
        train_seconds=zero,
    )


def cell_index(cache: Cache, point, depth):
    """The flat index of the cell of ``point`` at ``depth`` (int32 [])."""
    d, r = cache.count.shape[0], cache.count.shape[1]
    ijk = jnp.floor((jnp.asarray(point, jnp.float32) - cache.lo) * cache.scale)
    ijk = jnp.clip(ijk, 0, r - 1).astype(jnp.int32)
    b = jnp.clip(jnp.asarray(depth, jnp.int32), 0, d - 1)
    return ((b * r + ijk[0]) * r + ijk[1]) * r + ijk[2]


def is_trained(cache: Cache):
    """bool []: the query statistics are set (I, V, C > 0)."""
    return (
        (cache.query_mean > 0.0)
        & (cache.query_variance > 0.0)
        & (cache.query_cost > 0.0)
    )


def lookup(cache: Cache, point, depth) -> CellStats:
    """The statistics of the cell of ``point`` at ``depth``."""
    i = cell_index(cache, point, depth)
    n = cache.count.reshape(-1)[i]
    safe = jnp.maximum(n, 1.0)
    cost = cache.sum_cost.reshape(-1)[i] / safe
    known = (n >= jnp.maximum(cache.min_count, 1.0)) & (cost > 0.0) & is_trained(cache)
    return CellStats(
        known=known,
        mean=cache.sum_value.reshape(-1)[i] / safe,
        second=cache.sum_square.reshape(-1)[i] / safe,
        cost=cost,
    )


@jax.jit
def accumulate(cache: Cache, cell, value, cost, valid, outlier=20.0, quantile=0.999):
    """Add records (cell [M] int32, F [M], c [M], valid [M] bool) to the sums.

    Scatter-adds in float32; each F is first clamped at the batch's ``quantile`` of
    the valid F, then at ``outlier`` times its cell's provisional mean (previous sums
    and this batch): a winsorised estimate, robust to fireflies.
    """
    cell = jnp.where(valid, cell, 0)
    w = valid.astype(jnp.float32)
    value = jnp.where(valid, value, 0.0)
    top = jnp.nanquantile(jnp.where(valid, value, jnp.nan), quantile)
    top = jnp.where(jnp.isfinite(top), top, jnp.inf)
    value = jnp.minimum(value, top)
    count = cache.count.reshape(-1).at[cell].add(w)
    first = cache.sum_value.reshape(-1).at[cell].add(w * value)
    provisional = first / jnp.maximum(count, 1.0)
    value = jnp.minimum(value, outlier * provisional[cell])
    shape = cache.count.shape

    def add(total, x):
        return total.reshape(-1).at[cell].add(w * x).reshape(shape)

    return cache._replace(
        count=count.reshape(shape),
        sum_value=add(cache.sum_value, value),
        sum_square=add(cache.sum_square, value * value),
        sum_cost=add(cache.sum_cost, cost),
    )


def with_query_stats(cache: Cache, mean, variance, cost, per_query=None) -> Cache:
    """The cache with the image-wide I, V, C replaced, and the per-query arrays:
    ``per_query = (I_q, V_q, C_q)`` ([Q] each), or None for one entry (every query
    reads I, V, C)."""
    f = jnp.float32
    if per_query is None:
        per_query = (np.zeros(1),) * 3
    pm, pv, pc = (jnp.asarray(x, f).reshape(-1) for x in per_query)
    if not pm.shape == pv.shape == pc.shape:
        raise ValueError("the per-query arrays must have one shape")
    return cache._replace(
        query_mean=jnp.asarray(mean, f),
        query_variance=jnp.asarray(variance, f),
        query_cost=jnp.asarray(cost, f),
        pixel_mean=pm,
        pixel_variance=pv,
        pixel_cost=pc,
    )


def query_stats(cache: Cache, query):
    """(I_q, V_q, C_q) of ``query`` (uint32 []), each the image-wide value where the
    query is outside the arrays or its entry is not positive."""
    q = jnp.asarray(query).astype(jnp.int32)
    inside = (q >= 0) & (q < cache.pixel_mean.shape[0])
    i = jnp.clip(q, 0, cache.pixel_mean.shape[0] - 1)

    def pick(per, whole):
        value = per[i]
        return jnp.where(inside & (value > 0.0), value, whole)

    return (
        pick(cache.pixel_mean, cache.query_mean),
        pick(cache.pixel_variance, cache.query_variance),
        pick(cache.pixel_cost, cache.query_cost),
    )


def summary(cache: Cache) -> dict:
    """Host-side figures of a cache (for reports and ``describe``)."""
    count = np.asarray(cache.count)
    filled = count >= max(float(cache.min_count), 1.0)
    return {
        "cells": int(count.size),
        "resolution": int(count.shape[1]),
        "depth_bins": int(count.shape[0]),
        "filled_cells": int(filled.sum()),
        "records": int(count.sum()),
        "query_mean": float(cache.query_mean),
        "query_variance": float(cache.query_variance),
        "query_cost": float(cache.query_cost),
        "queries": int(cache.pixel_mean.shape[0]),
        "train_seconds": float(cache.train_seconds),
    }
