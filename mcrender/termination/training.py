"""Training a learned cache: recording walks and the progressive schedule.

:func:`train` fills a :class:`~mcrender.termination.cache.Cache` in ``iterations``
passes of ``samples`` walks each (spread evenly over the queries: one query for the
sphere scenes, every pixel of a camera for images).  Pass i walks with the policy
built from the cache of passes 0 … i-1 (pass 0: the empty cache, under which the
adjoint-driven policies are classic throughput roulette), records at each of the
first ``vertices`` vertices of every walk (cell, radiance beyond the vertex per unit
throughput F, rays beyond c; :mod:`.cache`) and adds the records to the cache's
sums; the query statistics (I, V, C) are the count-weighted mean of the estimates of
every pass, and V and C those of the pass of best measured efficiency 1/(V C), both
image-wide and per query (each pixel's, shrunk towards the image-wide relative
values where it has few samples: :func:`_per_query`).
(Not the last pass's: the training walks do not split, so under a policy that
would split their variance overstates the render's, and feeding it back lowers r,
which raises the variance again: a runaway, measured on the skylight room with a
4 x 4 image, V 1.1 -> 47 and rays 4.3 -> 1.2 per sample in six passes.)

The recording walk (:func:`record`) mirrors the path estimator
(:mod:`mcrender.estimators.path`, which this floor may not import) for cosine or
uniform direction sampling, with or without next-event estimation (one shadow ray,
light picked by ``light_selection``; MIS off), and reads its uniforms from the same
stream slots: the direction from ``uniforms(key, k + 1, 0)[:2]``, the decision from
``[2]``, NEE from ``uniforms(key, k + 1, 1)``, the pixel offset from
``uniforms(key, 0, 0)`` (as :func:`mcrender.estimators.camera.through_camera`).  The
policy's factor is cut to min(r, 1) while training (roulette only, no branch stack;
the recorded futures are then those of a walk that does not split, which changes
their second moments a little, never the means) and a walk stops after
``max_steps`` vertices (training only: a render is never truncated by this).  The
cache only steers the factor, which stays > 0, so whatever the training walk differs
in, the render it steers stays unbiased.

Addresses.  Pass i uses the seed word ``training_seed(seed, i)``, a hash of (seed,
a tag, i): a stream as independent of the render's (seed word ``seed``) as another
seed's, so the cache never holds the render's own samples.  ``leak_addresses=True``
uses the render's addresses instead (seed word ``seed``, samples i·n …): only for the
negative control, whose cache is then correlated with the samples it steers.

References:
    A. Rath et al. EARS: Efficiency-Aware Russian Roulette and Splitting. SIGGRAPH
    2022 (the progressive training schedule, §5).
    J. Vorba, J. Křivánek. Adjoint-Driven Russian Roulette and Splitting. SIGGRAPH
    2016.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender.geometry import dot, to_world
from mcrender.sampling import streams, warps
from mcrender.scenes import base as scene_base
from mcrender.scenes import camera as camera_lib
from mcrender.termination import base
from mcrender.termination import cache as cache_lib
from mcrender.types import Ray, luminance

__all__ = [
    "WalkOptions",
    "Records",
    "TrainResult",
    "record",
    "train",
    "training_seed",
    "camera_queries",
    "first_vertex_factors",
    "TRAIN_TAG",
    "CHUNK",
]

#: The tag hashed into the seed word of the training passes.
TRAIN_TAG = 0x45415253  # "EARS"
#: Walks per compiled call of the recording walk.
CHUNK = 1 << 14


class WalkOptions(NamedTuple):
    """Static options of the recording walk (hashable)."""

    nee: bool = True
    direction_sampling: str = "cosine"
    light_selection: str = "power"
    vertices: int = 8  # vertices recorded per walk
    max_steps: int = 64  # a training walk stops there


class Records(NamedTuple):
    """What the recording walks of one batch return (host arrays)."""

    cell: np.ndarray  # int32 [B, K]
    value: np.ndarray  # float32 [B, K] F: luminance beyond the vertex per throughput
    cost: np.ndarray  # float32 [B, K] rays traced after the decision
    valid: np.ndarray  # bool [B, K] the walk went on at that vertex
    estimate: np.ndarray  # float32 [B] luminance of the sample
    rays: np.ndarray  # int32 [B]


class TrainResult(NamedTuple):
    cache: cache_lib.Cache
    seconds: float  # wall time, compilation included
    iterations: int
    samples_per_query: int
    history: list  # one dict per pass: mean, variance, rays, records, seconds


def training_seed(seed: int, iteration: int) -> int:
    """The seed word of training pass ``iteration`` (disjoint from ``seed``'s)."""
    words = streams.hash4(
        np.uint32(seed % 2**32), np.uint32(TRAIN_TAG), np.uint32(iteration),
        np.uint32(0x9E3779B9),
    )  # fmt: skip
    return int(words[2])


def camera_queries(cam) -> Ray:
    """The query rays of an image: each pixel's centre ray (host, [W·H, 3]).

    The recording walk and the render jitter the ray in the pixel themselves; these
    are for callers that want one fixed ray per pixel.
    """
    index = jnp.arange(cam.num_pixels)
    half = jnp.full((cam.num_pixels, 2), 0.5, jnp.float32)
    r = jax.vmap(lambda i, u: camera_lib.ray(cam, i, u))(index, half)
    return Ray(np.asarray(r.origin), np.asarray(r.direction))


@functools.partial(jax.jit, static_argnums=(0,))
def _first_vertex_factors(cam, policy, scene):
    ops = scene_base.ops(scene)
    index = jnp.arange(cam.num_pixels)
    half = jnp.full((cam.num_pixels, 2), 0.5, jnp.float32)

    def one(i, u):
        hit = ops.intersect(scene, camera_lib.ray(cam, i, u))
        r = base.survival_probability(
            policy, hit.albedo, 0, hit.point, hit.normal, i.astype(jnp.uint32)
        )
        return jnp.where(hit.valid, r, 0.0)

    return jax.vmap(one)(index, half)


def first_vertex_factors(policy: base.Termination, scene, cam) -> np.ndarray:
    """The factor r a policy gives at each pixel's first vertex (host, [H, W]).

    The vertex is where the pixel's centre ray first hits the scene, at depth 0,
    with the throughput a walk from the camera shows there (its albedo); 0 where
    the ray escapes.  For a learned policy this is an image of what it learned:
    r < 1 where it roulettes the first bounce, r > 1 where it splits it.
    """
    r = _first_vertex_factors(cam, policy, scene)
    return np.asarray(r, np.float64).reshape(cam.height, cam.width)


# --- the recording walk ------------------------------------------------------------


def _direction(sampling: str, u, n, albedo):
    if sampling == "cosine":
        local = warps.sample_cosine_hemisphere(u[:2])
        weight = albedo
    else:
        local = warps.sample_uniform_hemisphere(u[:2])
        weight = albedo * (2.0 * local[2])
    return to_world(local, n), weight


def _nee(opts: WalkOptions, ops, scene, key, k, point, n, albedo, beta):
    """The NEE term (RGB) at x_k for term k + 1 and whether a shadow ray was traced
    (the path estimator's, without MIS and shadow roulette)."""
    light = ops.sample_emitter(
        scene, streams.uniforms(key, k + 1, 1), point, opts.light_selection
    )
    d = light.point - point
    r2 = dot(d, d)
    wl = d * jnp.where(r2 > 0.0, 1.0 / jnp.sqrt(jnp.where(r2 > 0.0, r2, 1.0)), 0.0)
    cos_x, cos_y = dot(n, wl), -dot(light.normal, wl)
    ok = (r2 > 0.0) & (cos_x > 0.0) & (cos_y > 0.0) & (light.pdf_area > 0.0)
    visible = ops.visible(scene, point, light.point)
    geometry = cos_x * cos_y / jnp.where(r2 > 0.0, r2, 1.0)
    pdf = jnp.where(light.pdf_area > 0.0, light.pdf_area, 1.0)
    term = beta * (albedo / jnp.pi) * light.emission * (geometry / pdf)
    return jnp.where(ok & visible, 1.0, 0.0) * term, ok


def record(opts: WalkOptions, policy: base.Termination, cache: cache_lib.Cache,
           key: streams.SampleKey, scene, ray: Ray):  # fmt: skip
    """One recording walk from ``ray`` (pure; vmap it).

    Returns:
        (cell [K], F [K], c [K], valid [K], estimate (luminance) [], rays [])
    """
    ops = scene_base.ops(scene)
    kk = opts.vertices
    slots = jnp.arange(kk, dtype=jnp.int32)
    zero3 = jnp.zeros(3, jnp.float32)
    carry = dict(
        origin=jnp.asarray(ray.origin, jnp.float32),
        direction=jnp.asarray(ray.direction, jnp.float32),
        beta=jnp.ones(3, jnp.float32),
        nee=zero3,
        depth=jnp.zeros((), jnp.int32),
        alive=jnp.ones((), bool),
        score=jnp.zeros((), jnp.float32),
        rays=jnp.zeros((), jnp.int32),
        cell=jnp.full((kk,), -1, jnp.int32),
        weight=jnp.zeros((kk,), jnp.float32),
        before=jnp.zeros((kk,), jnp.float32),
        rays_before=jnp.zeros((kk,), jnp.int32),
        ok=jnp.zeros((kk,), bool),
    )

    def body(c):
        hit = ops.intersect(scene, Ray(c["origin"], c["direction"]))
        k, beta = c["depth"], c["beta"]
        emitted = beta * hit.emission
        if opts.nee:
            emitted = jnp.where(k == 0, 1.0, 0.0) * emitted
        score = c["score"] + luminance(emitted + c["nee"])
        rays = c["rays"] + 1
        u = streams.uniforms(key, k + 1, 0)
        wi, bsdf_weight = _direction(opts.direction_sampling, u, hit.normal,
                                     hit.albedo)  # fmt: skip
        # --- the policy's decision (roulette only while training) ---------------
        shown = beta * hit.albedo
        r = base.survival_probability(
            policy, shown, k, hit.point, hit.normal, key.query
        )
        r = jnp.minimum(r, 1.0)
        survive = (u[2] < r) & hit.valid
        w = jnp.where(r > 0.0, 1.0 / jnp.where(r > 0.0, r, 1.0), 0.0)
        if opts.nee:
            nee, traced = _nee(opts, ops, scene, key, k, hit.point, hit.normal,
                               hit.albedo, beta * w)  # fmt: skip
            nee = jnp.where(survive, nee, 0.0)
            shadow = (traced & survive).astype(jnp.int32)
        else:
            nee, shadow = zero3, jnp.zeros((), jnp.int32)
        # --- record vertex k (where the walk goes on) ----------------------------
        here = slots == k
        weight = luminance(shown) * w
        keep = survive & (weight > 0.0)
        cell = cache_lib.cell_index(cache, hit.point, k)
        return dict(
            origin=ops.spawn(scene, hit.point, hit.normal, wi),
            direction=wi,
            beta=beta * bsdf_weight * w,
            nee=nee,
            depth=k + 1,
            alive=survive & (k + 1 < opts.max_steps),
            score=score,
            rays=rays + shadow,
            cell=jnp.where(here, cell, c["cell"]),
            weight=jnp.where(here, weight, c["weight"]),
            before=jnp.where(here, score, c["before"]),
            rays_before=jnp.where(here, rays, c["rays_before"]),
            ok=jnp.where(here, keep, c["ok"]),
        )

    c = jax.lax.while_loop(lambda c: c["alive"], body, carry)
    # the walk's last step scored the NEE of its last vertex only if it went on
    total = c["score"] + luminance(c["nee"])
    beyond = total - c["before"]
    value = jnp.where(c["ok"], beyond / jnp.where(c["ok"], c["weight"], 1.0), 0.0)
    cost = jnp.where(c["ok"], (c["rays"] - c["rays_before"]).astype(jnp.float32), 0.0)
    return c["cell"], value, cost, c["ok"], total, c["rays"]


@functools.partial(jax.jit, static_argnums=(0, 1))
def _batch(opts, cam, policy, cache, scene, origins, directions, seed, query, index):
    def one(q, s):
        key = streams.make_key(seed, q.astype(jnp.uint32), s.astype(jnp.uint32))
        if cam is None:
            ray = Ray(origins[q], directions[q])
        else:
            ray = camera_lib.ray(cam, q, streams.uniforms(key, 0, 0)[:2])
        return record(opts, policy, cache, key, scene, ray)

    return jax.vmap(one)(query, index)


def _walks(opts, cam, policy, cache, scene, rays: Ray, seed, n_queries, spp,
           first) -> Records:  # fmt: skip
    """Records of spp samples (first, first + spp) of every query, by chunks."""
    total = n_queries * spp
    out = []
    for start in range(0, total, CHUNK):
        p = np.arange(start, start + CHUNK, dtype=np.int64)
        p = np.minimum(p, total - 1)  # the last chunk repeats its last walk
        query = (p // spp).astype(np.int32)
        index = (first + p % spp).astype(np.uint32)
        res = _batch(opts, cam, policy, cache, scene, rays.origin, rays.direction,
                     np.uint32(seed), query, index)  # fmt: skip
        keep = min(CHUNK, total - start)
        out.append([np.asarray(x)[:keep] for x in res])
    return Records(*(np.concatenate(parts) for parts in zip(*out, strict=True)))


#: pseudo-samples of the image-wide value that each query's statistics are shrunk
#: towards (:func:`_per_query`)
PRIOR_SAMPLES = 8.0
#: a query's V_q stays within these factors of its shrinkage target
RELATIVE_RANGE = (1e-3, 1e3)


def _per_query(mean_q, n_q, variance_q, rays_q, spp, mean, variance, rays):
    """Robust per-query (I_q, V_q, C_q) from one query's training samples.

    I_q: the query's mean over every pass (n_q samples), shrunk towards the
    image-wide I with :data:`PRIOR_SAMPLES` pseudo-samples; V_q and C_q: the
    variance and mean rays of the query's samples in the pass of best efficiency
    (``spp`` each), shrunk the same way towards the image-wide *relative* variance
    at the query's mean, V I_q² / I², and towards C; V_q is then clamped to
    :data:`RELATIVE_RANGE` times that target.  A query with few samples (or a dark
    pixel: I_q = 0 in training) so reads nearly the image-wide relative values.
    """
    w0 = PRIOR_SAMPLES
    i_q = (n_q * mean_q + w0 * mean) / (n_q + w0)
    target = variance * (i_q / mean) ** 2 if mean > 0.0 else np.full_like(i_q, variance)
    v_q = (spp * variance_q + w0 * target) / (spp + w0)
    v_q = np.clip(v_q, RELATIVE_RANGE[0] * target, RELATIVE_RANGE[1] * target)
    c_q = (spp * rays_q + w0 * rays) / (spp + w0)
    return i_q, v_q, c_q


def _query_stats(estimate: np.ndarray, n_queries: int, spp: int):
    """(variance, robustly) of the per-sample estimates of one pass.

    One query: the sample variance of the values clamped at their 0.999 quantile.
    Several (pixels): the mean over pixels of the per-pixel variances, each clamped
    at the 0.99 quantile of them (a per-image scalar).
    """
    x = estimate.astype(np.float64).reshape(n_queries, spp)
    if n_queries == 1:
        v = np.minimum(x[0], np.quantile(x[0], 0.999))
        return float(np.var(v, ddof=1))
    per = np.var(x, axis=1, ddof=1)
    return float(np.mean(np.minimum(per, np.quantile(per, 0.99))))


def train(
    policy_for: Callable[[cache_lib.Cache], base.Termination],
    scene,
    queries,
    seed: int,
    *,
    resolution: int = 8,
    depth_bins: int = 1,
    iterations: int = 4,
    samples: int = 1 << 16,
    options: WalkOptions | None = None,
    min_count: int = 4,
    outlier: float = 20.0,
    leak_addresses: bool = False,
    per_query: bool = True,
    on_progress: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Fill a cache in ``iterations`` passes of ``samples`` walks each.

    Args:
        policy_for: the policy that walks with a given cache (the adjoint-driven
            policy being trained; under the empty cache: throughput roulette).
        scene: a registered scene.
        queries: query rays (a :class:`Ray`, [3] or [Q, 3]) or a
            :class:`~mcrender.scenes.camera.Camera` (one query per pixel, the ray
            jittered in the pixel as the render does).
        seed: the render's seed (the passes use :func:`training_seed` of it).
        resolution, depth_bins, min_count: the cache's grid (:func:`cache.empty`).
        iterations: passes (>= 1).
        samples: walks per pass, spread over the queries (at least 2 a query).
        options: the recording walk's options (match them to the estimator's).
        outlier: the per-cell winsorising factor (:func:`cache.accumulate`).
        leak_addresses: walk the render's own addresses (negative control only).
        per_query: learn I, V, C per query (pixel; :func:`_per_query`), else one
            image-wide value for every query.
        on_progress: called with (pass done, iterations) after each pass.
    """
    if iterations < 1 or samples < 1:
        raise ValueError(f"iterations and samples must be >= 1, got {iterations}, "
                         f"{samples}")  # fmt: skip
    options = WalkOptions() if options is None else options
    start = time.perf_counter()
    cam = queries if isinstance(queries, camera_lib.Camera) else None
    if cam is None:
        rays = Ray(*(np.asarray(x, np.float32).reshape(-1, 3) for x in queries))
        n_queries = rays.origin.shape[0]
    else:
        n_queries = cam.num_pixels
        rays = Ray(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32))
    spp = max(2, math.ceil(samples / n_queries))
    cache = cache_lib.empty(scene, resolution, depth_bins, min_count)
    sum_estimate, n_estimate = 0.0, 0
    best = (math.inf, 1.0)  # (V, C) of the most efficient pass so far
    sum_q = np.zeros(n_queries)  # per query: the sum of its estimates
    best_q = None  # per query (V_q, C_q) of that pass
    history = []
    for i in range(iterations):
        t0 = time.perf_counter()
        word = seed if leak_addresses else training_seed(seed, i)
        first = i * spp if leak_addresses else 0
        rec = _walks(options, cam, policy_for(cache), cache, scene, rays, word,
                     n_queries, spp, first)  # fmt: skip
        cache = cache_lib.accumulate(
            cache, rec.cell.reshape(-1), rec.value.reshape(-1),
            rec.cost.reshape(-1), rec.valid.reshape(-1), outlier,
        )  # fmt: skip
        sum_estimate += float(np.sum(rec.estimate, dtype=np.float64))
        n_estimate += rec.estimate.size
        variance = _query_stats(rec.estimate, n_queries, spp)
        rays_mean = float(np.mean(rec.rays, dtype=np.float64))
        x = rec.estimate.astype(np.float64).reshape(n_queries, spp)
        sum_q += x.sum(axis=1)
        if variance > 0.0 and variance * rays_mean < best[0] * best[1]:
            best = (variance, rays_mean)
            rays_q = rec.rays.astype(np.float64).reshape(n_queries, spp).mean(axis=1)
            best_q = (np.var(x, axis=1, ddof=1), rays_q)
        mean = sum_estimate / n_estimate
        stats_q = None
        if per_query and best_q is not None and n_queries > 1:
            n_q = (i + 1) * spp
            stats_q = _per_query(sum_q / n_q, n_q, *best_q, spp, mean, *best)
        cache = cache_lib.with_query_stats(cache, mean, *best, stats_q)
        history.append({
            "mean": float(np.mean(rec.estimate, dtype=np.float64)),
            "variance": variance,
            "rays": rays_mean,
            "records": int(rec.valid.sum()),
            "seconds": time.perf_counter() - t0,
        })  # fmt: skip
        if on_progress is not None:
            on_progress(i + 1, iterations)
    seconds = time.perf_counter() - start
    cache = cache._replace(train_seconds=jnp.asarray(seconds, jnp.float32))
    return TrainResult(cache, seconds, iterations, spp, history)
