"""Run one walk to its end: the single-sample form of every estimator."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mcrender import limits
from mcrender.types import Estimator, EstimatorInfo, Ray


def sample(estimator: Estimator, key, scene, ray: Ray, params, max_depth: int = 8):
    """One estimate of L along ``ray`` and its per-depth decomposition.

    A pure function of (key, scene, ray, params), safe under ``jit`` and ``vmap``.
    The walk is unbounded under roulette up to :data:`mcrender.limits.MAX_DEPTH`
    bounces, where it ends; ``info.per_bounce[max_depth - 1]`` gathers
    every term from depth max_depth - 1 on, and the estimate equals
    ``info.per_bounce.sum(0)``.

    Returns:
        (estimate [3], :class:`~mcrender.types.EstimatorInfo`)
    """
    state = estimator.init(key, scene, ray, params)

    def cond(carry):
        # a walk ends at MAX_DEPTH bounces, as in the harness: a policy or stream
        # that never stops cannot hang a run
        return ~carry[2] & (carry[4] < limits.MAX_DEPTH)

    counted = []  # whether the steps say how many vertices they add (static)

    def body(carry):
        state, per_bounce, _, rays, _, _, vertices = carry
        state, out = estimator.step(state, scene, params)
        counted.append(out.vertices is not None)
        row = jnp.minimum(out.depth, max_depth - 1)
        per_bounce = per_bounce.at[row].add(out.contribution)
        fresh = 1 if out.vertices is None else out.vertices
        return (
            state,
            per_bounce,
            out.done,
            rays + out.rays,
            out.depth,
            out.terminated_by_rr,
            vertices + fresh,
        )

    carry = (
        state,
        jnp.zeros((max_depth, 3), jnp.float32),
        jnp.zeros((), bool),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), bool),
        jnp.zeros((), jnp.int32),
    )
    _, per_bounce, _, rays, length, by_rr, vertices = jax.lax.while_loop(
        cond, body, _varying(carry, key)
    )
    # bounces: the last step's depth, or (a walk that says how many vertices each
    # step adds, a split walk) all its branches' vertices but one, as in the harness
    if counted[0]:
        length = vertices - 1
    info = EstimatorInfo(
        per_bounce=per_bounce, path_length=length, terminated_by_rr=by_rr, rays=rays
    )
    return sum_rows(per_bounce), info


def _varying(tree, key):
    """``tree``, to the bit, as values that vary with the sample's address.

    Under ``vmap`` every leaf comes out batched.  A walk's end depends on its key,
    so JAX's batching rule for ``while_loop`` batches every carry in the end anyway;
    but it finds that out by batching the whole body again for each carry that
    starts unbatched (zeros, a throughput of one) and turns batched, most of the
    time a test spends tracing :func:`mcrender.stats.harness.samples`.
    ``select(p, x, x)`` is ``x`` (XLA folds it away).
    """
    p = (key.query == key.query) & (key.sample == key.sample)
    return jax.tree.map(
        lambda x: jax.lax.select(jnp.broadcast_to(p, jnp.shape(x)), x, x), tree
    )


def sum_rows(per_bounce):
    """Σ_k per_bounce[k], added in order k = 0, 1, …

    A fixed sequential order, unlike ``sum(0)`` whose reduction order XLA may change
    with the batch shape: the estimate of an address then has the same bits in every
    batch (1-ulp differences were measured with ``sum(0)``).
    """
    total = per_bounce[..., 0, :]
    for k in range(1, per_bounce.shape[-2]):
        total = total + per_bounce[..., k, :]
    return total
