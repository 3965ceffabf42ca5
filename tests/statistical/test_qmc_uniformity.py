"""Randomised QMC: uniformity over seeds and independence of padded blocks (χ²).

Randomised QMC is unbiased because each randomised point, over the random seed, is
uniform in its cube: then E[f(x_i)] = ∫ f for every sample i, whatever the
correlations between samples.  These tests draw 4096 consecutive seeds (the hardest
case for the seed derivation) and histogram one point per seed, so the counts are
multinomial and their χ² statistic is χ²(cells - 1) distributed.  The tests are
two-sided, as in test_streams_chi2.py: counts far too even are a failure too.

Padded blocks (each with its own seed) must also be independent of each other: at a
fixed sample index over seeds, and along the samples of one seed.  Along consecutive
samples they are *not* independent, by construction: the index shuffle is a nested
scramble, which maps each pair of indices {2t, 2t+1} onto such a pair, and the two
points of a pair lie in opposite halves of every dimension of every block.  So the
2-D histogram of two blocks over consecutive indices is over-dispersed (χ² of 4096
points in 8 x 8 cells: variance ~330 instead of 126, measured), and the product of
two blocks' first digits has twice the Monte Carlo variance.  The test along samples
therefore takes every 8th index (8 = 2^3, the depth of the 8 x 8 cells), at which the
first three digits of two blocks are independent.

Each test is at level α = 1e-3, Šidák-split over its comparisons.  The points come
from the NumPy twins, which give the same bits as the jax functions (unit-tested in
tests/unit/test_qmc.py).  Negative controls (must reject, same tests and levels):
unrandomised Sobol blocks (the same point for every seed; and two blocks that are one
point), two blocks given one seed, two blocks sharing one index shuffle (two
scrambles of the same point along the samples), and CMJ on a partial grid without its
rotation (a corner of the square that no point ever reaches).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from _chi2 import failures, hist_1d, hist_2d

from mcrender.sampling import qmc, streams
from mcrender.stats import sidak

pytestmark = pytest.mark.statistical

ALPHA = 1e-3
SEEDS = 4096  # points per histogram
BINS_1D = 64  # 64 expected per cell
BINS_2D = 8  # 8 x 8 cells, 64 expected per cell


def _h1(u):
    return hist_1d(u, BINS_1D)


def _h2(u, v):
    return hist_2d(u, v, BINS_2D)


INDICES = (0, 1, 1000, 2**31 + 5)  # fixed sample indices
CMJ_CASES = ((16, 3), (5, 4), (7, 6), (257, 100))  # (n, s): full and partial grids

Case = tuple[str, np.ndarray]


def _unit(bits: np.ndarray) -> np.ndarray:
    return np.asarray(bits, np.float64) / 2.0**32


def _seeds(seed: int) -> np.ndarray:
    """SEEDS consecutive uint32 seeds from ``seed`` (wrapping)."""
    return ((seed + np.arange(SEEDS, dtype=np.uint64)) % 2**32).astype(np.uint32)


def _block_seeds(seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The seeds of two blocks of a path, hashed from its seed (as a stream would)."""
    with np.errstate(over="ignore"):
        u = np.uint32
        a, b, _, _ = streams._hash4(seeds, u(7), u(0x5EED), u(0xB10C), u)
    return a, b


# --- generators of cases ------------------------------------------------------------


def marginal_cases(seed: int, randomised: bool = True) -> Iterator[Case]:
    """1-D histograms over seeds of every coordinate of fixed points: Sobol blocks
    (4 dims) at INDICES, and CMJ points (x, y) of CMJ_CASES.  ``randomised=False``:
    the negative control, sobol_plain in place of the scrambled blocks."""
    seeds = _seeds(seed)
    for index in INDICES:
        if randomised:
            blocks = {
                "sobol_owen": qmc.sobol_owen_numpy(index, 4, seeds),
                "sobol_xor": qmc.sobol_xor_numpy(index, 4, seeds),
            }
        else:
            plain = qmc.sobol_plain_numpy(np.full(SEEDS, index, np.uint32), 4)
            blocks = {"sobol_plain": plain}
        for name, block in blocks.items():
            for d in range(4):
                yield f"{name} index {index} dim {d}", _h1(_unit(block[:, d]))
    if randomised:
        for n, s in CMJ_CASES:
            p = qmc.cmj_numpy(s, n, seeds)
            for axis in range(2):
                yield f"cmj n {n} s {s} axis {axis}", _h1(p[:, axis])


def joint_cases(seed: int, cmj_rotate: bool = True) -> Iterator[Case]:
    """2-D histograms over seeds of (dim 0, dim 1) of a block at fixed indices, and of
    CMJ points (x, y).  ``cmj_rotate=False``: the CMJ negative control."""
    seeds = _seeds(seed)
    if cmj_rotate:
        for index in INDICES[1:3]:
            for name in ("sobol_owen", "sobol_xor"):
                block = getattr(qmc, name + "_numpy")(index, 2, seeds)
                yield (
                    f"{name} index {index} dims 0,1",
                    _h2(_unit(block[:, 0]), _unit(block[:, 1])),
                )
    for n, s in CMJ_CASES:
        with np.errstate(over="ignore"):
            p = qmc._cmj(s, n, seeds, np, rotate=cmj_rotate)
        yield f"cmj n {n} s {s} (x, y)", _h2(p[:, 0], p[:, 1])


def blocks_over_seeds(seed: int, kind: str) -> Iterator[Case]:
    """2-D histograms over seeds of coordinates of two blocks at the same index.

    ``kind``: "sobol_owen" or "sobol_xor" (two seeds hashed from each seed); the
    negative controls "plain" (unrandomised blocks) and "same_seed" (two Owen blocks
    given the same seed: one point read twice)."""
    seeds = _seeds(seed)
    seed_a, seed_b = _block_seeds(seeds)
    for index in INDICES[1:3]:
        if kind == "plain":
            a = b = qmc.sobol_plain_numpy(np.full(SEEDS, index, np.uint32), 2)
        elif kind == "same_seed":
            a = b = qmc.sobol_owen_numpy(index, 2, seed_a)
        else:
            fn = getattr(qmc, kind + "_numpy")
            a, b = fn(index, 2, seed_a), fn(index, 2, seed_b)
        for da, db in ((0, 0), (1, 1), (0, 1)):
            yield (
                f"{kind} index {index} dims a{da},b{db}",
                _h2(_unit(a[:, da]), _unit(b[:, db])),
            )


def blocks_over_samples(seed: int, kind: str) -> Iterator[Case]:
    """2-D histograms of coordinates of two blocks of one seed along the samples
    8t, t < 4096 (see the module docstring for the stride).

    ``kind``: "sobol_owen" or "sobol_xor"; the negative controls "plain" and
    "shared_shuffle" (each block Owen-scrambles its coordinates with its own seeds,
    but both read the same shuffled index: two scrambles of one Sobol point)."""
    index = np.arange(SEEDS, dtype=np.uint32) * np.uint32(8)
    seed_a, seed_b = _block_seeds(np.array([seed], np.uint32))
    if kind == "plain":
        a = b = qmc.sobol_plain_numpy(index, 2)
    elif kind == "shared_shuffle":
        point = qmc.sobol_plain_numpy(qmc.shuffle_index_numpy(index, seed_a[0]), 2)
        a = qmc.owen_scramble_numpy(point, np.array([seed_a[0] ^ 1, seed_a[0] ^ 2]))
        b = qmc.owen_scramble_numpy(point, np.array([seed_b[0] ^ 1, seed_b[0] ^ 2]))
    else:
        fn = getattr(qmc, kind + "_numpy")
        a, b = fn(index, 2, seed_a[0]), fn(index, 2, seed_b[0])
    for da, db in ((0, 0), (1, 1), (0, 1)):
        yield f"{kind} dims a{da},b{db}", _h2(_unit(a[:, da]), _unit(b[:, db]))


# --- tests -------------------------------------------------------------------------


def test_marginals_uniform_over_seeds(seed: int) -> None:
    """α = 1e-3, Šidák-split over 40 histograms (64 cells, 4096 seeds): each of 4
    dims of sobol_owen and sobol_xor at 4 fixed indices, and x and y of 4 CMJ points
    (full and partial grids)."""
    cases = list(marginal_cases(seed))
    assert len(cases) == 40
    bad = failures(cases, sidak(ALPHA, len(cases)))
    assert not bad, f"seed {seed}:\n" + "\n".join(bad)


def test_negative_control_plain_marginals(seed: int) -> None:
    """Negative control (must reject, same level): unrandomised Sobol points are the
    same for every seed, so every histogram is a single spike."""
    cases = list(marginal_cases(seed, randomised=False))
    assert len(cases) == 16
    bad = failures(cases, sidak(ALPHA, 40))
    assert len(bad) == len(cases), f"only {len(bad)} of {len(cases)} rejected"


def test_joint_uniform_over_seeds(seed: int) -> None:
    """α = 1e-3, Šidák-split over 8 histograms (8 x 8 cells, 4096 seeds): dims (0, 1)
    of sobol_owen and sobol_xor at 2 fixed indices, and (x, y) of 4 CMJ points."""
    cases = list(joint_cases(seed))
    assert len(cases) == 8
    bad = failures(cases, sidak(ALPHA, len(cases)))
    assert not bad, f"seed {seed}:\n" + "\n".join(bad)


def test_negative_control_cmj_without_rotation(seed: int) -> None:
    """Negative control (must reject, same level): on a partial grid (n = 5, 7) the
    last row's missing cells leave a corner that no point reaches unless the y strata
    are rotated (n = 5: x > 3/5 and y > 4/5, 8% of the square)."""
    cases = list(joint_cases(seed, cmj_rotate=False))
    rejected = {f.split(":")[0] for f in failures(cases, sidak(ALPHA, 8))}
    assert {"cmj n 5 s 4 (x, y)", "cmj n 7 s 6 (x, y)"} <= rejected, rejected


def test_blocks_independent_over_seeds(seed: int) -> None:
    """α = 1e-3, Šidák-split over 12 histograms (8 x 8 cells, 4096 seeds): pairs of
    coordinates of two padded blocks at the same index, sobol_owen and sobol_xor, at
    2 indices."""
    cases = [c for k in ("sobol_owen", "sobol_xor") for c in blocks_over_seeds(seed, k)]
    assert len(cases) == 12
    bad = failures(cases, sidak(ALPHA, len(cases)))
    assert not bad, f"seed {seed}:\n" + "\n".join(bad)


def test_negative_control_blocks_over_seeds(seed: int) -> None:
    """Negative controls (must reject, same level): unrandomised blocks (one spike),
    and two blocks given the same seed (the diagonal, for the same dims)."""
    plain = list(blocks_over_seeds(seed, "plain"))
    assert len(failures(plain, sidak(ALPHA, 12))) == len(plain)
    same = failures(list(blocks_over_seeds(seed, "same_seed")), sidak(ALPHA, 12))
    assert {f.split(":")[0] for f in same} >= {
        f"same_seed index {i} dims a{d},b{d}" for i in INDICES[1:3] for d in (0, 1)
    }, same


def test_blocks_independent_over_samples(seed: int) -> None:
    """α = 1e-3, Šidák-split over 3 histograms (8 x 8 cells, samples 8t, t < 4096, of
    one seed): pairs of coordinates of two padded sobol_owen blocks.  (sobol_xor
    shuffles the index the same way, and its shift only relabels the cells, so its
    statistics here are the same.)"""
    cases = list(blocks_over_samples(seed, "sobol_owen"))
    assert len(cases) == 3
    bad = failures(cases, sidak(ALPHA, len(cases)))
    assert not bad, f"seed {seed}:\n" + "\n".join(bad)


def test_negative_control_blocks_over_samples(seed: int) -> None:
    """Negative controls (must reject, same level): unrandomised blocks (along every
    8th sample not even uniform: with the index unshuffled, the first two digits of
    dim 0 are constant), and blocks that share one index shuffle (two scrambles of one
    Sobol point: a coordinate of one block fixes the same coordinate of the other)."""
    plain = list(blocks_over_samples(seed, "plain"))
    bad = failures(plain, sidak(ALPHA, 3))
    assert len(bad) == len(plain), f"plain: only {len(bad)} of {len(plain)}"
    shared = failures(
        list(blocks_over_samples(seed, "shared_shuffle")), sidak(ALPHA, 3)
    )
    rejected = {f.split(":")[0] for f in shared}
    assert {"shared_shuffle dims a0,b0", "shared_shuffle dims a1,b1"} <= rejected, (
        shared
    )
