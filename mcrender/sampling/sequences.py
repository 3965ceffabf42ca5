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

References:
    I. M. Sobol'. On the distribution of points in a cube... USSR Comput. Math. 1967.
    S. Joe, F. Y. Kuo. Constructing Sobol sequences with better two-dimensional
    projections. SIAM J. Sci. Comput. 30, 2008.
    A. B. Owen. Randomly permuted (t,m,s)-nets and (t,s)-sequences. 1995.
    T. Kollig, A. Keller. Efficient multidimensional sampling. Eurographics 2002.
    B. Burley. Practical Hash-based Owen Scrambling. JCGT 9(4), 2020.
    A. Kensler. Correlated Multi-Jittered Sampling. Pixar Technical Memo 13-01, 2013.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from mcrender.sampling import qmc, streams

__all__ = ["Sobol", "Stratified", "SCRAMBLES"]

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
