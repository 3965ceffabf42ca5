"""Counter-based random streams: uniforms addressed by (seed, query, sample, bounce).

Every random number an estimator uses is a pure function of its *address*:

    u = hash(seed, query, sample, bounce, block)[lane]       (4 uniforms per block)

so a result does not depend on the batch size, the lane layout or the device count, a
single path can be replayed from its address, and two estimators given the same seed
share random numbers (common random numbers make comparisons less noisy).

The hash is ``pcg4d`` (Jarzynski & Olano, "Hash Functions for GPU Rendering", JCGT
2020) applied twice with the seed injected between rounds; one round of pcg4d passes
TestU01's BigCrush on a counter, two rounds remove the remaining low-bit correlations
between neighbouring counters.  It costs ~24 integer multiplies for 4 uniforms, several
times cheaper than threefry (see PERF-NOTES.md, lesson 2), and, unlike ``rbg`` keys, is
correct under ``vmap``.

Only streams turn addresses into uniforms: warps take uniforms.  The stream is part
of the key (:class:`Stream`, static): this module's hash is the default
(:data:`INDEPENDENT`), and the low-discrepancy streams of
:mod:`mcrender.sampling.sequences` replace it without a change to any estimator.

References:
    M. Jarzynski, M. Olano. Hash Functions for GPU Rendering. JCGT 9(3), 2020.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Stream",
    "Independent",
    "INDEPENDENT",
    "SampleKey",
    "StreamSeed",
    "stream_seed",
    "replicate_seed",
    "block_counter",
    "BLOCKS_PER_BOUNCE",
    "make_key",
    "wide_key",
    "offset_key",
    "split_index",
    "seed_from_key",
    "uniforms",
    "hash4",
    "branch_key",
]

#: Blocks of 4 uniforms reserved for each bounce (16 dimensions per bounce).
BLOCKS_PER_BOUNCE = 4

_U32 = jnp.uint32


class Stream(abc.ABC):
    """How a sample's address becomes uniforms: the plugin interface of samplers.

    A stream is a small frozen dataclass (hashable: it rides in the *static* part of
    a :class:`SampleKey`, so jitted code specialises on the stream kind and a sweep
    over anything else reuses one program).  ``uniforms(key, bounce, block)`` returns
    the 4 uniforms of one block of dimensions: dimension block ``bounce *
    BLOCKS_PER_BOUNCE + block`` of sample ``key.sample`` of query ``key.query``.

    A stream that stratifies over the samples of a query (a low-discrepancy sequence,
    jittered strata) reads ``key.points``, the number of samples of one
    randomisation (the N of randomised QMC, a traced value), and ``key.seed``, which
    the harness draws anew for each randomisation.
    """

    #: registered name (``sampler = "..."`` in configs)
    name: ClassVar[str] = ""

    @abc.abstractmethod
    def uniforms(self, key: SampleKey, bounce, block: int) -> jax.Array:
        """Four uniforms in [0, 1) (float32 [4]) at (key, bounce, block)."""

    def for_image(self, width: int, height: int) -> Stream:
        """This stream for the queries of a ``width`` x ``height`` image, query ``row
        * width + col`` being pixel (col, row): the renderer calls it before a render.

        A stream whose point sets depend on where a pixel lies (a screen-space
        ordering such as :class:`~mcrender.sampling.sequences.ZSobol`) returns a copy
        that knows the resolution; every other stream is itself (the default).
        """
        del width, height
        return self


@dataclasses.dataclass(frozen=True)
class Independent(Stream):
    """Independent uniforms: the counter hash of this module (the default)."""

    name: ClassVar[str] = "independent"

    def uniforms(self, key: SampleKey, bounce, block: int) -> jax.Array:
        return _hashed_uniforms(key, bounce, block)


#: the default stream
INDEPENDENT = Independent()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SampleKey:
    """The address of one sample: which seed, which query (pixel, ray), which sample.

    ``points`` (samples per randomisation, 0 where unknown) and the static
    ``stream`` say how the address becomes uniforms (:class:`Stream`).
    """

    seed: jax.Array  # uint32 []
    query: jax.Array  # uint32 []
    sample: jax.Array  # uint32 []
    points: jax.Array = dataclasses.field(default_factory=lambda: np.uint32(0))
    stream: Stream = dataclasses.field(default=INDEPENDENT, metadata={"static": True})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StreamSeed:
    """The run-level part of an address: the seed word, the points of one
    randomisation and the stream (static).  The harness passes one per run (and
    per replicate of a randomised-QMC run) into its compiled kernels."""

    seed: jax.Array  # uint32 []
    points: jax.Array = dataclasses.field(default_factory=lambda: np.uint32(0))
    stream: Stream = dataclasses.field(default=INDEPENDENT, metadata={"static": True})


def stream_seed(seed, points=0, stream: Stream | None = None) -> StreamSeed:
    """A :class:`StreamSeed` (host values are checked: uint32 words)."""
    return StreamSeed(
        np.uint32(seed) if isinstance(seed, int | np.integer) else seed,
        np.uint32(points) if isinstance(points, int | np.integer) else points,
        INDEPENDENT if stream is None else stream,
    )


def replicate_seed(seed: int, replicate: int) -> np.uint32:
    """The seed word of randomisation ``replicate`` of a randomised-QMC run.

    A hash of (seed, replicate): the R randomisations of a run are independent of
    each other and of the plain run of the same seed.
    """
    with np.errstate(over="ignore"):
        words = [
            np.asarray(v, np.uint32) for v in (seed, replicate, 0x3C6EF372, 0xA54FF53A)
        ]
        return np.uint32(_hash4(*words, np.uint32)[1])


def make_key(seed, query, sample, points=0, stream: Stream | None = None) -> SampleKey:
    """Build a :class:`SampleKey` from integers (traced or not).

    A Python int ``sample`` may be any index in [0, 2^64): from 2^32 on, it is
    addressed as :func:`wide_key` does.
    """
    stream = INDEPENDENT if stream is None else stream
    if isinstance(sample, int) and not 0 <= sample < 2**32:
        if not 0 <= sample < 2**64:
            raise ValueError(f"a sample index lies in [0, 2**64), got {sample}")
        high, low = split_index(sample)
        return wide_key(seed, query, high, low, points, stream)
    words = [jnp.asarray(v, dtype=_U32) for v in (seed, query, sample, points)]
    return SampleKey(*_broadcast_points(words), stream)


def split_index(index: int) -> tuple[np.uint32, np.uint32]:
    """A sample index in [0, 2^64) as its (high, low) uint32 words."""
    index = int(index)
    if not 0 <= index < 2**64:
        raise ValueError(f"a sample index lies in [0, 2**64), got {index}")
    return np.uint32(index >> 32), np.uint32(index & 0xFFFFFFFF)


def _wide_seed(seed, sample_high):
    """The seed word of the samples whose index has high word ``sample_high``.

    The seed itself for indices below 2^32, so every address there is unchanged (and
    results bit-identical to 32-bit indices); above, a hash of (seed, high word), so
    each block of 2^32 samples reads a stream as independent as another seed's.  (It
    equals some other seed's stream with probability 2^-32: the same as two seeds
    drawn at random.)
    """
    mixed = hash4(seed, sample_high, _U32(0x5A3C96E1), _U32(0x2545F491))[0]
    return jnp.where(sample_high == _U32(0), seed, mixed)


def wide_key(seed, query, sample_high, sample_low, points=0,
             stream: Stream | None = None) -> SampleKey:  # fmt: skip
    """The :class:`SampleKey` of 64-bit sample index ``high * 2^32 + low``.

    Sample counts beyond 2^32 (a reference image takes 10^10 samples and more) need
    more address bits than the hash's sample word: the high word goes into the seed
    word (:func:`_wide_seed`), the low word into the sample word.
    """
    seed = jnp.asarray(seed, dtype=_U32)
    high = jnp.asarray(sample_high, dtype=_U32)
    words = [
        _wide_seed(seed, high),
        jnp.asarray(query, dtype=_U32),
        jnp.asarray(sample_low, dtype=_U32),
        jnp.asarray(points, dtype=_U32),
    ]
    return SampleKey(
        *_broadcast_points(words), INDEPENDENT if stream is None else stream
    )


def _broadcast_points(words):
    """(seed, query, sample, points) broadcast to one shape: a batch of keys is
    mapped over every leaf.  (Scalars stay scalars, so single keys are unchanged.)"""
    shape = jnp.broadcast_shapes(*(jnp.shape(w) for w in words))
    return [jnp.broadcast_to(w, shape) for w in words]


def offset_key(seed, query, first: tuple, offset) -> SampleKey:
    """The key of sample ``first + offset``: ``first`` a 64-bit index as (high, low)
    uint32 words, ``offset`` a non-negative int32 below 2^31 (traced or not).
    ``seed`` is a seed word or a :class:`StreamSeed` (which also names the stream).

    The low word wraps and carries into the high word, so a batch of samples may
    straddle a multiple of 2^32; for ``first + offset < 2^32`` this is
    ``make_key(seed, query, first + offset)``.
    """
    if not isinstance(seed, StreamSeed):
        seed = StreamSeed(seed)
    first_high, first_low = (jnp.asarray(w, dtype=_U32) for w in first)
    low = first_low + jnp.asarray(offset).astype(_U32)  # wraps modulo 2^32
    high = first_high + (low < first_low).astype(_U32)
    return wide_key(seed.seed, query, high, low, seed.points, seed.stream)


def branch_key(key: SampleKey, depth, branch) -> SampleKey:
    """The address of continuation ``branch`` of a walk split at vertex ``depth``.

    Branch 0 keeps the parent's address (a walk that never splits reads the same
    uniforms as before); branch j > 0 reads the stream of a seed word hashed from
    (seed, depth, j), so every continuation of a split has its own address and a
    split path can be replayed.  Nested splits hash again.
    """
    depth = jnp.asarray(depth, dtype=_U32)
    branch = jnp.asarray(branch, dtype=_U32)
    mixed = hash4(key.seed, depth, branch, _U32(0x7F4A7C15))[1]
    return dataclasses.replace(key, seed=jnp.where(branch == _U32(0), key.seed, mixed))


def seed_from_key(key: jax.Array) -> jax.Array:
    """Derive a uint32 stream seed from a JAX PRNG key (typed or raw)."""
    return jax.random.bits(key, (), dtype=jnp.uint32)


def _pcg4d_round(x, y, z, w, m=_U32):
    # ``m`` is the uint32 scalar type of the array library (jnp or np), so the host
    # twin below runs exactly the same arithmetic.
    x = x * m(1664525) + m(1013904223)
    y = y * m(1664525) + m(1013904223)
    z = z * m(1664525) + m(1013904223)
    w = w * m(1664525) + m(1013904223)
    x = x + y * w
    y = y + z * x
    z = z + x * y
    w = w + y * z
    x = x ^ (x >> m(16))
    y = y ^ (y >> m(16))
    z = z ^ (z >> m(16))
    w = w ^ (w >> m(16))
    x = x + y * w
    y = y + z * x
    z = z + x * y
    w = w + y * z
    return x, y, z, w


def _hash4(a, b, c, d, m):
    x, y, z, w = _pcg4d_round(a, b, c, d, m)
    return _pcg4d_round(x ^ d, y ^ m(0x9E3779B9), z, w ^ a, m)


def hash4(a, b, c, d):
    """Hash four uint32 words to four uint32 words (two pcg4d rounds)."""
    a, b, c, d = (jnp.asarray(v, dtype=_U32) for v in (a, b, c, d))
    return _hash4(a, b, c, d, _U32)


def _to_unit(bits):
    # 24 high bits -> float32 in [0, 1) exactly representable, never 1.0.
    return (bits >> _U32(8)).astype(jnp.float32) * jnp.float32(1.0 / (1 << 24))


def uniforms(key: SampleKey, bounce, block: int = 0) -> jax.Array:
    """Four uniforms in [0, 1) at address (key, bounce, block), from the key's stream
    (independent ones for the default stream).

    Args:
        key: the sample's address.
        bounce: path depth (int, may be traced); the camera or query ray uses 0.
        block: which block of 4 uniforms within the bounce, 0 <= block < 4 (static).

    Returns:
        float32 array of shape (4,).
    """
    return key.stream.uniforms(key, bounce, block)


def block_counter(bounce, block: int) -> jax.Array:
    """The uint32 index of dimension block (bounce, block): bounce * 4 + block."""
    return jnp.asarray(bounce, dtype=_U32) * _U32(BLOCKS_PER_BOUNCE) + _U32(block)


def _hashed_uniforms(key: SampleKey, bounce, block: int) -> jax.Array:
    counter = jnp.asarray(bounce, dtype=_U32) * _U32(BLOCKS_PER_BOUNCE) + _U32(block)
    x, y, z, w = hash4(key.sample, key.query, counter, key.seed)
    return jnp.stack([_to_unit(x), _to_unit(y), _to_unit(z), _to_unit(w)], axis=-1)


def uniforms_numpy(seed: int, query, sample, bounce, block: int = 0) -> np.ndarray:
    """NumPy twin of :func:`uniforms` (same bits), for host reference code."""
    m = np.uint32
    with np.errstate(over="ignore"):
        a = np.asarray(sample, dtype=m)
        shape = np.broadcast_shapes(a.shape, np.shape(query), np.shape(bounce))
        a = np.broadcast_to(a, shape)
        b = np.broadcast_to(np.asarray(query, dtype=m), shape)
        c = np.broadcast_to(np.asarray(bounce, dtype=m), shape)
        c = c * m(BLOCKS_PER_BOUNCE) + m(block)
        d = np.full(shape, seed, dtype=m)
        x, y, z, w = _hash4(a, b, c, d, m)
    out = np.stack([x, y, z, w], axis=-1) >> m(8)
    return out.astype(np.float32) * np.float32(1.0 / (1 << 24))
