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
        cond, body, carry
    )
    # bounces: the last step's depth, or (a walk that says how many vertices each
    # step adds, a split walk) all its branches' vertices but one, as in the harness
    if counted[0]:
        length = vertices - 1
    info = EstimatorInfo(
        per_bounce=per_bounce, path_length=length, terminated_by_rr=by_rr, rays=rays
    )
    return sum_rows(per_bounce), info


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
