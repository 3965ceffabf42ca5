"""Unit tests of mcrender.sampling.streams: the counter-based uniforms.

Deterministic; the uniformity of the stream is tested statistically in
tests/statistical/test_streams_chi2.py.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.sampling import streams
from mcrender.sampling.streams import (
    BLOCKS_PER_BOUNCE,
    SampleKey,
    make_key,
    uniforms,
    uniforms_numpy,
)

SEEDS = (0, 1, 12345, 2**31 - 1, 2**31, 2**32 - 1)


def _addresses(n: int, rng: np.random.Generator):
    """Random (query, sample, bounce) triples, including the extremes of uint32."""
    q = rng.integers(0, 2**32, size=n, dtype=np.uint64).astype(np.uint32)
    s = rng.integers(0, 2**32, size=n, dtype=np.uint64).astype(np.uint32)
    b = rng.integers(0, 2**30, size=n, dtype=np.uint64).astype(np.uint32)
    q[:4] = [0, 0, 2**32 - 1, 2**32 - 1]
    s[:4] = [0, 2**32 - 1, 0, 2**32 - 1]
    b[:4] = [0, 1, 2**30 - 1, 7]
    return q, s, b


@jax.jit
def _jax_batch(seed, q, s, b):
    """uniforms() of every block, vmapped over addresses (seed and bounce traced)."""

    def one(q, s, b):
        key = make_key(seed, q, s)
        return jnp.stack([uniforms(key, b, k) for k in range(BLOCKS_PER_BOUNCE)])

    return jax.vmap(one)(q, s, b)


def test_uniforms_match_numpy_twin_bit_for_bit() -> None:
    rng = np.random.default_rng(30)
    q, s, b = _addresses(4096, rng)
    for seed in SEEDS:
        got = np.asarray(_jax_batch(np.uint32(seed), q, s, b))
        assert got.dtype == np.float32 and got.shape == (4096, BLOCKS_PER_BOUNCE, 4)
        for block in range(BLOCKS_PER_BOUNCE):
            want = uniforms_numpy(seed, q, s, b, block)
            assert want.dtype == np.float32 and want.shape == (4096, 4)
            np.testing.assert_array_equal(
                got[:, block].view(np.uint32), want.view(np.uint32)
            )


def test_numpy_twin_broadcasts_and_scalar_eager() -> None:
    want = uniforms_numpy(7, 3, np.arange(5), 2, 1)
    assert want.shape == (5, 4)
    for i in range(5):
        got = np.asarray(uniforms(make_key(7, 3, i), 2, 1))
        np.testing.assert_array_equal(got.view(np.uint32), want[i].view(np.uint32))


def test_values_in_unit_interval_on_the_24_bit_grid() -> None:
    rng = np.random.default_rng(31)
    q, s, b = _addresses(50_000, rng)
    u = uniforms_numpy(99, q, s, b, 0)
    assert np.all(u >= 0.0) and np.all(u < 1.0)
    k = u.astype(np.float64) * 2.0**24
    np.testing.assert_array_equal(k, np.round(k))  # exact multiples of 2^-24
    # the conversion maps the extreme hash values to 0 and 1 - 2^-24, never to 1
    bits = jnp.asarray([0, 255, 256, 2**32 - 1], jnp.uint32)
    unit = np.asarray(streams._to_unit(bits), np.float64)
    np.testing.assert_array_equal(unit, [0.0, 0.0, 2.0**-24, 1.0 - 2.0**-24])


@pytest.mark.parametrize("field", ["seed", "query", "sample", "bounce", "block"])
def test_changing_any_address_field_changes_every_lane(field: str) -> None:
    """Neighbouring addresses (±1 in one field) give unrelated numbers in all four
    lanes (a 24-bit collision has probability 2^-24 per lane; the addresses are fixed
    so this test is deterministic)."""
    rng = np.random.default_rng(32)
    n = 2000
    q, s, b = _addresses(n, rng)
    b = b % 1000
    seed = 4242
    base = uniforms_numpy(seed, q, s, b, 1)
    if field == "seed":
        other = uniforms_numpy(seed + 1, q, s, b, 1)
    elif field == "query":
        other = uniforms_numpy(seed, q + np.uint32(1), s, b, 1)
    elif field == "sample":
        other = uniforms_numpy(seed, q, s + np.uint32(1), b, 1)
    elif field == "bounce":
        other = uniforms_numpy(seed, q, s, b + np.uint32(1), 1)
    else:
        other = uniforms_numpy(seed, q, s, b, 2)
    same = base == other
    assert same.sum() <= 1, f"{int(same.sum())} equal lanes out of {same.size}"
    # and the change is not a small shift: decorrelated on average
    assert np.mean(np.abs(base - other)) == pytest.approx(1 / 3, abs=0.02)


def test_no_collisions_over_a_grid_of_addresses() -> None:
    """Every address of a grid over (seed, query, sample, bounce, block) gives a
    distinct 4-vector (96 bits: a collision among 5e4 vectors has probability
    ~1e-20)."""
    seeds, queries, samples_, bounces = range(3), range(8), range(64), range(8)
    rows = []
    for seed, block in itertools.product(seeds, range(BLOCKS_PER_BOUNCE)):
        qq, ss, bb = np.meshgrid(
            np.arange(len(queries)), np.arange(len(samples_)), np.arange(len(bounces))
        )
        rows.append(uniforms_numpy(seed, qq.ravel(), ss.ravel(), bb.ravel(), block))
    u = np.concatenate(rows)
    assert u.shape[0] == 3 * 4 * 8 * 64 * 8
    assert np.unique(u.view(np.uint32), axis=0).shape[0] == u.shape[0]
    # the four lanes of one block are different numbers too (expected number of
    # vectors with two equal lanes: 6 * 49152 / 2^24 ~ 0.02)
    assert np.sum(np.any(np.diff(np.sort(u, axis=1), axis=1) == 0.0, axis=1)) <= 1


def test_same_address_same_bits_under_jit_and_vmap() -> None:
    key = make_key(17, 5, 123)
    eager = np.asarray(uniforms(key, 3, 2))
    jitted = np.asarray(jax.jit(uniforms, static_argnums=2)(key, 3, 2))
    traced_bounce = np.asarray(jax.jit(lambda k, b: uniforms(k, b, 2))(key, 3))
    keys = make_key(
        jnp.full(10, 17, jnp.uint32), jnp.full(10, 5, jnp.uint32), jnp.arange(118, 128)
    )
    vmapped = np.asarray(jax.vmap(lambda k: uniforms(k, 3, 2))(keys))[5]
    jit_vmap = np.asarray(jax.jit(jax.vmap(lambda k: uniforms(k, 3, 2)))(keys))[5]
    bounces = np.asarray(jax.vmap(lambda b: uniforms(key, b, 2))(jnp.arange(6)))[3]
    for other in (jitted, traced_bounce, vmapped, jit_vmap, bounces):
        np.testing.assert_array_equal(other.view(np.uint32), eager.view(np.uint32))
    # a key built from a JAX PRNG key is a plain uint32 seed
    seed = streams.seed_from_key(jax.random.key(0))
    assert seed.dtype == jnp.uint32 and seed.shape == ()
    assert isinstance(make_key(seed, 0, 0), SampleKey)


def test_make_key_dtypes() -> None:
    key = make_key(2**32 - 1, 3, 4)
    for f in jax.tree.leaves(key):
        assert f.dtype == jnp.uint32 and f.shape == ()
    assert int(key.seed) == 2**32 - 1
