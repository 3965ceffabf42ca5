"""Quasi-Monte Carlo building blocks: Sobol points, Owen scrambles, padding, CMJ.

Pure functions of uint32 words, safe under ``jax.jit`` and ``jax.vmap``; every one has
a NumPy twin (``<name>_numpy``) that gives the same bits, for host reference code.  All
integer arithmetic is on uint32 and wraps modulo 2^32.

What each piece is for:

* :func:`sobol` is the digital (t, s)-sequence in base 2 of Sobol' (1967), with the
  direction numbers of Joe & Kuo (2008).  Its dimensions (0, 1) are a (0, 2)-sequence:
  the points of any aligned block of 2^m indices form a (0, m, 2)-net, so a pixel's
  first N = 2^m samples put one point in every elementary interval of area 1/N, and
  each single dimension is stratified in N strata.  Dimension 0 is the van der
  Corput sequence (bit reversal).
* Randomised QMC: a fixed point set gives a biased, deterministic estimate.  R
  independent *scrambles* of it give R independent estimates that are each unbiased
  (every scrambled point is uniform in [0, 1)^d), so the error can be estimated from
  their spread, as with plain Monte Carlo, while each keeps the low discrepancy of the
  net.  :func:`owen_scramble` is Owen's (1995) nested uniform scramble in base 2 (each
  binary digit is flipped by a random function of the digits before it), realised with
  a Laine–Karras style hash (Laine & Karras 2011; Burley 2020); it maps nets to nets.
  :func:`sobol_xor` is the cheaper random digital shift (one XOR per coordinate), also
  unbiased and net-preserving, with less variance reduction for smooth integrands.
* Padding: a light path reads a random number of dimensions, and Sobol dimensions of
  high order are poorly stratified in their pairs.  So the dimensions are read in small
  *blocks* (e.g. 2 or 4 per bounce and technique), each block the *first* dimensions
  0..dims-1 of the Sobol sequence, scrambled with its own seed, and each block with its
  own scramble of the sample *index* (:func:`shuffle_index`, Burley 2020).  A block of
  a path of random length then always reads the same, well stratified dimensions, and
  two blocks of a path are decorrelated (their points are paired by unrelated index
  permutations) instead of being the correlated dimensions 0, 1 of one point.  The
  index shuffle is itself a nested scramble: it maps the first 2^m indices onto one
  aligned block of 2^m indices, so the first 2^m samples of every block are still a
  net.  :func:`sobol_owen` is one such block.
  Caveat (measured over 400 seeds; see tests/statistical/test_qmc_uniformity.py): a
  nested shuffle maps each index pair {2t, 2t+1} onto such a pair, whose two points
  lie in opposite halves of every dimension, so two blocks are paired antithetically,
  pair by pair.  For an integrand that is a product across blocks, e.g.
  (x_a - 1/2)(x_b - 1/2), the variance at N = 4096 is 1.6 times that of independent
  samples (2.1 times for the product of the first binary digits), where a uniformly
  random pairing gives 1.0.  When the sample count N is fixed in advance,
  ``sobol_owen(permute(i, N, seed2), dims, seed)`` pairs the blocks at random
  (measured 1.0) and keeps the net of all N = 2^m samples, but not of their prefixes.
* :func:`permute` and :func:`cmj` are Kensler's (2013) hashed permutation of [0, n)
  and correlated multi-jittered 2-D points, for sample counts that are not powers of 2.

Conventions.  A 32-bit fixed-point fraction has its first binary digit in bit 31: the
point is ``bits / 2**32``, and :func:`to_unit` turns it into a float32 in [0, 1) from
its top 24 bits (as :mod:`mcrender.sampling.streams` does).  :func:`sobol` enumerates
the points in *Gray-code order*, as ``scipy.stats.qmc.Sobol`` (and Antonov & Saleev)
do: point i is the natural-order point of index ``i ^ (i >> 1)``.  Any aligned block
of 2^m indices holds the same points in both orders.

References:
    I. M. Sobol'. On the distribution of points in a cube and the approximate
    evaluation of integrals. USSR Comput. Math. Math. Phys. 7(4), 1967.
    S. Joe, F. Y. Kuo. Constructing Sobol sequences with better two-dimensional
    projections. SIAM J. Sci. Comput. 30(5), 2008 (direction numbers
    new-joe-kuo-6.21201, https://web.maths.unsw.edu.au/~fkuo/sobol/).
    A. B. Owen. Randomly permuted (t, m, s)-nets and (t, s)-sequences. Monte Carlo and
    Quasi-Monte Carlo Methods in Scientific Computing, LNS 106, 1995.
    S. Laine, T. Karras. Stratified sampling for stochastic transparency. Computer
    Graphics Forum 30(4) (EGSR), 2011.
    B. Burley. Practical hash-based Owen scrambling. JCGT 9(4), 2020.
    N. Vegdahl. Building a better LK hash. psychopath.io, 2021-01-30.
    A. Kensler. Correlated multi-jittered sampling. Pixar Technical Memo 13-01, 2013.
"""

from __future__ import annotations

from types import ModuleType

import jax
import jax.numpy as jnp
import numpy as np

from mcrender.sampling import streams
from mcrender.sampling.streams import hash4

__all__ = [
    "MAX_DIM",
    "SOBOL_DIRECTIONS",
    "sobol",
    "sobol_numpy",
    "reverse_bits",
    "reverse_bits_numpy",
    "laine_karras",
    "laine_karras_numpy",
    "owen_scramble",
    "owen_scramble_numpy",
    "shuffle_index",
    "shuffle_index_numpy",
    "sobol_owen",
    "sobol_owen_numpy",
    "sobol_xor",
    "sobol_xor_numpy",
    "sobol_plain",
    "sobol_plain_numpy",
    "permute",
    "permute_pow2",
    "permute_numpy",
    "cmj",
    "cmj_numpy",
    "to_unit",
    "to_unit_numpy",
]

_U32 = jnp.uint32

# --- Sobol direction numbers ---------------------------------------------------------

# Joe & Kuo, new-joe-kuo-6.21201, dimensions 2..64 (their numbering; our dimension is
# theirs minus 1).  Columns: d, s (degree of the primitive polynomial), a (its inner
# coefficients a_1..a_{s-1}, a_1 the most significant bit), m_1..m_s (initial direction
# numbers, m_k odd and below 2^k).  Dimension 1 (ours 0) is van der Corput: all m_k = 1.
# Copyright (c) 2008, Frances Y. Kuo and Stephen Joe; BSD-style licence, see the URL in
# the module docstring.
_JOE_KUO = """
2 1 0 1
3 2 1 1 3
4 3 1 1 3 1
5 3 2 1 1 1
6 4 1 1 1 3 3
7 4 4 1 3 5 13
8 5 2 1 1 5 5 17
9 5 4 1 1 5 5 5
10 5 7 1 1 7 11 19
11 5 11 1 1 5 1 1
12 5 13 1 1 1 3 11
13 5 14 1 3 5 5 31
14 6 1 1 3 3 9 7 49
15 6 13 1 1 1 15 21 21
16 6 16 1 3 1 13 27 49
17 6 19 1 1 1 15 7 5
18 6 22 1 3 1 15 13 25
19 6 25 1 1 5 5 19 61
20 7 1 1 3 7 11 23 15 103
21 7 4 1 3 7 13 13 15 69
22 7 7 1 1 3 13 7 35 63
23 7 8 1 3 5 9 1 25 53
24 7 14 1 3 1 13 9 35 107
25 7 19 1 3 1 5 27 61 31
26 7 21 1 1 5 11 19 41 61
27 7 28 1 3 5 3 3 13 69
28 7 31 1 1 7 13 1 19 1
29 7 32 1 3 7 5 13 19 59
30 7 37 1 1 3 9 25 29 41
31 7 41 1 3 5 13 23 1 55
32 7 42 1 3 7 3 13 59 17
33 7 50 1 3 1 3 5 53 69
34 7 55 1 1 5 5 23 33 13
35 7 56 1 1 7 7 1 61 123
36 7 59 1 1 7 9 13 61 49
37 7 62 1 3 3 5 3 55 33
38 8 14 1 3 1 15 31 13 49 245
39 8 21 1 3 5 15 31 59 63 97
40 8 22 1 3 1 11 11 11 77 249
41 8 38 1 3 1 11 27 43 71 9
42 8 47 1 1 7 15 21 11 81 45
43 8 49 1 3 7 3 25 31 65 79
44 8 50 1 3 1 1 19 11 3 205
45 8 52 1 1 5 9 19 21 29 157
46 8 56 1 3 7 11 1 33 89 185
47 8 67 1 3 3 3 15 9 79 71
48 8 70 1 3 7 11 15 39 119 27
49 8 84 1 1 3 1 11 31 97 225
50 8 97 1 1 1 3 23 43 57 177
51 8 103 1 3 7 7 17 17 37 71
52 8 115 1 3 1 5 27 63 123 213
53 8 122 1 1 3 5 11 43 53 133
54 9 8 1 3 5 5 29 17 47 173 479
55 9 13 1 3 3 11 3 1 109 9 69
56 9 16 1 1 1 5 17 39 23 5 343
57 9 22 1 3 1 5 25 15 31 103 499
58 9 25 1 1 1 11 11 17 63 105 183
59 9 44 1 1 5 11 9 29 97 231 363
60 9 47 1 1 5 15 19 45 41 7 383
61 9 52 1 3 7 7 31 19 83 137 221
62 9 55 1 1 1 3 23 15 111 223 83
63 9 59 1 1 5 13 31 15 55 25 161
64 9 62 1 1 3 13 25 47 39 87 257
"""

#: Number of Sobol dimensions available (the rows of :data:`SOBOL_DIRECTIONS`).
MAX_DIM = 64


def _direction_numbers(table: str, max_dim: int) -> np.ndarray:
    """Sobol direction numbers v_{d,j}, left-aligned in 32 bits: uint32 [max_dim, 32].

    v_{d,j} = m_{j+1} / 2^{j+1} as a 32-bit fraction.  Beyond the s initial numbers,
    Bratley & Fox's recurrence in left-aligned form:
    v_k = v_{k-s} ^ (v_{k-s} >> s) ^ XOR_{i=1}^{s-1} a_i v_{k-i}.
    """
    v = np.zeros((max_dim, 32), dtype=np.uint32)
    v[0] = [1 << (31 - j) for j in range(32)]  # van der Corput
    rows = [line.split() for line in table.strip().splitlines()]
    for fields in rows[: max_dim - 1]:
        d, s, a, *m = (int(f) for f in fields)
        if len(m) != s:
            raise ValueError(f"Joe-Kuo dimension {d}: {len(m)} numbers for degree {s}")
        col = [m_k << (31 - k) for k, m_k in enumerate(m)]
        for k in range(s, 32):
            value = col[k - s] ^ (col[k - s] >> s)
            for i in range(1, s):
                if (a >> (s - 1 - i)) & 1:
                    value ^= col[k - i]
            col.append(value)
        v[d - 1] = col[:32]
    return v


#: Sobol direction numbers: row d, column j is v_{d,j} left-aligned in 32 bits (the
#: contribution of bit j of the Gray-coded index to the point's 32-bit fraction).
SOBOL_DIRECTIONS: np.ndarray = _direction_numbers(_JOE_KUO, MAX_DIM)
SOBOL_DIRECTIONS.setflags(write=False)


def _byte_tables(directions: np.ndarray) -> np.ndarray:
    """T[d, k, b]: the XOR of v_{d, 8k+j} over the set bits j of the byte b, so that
    the Sobol word of a Gray-coded index g is XOR_k T[d, k, byte k of g]."""
    bits = (np.arange(256)[:, None] >> np.arange(8)[None, :]) & 1  # [256, 8]
    tables = np.zeros(directions.shape[:1] + (4, 256), dtype=np.uint32)
    for k in range(4):
        for j in range(8):
            chosen = np.where(bits[:, j] == 1, directions[:, 8 * k + j, None], 0)
            tables[:, k] ^= chosen.astype(np.uint32)
    tables.setflags(write=False)
    return tables


# 4 lookups per coordinate instead of 32 masked XORs: fewer operations, and (measured
# on XLA:CPU) a fused loop whose speed does not swing with the block size.
_SOBOL_BYTES = _byte_tables(SOBOL_DIRECTIONS)

# Seed-derivation tags (arbitrary odd constants), so each use of a seed reads its own
# hash stream.
_SALT = 0x2F6B9A1D
_TAG_OWEN = 0x51633E2D  # counter 0: index shuffle; counters 1..dims: Owen seeds
_TAG_SHIFT = 0x68BC21EB  # digital shifts of sobol_xor
_TAG_CMJ = 0x02E5BE93  # cmj permutation seeds
_TAG_JITTER = 0x967A889B  # cmj jitter

# --- array-library agnostic kernels --------------------------------------------------
# ``xp`` is jax.numpy or numpy; every kernel runs the same uint32 operations in both,
# which is what makes the NumPy twins bit-identical.


def _u(xp: ModuleType):
    return xp.uint32


def _reverse_bits(x, xp: ModuleType):
    u = _u(xp)
    x = ((x >> u(1)) & u(0x55555555)) | ((x & u(0x55555555)) << u(1))
    x = ((x >> u(2)) & u(0x33333333)) | ((x & u(0x33333333)) << u(2))
    x = ((x >> u(4)) & u(0x0F0F0F0F)) | ((x & u(0x0F0F0F0F)) << u(4))
    x = ((x >> u(8)) & u(0x00FF00FF)) | ((x & u(0x00FF00FF)) << u(8))
    return (x >> u(16)) | (x << u(16))


def _laine_karras(x, seed, xp: ModuleType):
    # Vegdahl's (2021) constants.  Each step maps bit k from bits <= k only: adding,
    # multiplying by an odd number, and x ^= x * even (whose product bit k depends on
    # bits < k).  All are bijections of uint32.
    u = _u(xp)
    x = x ^ (x * u(0x3D20ADEA))
    x = x + seed
    x = x * ((seed >> u(16)) | u(1))
    x = x ^ (x * u(0x05526C56))
    x = x ^ (x * u(0x53A22864))
    return x


def _owen(x, seed, xp: ModuleType):
    return _reverse_bits(_laine_karras(_reverse_bits(x, xp), seed, xp), xp)


def _gray(index, xp: ModuleType):
    return index ^ (index >> _u(xp)(1))


def _leading(a, ndim: int, xp: ModuleType):
    # Explicit leading singleton axes: the library runs with rank promotion raising.
    return xp.reshape(a, (1,) * ndim + tuple(a.shape))


def _sobol_dims(gray, first: int, dims: int, xp: ModuleType):
    """Sobol dimensions first..first+dims-1 of the Gray-coded index ``gray``:
    [..., dims].  The product over GF(2) of the direction matrix and the index bits,
    as the XOR of 4 byte-table lookups per coordinate."""
    u = _u(xp)
    if xp is not np:
        # inside jit: the masked XOR of the 32 direction numbers, elementwise only.
        # (The byte-table gathers below run faster in isolation, but inside a
        # triangle scene's walk loop XLA:CPU took minutes to compile them.)
        rows = SOBOL_DIRECTIONS[first : first + dims]  # [dims, 32]
        g = gray[..., None]
        out = jnp.zeros(gray.shape + (dims,), jnp.uint32)
        for j in range(32):
            bit = (g >> u(j)) & u(1)
            column = jnp.asarray(rows[:, j]).reshape((1,) * gray.ndim + (dims,))
            out = out ^ (bit * column)
        return out
    dim = _leading(xp.arange(dims, dtype=np.int32), gray.ndim, xp)
    out = None
    for k in range(4):
        byte = ((gray >> u(8 * k)) & u(0xFF)).astype(np.int32)[..., None]
        # only the block's rows: a constant of dims KiB in the compiled program
        table = xp.asarray(_SOBOL_BYTES[first : first + dims, k])  # [dims, 256]
        if xp is np:
            word = table[dim, byte]
        else:
            word = table.at[dim, byte].get(mode="promise_in_bounds")
        out = word if out is None else out ^ word
    return out


def _dim_words(seed, dims: int, tag: int, xp: ModuleType):
    """One hashed word per dimension d of a block: hash4(seed, d + 1, tag, salt)[0],
    uint32 [..., dims].  Elementwise over (sample, dimension): no concatenate of
    hash words in the consumer's loop (measured 3-10 times slower on XLA:CPU)."""
    counters = _leading(xp.arange(1, dims + 1, dtype=np.uint32), seed.ndim, xp)
    return _hash4_any(seed[..., None], counters, tag, _SALT, xp)[0]


def _hash4_any(a, b, c, d, xp: ModuleType):
    if xp is np:
        # streams' generic two-round pcg4d on NumPy arrays: the same bits as hash4
        u = np.uint32
        a, b, c, d = (np.asarray(v, dtype=u) for v in (a, b, c, d))
        return streams._hash4(a, b, c, d, u)
    return hash4(a, b, c, d)


def _index_seed(seed, xp: ModuleType):
    """The seed word of a block's index shuffle (shared by sobol_owen and sobol_xor)."""
    return _hash4_any(seed, 0, _TAG_OWEN, _SALT, xp)[0]


def _broadcast(xp: ModuleType, *arrays):
    arrays = [xp.asarray(a, dtype=np.uint32) for a in arrays]
    shape = np.broadcast_shapes(*(a.shape for a in arrays))
    return [xp.broadcast_to(a, shape) for a in arrays]


def _check_dims(dims: int) -> int:
    if not isinstance(dims, int | np.integer) or not 1 <= int(dims) <= MAX_DIM:
        raise ValueError(f"dims must be a static int in [1, {MAX_DIM}], got {dims!r}")
    return int(dims)


def _check_dim(dim: int) -> int:
    if not isinstance(dim, int | np.integer) or not 0 <= int(dim) < MAX_DIM:
        raise ValueError(f"dim must be a static int in [0, {MAX_DIM}), got {dim!r}")
    return int(dim)


def _shuffled_gray(index, seed, xp):
    """The Gray code of a block's shuffled index, the seed, and the output shape."""
    index = xp.asarray(index, dtype=np.uint32)
    seed = xp.asarray(seed, dtype=np.uint32)
    shape = np.broadcast_shapes(index.shape, seed.shape)
    # hash the seed on its own shape (once for a scalar seed), then broadcast
    index_seed = xp.broadcast_to(_index_seed(seed, xp), shape)
    return _gray(_owen(xp.broadcast_to(index, shape), index_seed, xp), xp), seed, shape


def _sobol_owen(index, dims, seed, xp):
    gray, seed, shape = _shuffled_gray(index, seed, xp)
    dim_seeds = xp.broadcast_to(_dim_words(seed, dims, _TAG_OWEN, xp), shape + (dims,))
    return _owen(_sobol_dims(gray, 0, dims, xp), dim_seeds, xp)


def _sobol_xor(index, dims, seed, xp):
    gray, seed, shape = _shuffled_gray(index, seed, xp)
    shifts = xp.broadcast_to(_dim_words(seed, dims, _TAG_SHIFT, xp), shape + (dims,))
    return _sobol_dims(gray, 0, dims, xp) ^ shifts


def _sobol_plain(index, dims, xp):
    return _sobol_dims(_gray(xp.asarray(index, dtype=np.uint32), xp), 0, dims, xp)


def _permute_round(i, w, p, xp):
    # Kensler (2013), permute(): each step is a bijection of the low bits under the
    # mask w = 2^k - 1 (xor, odd multiply, xorshift of the masked value).
    u = _u(xp)
    i = i ^ p
    i = i * u(0xE170893D)
    i = i ^ (p >> u(16))
    i = i ^ ((i & w) >> u(4))
    i = i ^ (p >> u(8))
    i = i * u(0x0929EB3F)
    i = i ^ (p >> u(23))
    i = i ^ ((i & w) >> u(1))
    i = i * (u(1) | (p >> u(27)))
    i = i * u(0x6935FA69)
    i = i ^ ((i & w) >> u(11))
    i = i * u(0x74DCB303)
    i = i ^ ((i & w) >> u(2))
    i = i * u(0x9E501CC3)
    i = i ^ ((i & w) >> u(2))
    i = i * u(0xC860A3DF)
    i = i & w
    return i ^ (i >> u(5))


def _permute(i, n, seed, xp):
    u = _u(xp)
    i, n, p = _broadcast(xp, i, n, seed)
    n = xp.maximum(n, u(1))  # n = 0 would cycle-walk for ever
    w = n - u(1)
    for shift in (1, 2, 4, 8, 16):
        w = w | (w >> u(shift))
    i = _permute_round(i, w, p, xp)

    def walk(i):
        return xp.where(i >= n, _permute_round(i, w, p, xp), i)

    if xp is np:
        while np.any(i >= n):
            i = walk(i)
    else:
        i = jax.lax.while_loop(lambda i: jnp.any(i >= n), walk, i)
    # (i + p) mod n without the uint32 wrap of i + p, which would break the bijection
    t = i + p % n
    return xp.where((t >= n) | (t < i), t - n, t)


def _isqrt(n, xp):
    """floor(sqrt(n)) for 1 <= n <= 2^24, exact."""
    u = _u(xp)
    m = xp.sqrt(n.astype(np.float32)).astype(np.uint32)
    for _ in range(2):
        m = xp.where(m * m > n, m - u(1), m)
    for _ in range(2):
        m = xp.where((m + u(1)) * (m + u(1)) <= n, m + u(1), m)
    return m


def _ceil_frac24(x, n, xp):
    """ceil(x * 2^24 / n) for 0 <= x <= n <= 2^24, by long division in bytes."""
    u = _u(xp)
    q = (x // n) << u(24)
    r = x % n
    low = xp.zeros_like(x)
    for _ in range(3):
        r = r << u(8)  # r < n <= 2^24: no overflow
        low = (low << u(8)) | (r // n)
        r = r % n
    return q + low + (r != u(0)).astype(np.uint32)


def _mulhi(a, b, xp):
    """floor(a * b / 2^32) of uint32 words, from 16-bit halves."""
    u = _u(xp)
    a_lo, a_hi = a & u(0xFFFF), a >> u(16)
    b_lo, b_hi = b & u(0xFFFF), b >> u(16)
    lh, hl = a_lo * b_hi, a_hi * b_lo
    carry = ((a_lo * b_lo) >> u(16)) + (lh & u(0xFFFF)) + (hl & u(0xFFFF))
    return a_hi * b_hi + (lh >> u(16)) + (hl >> u(16)) + (carry >> u(16))


def _jittered(stratum, jitter, n, xp):
    """A point of stratum [stratum/n, (stratum+1)/n) on the 2^-24 grid: float32.

    The grid points in the stratum are ceil(X 2^24/n) .. ceil((X+1) 2^24/n) - 1 (at
    least one for n <= 2^24); ``jitter`` picks one uniformly (to 2^-32).  Exact
    integer arithmetic: the point lies in its stratum and below 1 on every backend.
    """
    u = _u(xp)
    lo = _ceil_frac24(stratum, n, xp)
    hi = _ceil_frac24(stratum + u(1), n, xp)
    grid = lo + _mulhi(jitter, hi - lo, xp)
    return grid.astype(np.float32) * np.float32(1.0 / (1 << 24))


def _cmj(s, n, seed, xp, rotate: bool = True):
    # ``rotate=False`` drops the rotation of y for partial grids: only for the tests'
    # negative control (it leaves a region of [0, 1)^2 that no point ever reaches).
    u = _u(xp)
    s, n, seed = _broadcast(xp, s, n, seed)
    n = xp.maximum(n, u(1))
    m = _isqrt(n, xp)  # columns
    rows = (n + m - u(1)) // m
    full = n - m * (rows - u(1))  # cells of the last row, 1..m
    p_cell, p_col, p_row, p_jitter = _hash4_any(seed, _TAG_CMJ, 0, _SALT, xp)
    cell = _permute(s, n, p_cell, xp)  # row-major cell of the m x rows grid
    row, col = cell // m, cell % m
    # y: stratum row * m + (shared permutation of the columns present in that row)
    in_row = xp.where(row == rows - u(1), full, m)
    y_stratum = row * m + _permute(col, in_row, p_col, xp)
    # x: column-major rank of the cell, with a shared permutation of the rows present
    # in its column (columns 0..full-1 have `rows` cells, the others rows - 1)
    in_col = rows - (col >= full).astype(np.uint32)
    start = col * (rows - u(1)) + xp.minimum(col, full)
    x_stratum = start + _permute(row, in_col, p_row, xp)
    if rotate:
        # A partial last row leaves cells of the grid empty; a random rotation of the
        # y strata (a bijection of them: both Latin hypercubes stay) makes y of every
        # point uniform and independent of its cell, hence each point uniform in the
        # square.  A full grid needs none (its cells are equally likely and tile it).
        shift = _mulhi(_hash4_any(seed, _TAG_CMJ, 1, _SALT, xp)[0], n, xp)
        shift = xp.where(full == m, u(0), shift)
        y_stratum = y_stratum + shift
        y_stratum = xp.where(y_stratum >= n, y_stratum - n, y_stratum)
    jx, jy, _, _ = _hash4_any(cell, p_jitter, n, _TAG_JITTER, xp)
    x = _jittered(x_stratum, jx, n, xp)
    y = _jittered(y_stratum, jy, n, xp)
    return xp.stack([x, y], axis=-1)


def _to_unit(bits, xp):
    return (bits >> _u(xp)(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


# --- public API: jax.numpy -----------------------------------------------------------


def sobol(index, dim: int) -> jax.Array:
    """The Sobol point ``index`` in dimension ``dim`` as a 32-bit fraction.

    The point is ``sobol(index, dim) / 2**32``; it equals point ``index`` of
    ``scipy.stats.qmc.Sobol(d, scramble=False, bits=32)`` (Gray-code order: the XOR of
    the direction numbers of the set bits of ``index ^ (index >> 1)``).

    Args:
        index: uint32 point indices, any shape (traced).
        dim: dimension in [0, MAX_DIM) (static); 0 is van der Corput.

    Returns:
        uint32 array of the shape of ``index``.
    """
    dim = _check_dim(dim)
    return _sobol_dims(_gray(jnp.asarray(index, dtype=_U32), jnp), dim, 1, jnp)[..., 0]


def reverse_bits(x) -> jax.Array:
    """Reverse the 32 bits of each uint32 word (bit 0 <-> bit 31): an involution."""
    return _reverse_bits(jnp.asarray(x, dtype=_U32), jnp)


def laine_karras(x, seed) -> jax.Array:
    """Laine–Karras style permutation of uint32: output bit k depends only on input
    bits 0..k (and the seed).

    Vegdahl's (2021) improvement of Burley's (2020) hash of Laine & Karras (2011):
    ``x ^= x * 0x3d20adea; x += seed; x *= (seed >> 16) | 1; x ^= x * 0x05526c56;
    x ^= x * 0x53a22864``.  A bijection of uint32 for every seed; seeds should be
    well-mixed words (hash them first).

    Args:
        x: uint32 words, any shape.
        seed: uint32 seeds, broadcastable with ``x``.
    """
    return _laine_karras(*_broadcast(jnp, x, seed), jnp)


def owen_scramble(x, seed) -> jax.Array:
    """Nested uniform (Owen) scramble in base 2 of a 32-bit fraction (bit 31 first).

    ``reverse_bits(laine_karras(reverse_bits(x), seed))``: binary digit k of the
    output is digit k of ``x`` flipped by a hashed function of the seed and digits
    1..k-1.  Maps (t, m, s)-nets to (t, m, s)-nets; over random seeds each point is
    uniform (Owen 1995; Burley 2020).

    Args:
        x: uint32 fractions, any shape.
        seed: uint32 seeds, broadcastable with ``x``.
    """
    return _owen(*_broadcast(jnp, x, seed), jnp)


def shuffle_index(index, seed) -> jax.Array:
    """Burley's (2020) index shuffle: the nested scramble of a sample index.

    Bit k of the result depends only on bits >= k of ``index``, so the indices
    0..2^m - 1 map to a permutation of one aligned block {C 2^m, ..., C 2^m + 2^m - 1}
    (C a function of the seed), and a net's first 2^m points stay a net.
    """
    return owen_scramble(index, seed)


def sobol_owen(index, dims: int, seed) -> jax.Array:
    """One padded block of ``dims`` Owen-scrambled Sobol dimensions at sample ``index``.

    The index is shuffled (:func:`shuffle_index`), then Sobol dimensions 0..dims-1 of
    the shuffled index are each Owen-scrambled; the index and each dimension get
    their own seed word, hashed from ``seed`` with :func:`streams.hash4`.  Give each
    block of a path its own ``seed`` (e.g. hashed from pixel, bounce and block).

    Args:
        index: uint32 sample indices, any shape (traced).
        dims: dimensions in the block, 1 <= dims <= MAX_DIM (static).
        seed: uint32 block seeds, broadcastable with ``index`` (traced).

    Returns:
        uint32 [..., dims] 32-bit fractions (:func:`to_unit` for floats).
    """
    return _sobol_owen(index, _check_dims(dims), seed, jnp)


def sobol_xor(index, dims: int, seed) -> jax.Array:
    """One padded block of ``dims`` Sobol dimensions with a random digital shift.

    The index is shuffled exactly as in :func:`sobol_owen` (the same seed word), then
    each coordinate is XORed with its own hashed word.  Arguments and result as in
    :func:`sobol_owen`.
    """
    return _sobol_xor(index, _check_dims(dims), seed, jnp)


def sobol_plain(index, dims: int) -> jax.Array:
    """Sobol dimensions 0..dims-1 of ``index``, unrandomised: uint32 [..., dims].

    Deterministic (every block and seed reads the same points): a baseline and a
    negative control, biased as an estimator.
    """
    return _sobol_plain(index, _check_dims(dims), jnp)


def permute(i, n, seed) -> jax.Array:
    """Element ``i`` of Kensler's (2013) hashed permutation of [0, n).

    A hash of the low k bits (2^k >= n) that is a bijection of [0, 2^k), iterated
    until it falls in [0, n) (cycle walking, a ``lax.while_loop``: fewer than 2 rounds
    on average), then rotated by ``seed mod n``.  Differs from Kensler's listing only
    in computing the rotation without uint32 wrap-around (his ``(i + p) % l`` is not
    a bijection when ``i + p`` wraps).

    Args:
        i: uint32 in [0, n), any shape.
        n: uint32 permutation lengths >= 1 (traced; 0 is treated as 1), broadcastable.
        seed: uint32 seeds, broadcastable.

    Returns:
        uint32 in [0, n): for fixed (n, seed), a bijection of [0, n).
    """
    return _permute(i, n, seed, jnp)


def permute_pow2(i, n, seed) -> jax.Array:
    """A hashed permutation of [0, n) for n a power of 2 (traced), without a loop.

    One round of Kensler's hash is a bijection of the low k bits (n = 2^k), so no
    cycle walking is needed: cheap inside a walk's loop, where the ``while_loop`` of
    :func:`permute` made XLA:CPU's compile of a triangle-scene kernel take minutes.
    ``i`` must lie in [0, n); for an n that is not a power of 2 the result is
    ``i & (2^k - 1)`` permuted for the next power of 2 above n (not a bijection of
    [0, n): use :func:`permute`).
    """
    i, n, p = _broadcast(jnp, i, n, seed)
    w = jnp.maximum(n, jnp.uint32(1)) - jnp.uint32(1)
    for shift in (1, 2, 4, 8, 16):
        w = w | (w >> jnp.uint32(shift))
    return _permute_round(i & w, w, p, jnp)


def cmj(s, n, seed) -> jax.Array:
    """Point ``s`` of a correlated multi-jittered pattern of ``n`` points in [0, 1)^2.

    Kensler's (2013) construction for arbitrary n: m = floor(sqrt(n)) columns and
    ceil(n/m) rows, the last row holding the remaining cells; the sample number is
    hashed-permuted onto the cells, and, as in his square case, the y sub-stratum of
    a cell is a permutation of its column shared by all rows, the x sub-stratum a
    permutation of its row shared by all columns.  Unlike his arbitrary-n listing
    (whose x is stratified on the m * ceil(n/m) fine grid only), x takes the
    column-major rank of the cell, so *both* 1-D projections are Latin hypercubes of
    n strata for every n.  When n = m * ceil(n/m) the pattern is exactly his
    multi-jittered grid (one point in each of the m x n/m cells); otherwise the empty
    cells of the partial row would leave a region of the square that no point
    reaches, so the y strata are rotated by a random shift (mod n), which keeps both
    Latin hypercubes and makes each point uniform in [0, 1)^2 over random seeds.  The
    jitter within a stratum is hashed and exact (integer arithmetic on the 2^-24
    grid), so each point lies in its stratum, and below 1, on every backend.

    Args:
        s: uint32 sample numbers in [0, n), any shape (traced).
        n: uint32 pattern sizes, 1 <= n <= 2^24 (traced), broadcastable.
        seed: uint32 pattern seeds, broadcastable (traced).

    Returns:
        float32 [..., 2] in [0, 1), multiples of 2^-24.
    """
    return _cmj(s, n, seed, jnp)


def to_unit(bits) -> jax.Array:
    """uint32 32-bit fraction -> float32 in [0, 1) from its top 24 bits (exact, never
    1.0); the same conversion as :mod:`mcrender.sampling.streams`."""
    return _to_unit(jnp.asarray(bits, dtype=_U32), jnp)


# --- public API: NumPy twins (same bits) ---------------------------------------------


def sobol_numpy(index, dim: int) -> np.ndarray:
    """NumPy twin of :func:`sobol` (same bits)."""
    dim = _check_dim(dim)
    with np.errstate(over="ignore"):
        gray = _gray(np.asarray(index, dtype=np.uint32), np)
        return _sobol_dims(gray, dim, 1, np)[..., 0]


def reverse_bits_numpy(x) -> np.ndarray:
    """NumPy twin of :func:`reverse_bits` (same bits)."""
    return _reverse_bits(np.asarray(x, dtype=np.uint32), np)


def laine_karras_numpy(x, seed) -> np.ndarray:
    """NumPy twin of :func:`laine_karras` (same bits)."""
    with np.errstate(over="ignore"):
        x, seed = _broadcast(np, x, seed)
        return _laine_karras(x, seed, np)


def owen_scramble_numpy(x, seed) -> np.ndarray:
    """NumPy twin of :func:`owen_scramble` (same bits)."""
    with np.errstate(over="ignore"):
        x, seed = _broadcast(np, x, seed)
        return _owen(x, seed, np)


def shuffle_index_numpy(index, seed) -> np.ndarray:
    """NumPy twin of :func:`shuffle_index` (same bits)."""
    return owen_scramble_numpy(index, seed)


def sobol_owen_numpy(index, dims: int, seed) -> np.ndarray:
    """NumPy twin of :func:`sobol_owen` (same bits)."""
    with np.errstate(over="ignore"):
        return _sobol_owen(index, _check_dims(dims), seed, np)


def sobol_xor_numpy(index, dims: int, seed) -> np.ndarray:
    """NumPy twin of :func:`sobol_xor` (same bits)."""
    with np.errstate(over="ignore"):
        return _sobol_xor(index, _check_dims(dims), seed, np)


def sobol_plain_numpy(index, dims: int) -> np.ndarray:
    """NumPy twin of :func:`sobol_plain` (same bits)."""
    with np.errstate(over="ignore"):
        return _sobol_plain(index, _check_dims(dims), np)


def permute_numpy(i, n, seed) -> np.ndarray:
    """NumPy twin of :func:`permute` (same bits)."""
    with np.errstate(over="ignore"):
        return _permute(i, n, seed, np)


def cmj_numpy(s, n, seed) -> np.ndarray:
    """NumPy twin of :func:`cmj` (same bits)."""
    with np.errstate(over="ignore"):
        return _cmj(s, n, seed, np)


def to_unit_numpy(bits) -> np.ndarray:
    """NumPy twin of :func:`to_unit` (same bits)."""
    return _to_unit(np.asarray(bits, dtype=np.uint32), np)
