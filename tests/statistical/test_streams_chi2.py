"""Uniformity of the counter-based stream (χ² on 1-D and 2-D counts).

A uniform stream gives, on a grid of C equal cells, counts whose χ² statistic is
χ²(C - 1) distributed.  The tests are *two-sided*: a statistic far too small (counts
too even, as a counter or a lattice gives) is as much a failure as one far too large.
1-D: histograms of the uniforms of N consecutive sample indices, per lane, block and
bounce.  2-D: joint histograms of pairs of dimensions (lanes of one block, blocks of one
bounce), of consecutive samples, consecutive bounces, consecutive queries and
consecutive seeds, which is where a weak hash of neighbouring counters fails.

Each test is at level α = 1e-4, Šidák-split over its comparisons.  Negative controls
(must reject): the low 16 bits of a plain counter (1-D: too even; 2-D: consecutive
samples on a line), and a stream whose bounce only shifts the uniforms (u + b/2 mod 1:
perfectly uniform in 1-D, on two lines in the consecutive-bounce 2-D test).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _chi2 import failures, hist_1d, hist_2d

from mcrender.sampling import streams
from mcrender.stats import sidak

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
N = 1 << 18
BINS_1D = 1024  # 256 expected per cell
BINS_2D = 32  # 32 x 32 cells, 256 expected per cell


def _h1(u):
    return hist_1d(u, BINS_1D)


def _h2(u, v):
    return hist_2d(u, v, BINS_2D)


# A generator maps (seed, query, samples [n], bounce, block) to uniforms [n, 4].
Generator = Callable[[int, int, np.ndarray, int, int], np.ndarray]


@jax.jit
def _library_batch(seed, query, samples, bounce, block_uniforms_index):
    del block_uniforms_index

    def one(s):
        key = streams.make_key(seed, query, s)
        return jnp.stack([streams.uniforms(key, bounce, k) for k in range(4)])

    return jax.vmap(one)(samples)  # [n, 4 blocks, 4 lanes]


def library(seed, query, samples, bounce, block) -> np.ndarray:
    out = _library_batch(
        np.uint32(seed),
        np.uint32(query),
        jnp.asarray(samples, jnp.uint32),
        np.uint32(bounce),
        0,
    )
    return np.asarray(out)[:, block]


def low_bits_counter(seed, query, samples, bounce, block) -> np.ndarray:
    """Bad generator: the low 16 bits of the sample counter, in every lane."""
    del seed, query, bounce, block
    u = (np.asarray(samples, np.uint64) & 0xFFFF).astype(np.float64) / 65536.0
    return np.repeat(u[:, None], 4, axis=1)


def bounce_shift(seed, query, samples, bounce, block) -> np.ndarray:
    """Bad generator: the library's bounce-0 uniforms shifted by bounce / 2."""
    u = library(seed, query, samples, 0, block).astype(np.float64)
    return np.mod(u + 0.5 * bounce, 1.0)


def one_d_cases(gen: Generator, seed: int):
    samples = np.arange(N, dtype=np.uint32)
    for bounce in (0, 1, 9):
        for block in (0, 3):
            u = gen(seed, 5, samples, bounce, block)
            for lane in range(4):
                yield f"bounce {bounce} block {block} lane {lane}", _h1(u[:, lane])


def two_d_cases(gen: Generator, seed: int):
    s = np.arange(N, dtype=np.uint32)
    b0 = gen(seed, 5, s, 2, 0)
    b1 = gen(seed, 5, s, 2, 1)
    for i, j in ((0, 1), (1, 2), (2, 3), (0, 3)):
        yield f"lanes {i},{j} of a block", _h2(b0[:, i], b0[:, j])
    yield "lane 0 of blocks 0,1", _h2(b0[:, 0], b1[:, 0])
    yield "lane 3 of blocks 0,1", _h2(b0[:, 3], b1[:, 3])
    # consecutive samples: (u_s, u_{s+1}), disjoint pairs
    even = gen(seed, 5, 2 * s, 2, 0)
    odd = gen(seed, 5, 2 * s + 1, 2, 0)
    yield "consecutive samples, lane 0", _h2(even[:, 0], odd[:, 0])
    yield "consecutive samples, lane 2", _h2(even[:, 2], odd[:, 2])
    # consecutive bounces of one sample
    nxt = gen(seed, 5, s, 3, 0)
    yield "consecutive bounces, lane 0", _h2(b0[:, 0], nxt[:, 0])
    yield "consecutive bounces, lane 1", _h2(b0[:, 1], nxt[:, 1])
    # consecutive queries and seeds at the same sample
    other_query = gen(seed, 6, s, 2, 0)
    yield "consecutive queries, lane 0", _h2(b0[:, 0], other_query[:, 0])
    other_seed = gen((seed + 1) % 2**32, 5, s, 2, 0)
    yield "consecutive seeds, lane 0", _h2(b0[:, 0], other_seed[:, 0])


def test_uniform_1d(seed: int) -> None:
    """α = 1e-4, Šidák-split over 24 histograms (3 bounces × 2 blocks × 4 lanes) of
    N = 2^18 consecutive samples in 1024 cells."""
    cases = list(one_d_cases(library, seed))
    assert len(cases) == 24
    bad = failures(cases, sidak(ALPHA, len(cases)))
    assert not bad, f"seed {seed}:\n" + "\n".join(bad)


def test_uniform_2d(seed: int) -> None:
    """α = 1e-4, Šidák-split over 12 joint histograms (32 × 32 cells, N = 2^18):
    pairs of lanes and of blocks, consecutive samples, bounces, queries and seeds."""
    cases = list(two_d_cases(library, seed))
    assert len(cases) == 12
    bad = failures(cases, sidak(ALPHA, len(cases)))
    assert not bad, f"seed {seed}:\n" + "\n".join(bad)


def test_negative_control_counter_low_bits(seed: int) -> None:
    """Negative control (must reject, same tests and levels): the low 16 bits of a
    counter are exactly equidistributed in 1-D (χ² = 0: too even) and lie on the line
    v = u + 2^-16 in the consecutive-samples 2-D test."""
    one = failures(list(one_d_cases(low_bits_counter, seed)), sidak(ALPHA, 24))
    assert len(one) == 24, f"only {len(one)} of 24 1-D histograms rejected"
    two = failures(list(two_d_cases(low_bits_counter, seed)), sidak(ALPHA, 12))
    assert any(f.startswith("consecutive samples") for f in two), two


def test_negative_control_bounce_shift(seed: int) -> None:
    """Negative control (must reject in 2-D, same level): uniforms that a bounce only
    shifts by 1/2 pass every 1-D test but fall on two lines for consecutive bounces."""
    two = failures(list(two_d_cases(bounce_shift, seed)), sidak(ALPHA, 12))
    rejected = {f.split(":")[0] for f in two}
    assert {"consecutive bounces, lane 0", "consecutive bounces, lane 1"} <= rejected, (
        two
    )
