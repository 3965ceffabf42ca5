"""Run an estimator for many samples and accumulate its statistics.

Layout: **path regeneration**.  A fixed set of lanes steps walks in lock-step; a lane
whose walk ends immediately starts the next sample of the chunk, so every lane stays
busy (a ``vmap`` of a ``while_loop`` would run as long as the longest path of the
batch, PERF-NOTES.md lesson 1).  Samples are addressed by (seed, query id, sample
index), never by lane, so every sample's value is independent of the lane count, the
chunk size and the device: the per-sample values of :func:`samples` equal those of
the single-sample :func:`mcrender.estimators.sample` for the same address.

Statistics: each chunk's samples are written to a device buffer, reduced on the device
to :class:`~mcrender.stats.moments.Moments` (two-pass, in float32), and the chunks are
merged exactly in float64 on the host (Chan et al.), so float32 cannot ruin a variance
however many samples are taken.

Every chunk has the same static shape (the last one is padded and masked), and all the
swept numbers (termination parameters, albedo, seed, offsets) are traced, so a whole
sweep runs one compiled program.  Compilation is done ahead of time and excluded from
the measured seconds.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender.estimators.core import sample
from mcrender.sampling.streams import SampleKey
from mcrender.stats import moments as mom
from mcrender.types import Estimator, Ray

__all__ = ["RunResult", "run", "samples", "LUMINANCE", "trace_count"]

#: Rec. 709 luminance weights: the 4th channel of every statistic is Y.
LUMINANCE = (0.2126, 0.7152, 0.0722)

DEFAULT_CHUNK = 1 << 18
DEFAULT_LANES = 1 << 14
TEAM = 8

_TRACES = {"chunk": 0}


def trace_count() -> int:
    """How many times the chunk kernel has been traced (for compile-once tests)."""
    return _TRACES["chunk"]


class RunResult(NamedTuple):
    """Statistics of a run, per query, merged in float64.

    Channels of ``estimate`` and ``per_bounce`` are (R, G, B, Y), Y the luminance.
    """

    estimate: mom.Moments  # [Q, 4]
    per_bounce: mom.Moments  # [Q, K, 4] (last row: every deeper term)
    rays: mom.Moments  # [Q] rays per sample
    path_length: mom.Moments  # [Q] bounces per sample
    terminated_by_rr: np.ndarray  # [Q] fraction of walks ended by roulette
    n: int  # samples per query
    seconds: float  # wall time of the runs, compilation excluded
    compile_seconds: float
    lane_occupancy: float  # mean fraction of lanes doing useful work


def _with_luminance(c):
    y = c[..., 0] * LUMINANCE[0] + c[..., 1] * LUMINANCE[1] + c[..., 2] * LUMINANCE[2]
    return jnp.concatenate([c, y[..., None]], axis=-1)


class _LaneSums(NamedTuple):
    """Per-lane power sums of (x - shift), shift = the lane's first sample (exact 0
    for a zero-variance estimator); converted to central moments on the host."""

    shift: jnp.ndarray
    s1: jnp.ndarray
    s2: jnp.ndarray
    s3: jnp.ndarray
    s4: jnp.ndarray
    min: jnp.ndarray
    max: jnp.ndarray


def _lane_sums(shape) -> _LaneSums:
    z = jnp.zeros(shape, jnp.float32)
    return _LaneSums(z, z, z, z, z, jnp.full(shape, jnp.inf), jnp.full(shape, -jnp.inf))


def _accumulate(acc: _LaneSums, x, finished, first) -> _LaneSums:
    extra = (1,) * (x.ndim - 1)
    fin = finished.reshape((-1,) + extra)
    shift = jnp.where(first.reshape((-1,) + extra), x, acc.shift)
    d = jnp.where(fin, x - shift, 0.0)
    d2 = d * d
    return _LaneSums(
        shift=shift,
        s1=acc.s1 + d,
        s2=acc.s2 + d2,
        s3=acc.s3 + d2 * d,
        s4=acc.s4 + d2 * d2,
        min=jnp.where(fin, jnp.minimum(acc.min, x), acc.min),
        max=jnp.where(fin, jnp.maximum(acc.max, x), acc.max),
    )


def _chunk(
    estimator: Estimator,
    record_depth: int,
    group: int,
    n_queries: int,
    team: int,
    scene,
    rays: Ray,
    query_ids,
    valid_queries,
    first_sample,
    valid_samples,
    seed,
    params,
):
    """Take samples [first, first + valid) of queries [0, valid_queries) of the block.

    Lanes form ``n_queries`` groups of ``group`` lanes; a lane only takes samples of
    its group's query, so per-query statistics need no scatter (XLA's CPU scatter
    costs ~60 ns an update, more than a whole path step).  A group is split in teams
    of ``team`` lanes; team j takes the samples j, j + T, j + 2T, ... (T teams), a
    finished lane taking its team's next one (a prefix sum over ``team`` lanes only:
    a prefix sum over all lanes costs a third of a path step on the CPU).
    """
    _TRACES["chunk"] += 1
    lanes = n_queries * group
    teams = group // team
    seed = jnp.asarray(seed, jnp.uint32)
    lane_id = jnp.arange(lanes, dtype=jnp.int32)
    lane_query = lane_id // group
    lane_team = (lane_id % group) // team
    lane_sample = lane_team + teams * (lane_id % team)
    k_rows = record_depth

    def fresh(q, s):
        key = SampleKey(seed, query_ids[q], (first_sample + s).astype(jnp.uint32))
        ray = Ray(rays.origin[q], rays.direction[q])
        return estimator.init(key, scene, ray, params)

    state = jax.vmap(fresh)(lane_query, lane_sample)
    active = (lane_sample < valid_samples) & (lane_query < valid_queries)
    step = jax.vmap(estimator.step, in_axes=(0, None, None))
    zeros_i = jnp.zeros((lanes,), jnp.int32)
    stats = (
        _lane_sums((lanes, 4)),
        _lane_sums((lanes, k_rows, 4)) if k_rows > 1 else None,
        _lane_sums((lanes,)),
        _lane_sums((lanes,)),
    )
    current = (jnp.zeros((lanes, k_rows, 4), jnp.float32), zeros_i)

    def cond(carry):
        return jnp.any(carry[1])

    def body(carry):
        state, active, next_sample, current, stats, counts, busy, it = carry
        per_bounce, ray_count = current
        state, out = step(state, scene, params)
        c4 = jnp.where(active[:, None], _with_luminance(out.contribution), 0.0)
        if k_rows > 1:
            rows = jnp.minimum(out.depth, k_rows - 1)
            one_hot = rows[:, None] == jnp.arange(k_rows)[None, :]
            per_bounce = per_bounce + jnp.where(one_hot[..., None], c4[:, None, :], 0.0)
        else:
            per_bounce = per_bounce + c4[:, None, :]
        ray_count = ray_count + jnp.where(active, out.rays, 0)
        finished = active & out.done
        n_done, n_rr = counts
        first = finished & (n_done == 0)
        est_s, pb_s, ray_s, len_s = stats
        stats = (
            _accumulate(est_s, per_bounce.sum(axis=1), finished, first),
            None if pb_s is None else _accumulate(pb_s, per_bounce, finished, first),
            _accumulate(ray_s, ray_count.astype(jnp.float32), finished, first),
            _accumulate(len_s, out.depth.astype(jnp.float32), finished, first),
        )
        counts = (
            n_done + finished.astype(jnp.int32),
            n_rr + (finished & out.terminated_by_rr).astype(jnp.int32),
        )
        per_bounce = jnp.where(finished[:, None, None], 0.0, per_bounce)
        ray_count = jnp.where(finished, 0, ray_count)
        # --- path regeneration: finished lanes take their query's next samples --------
        fin_g = finished.reshape(n_queries * teams, team).astype(jnp.int32)
        new_m = (next_sample[:, None] + jnp.cumsum(fin_g, axis=1) - 1).reshape(-1)
        new_sample = lane_team + teams * new_m
        restart = finished & (new_sample < valid_samples)
        new_state = jax.vmap(fresh)(lane_query, new_sample)
        state = jax.tree.map(
            lambda a, b: jnp.where(restart.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
            new_state,
            state,
        )
        busy = busy + jnp.sum(active.astype(jnp.int32))
        active = jnp.where(finished, restart, active)
        next_sample = next_sample + jnp.sum(fin_g, axis=1)  # per team
        return (
            state,
            active,
            next_sample,
            (per_bounce, ray_count),
            stats,
            counts,
            busy,
            it + 1,
        )

    carry = (
        state,
        active,
        jnp.full((n_queries * teams,), team, jnp.int32),
        current,
        stats,
        (zeros_i, zeros_i),
        jnp.int32(0),
        jnp.int32(0),
    )
    out = jax.lax.while_loop(cond, body, carry)
    _, _, _, _, stats, counts, busy, iterations = out
    slots = jnp.maximum(iterations * lanes, 1).astype(jnp.float32)
    occupancy = busy.astype(jnp.float32) / slots
    return stats, counts, occupancy


def _host_moments(count, sums: _LaneSums, group: int) -> mom.Moments:
    """Central moments per query from per-lane shifted power sums, in float64."""
    s = [np.asarray(f, np.float64) for f in sums]
    shift, s1, s2, s3, s4, mn, mx = s
    n = np.asarray(count, np.float64).reshape((-1,) + (1,) * (shift.ndim - 1))
    n = np.broadcast_to(n, shift.shape)
    safe = np.where(n > 0, n, 1.0)
    delta = s1 / safe
    lane = mom.Moments(
        count=n.copy(),
        mean=np.where(n > 0, shift + delta, 0.0),
        m2=np.maximum(s2 - n * delta**2, 0.0),
        m3=s3 - 3.0 * delta * s2 + 2.0 * n * delta**3,
        m4=np.maximum(
            s4 - 4.0 * delta * s3 + 6.0 * delta**2 * s2 - 3.0 * n * delta**4, 0.0
        ),
        min=mn,
        max=mx,
    )
    lane = mom.Moments(*(f.reshape((-1, group) + f.shape[1:]) for f in lane))
    return mom.reduce(lane, axis=1)


_KERNEL = jax.jit(_chunk, static_argnums=(0, 1, 2, 3, 4))
_COMPILED: dict[Any, Any] = {}


def _compiled(static, dynamic):
    leaves, treedef = jax.tree.flatten(dynamic)
    avals = tuple((np.shape(x), jnp.result_type(x)) for x in leaves)
    key = (static, treedef, avals)
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit, 0.0
    start = time.perf_counter()
    compiled = _KERNEL.lower(*static, *dynamic).compile()
    seconds = time.perf_counter() - start
    _COMPILED[key] = compiled
    return compiled, seconds


def _as_rays(rays: Ray) -> Ray:
    origin = jnp.asarray(rays.origin, jnp.float32).reshape(-1, 3)
    direction = jnp.asarray(rays.direction, jnp.float32).reshape(-1, 3)
    if origin.shape != direction.shape:
        raise ValueError("rays.origin and rays.direction must have the same shape")
    return Ray(origin, direction)


def _plan(n_queries: int, n: int, chunk: int, lanes: int):
    """Queries per block, samples per chunk and lanes per query."""
    samples_per_chunk = max(1, min(n, chunk))
    queries_per_block = max(1, min(n_queries, chunk // samples_per_chunk, lanes))
    group = max(1, min(samples_per_chunk, lanes // queries_per_block))
    team = min(TEAM, group)
    group = group // team * team
    return queries_per_block, samples_per_chunk, group, team


def _check(n: int, record_depth: int) -> None:
    if int(n) != n or n < 1:
        raise ValueError(f"the number of samples must be an integer >= 1, got {n}")
    if int(record_depth) != record_depth or record_depth < 1:
        raise ValueError(f"record_depth must be an integer >= 1, got {record_depth}")


def run(
    estimator: Estimator,
    scene,
    rays: Ray,
    params,
    n: int,
    seed: int = 0,
    record_depth: int = 8,
    chunk: int = DEFAULT_CHUNK,
    lanes: int = DEFAULT_LANES,
    on_chunk: Callable[[int], None] | None = None,
) -> RunResult:
    """Take ``n`` samples of ``estimator`` for each query ray; return their statistics.

    Args:
        estimator: any :class:`~mcrender.types.Estimator`.
        scene: a registered scene pytree.
        rays: query rays, ``origin``/``direction`` of shape [3] or [Q, 3].
        params: the estimator's traced parameters (e.g. ``PathParams``).
        n: samples per query.
        seed: stream seed (uint32); sample s of query q has address (seed, q, s).
        record_depth: K rows of per-depth statistics (last row: depth >= K - 1).
        chunk: samples per compiled call (bounds the time between progress updates).
        lanes: walks stepped in parallel.
        on_chunk: called with the number of samples done after each chunk.
    """
    _check(n, record_depth)
    rays = _as_rays(rays)
    n_queries = rays.origin.shape[0]
    qb, sc, group, team = _plan(n_queries, n, chunk, lanes)
    static = (estimator, int(record_depth), group, qb, team)
    seed = np.uint32(seed)
    blocks = []
    total_seconds = compile_total = 0.0
    busy = []
    for q0 in range(0, n_queries, qb):
        nq = min(qb, n_queries - q0)
        idx = np.minimum(np.arange(q0, q0 + qb), n_queries - 1)
        block = Ray(rays.origin[idx], rays.direction[idx])
        ids = jnp.asarray(idx, jnp.uint32)
        parts = []
        for s0 in range(0, n, sc):
            ns = min(sc, n - s0)
            dynamic = (
                scene,
                block,
                ids,
                np.int32(nq),
                np.int32(s0),
                np.int32(ns),
                seed,
                params,
            )
            compiled, compile_seconds = _compiled(static, dynamic)
            start = time.perf_counter()
            stats, counts, occupancy = jax.block_until_ready(compiled(*dynamic))
            total_seconds += time.perf_counter() - start
            compile_total += compile_seconds
            busy.append(float(occupancy))
            count, n_rr = (np.asarray(c) for c in counts)
            est, pb, ray_s, len_s = (
                None if x is None else _host_moments(count, x, group) for x in stats
            )
            rr = np.asarray(n_rr, np.float64).reshape(qb, group).sum(axis=1)
            parts.append((est, est if pb is None else pb, ray_s, len_s, rr))
            if on_chunk is not None:
                on_chunk(nq * ns)
        merged = [mom.merge_all([p[i] for p in parts]) for i in range(4)]
        rr = sum(p[4] for p in parts)
        blocks.append([_head(m, nq) for m in merged] + [rr[:nq]])
    fields = [_concat([b[i] for b in blocks]) for i in range(4)]
    per_bounce = fields[1]
    if record_depth == 1:
        per_bounce = mom.Moments(*(np.asarray(f)[:, None] for f in fields[0]))
    return RunResult(
        estimate=fields[0],
        per_bounce=per_bounce,
        rays=fields[2],
        path_length=fields[3],
        terminated_by_rr=np.concatenate([b[4] for b in blocks]) / n,
        n=int(n),
        seconds=total_seconds,
        compile_seconds=compile_total,
        lane_occupancy=float(np.mean(busy)),
    )


def samples(
    estimator: Estimator,
    scene,
    rays: Ray,
    params,
    n: int,
    seed: int = 0,
    record_depth: int = 8,
    first_sample: int = 0,
):
    """Per-sample values, one walk per (query, sample) address.

    Runs the single-sample form :func:`mcrender.estimators.sample` under ``vmap``:
    the same addresses as :func:`run`, so the values are the ones :func:`run` averages.
    Meant for tests, histograms and replaying a path.

    Returns:
        ``(estimate [Q, n, 3], EstimatorInfo with a leading [Q, n])``.
    """
    _check(n, record_depth)
    rays = _as_rays(rays)
    return _samples(
        estimator,
        int(record_depth),
        scene,
        rays,
        np.int32(first_sample),
        np.int32(n),
        np.uint32(seed),
        params,
        int(n),
    )


@functools.partial(jax.jit, static_argnums=(0, 1, 8))
def _samples(estimator, record_depth, scene, rays, first, _n, seed, params, n):
    def one(q, ray_o, ray_d, s):
        key = SampleKey(seed, q.astype(jnp.uint32), (first + s).astype(jnp.uint32))
        return sample(estimator, key, scene, Ray(ray_o, ray_d), params, record_depth)

    per_query = jax.vmap(one, in_axes=(None, None, None, 0))
    over = jax.vmap(per_query, in_axes=(0, 0, 0, None))
    q = jnp.arange(rays.origin.shape[0])
    return over(q, rays.origin, rays.direction, jnp.arange(n))


def _head(m: mom.Moments, n: int) -> mom.Moments:
    return mom.Moments(*(np.asarray(f)[:n] for f in m))


def _concat(ms: list[mom.Moments]) -> mom.Moments:
    return mom.Moments(
        *(np.concatenate([np.asarray(f) for f in fs]) for fs in zip(*ms, strict=True))
    )
