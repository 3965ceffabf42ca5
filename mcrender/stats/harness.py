"""Run an estimator for many samples and accumulate its statistics.

Layout: **path regeneration**.  A fixed set of lanes steps walks in lock-step; a lane
whose walk ends immediately starts the next sample of the chunk, so every lane stays
busy (a ``vmap`` of a ``while_loop`` would run as long as the longest path of the
batch, PERF-NOTES.md lesson 1).  Samples are addressed by (seed, query id, sample
index), never by lane, so every sample's value is independent of the lane count, the
chunk size and the device: the per-sample values of :func:`samples` equal those of
the single-sample :func:`mcrender.estimators.sample` for the same address.

Statistics: when a walk ends, its sample is added on the device to float32 power sums
of its *team* (8 lanes), shifted by one of the team's samples; each chunk's sums are
turned into :class:`~mcrender.stats.moments.Moments` and merged exactly in float64 on
the host (Chan et al.), so float32 cannot ruin a variance however many samples are
taken, and a zero-variance estimator gets exactly zero.

Every chunk has the same static shape (the last one is padded and masked), and all the
swept numbers (termination parameters, albedo, seed, offsets) are traced, so a whole
sweep runs one compiled program.  Compilation is done ahead of time and excluded from
the measured seconds.

Throughput (the measurements behind these choices are in ``benchmarks/README.md``):
one XLA:CPU execution keeps about one core busy (its intra-op threads mostly wait), so
the chunks of a run execute on one thread per core, ``MAX_WORKERS`` at most:
concurrent chunks ran faster than the same chunks in turn, with less CPU time.
Defaults: 2048 lanes (the kernel's arrays stay in a core's L2 cache; more lanes ran
slower at record_depth 8, and an image of 4096 pixels or more is then at least two
chunks, one for each core), chunks of 2^20 samples (large enough that few lanes idle
while the last paths of a chunk finish).

Same bits on any machine (issue 14): the chunks form a grid that is a fixed function
of the run (:func:`grid`: a run of fewer than ``GRID`` chunks has them split, down
to 32 samples a lane, however many cores there are), each chunk a fixed function of
its addresses, and the chunks are merged in grid order by a fixed tree
(:class:`_Fold`).  Threads, local devices (:class:`_Devices`) and processes
(:class:`Session`) only decide *who* computes a chunk, so results are bit-identical
for any number of them.  A :class:`Session` also stores the merged state after
chunks (checkpoint, resume) and stops a run at a deadline.

Local devices: one device runs one chunk a call (:class:`_Chunk`).  D > 1 devices
run D chunks a call, one each (:class:`_Group`): every program of a chunk is
compiled once for all of them, ``shard_map``-ped over a one-axis mesh of the local
devices, and each device runs the single-device program on its own chunk (its own
while_loops, no collectives), so compile time no longer grows with D and the bits
are those of one device.  A group of D chunks is one task of the thread pool (one
thread per core, divided by D, groups at once); the last group of a run, short of
chunks, fills its other devices with idle chunks of no samples (the same program).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import contextvars
import functools
import math
import os
import threading
import time
import zlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from mcrender import limits, types
from mcrender.estimators.core import sample
from mcrender.sampling import streams
from mcrender.sampling.streams import offset_key, split_index
from mcrender.stats import moments as mom
from mcrender.stats import programs
from mcrender.types import Estimator, Ray

__all__ = ["RunResult", "run", "samples", "LUMINANCE", "trace_count", "grid",
           "Session", "session", "stopped", "Stopped",
           "CheckpointMismatch"]  # fmt: skip

#: Rec. 709 luminance weights: the 4th channel of every statistic is Y.
LUMINANCE = types.LUMINANCE

DEFAULT_CHUNK = 1 << 20
DEFAULT_LANES = 1 << 11
#: Most samples per compiled call: sample offsets inside a chunk are int32.
MAX_CHUNK = 1 << 30
TEAM = 8
#: At most this many chunks run at once on one device (see :func:`run`).
MAX_WORKERS = 8
#: A run of fewer chunks than this has them split towards this many (:func:`grid`),
#: whatever the cores: the chunk grid never depends on the machine.
GRID = 8

_TRACES = {"chunk": 0}
#: Tail compaction of one-lane-per-team chunks (images, see ``_Chunk``): a chunk of at
#: least this many lanes runs as ``_SLICES`` slices of one loop width, each until its
#: active lanes fit in 1/``_SLICES`` of it, then as one slice of the lanes still
#: active: one loop program for all.
_COMPACT_FROM = 1024
_SLICES = 2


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
    #: randomised QMC (:func:`run_replicated`): R replicates of ``points`` samples,
    #: ``estimate``/``per_bounce`` being the moments of the R replicate means; 0 for
    #: the moments of the samples themselves
    replicates: int = 0
    points: int = 0
    #: a run stopped at its session's deadline (``Session(partial=True)``): the
    #: samples per query it was asked for, ``n`` (the fewest any query holds) being
    #: fewer; 0 for a complete run
    asked: int = 0

    @property
    def partial(self) -> bool:
        """True for the statistics of a run stopped at its deadline (``asked``)."""
        return self.asked > 0

    @property
    def per_sample_variance(self) -> np.ndarray:
        """Variance of one sample, or its equivalent for randomised QMC: N times the
        variance of a replicate mean (what N independent samples would need to give
        the same error), so efficiencies compare across streams.  [Q, 4]"""
        var = mom.variance(self.estimate)
        return var * self.points if self.replicates else var


class _TeamSums(NamedTuple):
    """Power sums of (x - shift) over the finished samples of each team.

    Every field is [C, teams].  ``shift`` is one of the team's own sample values (its
    first finished one), so the deviations stay small in float32 and a zero-variance
    estimator gets exactly zero; the host turns the sums into central moments."""

    shift: jax.Array
    s1: jax.Array
    s2: jax.Array
    s3: jax.Array
    s4: jax.Array
    min: jax.Array
    max: jax.Array


def _team_sums(shape) -> _TeamSums:
    z = jnp.zeros(shape, jnp.float32)
    inf = jnp.full(shape, jnp.inf, jnp.float32)
    return _TeamSums(z, z, z, z, z, inf, -inf)


def _over_members(f, x):
    """Reduce [..., team, teams] over the members, unrolled: element-wise ops on
    contiguous rows (a reduce over that axis is slower on the CPU)."""
    acc = x[..., 0, :]
    for m in range(1, x.shape[-2]):
        acc = f(acc, x[..., m, :])
    return acc


def _fold(acc: _TeamSums, n_done, x, finished) -> _TeamSums:
    """Add the finished members' samples x [C, team, teams] to the team sums."""
    fin = finished[None]
    hi = _over_members(jnp.maximum, jnp.where(fin, x, -jnp.inf))
    lo = _over_members(jnp.minimum, jnp.where(fin, x, jnp.inf))
    first = (n_done == 0) & jnp.any(finished, axis=0)
    shift = jnp.where(first[None], hi, acc.shift)  # hi is a sample value of the team
    d = jnp.where(fin, x - shift[:, None, :], 0.0)
    d2 = d * d
    add = jnp.add
    return _TeamSums(
        shift=shift,
        s1=acc.s1 + _over_members(add, d),
        s2=acc.s2 + _over_members(add, d2),
        s3=acc.s3 + _over_members(add, d2 * d),
        s4=acc.s4 + _over_members(add, d2 * d2),
        min=jnp.minimum(acc.min, lo),
        max=jnp.maximum(acc.max, hi),
    )


def _materialize(tree, iteration):
    """``tree`` computed once, in memory, instead of inside each consumer.

    XLA:CPU fuses element-wise producers into every consumer, so a value read by
    several fusions is recomputed by each (the hash, the roulette decision and the
    regeneration mask were computed 5-20 times an iteration), and it removes
    ``optimization_barrier``.  A conditional is a fusion boundary: its result is
    materialised.  The predicate is always true but traced, so it is not folded away.
    Other backends (a GPU reads a conditional's predicate on the host) skip this.
    """
    if jax.default_backend() != "cpu":
        return tree
    return jax.lax.cond(
        iteration >= 0,
        lambda t: t,
        lambda t: jax.tree.map(jnp.zeros_like, t),
        tree,
    )


def _on_lanes(mask, x):
    """A lane mask [lanes] shaped to broadcast against x [..., lanes]."""
    return mask.reshape((1,) * (jnp.ndim(x) - 1) + mask.shape)


def _luminance(c):
    """[3, lanes] RGB -> [4, lanes] RGBY."""
    y = c[0] * LUMINANCE[0] + c[1] * LUMINANCE[1] + c[2] * LUMINANCE[2]
    return jnp.concatenate([c, y[None]], axis=0)


def _prologue(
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
    """The loop carry of a chunk that takes samples [first, first + valid) of queries
    [0, valid_queries) of the block (stepped by :func:`_loop`, driven by
    :class:`_Chunk`).

    Lanes form ``n_queries`` groups of ``group`` lanes; a lane only takes samples of
    its group's query, so per-query statistics need no scatter (XLA's CPU scatter
    costs more an update than a whole path step).  A group is split in teams
    of ``team`` lanes; team j takes the samples j, j + T, j + 2T, ... (T teams), a
    finished lane taking its team's next one (a prefix sum over ``team`` lanes only:
    a prefix sum over all lanes costs a large part of a path step on the CPU).

    Layout (each choice measured, figures in ``benchmarks/README.md``):

    * lanes are the *last* axis of every array (``vmap`` with axis -1): a vector
      field is [3, lanes], rows contiguous (batch-first [lanes, 3], with its
      reductions over a minor axis of 3, made the step and the kernel slower);
    * lane ``l`` is member ``l // teams`` of team ``l % teams``: the members of a team
      are contiguous rows, so sums and prefix sums over a team are 7 element-wise adds;
    * statistics are power sums per *team*, not per lane: 7 accumulators per channel
      and team, 1/8 of the memory the kernel reads and writes each step (per-lane
      sums made record_depth 8 much slower);
    * the step's outputs, the per-sample accumulators and the regeneration mask are
      materialised once each (:func:`_materialize`).  Without the first, XLA
      recomputed the step's hash and roulette decision inside every select of the
      regeneration, and without the mask or the accumulators the kernel was slower
      too.
    """
    _TRACES["chunk"] += 1
    teams_per_group = group // team
    n_teams = n_queries * teams_per_group
    lanes = n_teams * team
    k_rows = record_depth
    team_id = jnp.arange(n_teams, dtype=jnp.int32)
    team_query = team_id // teams_per_group
    team_pos = team_id % teams_per_group  # j: the team's place in its group
    lane_query = jnp.tile(team_query, team)
    lane_member = jnp.repeat(jnp.arange(team, dtype=jnp.int32), n_teams)
    lane = Lanes(
        origin=rays.origin[lane_query].T,  # [3, lanes], loop-invariant
        direction=rays.direction[lane_query].T,
        qid=query_ids[lane_query],
        team_pos=team_pos,
        index=jnp.arange(lanes, dtype=jnp.int32),
    )
    fresh_all = _fresh(estimator, scene, params, seed, first_sample)
    lane_sample = jnp.tile(team_pos, team) + teams_per_group * lane_member
    state = fresh_all(lane.origin, lane.direction, lane.qid, lane_sample)
    active = (lane_sample < valid_samples) & (lane_query < valid_queries)
    zeros_t = jnp.zeros((n_teams,), jnp.int32)
    return (
        lane,
        state,
        active,
        jnp.full((n_teams,), team, jnp.int32),
        (
            jnp.zeros((4, lanes), jnp.float32),
            jnp.zeros((k_rows, 4, lanes), jnp.float32) if k_rows > 1 else None,
            jnp.zeros((2, lanes), jnp.int32),  # rays, vertices of the current samples
        ),
        (
            _team_sums((4, n_teams)),
            _team_sums((4 * k_rows, n_teams)) if k_rows > 1 else None,
            _team_sums((2, n_teams)),
        ),
        (zeros_t, zeros_t),
        jnp.zeros((lanes,), jnp.int32),
        jnp.int32(0),
    )


def _fresh(estimator, scene, params, seed, first_sample):
    """The walks' initial states for (origin, direction, query id, sample) lanes;
    ``seed`` is a :class:`~mcrender.sampling.streams.StreamSeed` (which stream)."""

    def fresh(origin, direction, qid, s):
        key = offset_key(seed, qid, first_sample, s)
        return estimator.init(key, scene, Ray(origin, direction), params)

    return jax.vmap(fresh, in_axes=-1, out_axes=-1)


def _loop(
    estimator: Estimator,
    record_depth: int,
    group: int,
    team: int,
    scene,
    first_sample,
    valid_samples,
    seed,
    params,
    stop_at,
    carry,
):
    """Step the lanes of ``carry`` until at most ``stop_at`` of them are active."""
    teams_per_group = group // team
    k_rows = record_depth
    fresh_all = _fresh(estimator, scene, params, seed, first_sample)
    step = jax.vmap(estimator.step, in_axes=(-1, None, None), out_axes=-1)
    rows = jnp.arange(k_rows, dtype=jnp.int32)[:, None, None]

    def body(carry):
        lane, state, active, next_sample, current, stats, counts, busy, it = carry
        width = active.shape[-1]
        teams = width // team

        def by_team(x):
            return x.reshape(x.shape[:-1] + (team, teams))

        estimate, per_bounce, cost = current
        state, out = _materialize(step(state, scene, params), it)
        # --- the current samples' running sums -------------------------------------
        c4 = _luminance(out.contribution)
        c4 = jnp.where(_on_lanes(active, c4), c4, 0.0)
        estimate = estimate + c4
        if k_rows > 1:
            row = jnp.minimum(out.depth, k_rows - 1)
            one_hot = row[None, None, :] == rows
            per_bounce = per_bounce + jnp.where(one_hot, c4[None], 0.0)
        fresh = jnp.ones_like(out.rays) if out.vertices is None else out.vertices
        step_cost = jnp.stack([out.rays, fresh])
        cost = cost + jnp.where(active[None], step_cost, 0)
        estimate, per_bounce, cost = _materialize((estimate, per_bounce, cost), it)
        ray_count, vertex_count = cost[0], cost[1]
        # --- statistics of the samples that finished ------------------------------
        # a walk past MAX_DEPTH bounces ends there (a policy or stream that never
        # stops would hang the run; the bias is zero in float32 for any albedo < 1)
        finished = active & (out.done | (out.depth >= limits.MAX_DEPTH))
        fin = by_team(finished)
        n_done, n_rr = counts
        est_s, pb_s, aux_s = stats
        est_s = _fold(est_s, n_done, by_team(estimate), fin)
        if k_rows > 1:
            flat = per_bounce.reshape(k_rows * 4, width)
            pb_s = _fold(pb_s, n_done, by_team(flat), fin)
        # bounces of the sample: the last step's depth, or (a walk that says how many
        # vertices each step adds, a split walk) all its branches' vertices but one
        length = out.depth if out.vertices is None else vertex_count - 1
        aux = jnp.stack([ray_count.astype(jnp.float32), length.astype(jnp.float32)])
        aux_s = _fold(aux_s, n_done, by_team(aux), fin)
        fin_i = fin.astype(jnp.int32)
        rr_i = (fin & by_team(out.terminated_by_rr)).astype(jnp.int32)
        # --- path regeneration: finished lanes take their team's next samples --------
        cum = [fin_i[0]]
        for m in range(1, team):
            cum.append(cum[-1] + fin_i[m])
        new_m = next_sample[None] + jnp.stack(cum) - 1
        new_sample = (lane.team_pos[None] + teams_per_group * new_m).reshape(width)
        restart = finished & (new_sample < valid_samples)
        restart, new_sample = _materialize((restart, new_sample), it)
        new_state = fresh_all(lane.origin, lane.direction, lane.qid, new_sample)
        state = jax.tree.map(
            lambda a, b: jnp.where(_on_lanes(restart, a), a, b), new_state, state
        )

        def reset(x, zero):
            return None if x is None else jnp.where(_on_lanes(finished, x), zero, x)

        current = (
            reset(estimate, 0.0),
            reset(per_bounce, 0.0),
            reset(cost, 0),
        )
        busy = busy + active.astype(jnp.int32)
        active = jnp.where(finished, restart, active)
        return (
            lane,
            state,
            active,
            next_sample + cum[-1],
            current,
            (est_s, pb_s, aux_s),
            (n_done + cum[-1], n_rr + _over_members(jnp.add, rr_i)),
            busy,
            it + 1,
        )

    def cond(carry):
        return jnp.sum(carry[2].astype(jnp.int32)) > stop_at

    return jax.lax.while_loop(cond, body, carry)


def _narrow(width: int, carry):
    """The ``width`` lanes of ``carry`` to go on with: the active ones first (in
    order), then as many finished ones as needed (one lane per team only)."""
    return _take_lanes(carry, jnp.argsort(~carry[2], stable=True)[:width])


def _take_lanes(carry, lanes):
    """Lanes ``lanes`` of every per-lane array of ``carry`` (scalars as they are)."""
    return jax.tree.map(
        lambda x: x if x.ndim == 0 else jnp.take(x, lanes, axis=-1), carry
    )


def _slice(slices: int, carry):
    """``carry`` (one lane per team) as ``slices`` carries of equal width.  A last
    slice short of lanes is padded with idle copies of the last lane, whose
    ``index`` -1 says they hold nothing (:func:`_lane_statistics` skips them)."""
    lanes = carry[2].shape[-1]
    width = -(-lanes // slices)
    padded = jnp.arange(slices * width, dtype=jnp.int32)
    real = padded < lanes
    whole = _take_lanes(carry, jnp.minimum(padded, lanes - 1))
    lane = whole[0]._replace(index=jnp.where(real, whole[0].index, -1))
    whole = (lane, whole[1], whole[2] & real, *whole[3:])
    return tuple(
        jax.tree.map(
            lambda x, i=i: x if x.ndim == 0 else x[..., i * width : (i + 1) * width],
            whole,
        )
        for i in range(slices)
    )


def _pool(parts):
    """The slices ``parts`` gathered into one of their width: the lanes still
    active first (all of them fit), then finished ones."""
    width = parts[0][2].shape[-1]
    whole = jax.tree.map(
        lambda *xs: xs[0] if xs[0].ndim == 0 else jnp.concatenate(xs, axis=-1), *parts
    )
    return _narrow(width, whole)


class Lanes(NamedTuple):
    """Per-lane constants of a chunk's loop (gathered with the lanes on compaction)."""

    origin: jax.Array  # [3, lanes] query ray
    direction: jax.Array  # [3, lanes]
    qid: jax.Array  # [lanes] query id (stream address)
    team_pos: jax.Array  # [teams] the team's place in its group
    index: jax.Array  # [lanes] the lane's place in the full layout


def _host_moments(count, sums: _TeamSums, group: int) -> mom.Moments:
    """Central moments [Q, C] from per-team shifted power sums, in float64.

    ``count`` is [teams], every field of ``sums`` [C, teams]; ``group`` teams per
    query."""
    shift, s1, s2, s3, s4, mn, mx = (np.asarray(f, np.float64).T for f in sums)
    n = np.broadcast_to(np.asarray(count, np.float64)[:, None], shift.shape)
    safe = np.where(n > 0, n, 1.0)
    delta = s1 / safe
    team = mom.Moments(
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
    team = mom.Moments(*(f.reshape((-1, group) + f.shape[1:]) for f in team))
    return mom.reduce(team, axis=1)


_PROLOGUE = jax.jit(_prologue, static_argnums=(0, 1, 2, 3, 4))
_LOOP = jax.jit(_loop, static_argnums=(0, 1, 2, 3))
_SLICE = jax.jit(_slice, static_argnums=0)
_POOL = jax.jit(_pool)
#: XLA:CPU options of the chunk kernel: 512-bit vectors where the CPU has them
#: (AVX-512; faster there, the same results).
_CPU_OPTIONS = {"xla_cpu_prefer_vector_width": 512}
_COMPILED: dict[Any, Any] = {}
#: The chunk programs that :mod:`~mcrender.stats.programs` may keep on disk, with the
#: structure of their results from (static, dynamic): a loop returns its carry, a
#: slicing that many copies of it, a pooling one of its slices; the prologue's is
#: found by a trace (and kept in the file).
_OUT_TREES = {
    _PROLOGUE: None,
    _LOOP: lambda static, dynamic: jax.tree.structure(dynamic[-1]),
    _SLICE: lambda static, dynamic: jax.tree.structure((dynamic[0],) * static[0]),
    _POOL: lambda static, dynamic: jax.tree.structure(dynamic[0][0]),
}


class _Program:
    """A compiled program, built on first use: ``out_info`` (its result's shapes) is
    known at once, from the trace, and :func:`_compile_all` compiles several
    programs at the same time."""

    def __init__(self, out_info, build):
        self.out_info = out_info
        self.new = False
        self._build = build
        self._executable = None
        self._lock = threading.Lock()

    @property
    def ready(self) -> bool:
        return self._executable is not None

    def compile(self):
        with self._lock:
            if self._executable is None:
                self._executable = self._build()
                self._build = None
            return self._executable

    def __call__(self, *args):
        return self.compile()(*args)


def _prepared(kernel, static, dynamic, device=None) -> _Program:
    """``kernel`` traced (and lowered) for ``dynamic``, compiled later; one per
    (kernel, static arguments, argument shapes, device) in a process."""
    leaves, treedef = jax.tree.flatten(dynamic)
    avals = tuple(
        (tuple(x.shape), jnp.dtype(x.dtype))
        if hasattr(x, "shape") and hasattr(x, "dtype")
        else (np.shape(x), jnp.result_type(x))
        for x in leaves
    )
    key = (kernel, static, treedef, avals, device)
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit
    options = _CPU_OPTIONS if jax.default_backend() == "cpu" else {}
    ready = None
    if kernel in _OUT_TREES:  # a single-device chunk program: through the disk cache
        ready = programs.prepare(kernel, static, dynamic, options, _OUT_TREES[kernel],
                                 device)  # fmt: skip
    if ready is None:
        lowered = kernel.lower(*static, *dynamic)
        ready = (lowered.out_info,
                 lambda: lowered.compile(compiler_options=options))  # fmt: skip
    program = _COMPILED[key] = _Program(*ready)
    program.new = True  # traced by this call: its caller counts the time
    return program


def _compile_all(todo) -> None:
    """Compile the programs of ``todo`` not compiled yet, several at once: XLA
    compiles (and loads from the persistent cache) outside the GIL, so on two cores
    a chunk's six programs take about 15 % less time than one after the other
    (``benchmarks/README.md``, "Start-up")."""
    todo = [p for p in todo if not p.ready]
    if len(todo) <= 1:
        for p in todo:
            p.compile()
        return
    workers = min(len(todo), max(_workers(), 2))
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        for done in [pool.submit(p.compile) for p in todo]:
            done.result()


def _finish(start: float, todo) -> float:
    """Compile ``todo`` (:func:`_compile_all`); the seconds since ``start`` if any
    of them was traced or compiled since then, else 0 (all were in memory)."""
    fresh = any(p.new or not p.ready for p in todo)
    _compile_all(todo)
    for p in todo:
        p.new = False
    return time.perf_counter() - start if fresh else 0.0


def _compiled(kernel, static, dynamic, device=None):
    """``kernel`` compiled for ``dynamic``, and the seconds it took (0 if it was)."""
    start = time.perf_counter()
    program = _prepared(kernel, static, dynamic, device)
    return program, _finish(start, [program])


def _layout(lanes: int, team: int) -> tuple[int, int]:
    """(loop width, slices) of a chunk of ``lanes`` lanes: all of them in one slice,
    or (tail compaction) ``_SLICES`` slices."""
    if team != 1 or lanes < _COMPACT_FROM:
        return lanes, 1
    return -(-lanes // _SLICES), _SLICES


class _Chunk:
    """One chunk's programs: the prologue, the loop, the slicing and pooling steps.

    A chunk runs until its slowest lane is done.  On images the pixels' costs
    differ (up to 11x on the Cornell box: camera rays that leave the box against
    walks between its walls), so most lanes would idle through the tail.  With one
    lane per team (a lane's statistics are its own), a chunk's lanes are cut into
    ``_SLICES`` slices, each stepped until its active lanes fit in a ``_SLICES``-th
    of it; the lanes still active in all of them are then gathered into one slice,
    stepped to the end, and the statistics of every lane are put back in place on
    the host.  Every loop is the same program (one width): one loop is traced and
    compiled whatever the lanes, and each lane is stepped by the same machine code
    in whichever slice it is.  (Narrower loops for the tail, one program per
    width, cost about 2.4 s of a cold start each on two cores; two slices ran as
    fast as a loop at full width and one at a quarter: ``benchmarks/README.md``,
    "One loop program".)
    """

    def __init__(self, static, dynamic, device=None):
        estimator, record_depth, group, n_queries, team = static
        start = time.perf_counter()
        self.device = device
        self.prologue = self._compile(_PROLOGUE, static, dynamic)
        carry = self.prologue.out_info
        scene, _, _, _, first, valid, seed, params = dynamic
        self.width, self.slices = _layout(carry[2].shape[-1], team)
        todo = [self.prologue]
        if self.slices > 1:
            self.slice = self._compile(_SLICE, (self.slices,), (carry,))
            carry = self.slice.out_info[0]
            self.pool = self._compile(_POOL, (), ((carry,) * self.slices,))
            todo += [self.slice, self.pool]
        args = (scene, first, valid, seed, params, np.int32(0), carry)
        self.loop = self._compile(_LOOP, (estimator, record_depth, group, team), args)
        self.compile_seconds = _finish(start, [self.loop, *todo])  # the longest first

    def _compile(self, kernel, static, dynamic):
        return _prepared(kernel, static, dynamic, self.device)

    def __call__(self, dynamic):
        scene, _, _, _, first, valid, seed, params = dynamic
        carry = self.prologue(*dynamic)
        loop_args = (scene, first, valid, seed, params)
        levels = _queue(self, carry, loop_args)
        ((stats, counts, busy),), slots = _lane_statistics(
            levels, lambda x: np.asarray(x)[None], 1
        )
        return stats, counts, float(busy.sum()) / max(slots[0], 1.0)


def _queue(programs, carry, loop_args) -> list:
    """Queue a chunk's loops after its prologue's ``carry`` (the slices, each to a
    ``slices``-th of its width, then their pool to the end); returns per loop (its
    width, iterations before, after, lane statistics, lane indices or None), device
    arrays all: the host reads them once every program is queued.  ``programs``: a
    :class:`_Chunk` or :class:`_Group`."""

    def loop(stop, part):
        before = part[-1]
        part = programs.loop(*loop_args, np.int32(stop), part)
        return part, (programs.width, before, part[-1], (part[5], part[6], part[7]),
                      part[0].index)  # fmt: skip

    if programs.slices == 1:
        carry, level = loop(0, carry)
        return [(*level[:4], None)]
    # the prologue's (zero) statistics of every lane first: each slice's overwrite them
    levels = [(0, carry[-1], carry[-1], (carry[5], carry[6], carry[7]), None)]
    parts = []
    for part in programs.slice(carry):
        part, level = loop(programs.width // programs.slices, part)
        parts.append(part)
        levels.append(level)
    levels.append(loop(0, programs.pool(tuple(parts)))[1])
    return levels


def _lane_statistics(levels, split, size: int):
    """The lane statistics of ``size`` chunks run together, each loop's lanes put
    back in their places (a lane index of -1 is padding); and each chunk's
    lane-steps (slots).

    ``split`` maps a device array of the chunks' values to [size, one chunk's...]."""
    final = None
    slots = np.zeros(size)
    for width, before, after, part, where in levels:
        steps = np.asarray(after, np.int64) - np.asarray(before, np.int64)
        slots += steps.reshape(size) * width
        part = jax.tree.map(split, part)
        if where is None:
            final = jax.tree.map(np.array, part)
        else:  # each chunk's lane statistics back in their places
            where = split(where)

            def put(full, new, where=where):
                for d in range(size):
                    real = where[d] >= 0
                    full[d][..., where[d][real]] = new[d][..., real]
                return full

            final = jax.tree.map(put, final, part)
    return [jax.tree.map(lambda x, d=d: x[d], final) for d in range(size)], slots


#: The mesh axis of the local devices (:class:`_Group`).
_AXIS = "chunks"
#: Which kernel arguments are one per chunk (stacked on the mesh axis); the others
#: (scene, seed, parameters, a loop's stop width) are the same for every chunk.
_STACKED = {
    _prologue: (False, True, True, True, True, True, False, False),
    _loop: (False, True, True, False, False, False, True),
    _slice: (True,),
    _pool: (True,),
}


def _ndim(x) -> int:
    return len(x.shape) if hasattr(x, "shape") else np.ndim(x)


def _scalars(fn, args) -> tuple:
    """Which leaves of ``fn``'s per-chunk arguments ``args`` (one chunk's) are
    scalars: per argument, a flag per leaf, or None for an argument shared by all."""
    return tuple(tuple(_ndim(x) == 0 for x in jax.tree.leaves(a)) if s else None
                 for a, s in zip(args, _STACKED[fn], strict=True))  # fmt: skip


def _own(fn, scalars):
    """``fn`` on one device's own chunk, with that chunk's shapes exactly.

    Across the mesh, a per-chunk array is the D chunks' arrays concatenated on their
    first axis (a device's block is its own array, no reshape), a scalar the vector
    of the D chunks' scalars (a device's block: shape [1])."""

    def body(*args):
        own = []
        for a, flags in zip(args, scalars, strict=True):
            if flags is not None:
                leaves, tree = jax.tree.flatten(a)
                pairs = zip(leaves, flags, strict=True)
                a = tree.unflatten([x.reshape(()) if f else x for x, f in pairs])
            own.append(a)
        out = fn(*own)
        return jax.tree.map(lambda x: x.reshape((1,)) if x.ndim == 0 else x, out)

    return body


@functools.cache
def _mesh_kernel(fn, n_static: int, devices: tuple):
    """``fn`` (static arguments first, then which per-chunk leaves are scalars)
    mapped over a mesh of ``devices``, each device running it alone on its chunk:
    one program for all of them."""
    mesh = jax.sharding.Mesh(np.array(devices), (_AXIS,))
    specs = tuple(P(_AXIS) if s else P() for s in _STACKED[fn])

    def kernel(*args):
        scalars = args[n_static]
        own = _own(functools.partial(fn, *args[:n_static]), scalars)
        mapped = jax.shard_map(own, mesh=mesh, in_specs=specs, out_specs=P(_AXIS),
                               check_vma=False)  # fmt: skip
        return mapped(*args[n_static + 1 :])

    return jax.jit(kernel, static_argnums=tuple(range(n_static + 1)))


class _Group:
    """:class:`_Chunk` on D > 1 local devices at once: each program compiled once,
    ``shard_map``-ped over the devices, chunk j of a call on device j.

    Every device steps its own while_loop to its own end (no collectives), so a
    device computes what :class:`_Chunk` computes alone, bit for bit; a program
    returns when the last device is done.  Tail compaction as in :class:`_Chunk`, per
    device: each one slices and pools its own lanes, and the host puts back each
    device's lane statistics.  A call of fewer than D chunks fills the other
    devices with a chunk of no samples (every lane idle from the start: no step), so
    one compiled program serves any count."""

    def __init__(self, static, dynamic, devices):
        estimator, record_depth, group, n_queries, team = static
        self.devices = tuple(devices)
        self.size = len(self.devices)
        mesh = jax.sharding.Mesh(np.array(self.devices), (_AXIS,))
        self.stacked = jax.sharding.NamedSharding(mesh, P(_AXIS))
        scene, *_, seed, params = dynamic
        replicated = jax.sharding.NamedSharding(mesh, P())
        self.shared = jax.device_put((scene, seed, params), replicated)
        start = time.perf_counter()
        chunk = self._stack([dynamic] * self.size)
        scene, seed, params = self.shared
        block, ids, nq, first, ns = chunk
        one = dynamic  # one chunk's arguments: which leaves are scalars
        self.prologue = self._compile(_prologue, static, (scene, *chunk, seed, params),
                                      one)  # fmt: skip
        carry = self.prologue.out_info
        one_carry = jax.eval_shape(functools.partial(_prologue, *static), *dynamic)
        self.width, self.slices = _layout(one_carry[2].shape[-1], team)
        todo = [self.prologue]
        if self.slices > 1:
            self.slice = self._compile(_slice, (self.slices,), (carry,), (one_carry,))
            carry = self.slice.out_info[0]
            one_carry = jax.eval_shape(functools.partial(_slice, self.slices),
                                       one_carry)[0]  # fmt: skip
            parts, one_parts = (carry,) * self.slices, (one_carry,) * self.slices
            self.pool = self._compile(_pool, (), (parts,), (one_parts,))
            todo += [self.slice, self.pool]
        args = (scene, first, ns, seed, params, np.int32(0), carry)
        one = (None, dynamic[4], dynamic[5], None, None, None, one_carry)
        self.loop = self._compile(_loop, (estimator, record_depth, group, team), args,
                                  one)  # fmt: skip
        self.compile_seconds = _finish(start, [self.loop, *todo])  # the longest first

    def _compile(self, fn, static, dynamic, one):
        kernel = _mesh_kernel(fn, len(static), self.devices)
        static = (*static, _scalars(fn, one))
        return _prepared(kernel, static, dynamic)

    def _stack(self, dynamics):
        """The per-chunk arguments of D chunks across the mesh (:func:`_own`), chunk
        j on device j."""

        def join(*xs):
            xs = [np.asarray(x) for x in xs]
            return np.stack(xs) if xs[0].ndim == 0 else np.concatenate(xs)

        own = [d[1:6] for d in dynamics]
        return jax.device_put(jax.tree.map(join, *own), self.stacked)

    def _split(self, x):
        """A per-chunk array across the mesh -> [D, one chunk's shape...]."""
        x = np.asarray(x)
        return x.reshape((self.size, x.shape[0] // self.size) + x.shape[1:])

    def __call__(self, dynamics: list) -> list:
        k = len(dynamics)
        last = dynamics[-1]
        idle = (*last[:5], np.int32(0), *last[6:])  # no samples: no step
        chunk = self._stack(list(dynamics) + [idle] * (self.size - k))
        scene, seed, params = self.shared
        first, valid = chunk[3], chunk[4]
        carry = self.prologue(scene, *chunk, seed, params)
        levels = _queue(self, carry, (scene, first, valid, seed, params))
        outs, slots = _lane_statistics(levels, self._split, self.size)
        return [(stats, counts, float(busy.sum()) / max(slots[d], 1.0))
                for d, (stats, counts, busy) in enumerate(outs[:k])]  # fmt: skip


def _workers() -> int:
    """Chunks run at once: one per core on the CPU, one per device on accelerators."""
    if jax.default_backend() != "cpu":
        return len(jax.local_devices())
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS), len(jax.local_devices()))


def _as_rays(rays: Ray) -> Ray:
    origin = jnp.asarray(rays.origin, jnp.float32).reshape(-1, 3)
    direction = jnp.asarray(rays.direction, jnp.float32).reshape(-1, 3)
    if origin.shape != direction.shape:
        raise ValueError("rays.origin and rays.direction must have the same shape")
    return Ray(origin, direction)


def _plan(n_queries: int, n: int, chunk: int, lanes: int):
    """Queries per block, samples per chunk and lanes per query."""
    samples_per_chunk = max(1, min(n, chunk, MAX_CHUNK))
    queries_per_block = max(1, min(n_queries, chunk // samples_per_chunk, lanes))
    group = max(1, min(samples_per_chunk, lanes // queries_per_block))
    team = min(TEAM, group)
    group = group // team * team
    return queries_per_block, samples_per_chunk, group, team


def _split(qb, sc, group, team, lanes, parts: int):
    """A plan of up to ``parts`` times as many chunks: each chunk's samples are
    split, down to 32 samples a lane, so that a run of 1e6 samples of one query keeps
    several cores busy.

    The blocks keep their queries: an image of 64x64 pixels at 64 spp runs as two
    chunks of 32 samples of all 4096 pixels.  (Re-planning from the smaller chunk
    instead made each block one pixel: 8192 chunks, 45x slower; benchmarks/README.md.)
    """
    split = min(parts, sc // (32 * group))
    if split <= 1:
        return qb, sc, group, team
    sc = -(-sc // split)
    group = max(1, min(sc, lanes // qb))
    team = min(TEAM, group)
    return qb, sc, group // team * team, team


def grid(
    n_queries: int, n: int, chunk: int = DEFAULT_CHUNK, lanes: int = DEFAULT_LANES
):
    """The canonical chunk grid of a run: (queries per block, samples per chunk,
    lanes per query, lanes per team).

    A fixed function of the run's size and ``chunk``/``lanes``, never of the cores,
    devices or processes that execute it: a run of fewer than :data:`GRID` chunks
    always has them split towards ``GRID`` (:func:`_split`), so the chunks, and with
    them every bit of the merged statistics, are the same on any machine layout.
    """
    qb, sc, group, team = _plan(n_queries, n, chunk, lanes)
    n_tasks = -(-n_queries // qb) * -(-n // sc)
    if n_tasks < GRID:
        qb, sc, group, team = _split(qb, sc, group, team, lanes, -(-GRID // n_tasks))
    return qb, sc, group, team


def _points_word(n: int) -> int:
    """``n`` as the uint32 ``points`` word of a stream seed: 0 ("unknown", no
    stratification over the samples) for a run of 2**32 samples or more, which a
    uint32 cannot hold (a run may take up to 2**53; ``np.uint32(n)`` raised
    OverflowError)."""
    return int(n) if int(n) < 2**32 else 0


def _check(n: int, record_depth: int) -> None:
    if int(n) != n or n < 1:
        raise ValueError(f"the number of samples must be an integer >= 1, got {n}")
    if int(record_depth) != record_depth or record_depth < 1:
        raise ValueError(f"record_depth must be an integer >= 1, got {record_depth}")


def _tasks(n_queries: int, n: int, qb: int, sc: int, scene, rays: Ray, seed, params):
    """The chunks of a run, in merge order: (block, queries in it, samples in the
    chunk, kernel arguments).  Sample-major: every block takes samples [s0, s0 + sc)
    before any takes the next ones, so a prefix of the chunks (a run stopped at a
    time limit) holds nearly the same count of every query.  The first sample of a
    chunk is a 64-bit index, passed as its (high, low) uint32 words: a run may take
    more than 2^32 samples.  ``seed`` is the run's
    :class:`~mcrender.sampling.streams.StreamSeed`."""
    blocks = []
    # gathered on the host: an eager gather on the device compiles programs
    origin, direction = np.asarray(rays.origin), np.asarray(rays.direction)
    for q0 in range(0, n_queries, qb):
        idx = np.minimum(np.arange(q0, q0 + qb), n_queries - 1)
        block = jax.device_put(Ray(origin[idx], direction[idx]))
        ids = jax.device_put(idx.astype(np.uint32))
        blocks.append((min(qb, n_queries - q0), block, ids))
    tasks = []
    for s0 in range(0, n, sc):
        ns = min(sc, n - s0)
        for b, (nq, block, ids) in enumerate(blocks):
            dynamic = (scene, block, ids, np.int32(nq), split_index(s0),
                       np.int32(ns), seed, params)  # fmt: skip
            tasks.append((b, nq, ns, dynamic))
    return tasks


# --- Sessions: processes, checkpoints, time limits ----------------------------------


class Stopped(Exception):
    """A run stopped at a chunk boundary, its deadline passed; what it had is in the
    session's store (``samples`` of ``total`` done)."""

    def __init__(self, samples: int, total: int):
        super().__init__(
            f"stopped at the time limit after {samples} of {total} samples"
        )
        self.samples, self.total = samples, total


class CheckpointMismatch(ValueError):
    """The stored state is not that of this run (another config, seed or plan)."""


class RunTooLarge(ValueError):
    """A run whose chunk plan alone cannot fit in memory (refused before its work)."""


#: Host memory the plan of one chunk takes (its task tuple, kernel arguments and
#: bookkeeping in :func:`_execute`): measured, about 2.9 KB a chunk (a run of 2**40
#: samples of one query plans 2**20 chunks in 3 GB).
TASK_BYTES = 3 * 2**10


def _check_plan(n_tasks: int, n: int, n_queries: int) -> None:
    """Refuse a run whose list of chunks would exhaust memory: ``--samples 2**53``
    (accepted as a count) planned 2**33 chunks, growing without end instead of
    starting (a hang, then the out-of-memory killer)."""
    try:
        limits.check_memory(
            n_tasks * TASK_BYTES,
            f"samples: {n} samples of {n_queries} "
            f"quer{'y' if n_queries == 1 else 'ies'} make {n_tasks:,} chunks, whose "
            "plan needs",
        )
    except ValueError as err:
        raise RunTooLarge(str(err)) from None


class Session:
    """How :func:`run` executes: on how many processes, with what store and deadline.

    Every field is optional; the default session is one process, nothing stored.

    * ``exchange``: the processes of a distributed job (:mod:`mcrender.distributed`):
      ``index`` and ``count``, ``put(key, arrays)`` and ``first(keys) -> (key,
      arrays)``, which waits for the first of ``keys`` that is set, and ``get(key)``
      (None while unset).  Chunk ``i`` of a run is computed by process ``i % count``
      and published; process 0 merges all chunks in grid order and publishes the
      merged result, which every process returns: all hold the same bits.
    * ``store``: the checkpoint (:mod:`mcrender.io.checkpoint`): ``load() -> (meta,
      arrays) | None`` and ``save(meta, arrays)``.  Process 0 saves the merged
      statistics of every finished call and of the chunks of the current one,
      at most every ``every`` seconds and when a deadline stops it.  A session made
      from a loaded state replays it: the finished calls return their stored results,
      the current one goes on after its stored chunks (the same bits as a run never
      stopped: the merge is a fixed function of the grid, :class:`_Fold`).
    * ``deadline``: a :func:`time.monotonic` time after which process 0 stops the run
      at the next chunk boundary (:class:`Stopped`, in every process).
    * ``partial``: at the deadline, process 0's call returns the statistics of the
      chunks merged so far instead (a :class:`RunResult` with ``asked`` > ``n``,
      when every block of its queries has a chunk; else :class:`Stopped`), so that
      what it has can be written; every later call raises :class:`Stopped`.  The
      stored state is the same: a resumed run gives the bits of one never stopped.

    The harness does no I/O itself: the store and the exchange are given to it.
    """

    def __init__(self, exchange=None, store=None, deadline: float | None = None,
                 every: float = 0.0, partial: bool = False):  # fmt: skip
        self.exchange, self.store, self.deadline = exchange, store, deadline
        self.every, self.partial = float(every), bool(partial)
        #: the :class:`Stopped` of the call a deadline stopped (None before)
        self.stopped: Stopped | None = None
        self.index = 0 if exchange is None else int(exchange.index)
        self.count = 1 if exchange is None else int(exchange.count)
        loaded = None if store is None else store.load()
        self.meta, self.arrays = loaded or ({"calls": [], "current": None}, {})
        self.calls = 0
        self._saved_at = time.monotonic()
        self._pending = None

    def _begin(self, fingerprint: str):
        """This call's number, and its stored result or state (None if not stored)."""
        call = self.calls
        self.calls += 1
        done = self.meta["calls"]
        current = self.meta["current"]
        if call < len(done):
            self._match(call, done[call], fingerprint)
            return call, _result_from(self.arrays, f"call{call}."), None
        if current is not None and current["call"] == call:
            self._match(call, current["fingerprint"], fingerprint)
            return call, None, current
        return call, None, None

    @staticmethod
    def _match(call: int, stored: str, fingerprint: str) -> None:
        if stored != fingerprint:
            raise CheckpointMismatch(
                f"the checkpoint is not of this run: its harness call {call} was "
                f"{stored}, this run's is {fingerprint}"
            )

    def _save(self, force: bool = False) -> None:
        """Write the state, if there is a store here and it is time to."""
        if self.store is None or self.index != 0:
            return
        now = time.monotonic()
        if not force and now - self._saved_at < self.every:
            return
        if self._pending is not None:  # the current call's state, made data now
            call, fingerprint, fold, done, seconds, busy, samples, total = self._pending
            self.arrays = {k: v for k, v in self.arrays.items()
                           if not k.startswith("current.")}  # fmt: skip
            self.arrays.update(fold.arrays("current."))
            self.arrays["current.busy"] = np.asarray(busy, np.float64)
            self.meta["current"] = {
                "call": call, "fingerprint": fingerprint, "done": done,
                "seconds": seconds, "samples": samples, "total": total,
            }  # fmt: skip
        self.store.save(self.meta, self.arrays)
        self._saved_at = now

    def _progress(self, call, fingerprint, fold, done, seconds, busy, samples, total):
        """The state of the current call after ``done`` chunks (kept by reference:
        turned into arrays only when saved)."""
        if self.store is not None:
            self._pending = (call, fingerprint, fold, done, seconds, list(busy),
                             samples, total)  # fmt: skip

    def _finish(self, call: int, fingerprint: str, result: RunResult) -> None:
        if self.store is None:  # nothing to resume from: keep nothing
            return
        self._pending = None
        self.arrays = {k: v for k, v in self.arrays.items()
                       if not k.startswith("current.")}  # fmt: skip
        self.arrays.update(_result_arrays(result, f"call{call}."))
        self.meta["calls"].append(fingerprint)
        self.meta["current"] = None
        self._save()

    def _late(self) -> bool:
        return self.deadline is not None and time.monotonic() >= self.deadline


_DEFAULT = Session()
_SESSION: contextvars.ContextVar[Session] = contextvars.ContextVar(
    "mcrender_harness_session", default=_DEFAULT
)


def stopped() -> Stopped | None:
    """The :class:`Stopped` of the current session's stopped call (None if none)."""
    return _SESSION.get().stopped


@contextlib.contextmanager
def session(s: Session):
    """Run every :func:`run` inside the block in session ``s``."""
    token = _SESSION.set(s)
    try:
        yield s
    finally:
        _SESSION.reset(token)


def _fingerprint(estimator, scene, rays, params, n, seed, record_depth, plan) -> str:
    """What makes a call's chunks what they are, in one line (a stored state must
    match it): sizes, plan, seed, estimator, and a CRC of every array."""
    crc = 0
    for leaf in jax.tree.leaves((scene, rays, params, seed)):
        crc = zlib.crc32(np.ascontiguousarray(np.asarray(leaf)).tobytes(), crc)
    q = rays.origin.shape[0]
    return (f"{estimator.name} queries={q} n={n} depth={record_depth} "
            f"plan={'/'.join(map(str, plan))} crc={crc:08x}")  # fmt: skip


# --- The merge: a fixed tree over the grid ------------------------------------------

_PART_MOMENTS = 4  # estimate, per_bounce, rays, path_length; then the roulette count


def _merge_parts(a, b):
    return tuple(mom.merge(x, y) for x, y in zip(a[:4], b[:4], strict=True)) + (
        a[4] + b[4],
    )


class _Fold:
    """The merged statistics of each block's chunks, taken in grid order.

    A binary counter per block: a chunk enters at level 0, and two entries of equal
    level merge into one of the next (earlier chunks on the left), so the tree of
    merges is a fixed function of the number of chunks, its depth (and the float64
    rounding) grows as log2 of it, and the state of a run is at most log2(chunks)
    entries a block.  :meth:`arrays` and :meth:`from_arrays` make that state data.
    """

    def __init__(self, n_blocks: int):
        self.stacks: list[list] = [[] for _ in range(n_blocks)]

    def add(self, block: int, parts) -> None:
        stack = self.stacks[block]
        level = 0
        while stack and stack[-1][0] == level:
            _, left = stack.pop()
            parts = _merge_parts(left, parts)
            level += 1
        stack.append((level, parts))

    def result(self, block: int):
        stack = self.stacks[block]
        acc = stack[-1][1]
        for _, left in reversed(stack[:-1]):
            acc = _merge_parts(left, acc)
        return acc

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        out = {}
        for b, stack in enumerate(self.stacks):
            for j, (level, parts) in enumerate(stack):
                key = f"{prefix}b{b}.{j}."
                out[key + "level"] = np.asarray(level)
                out.update(_parts_arrays(parts, key))
        return out

    @classmethod
    def from_arrays(cls, n_blocks: int, arrays, prefix: str) -> _Fold:
        fold = cls(n_blocks)
        for b in range(n_blocks):
            j = 0
            while f"{prefix}b{b}.{j}.level" in arrays:
                key = f"{prefix}b{b}.{j}."
                fold.stacks[b].append(
                    (int(arrays[key + "level"]), _parts_from(arrays, key))
                )
                j += 1
        return fold


def _parts_arrays(parts, key: str) -> dict[str, np.ndarray]:
    out = {f"{key}{i}": np.stack([np.asarray(f, np.float64) for f in m])
           for i, m in enumerate(parts[:_PART_MOMENTS])}  # fmt: skip
    out[f"{key}rr"] = np.asarray(parts[4], np.float64)
    return out


def _parts_from(arrays, key: str):
    ms = tuple(mom.Moments(*np.asarray(arrays[f"{key}{i}"], np.float64))
               for i in range(_PART_MOMENTS))  # fmt: skip
    return ms + (np.asarray(arrays[f"{key}rr"], np.float64),)


def _result_arrays(res: RunResult, key: str) -> dict[str, np.ndarray]:
    parts = (res.estimate, res.per_bounce, res.rays, res.path_length,
             res.terminated_by_rr)  # fmt: skip
    out = _parts_arrays(parts, key)
    out[key + "scalars"] = np.asarray(
        [res.n, res.seconds, res.compile_seconds, res.lane_occupancy], np.float64
    )
    return out


def _result_from(arrays, key: str) -> RunResult:
    est, pb, ray_s, len_s, rr = _parts_from(arrays, key)
    n, seconds, compile_seconds, occupancy = (float(x) for x in arrays[key + "scalars"])
    return RunResult(est, pb, ray_s, len_s, rr, int(n), seconds, compile_seconds,
                     occupancy)  # fmt: skip


# --- Running a call -----------------------------------------------------------------


def _chunk_parts(out, qb: int, tpg: int):
    """A chunk's kernel output -> its (estimate, per_bounce, rays, path_length,
    roulette count) on the host, in float64, and its lane occupancy."""
    (est_s, pb_s, aux_s), (count, n_rr), occupancy = out
    count = np.asarray(count)
    est = _host_moments(count, est_s, tpg)
    if pb_s is None:
        pb = est
    else:
        pb = _host_moments(count, pb_s, tpg)
        pb = mom.Moments(*(f.reshape(qb, -1, 4) for f in pb))
    aux = _host_moments(count, aux_s, tpg)
    ray_s = mom.Moments(*(f[:, 0] for f in aux))
    len_s = mom.Moments(*(f[:, 1] for f in aux))
    rr = np.asarray(n_rr, np.float64).reshape(qb, tpg).sum(axis=1)
    return (est, pb, ray_s, len_s, rr), float(occupancy)


class _Devices:
    """The chunk programs on every local device, compiled once for all of them.

    One device: a :class:`_Chunk` on it, one chunk a call.  D > 1 devices: a
    :class:`_Group` whose programs are ``shard_map``-ped over a one-axis mesh of the
    local devices, D chunks a call, chunk j of a group on device j.  Each device runs
    the single-device program on its own chunk (no collectives), so which device, or
    which group, runs a chunk does not change its bits."""

    def __init__(self, static, dynamic):
        self.devices = jax.local_devices()
        self.size = len(self.devices)
        if self.size > 1:
            self.program = _Group(static, dynamic, self.devices)
        else:
            device = self.devices[0]
            scene, *_, seed, params = dynamic
            self.shared = jax.device_put((scene, seed, params), device)
            self.program = _Chunk(static, self._on(dynamic), device)
        self.compile_seconds = self.program.compile_seconds

    def _on(self, dynamic):
        scene, seed, params = self.shared
        _, block, ids, nq, first, ns, _, _ = dynamic
        moved = jax.device_put((block, ids, nq, first, ns), self.devices[0])
        return (scene, *moved, seed, params)

    def __call__(self, dynamics: list) -> list:
        """The outputs of up to ``size`` chunks (kernel arguments), run at once."""
        if self.size > 1:
            return self.program(dynamics)
        return [self.program(self._on(d)) for d in dynamics]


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
    stream: streams.Stream | None = None,
    replicates: int = 0,
) -> RunResult:
    """Take ``n`` samples of ``estimator`` for each query ray; return their statistics.

    The chunks of the run are a fixed grid (:func:`grid`), merged in float64 in a
    fixed order (:class:`_Fold`), whoever computes them: the results are the same
    bits on any number of cores, local devices (each runs its share of the chunks)
    and processes (the current :class:`Session`, which may also store the run's
    state and stop it at a deadline).

    Args:
        estimator: any :class:`~mcrender.types.Estimator`.
        scene: a registered scene pytree.
        rays: query rays, ``origin``/``direction`` of shape [3] or [Q, 3].
        params: the estimator's traced parameters (e.g. ``PathParams``).
        n: samples per query (any count: indices are 64-bit).
        seed: stream seed (uint32); sample s of query q has address (seed, q, s),
            s a 64-bit index (:func:`mcrender.sampling.streams.wide_key`).
        record_depth: K rows of per-depth statistics (last row: depth >= K - 1).
        chunk: at most this many samples per compiled call (bounds the time between
            progress updates).  On the CPU, chunks run concurrently, one per core.
        lanes: walks stepped in parallel by each chunk.
        on_chunk: called with the number of samples done after each chunk, in order.
        stream: how addresses become uniforms (default: independent uniforms,
            :data:`mcrender.sampling.streams.INDEPENDENT`).
        replicates: 0 for the statistics of the ``n`` samples; R >= 2 for
            randomised QMC: R independent randomisations of ``n`` points each
            (:func:`run_replicated`), whose statistics are those of the R
            replicate means.

    Returns:
        The run's statistics; in a partial session stopped by its deadline, those
        of the chunks merged so far (``asked`` > ``n``, see :class:`Session`).

    Raises:
        Stopped: the session's deadline passed (the state is in its store).
        CheckpointMismatch: the session's stored state is of another run.
    """
    if replicates:
        return run_replicated(
            estimator, scene, rays, params, n, replicates, seed=seed,
            record_depth=record_depth, chunk=chunk, lanes=lanes, on_chunk=on_chunk,
            stream=stream,
        )  # fmt: skip
    _check(n, record_depth)
    seed = streams.stream_seed(_seed_word(seed), _points_word(n), stream)
    rays = _as_rays(rays)
    n_queries = rays.origin.shape[0]
    qb, sc, group, team = plan = grid(n_queries, n, chunk, lanes)
    _check_plan(-(-n_queries // qb) * -(-n // sc), n, n_queries)
    sess = _SESSION.get()
    if sess.stopped is not None:  # a previous call was stopped: nothing more runs
        raise sess.stopped
    fingerprint = (
        ""
        if sess.store is None
        else _fingerprint(estimator, scene, rays, params, n, seed, record_depth, plan)
    )
    call, stored, current = _stored(sess, fingerprint, n_queries, record_depth)
    if stored is not None:
        if on_chunk is not None:
            on_chunk(n_queries * n)
        return stored
    static = (estimator, int(record_depth), group, qb, team)
    tasks = _tasks(n_queries, n, qb, sc, scene, rays, seed, params)
    n_blocks = -(-n_queries // qb)
    first, fold, busy, before = 0, _Fold(n_blocks), [], 0.0
    if current is not None:
        first, before, fold, busy = _resumed(current, sess.arrays, tasks, n_blocks, qb,
                                             record_depth)  # fmt: skip
        if on_chunk is not None:
            on_chunk(sum(t[1] * t[2] for t in tasks[:first]))
    programs = _Devices(static, tasks[0][3])
    layout = (qb, group // team)
    stats, start = _execute(sess, call, tasks, first, programs, fold, busy, layout,
                            on_chunk, fingerprint, before)  # fmt: skip
    if isinstance(stats, _Partial):  # process 0 at a deadline, Session(partial=True)
        return _partial_result(stats, tasks, fold, n_queries, qb, n, record_depth,
                               programs.compile_seconds)  # fmt: skip
    if sess.index != 0:  # process 0's merge of every chunk
        result = _result_from(stats, "")
        sess._finish(call, fingerprint, result)
        return result
    end, occupancy = stats
    result = RunResult(
        **_merged(fold, n_queries, qb, record_depth, np.full(n_blocks, n)),
        n=int(n),
        seconds=before + end - start,
        compile_seconds=programs.compile_seconds,
        lane_occupancy=occupancy,
    )
    if sess.exchange is not None:
        sess.exchange.put(f"c{call}/result", _result_arrays(result, ""))
    sess._finish(call, fingerprint, result)
    return result


#: What a damaged or edited checkpoint raises while its state is read back.
_STATE_ERRORS = (KeyError, IndexError, TypeError, ValueError, AttributeError)


def _damaged(err) -> CheckpointMismatch:
    return CheckpointMismatch(
        f"the checkpoint's state of this run is damaged ({type(err).__name__}: {err})"
    )


def _part_shapes(queries: int, record_depth: int, result: bool = False) -> tuple:
    """Shapes of the (estimate, per_bounce, rays, path_length, roulette count)
    arrays of ``queries`` queries, as :func:`_parts_arrays` stores a chunk's parts
    (per_bounce is the estimate itself for ``record_depth`` 1) or, with ``result``,
    a :class:`RunResult` (per_bounce always [Q, K, 4])."""
    fields = len(mom.Moments._fields)
    per_bounce = (fields, queries, record_depth, 4) if record_depth > 1 or result else (
        fields, queries, 4)  # fmt: skip
    return ((fields, queries, 4), per_bounce, (fields, queries), (fields, queries),
            (queries,))  # fmt: skip


def _check_parts(arrays, key: str, shapes: tuple, result: bool = False) -> None:
    """The stored parts under ``key`` have ``shapes`` and values that samples give
    (:func:`_check_moments`): the estimate and its terms hold the same samples, so
    do the rays and path lengths, and the roulette count (the fraction, in a
    ``result``) is one of the walks."""
    names = [f"{key}{i}" for i in range(_PART_MOMENTS)] + [f"{key}rr"]
    for name, shape in zip(names, shapes, strict=True):
        got = np.shape(arrays[name])
        if got != shape or np.asarray(arrays[name]).dtype.kind != "f":
            raise ValueError(f"{name} is {got}, not {shape} floats")
    counts = [_check_moments(np.asarray(arrays[n], np.float64), n) for n in names[:-1]]
    walks = counts[2]

    def per_query(i):
        return counts[i].reshape(len(walks), -1)

    # each query: one count for the estimate's channels and terms, one for the walks
    for first, other in ((0, 0), (0, 1), (2, 3)):
        if not np.all(per_query(other) == per_query(first)[:, :1]):
            raise ValueError(f"{names[other]}: sample counts unlike {names[first]}'s")
    rr = np.asarray(arrays[names[-1]], np.float64)
    most = np.ones_like(walks) if result else walks
    if not np.all((rr >= 0) & (rr <= most) & (result | (rr == np.floor(rr)))):
        raise ValueError(f"{names[-1]}: walks ended by roulette that no run gives")


def _check_moments(m: np.ndarray, name: str) -> np.ndarray:
    """The sample counts of the stored moments ``m`` ([fields, ...], the fields of
    :class:`Moments`), after checking what holds for any samples: whole counts of
    at least 0, the values of no samples where the count is 0, and where the samples
    were finite (finite min and max) a mean between them, finite higher moments
    and m2 >= 0.  NaN or infinite samples (an estimator's own) make min or max
    non-finite, and their moments are taken as they are."""
    count, mean, m2, m3, m4, lo, hi = m
    if not np.all(np.isfinite(count) & (count >= 0) & (count == np.floor(count))):
        raise ValueError(f"{name}: sample counts that are not whole numbers >= 0")
    empty = count == 0
    none = (mean == 0) & (m2 == 0) & (m3 == 0) & (m4 == 0) & (lo == np.inf) & (
        hi == -np.inf)  # fmt: skip
    if not np.all(none | ~empty):
        raise ValueError(f"{name}: the moments of no samples are not empty")
    finite = ~empty & np.isfinite(lo) & np.isfinite(hi)
    span = np.where(finite, hi - lo, 0.0)
    scale = np.where(finite, np.maximum(np.abs(lo), np.abs(hi)), 0.0)
    tol = 1e-3 * span + 1e-6 * scale
    ok = (lo <= hi) & (mean >= lo - tol) & (mean <= hi + tol) & (m2 >= 0) & (
        np.isfinite(m2) & np.isfinite(m3) & np.isfinite(m4))  # fmt: skip
    if not np.all(ok | ~finite):
        raise ValueError(f"{name}: moments that no finite samples have")
    return count


def _stored(sess, fingerprint, n_queries: int, record_depth: int):
    """:meth:`Session._begin`, its stored result checked against this call."""
    try:
        call, stored, current = sess._begin(fingerprint)
        if stored is not None:
            key = f"call{call}."
            shapes = _part_shapes(n_queries, record_depth, result=True)
            _check_parts(sess.arrays, key, shapes, result=True)
            scalars = np.asarray(sess.arrays[key + "scalars"], np.float64)
            if scalars.shape != (4,) or not np.all(np.isfinite(scalars)):
                raise ValueError(f"{key}scalars: {scalars.tolist()}")
    except CheckpointMismatch:
        raise
    except _STATE_ERRORS as err:
        raise _damaged(err) from None
    return call, stored, current


def _resumed(current: dict, arrays, tasks, n_blocks: int, qb: int, record_depth: int):
    """(chunks done, seconds, fold, lane occupancies) of the stored current call,
    checked against this run's grid: the chunks done, the merge state each block
    must then have (:class:`_Fold`'s binary counter), the arrays' shapes."""
    try:
        done, seconds = current["done"], current["seconds"]
        if isinstance(done, bool) or not isinstance(done, int) or not (
                0 <= done <= len(tasks)):  # fmt: skip
            raise ValueError(f"{done!r} chunks done of {len(tasks)}")
        if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not (
                math.isfinite(seconds) and seconds >= 0):  # fmt: skip
            raise ValueError(f"{seconds!r} seconds")
        busy = np.asarray(arrays["current.busy"], np.float64)
        if busy.shape != (done,) or not np.all((busy >= 0.0) & (busy <= 1.0)):
            raise ValueError(f"lane occupancies of shape {busy.shape}")
        fold = _Fold.from_arrays(n_blocks, arrays, "current.")
        counts = np.bincount([t[0] for t in tasks[:done]], minlength=n_blocks)
        shapes = _part_shapes(qb, record_depth)
        for b, stack in enumerate(fold.stacks):
            c = int(counts[b])
            want = [k for k in reversed(range(c.bit_length())) if c >> k & 1]
            if [level for level, _ in stack] != want:
                raise ValueError(f"block {b} holds no merge of {c} chunks")
            for j in range(len(stack)):
                _check_parts(arrays, f"current.b{b}.{j}.", shapes)
    except _STATE_ERRORS as err:
        raise _damaged(err) from None
    return done, float(seconds), fold, list(busy)


def _merged(fold, n_queries, qb, record_depth, samples) -> dict:
    """The statistics fields of a :class:`RunResult` from each block's merged
    chunks (``samples``: how many each block's queries hold)."""
    blocks = []
    for b in range(len(samples)):
        nq = min(qb, n_queries - b * qb)
        merged = fold.result(b)
        blocks.append([_head(m, nq) for m in merged[:4]]
                      + [merged[4][:nq] / samples[b]])  # fmt: skip
    fields = [_concat([b[i] for b in blocks]) for i in range(4)]
    per_bounce = fields[1]
    if record_depth == 1:
        per_bounce = mom.Moments(*(np.asarray(f)[:, None] for f in fields[0]))
    return {"estimate": fields[0], "per_bounce": per_bounce, "rays": fields[2],
            "path_length": fields[3],
            "terminated_by_rr": np.concatenate([b[4] for b in blocks])}  # fmt: skip


class _Partial(NamedTuple):
    """What :func:`_execute` returns when a partial session stopped the run."""

    done: int  # chunks merged
    seconds: float
    occupancy: float


def _partial_result(stopped: _Partial, tasks, fold, n_queries, qb, n, record_depth,
                    compile_seconds) -> RunResult:  # fmt: skip
    """The statistics of the first ``stopped.done`` chunks of a run (every block has
    one at least): per query the samples it holds; ``n`` the fewest."""
    held = np.zeros(-(-n_queries // qb), np.int64)
    for b, _, ns, _ in tasks[: stopped.done]:
        held[b] += ns
    return RunResult(
        **_merged(fold, n_queries, qb, record_depth, held),
        n=int(held.min()),
        seconds=stopped.seconds,
        compile_seconds=compile_seconds,
        lane_occupancy=stopped.occupancy,
        asked=int(n),
    )


def _execute(sess, call, tasks, first, programs, fold, busy, layout, on_chunk,
             fingerprint, before):  # fmt: skip
    """Run this process's chunks of ``tasks[first:]``.  Process 0 folds every chunk
    (its own and the others') into ``fold`` in grid order and returns ((end time,
    mean lane occupancy), start time); another process publishes its chunks and
    returns the arrays of the merged result that process 0 publishes."""
    qb, tpg = layout
    p, count, exchange = sess.index, sess.count, sess.exchange
    tag = f"c{call}"
    mine = [i for i in range(first, len(tasks)) if i % count == p]
    stop = threading.Event()
    total = sum(t[1] * t[2] for t in tasks)

    # D local devices run D chunks a call (_Devices): this process's chunks in
    # groups of D, in order; the thread pool runs groups
    size = programs.size
    groups = [mine[j : j + size] for j in range(0, len(mine), size)]
    group_of = {i: g for g, members in enumerate(groups) for i in members}

    def execute(g):
        if stop.is_set() or (p and exchange.get(f"{tag}/end") is not None):
            return None  # process 0 stopped the run (a deadline)
        members = groups[g]
        outs = programs([tasks[i][3] for i in members])
        results = {}
        for i, out in zip(members, outs, strict=True):
            parts, occupancy = _chunk_parts(out, qb, tpg)
            if p:
                exchange.put(f"{tag}/t{i}", _payload(parts, occupancy))
            results[i] = parts, occupancy, time.perf_counter()
        return results

    workers = min(-(-_workers() // size), max(1, len(groups)))
    pool = ThreadPoolExecutor(workers) if workers > 1 else None
    start = time.perf_counter()
    end = start
    futures = {}
    if pool is not None:
        futures = {g: pool.submit(execute, g) for g in range(len(groups))}
    held = {}  # without a pool: the group of the chunk asked for

    def mine_done(i):
        g = group_of[i]
        if pool is not None:
            results = futures[g].result()
        else:
            if g not in held:
                held.clear()
                held[g] = execute(g)
            results = held[g]
        return None if results is None else results[i]

    done_samples = sum(t[1] * t[2] for t in tasks[:first])
    try:
        if p:  # a worker: its chunks, then the merged result (or the stop)
            for i in mine:
                mine_done(i)
            key, data = exchange.first([f"{tag}/result", f"{tag}/end"])
            if key.endswith("/end"):
                raise Stopped(int(data["samples"]), total)
            return data, start
        if first < len(tasks) and sess._late():
            return _stop(sess, call, fingerprint, fold, first, before, busy,
                         done_samples, total, exchange, tag), start  # fmt: skip
        for i in range(first, len(tasks)):
            b, nq, ns, _ = tasks[i]
            if i % count == 0:
                parts, occupancy, finished = mine_done(i)
                end = max(end, finished)
            else:
                _, data = exchange.first([f"{tag}/t{i}"])
                parts, occupancy = _unpayload(data)
                end = time.perf_counter()
            fold.add(b, parts)
            busy.append(occupancy)
            done_samples += nq * ns
            if on_chunk is not None:
                on_chunk(nq * ns)
            seconds = before + end - start
            sess._progress(call, fingerprint, fold, i + 1, seconds, busy,
                           done_samples, total)  # fmt: skip
            if i + 1 < len(tasks) and sess._late():
                return _stop(sess, call, fingerprint, fold, i + 1, seconds, busy,
                             done_samples, total, exchange, tag), start  # fmt: skip
            sess._save()
    finally:
        stop.set()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return (end, float(np.mean(busy))), start


def _stop(sess, call, fingerprint, fold, done, seconds, busy, samples, total,
          exchange, tag):  # fmt: skip
    """Process 0 at a passed deadline: store the state, tell the others, stop.

    Raises :class:`Stopped`, or in a partial session (``Session(partial=True)``)
    whose every block has a chunk merged, returns a :class:`_Partial` for the
    statistics so far (later calls of the session raise :class:`Stopped`)."""
    sess._progress(call, fingerprint, fold, done, seconds, busy, samples, total)
    sess._save(force=True)
    if exchange is not None:
        exchange.put(f"{tag}/end", {"samples": np.asarray(samples)})
    sess.stopped = Stopped(samples, total)
    if sess.partial and all(fold.stacks):
        return _Partial(done, seconds, float(np.mean(busy)))
    raise sess.stopped


def _payload(parts, occupancy) -> dict[str, np.ndarray]:
    out = _parts_arrays(parts, "")
    out["occupancy"] = np.asarray(occupancy, np.float64)
    return out


def _unpayload(arrays):
    return _parts_from(arrays, ""), float(arrays["occupancy"])


def _seed_word(seed) -> int:
    seed = int(seed)
    if not 0 <= seed < 2**32:
        raise ValueError(f"a seed is a uint32 in [0, 2**32), got {seed}")
    return seed


def run_replicated(
    estimator: Estimator,
    scene,
    rays: Ray,
    params,
    points: int,
    replicates: int,
    seed: int = 0,
    record_depth: int = 8,
    chunk: int = DEFAULT_CHUNK,
    lanes: int = DEFAULT_LANES,
    on_chunk: Callable[[int], None] | None = None,
    stream: streams.Stream | None = None,
) -> RunResult:
    """Randomised QMC: R independent randomisations of ``points`` samples each.

    The samples of one randomisation are not independent (a low-discrepancy point
    set is built so that they are not), so their sample variance says nothing about
    the error of their mean.  The error comes from the spread *between*
    randomisations: replicate r runs the stream with the seed word
    :func:`~mcrender.sampling.streams.replicate_seed` (seed, r) and sample indices
    0 … N - 1, and its mean is one draw of an unbiased estimator of the integral.

    Returns a :class:`RunResult` whose ``estimate`` and ``per_bounce`` are the
    moments of the R replicate means (count R: a t-test on them has R - 1 degrees of
    freedom, and ``stderr`` is the error of the overall mean), while ``rays`` and
    ``path_length`` are per-sample costs over all R × N samples; ``n`` is R × N,
    ``replicates`` R and ``points`` N.  The replicates run one after another through
    the same compiled program (the seed is traced).

    In a partial session (:class:`Session`) stopped by its deadline in replicate
    r >= 2, the result holds the r whole replicates before it (``replicates`` r,
    ``n`` r × N, ``asked`` R × N); stopped earlier, :class:`Stopped`.
    """
    _check(points, record_depth)
    replicates = int(replicates)
    if replicates < 2:
        raise ValueError(
            f"randomised QMC needs at least 2 replicates for an error bar, "
            f"got {replicates}"
        )
    word = _seed_word(seed)
    runs = []
    for r in range(replicates):
        try:
            res = run(
                estimator, scene, rays, params, points,
                seed=int(streams.replicate_seed(word, r)), record_depth=record_depth,
                chunk=chunk, lanes=lanes, on_chunk=on_chunk, stream=stream,
            )  # fmt: skip
        except Stopped:
            res = None
        if res is None or res.partial:  # a deadline stopped replicate r
            # a stopped replicate's points are not a point set: no mean to use;
            # the replicates before it are whole randomisations, an error bar
            # needs two (the stored state still holds replicate r's chunks)
            if len(runs) < 2 or not _SESSION.get().partial:
                raise stopped()
            break
        runs.append(res)
    means = np.stack([np.asarray(res.estimate.mean) for res in runs])
    pb_means = np.stack([np.asarray(res.per_bounce.mean) for res in runs])
    return RunResult(
        estimate=mom.from_samples_host(means, axis=0),
        per_bounce=mom.from_samples_host(pb_means, axis=0),
        rays=mom.merge_all([res.rays for res in runs]),
        path_length=mom.merge_all([res.path_length for res in runs]),
        terminated_by_rr=np.mean([res.terminated_by_rr for res in runs], axis=0),
        n=int(points) * len(runs),
        seconds=sum(res.seconds for res in runs),
        compile_seconds=sum(res.compile_seconds for res in runs),
        lane_occupancy=float(np.mean([res.lane_occupancy for res in runs])),
        replicates=len(runs),
        points=int(points),
        asked=int(points) * replicates if len(runs) < replicates else 0,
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
    stream: streams.Stream | None = None,
    points: int = 0,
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
    static = (estimator, int(record_depth), int(n))
    seed = streams.stream_seed(_seed_word(seed), points, stream)
    dynamic = (scene, rays, split_index(first_sample), np.int32(n), seed, params)
    program, _ = _compiled(_SAMPLES, static, dynamic)
    return program(*dynamic)


def _samples(estimator, record_depth, n, scene, rays, first, _n, seed, params):
    def one(q, ray_o, ray_d, s):
        key = offset_key(seed, q.astype(jnp.uint32), first, s)
        return sample(estimator, key, scene, Ray(ray_o, ray_d), params, record_depth)

    # one vmap over the (query, sample) pairs, not one per axis: batching a while
    # loop re-traces its body until the batched carries settle, and nested vmaps
    # repeat that at each level (most of a compile's time)
    queries = rays.origin.shape[0]
    q = jnp.repeat(jnp.arange(queries), n)
    s = jnp.tile(jnp.arange(n), queries)
    out = jax.vmap(one)(q, rays.origin[q], rays.direction[q], s)
    return jax.tree.map(lambda x: x.reshape(queries, n, *x.shape[1:]), out)


_SAMPLES = jax.jit(_samples, static_argnums=(0, 1, 2))
_OUT_TREES[_SAMPLES] = lambda static, dynamic: jax.tree.structure(
    (0, types.EstimatorInfo(0, 0, 0, 0))
)


def _head(m: mom.Moments, n: int) -> mom.Moments:
    return mom.Moments(*(np.asarray(f)[:n] for f in m))


def _concat(ms: list[mom.Moments]) -> mom.Moments:
    return mom.Moments(
        *(np.concatenate([np.asarray(f) for f in fs]) for fs in zip(*ms, strict=True))
    )
