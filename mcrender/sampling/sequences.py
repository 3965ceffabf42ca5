"""Low-discrepancy and stratified streams: drop-in replacements of the hash.

Each stream here is a :class:`~mcrender.sampling.streams.Stream`: it maps the address
(seed, query, sample, bounce, block) of 4 uniforms to a point of a point set that
fills the unit cube more evenly than independent points do.  Estimators do not
change: they ask ``streams.uniforms(key, bounce, block)`` as before, and the stream
rides in the key.

**Dimensions.**  A path of random length uses a random number of dimensions, and
the walks of a batch disagree on what dimension 37 means.  So no stream here is a
single high-dimensional sequence: each *block* of 4 dimensions (the uniforms of one
``(bounce, block)``) is its own low-dimensional point set, and blocks are decorrelated
by randomisations seeded by the block index ("padding", Kollig & Keller 2002; the
hashed variant of Burley 2020).  A bounce reads the same dimensions whatever the
length of the path before or after it.

**Randomisation.**  Every stream is randomised by the key's seed word (one draw per
replicate of a randomised-QMC run, :func:`mcrender.stats.harness.run_replicated`) and
by its query (each pixel its own randomisation, so pixel errors are independent),
which makes each point uniform on the unit cube: the estimate of one replicate is
unbiased, and the spread of R replicates is an honest error bar.

* :class:`Sobol` (``scramble = "owen"``): the first 4 Sobol dimensions, the index
  randomly permuted within the replicate's N = 2^m points (so two blocks are paired
  at random, not antithetically: :func:`_paired`) and the coordinates nested-uniform
  (Owen) scrambled by hashing (Burley 2020); ``"xor"``: a random digital shift
  instead of Owen's scrambling, index permuted the same way;
  ``"none"``: *the negative control*, the plain Sobol points with one random
  Cranley–Patterson shift per replicate and query, the same in every block: each
  point is uniform, but every bounce reads the same point, so the dimensions of a
  walk are dependent and a multi-bounce estimate is biased.
* :class:`Stratified`: correlated multi-jittered samples (Kensler 2013) of the N
  points of a replicate, in two 2D pairs per block: each 1D projection stratified in
  N strata, each pair jittered in a ~sqrt(N) x sqrt(N) grid.
* :class:`ZSobol`: one Owen-scrambled Sobol (0, 2)-sequence per 2D pair shared by
  the whole image, pixels ordered along a Z (Morton) curve (Ahmed & Wonka 2020, as
  pbrt-v4's ``ZSobolSampler``): pixel p reads the N indices after those of the
  pixels before it on the curve, so each pixel's points are a net, so are those of
  every aligned 2x2, 4x4 ... block of pixels, and the error is blue noise across the
  screen.  Unlike the streams above, the randomisation is not per query: it is the
  one image-wide sequence that spreads the error.

References:
    I. M. Sobol'. On the distribution of points in a cube... USSR Comput. Math. 1967.
    S. Joe, F. Y. Kuo. Constructing Sobol sequences with better two-dimensional
    projections. SIAM J. Sci. Comput. 30, 2008.
    A. B. Owen. Randomly permuted (t,m,s)-nets and (t,s)-sequences. 1995.
    T. Kollig, A. Keller. Efficient multidimensional sampling. Eurographics 2002.
    B. Burley. Practical Hash-based Owen Scrambling. JCGT 9(4), 2020.
    A. Kensler. Correlated Multi-Jittered Sampling. Pixar Technical Memo 13-01, 2013.
    A. G. M. Ahmed, P. Wonka. Screen-space blue-noise diffusion of Monte Carlo
    sampling error via hierarchical ordering of pixels. ACM TOG 39(6), 2020.
    M. Pharr, W. Jakob, G. Humphreys. Physically Based Rendering, 4th ed., 2023,
    section 8.7.7 (ZSobolSampler).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import ClassVar

import jax
import jax.numpy as jnp

from mcrender.sampling import qmc, streams

__all__ = ["Sobol", "Stratified", "ZSobol", "SCRAMBLES", "morton2"]

_U32 = jnp.uint32
SCRAMBLES = ("owen", "xor", "none")


def _block_seed(key: streams.SampleKey, bounce, block: int, salt) -> jax.Array:
    """A seed word of (replicate seed, query, dimension block, salt)."""
    counter = streams.block_counter(bounce, block)
    return streams.hash4(key.seed, key.query, counter, jnp.asarray(salt, _U32))[0]


@dataclasses.dataclass(frozen=True)
class Sobol(streams.Stream):
    """Padded Sobol points, randomised by ``scramble`` (see the module doc)."""

    name: ClassVar[str] = "sobol"
    scramble: str = "owen"

    def __post_init__(self):
        if self.scramble not in SCRAMBLES:
            raise ValueError(
                f"scramble must be one of {SCRAMBLES}, got {self.scramble!r}"
            )

    def uniforms(self, key: streams.SampleKey, bounce, block: int) -> jax.Array:
        index = key.sample
        if self.scramble == "none":
            # the same point in every block, one shift per (replicate, query)
            bits = qmc.sobol_plain(index, 4)
            shift = streams.hash4(key.seed, key.query, _U32(0x1B873593), _U32(7))
            return qmc.to_unit(bits + jnp.stack(shift, axis=-1))
        seed = _block_seed(key, bounce, block, 0x85EBCA6B)
        index = _paired(key, seed)
        if self.scramble == "owen":
            bits = qmc.sobol_owen(index, 4, seed)
        else:
            bits = qmc.sobol_xor(index, 4, seed)
        return qmc.to_unit(bits)


def _paired(key: streams.SampleKey, seed) -> jax.Array:
    """The Sobol index of sample ``key.sample`` in one block: a random permutation
    of the N = ``key.points`` indices of its replicate when N is a power of 2, so two
    blocks are paired at random.

    The nested index shuffle inside :func:`~mcrender.sampling.qmc.sobol_owen` alone
    pairs two blocks antithetically, pair by pair (see :mod:`~mcrender.sampling.qmc`:
    1.6x the variance of independent samples for a product across blocks); the
    permutation keeps the net of the N = 2^m points.  Sample s >= N reads pass
    s div N: the N points after those of the passes before.  For N not a power of 2
    (or unknown) only the nested shuffle applies.
    """
    n = key.points
    pow2 = (n > _U32(0)) & ((n & (n - _U32(1))) == _U32(0))
    safe = jnp.where(pow2, n, _U32(1))
    salt = streams.hash4(seed, n, _U32(3), _U32(5))[0]
    within = qmc.permute_pow2(key.sample % safe, safe, salt)
    permuted = (key.sample // safe) * safe + within
    return jnp.where(pow2, permuted, key.sample)


@dataclasses.dataclass(frozen=True)
class Stratified(streams.Stream):
    """Correlated multi-jittered points: N = ``key.points`` per replicate.

    Sample s reads point ``s mod N`` of pass ``s div N`` (each pass of N samples is
    one more independent stratified set, so an index past N stays uniform); with N
    unknown (``points = 0``) every sample is its own pass: independent uniforms.
    """

    name: ClassVar[str] = "stratified"

    def uniforms(self, key: streams.SampleKey, bounce, block: int) -> jax.Array:
        n = jnp.maximum(key.points, _U32(1))
        index = key.sample % n
        passes = key.sample // n
        seed = _block_seed(key, bounce, block, passes)
        a = qmc.cmj(index, n, streams.hash4(seed, _U32(1), _U32(0), _U32(0))[0])
        b = qmc.cmj(index, n, streams.hash4(seed, _U32(2), _U32(0), _U32(0))[0])
        return jnp.concatenate([a, b], axis=-1)


# --- ZSobol: Morton-ordered pixels (Ahmed & Wonka 2020) ------------------------------

#: The 24 permutations of a base-4 digit, packed: digit j maps to bits 2j, 2j + 1.
_DIGIT_PERMUTATIONS = tuple(
    sum(d << (2 * j) for j, d in enumerate(perm))
    for perm in itertools.permutations(range(4))
)
#: Bits of a global index below the tile word (see :meth:`ZSobol.index`): 30 or 31,
#: so that the base-4 digits above a pixel's log2 N bits fill them exactly.
_INDEX_BITS = 30
#: Most log2 N (N rounded up to a power of 2) that ZSobol orders per pixel.
_MAX_LOG2_POINTS = 30


def _spread_bits(v):
    """The low 16 bits of ``v`` moved to the even bits (0, 2, 4 ...)."""
    v = v & _U32(0x0000FFFF)
    v = (v | (v << _U32(8))) & _U32(0x00FF00FF)
    v = (v | (v << _U32(4))) & _U32(0x0F0F0F0F)
    v = (v | (v << _U32(2))) & _U32(0x33333333)
    return (v | (v << _U32(1))) & _U32(0x55555555)


def morton2(x, y) -> jax.Array:
    """The Morton (Z-order) code of (x, y), both below 2^16: x in the even bits."""
    x, y = (jnp.asarray(v, dtype=_U32) for v in (x, y))
    return _spread_bits(x) | (_spread_bits(y) << _U32(1))


def _mix(v):
    """A 32-bit finaliser (MurmurHash3's fmix32): each output bit depends on all."""
    v = v ^ (v >> _U32(16))
    v = v * _U32(0x85EBCA6B)
    v = v ^ (v >> _U32(13))
    v = v * _U32(0xC2B2AE35)
    return v ^ (v >> _U32(16))


def _log2_ceil(n):
    """ceil(log2(n)) of uint32 n >= 1 (0 for n <= 1), at most _MAX_LOG2_POINTS."""
    n = jnp.maximum(n, _U32(1))
    bits = _U32(32) - jax.lax.clz(n - _U32(1))
    return jnp.minimum(jnp.where(n == _U32(1), _U32(0), bits), _U32(_MAX_LOG2_POINTS))


def _permute_digits(index, odd, seed):
    """A nested random permutation of the base-4 digits of ``index`` (< 2^(30 +
    odd)): digit i, at bits (2i + odd, 2i + odd + 1), goes through one of the 24
    permutations of {0, 1, 2, 3}, chosen by a hash of (the digits above it, i,
    ``seed``); with ``odd`` the lone bit 0 is flipped by a hash of the bits above it.

    Indices that agree above a digit still agree after it, so every aligned block of
    4^k (or 2 x 4^k) indices maps onto an aligned block of the same size: a pixel's
    points, and those of every aligned block of pixels, stay a net of the sequence.
    """
    table = jnp.asarray(_DIGIT_PERMUTATIONS, dtype=_U32)
    out = jnp.zeros_like(index)
    for i in range(_INDEX_BITS // 2):
        shift = _U32(2 * i) + odd
        digit = (index >> shift) & _U32(3)
        higher = index >> (shift + _U32(2))
        h = _mix(higher ^ (seed + _U32((0x9E3779B9 * (i + 1)) & 0xFFFFFFFF)))
        choice = ((h >> _U32(8)) * _U32(24)) >> _U32(24)  # one of the 24
        digit = (table[choice] >> (_U32(2) * digit)) & _U32(3)
        out = out | (digit << shift)
    flip = _mix((index >> _U32(1)) ^ seed) & _U32(1)
    return jnp.where(odd == _U32(1), out | ((index & _U32(1)) ^ flip), out)


@dataclasses.dataclass(frozen=True)
class ZSobol(streams.Stream):
    """Owen-scrambled Sobol points with pixels in Morton order (Ahmed & Wonka 2020).

    Sample s of pixel (x, y) has the global index ``(morton2(x, y) << log2 N) | s``
    (N = ``key.points`` rounded up to a power of 2), whose base-4 digits are then
    permuted (:func:`_permute_digits`, a hash of the higher digits, the dimension
    and the seed chooses each digit's permutation).  Each 2D pair of a block reads
    Sobol dimensions 0 and 1 at that index, Owen-scrambled with seeds hashed from
    the replicate seed and the pair's dimension: a block of 4 uniforms is the pairs
    of dimensions ``2 c`` and ``2 c + 1``, ``c`` the block counter (bounce, block).

    * Unbiased: an Owen-scrambled point is uniform on [0, 1)^2 whatever its index,
      so every point of a replicate is, and replicates (seeds) are independent.
    * Blue noise: the N points of one pixel are an aligned block of 2^log2N indices,
      a (0, log2 N, 2)-net, and the 4 pixels of each aligned 2x2 block of the image
      are consecutive on the Z curve, together a net of 4N points, and so on up.
      Pixel errors are therefore *correlated* (negatively, for neighbours): each
      pixel's replicate means are still independent draws, but sums over pixels
      should not assume independent pixels.
    * ``width``: the image width, set by :meth:`for_image` (the renderer calls it),
      pixel (x, y) = (query mod width, query div width).  With ``width = 0`` (queries
      that are not an image: the analytic scenes' rays, one pixel's centre ray) the
      query index itself is the Morton index, as for a 1-D image: consecutive queries
      read consecutive index ranges.
    * Index range: bits of ``morton << log2 N`` above the low 30 or 31 (a "tile" of
      2^(30 - log2 N) Morton codes: a 1024 x 1024 block of pixels at N = 1024), and
      the pass ``s div N`` of a sample past N, go into the scramble seeds: each tile
      and pass is its own independent scramble.  With N unknown (``points = 0``)
      every sample is its own pass.  Pixels x, y are taken modulo 2^16.
    """

    name: ClassVar[str] = "zsobol"
    width: int = 0

    def for_image(self, width: int, height: int) -> ZSobol:
        del height  # row-major queries: the width alone gives (x, y)
        return dataclasses.replace(self, width=int(width))

    def morton(self, query) -> jax.Array:
        """The Morton index of query ``query`` (see the class doc)."""
        query = jnp.asarray(query, dtype=_U32)
        if not self.width:
            return query
        width = _U32(self.width)
        return morton2(query % width, query // width)

    def index(self, key: streams.SampleKey):
        """(global index below 2^(30 + odd), odd, tile word, pass) of sample
        ``key.sample``, before the digit permutation; odd = log2 N mod 2."""
        log2n = _log2_ceil(key.points)
        odd = log2n & _U32(1)
        low_bits = _U32(_INDEX_BITS) + odd
        morton = self.morton(key.query)
        within = key.sample & ((_U32(1) << log2n) - _U32(1))
        index = ((morton << log2n) | within) & ((_U32(1) << low_bits) - _U32(1))
        tile = morton >> (low_bits - log2n)
        return index, odd, tile, key.sample >> log2n

    def uniforms(self, key: streams.SampleKey, bounce, block: int) -> jax.Array:
        index, odd, tile, passes = self.index(key)
        counter = streams.block_counter(bounce, block)
        pairs = []
        for pair in range(2):
            dimension = counter * _U32(2) + _U32(pair)
            perm_seed, seed_x, seed_y, _ = streams.hash4(
                key.seed, dimension, tile, passes ^ _U32(0x68E31DA4)
            )
            bits = qmc.sobol_plain(_permute_digits(index, odd, perm_seed), 2)
            pairs.append(qmc.owen_scramble(bits[..., 0], seed_x))
            pairs.append(qmc.owen_scramble(bits[..., 1], seed_y))
        return qmc.to_unit(jnp.stack(pairs, axis=-1))
