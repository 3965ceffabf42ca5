"""Unit tests of mcrender.sampling.qmc: Sobol points, scrambles, shuffles and CMJ.

Deterministic.  Exact properties (scipy's Sobol bits, bijections, digit nesting, the
(0, m, 2)-net property, Latin hypercubes) are checked exactly; the discrepancy test
compares means over a few seeds with a wide margin and a negative control.  The
uniformity over seeds is tested statistically in
tests/statistical/test_qmc_uniformity.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import qmc as scipy_qmc

from mcrender.sampling import qmc, streams

SEEDS = (0, 1, 12345, 2**31 - 1, 2**31, 2**32 - 1)

# Compiled once per module (eager jnp would dispatch, and compile, op by op per shape).
_sobol_jit = jax.jit(qmc.sobol, static_argnums=1)
_block_jit = {
    "sobol_owen": jax.jit(qmc.sobol_owen, static_argnums=1),
    "sobol_xor": jax.jit(qmc.sobol_xor, static_argnums=1),
}
_permute_jit = jax.jit(qmc.permute)
_shuffle_jit = jax.jit(qmc.shuffle_index)
_lk_jit = jax.jit(qmc.laine_karras)
_owen_jit = jax.jit(qmc.owen_scramble)
_cmj_jit = jax.jit(qmc.cmj)


def _ranges(lengths) -> tuple[np.ndarray, np.ndarray]:
    """(i, n): the concatenation of arange(n) for each n, and its n, as uint32."""
    lengths = np.asarray(lengths, np.uint32)
    i = np.concatenate([np.arange(n, dtype=np.uint32) for n in lengths])
    return i, np.repeat(lengths, lengths)


def _words(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random uint32 words, with the extremes first."""
    w = rng.integers(0, 2**32, size=n, dtype=np.uint64).astype(np.uint32)
    w[:4] = [0, 1, 2**31, 2**32 - 1]
    return w


def _is_net(x: np.ndarray, y: np.ndarray, m: int) -> bool:
    """Whether 2^m points (uint32 fractions) form a (0, m, 2)-net in base 2: every
    elementary interval of shape 2^-a x 2^-(m - a) holds exactly one point."""
    x, y = np.asarray(x, np.uint64), np.asarray(y, np.uint64)
    assert x.size == y.size == 2**m
    for a in range(m + 1):
        cell = (x >> np.uint64(32 - a)) << np.uint64(m - a) | (
            y >> np.uint64(32 - m + a)
        )
        if not np.array_equal(np.sort(cell), np.arange(2**m, dtype=np.uint64)):
            return False
    return True


def _is_latin(u: np.ndarray, n: int) -> bool:
    """Whether n values in [0, 1) hit each stratum [k/n, (k+1)/n) exactly once."""
    strata = np.floor(np.asarray(u, np.float64) * n).astype(np.int64)
    return np.array_equal(np.sort(strata), np.arange(n))


# --- Sobol --------------------------------------------------------------------------


def test_direction_numbers_table() -> None:
    v = qmc.SOBOL_DIRECTIONS
    assert qmc.MAX_DIM >= 8 and v.shape == (qmc.MAX_DIM, 32) and v.dtype == np.uint32
    assert not v.flags.writeable
    # v_{d,j} = m_{j+1} 2^-(j+1) with m odd (and below 2^(j+1)): its lowest set bit
    # is bit 31 - j
    j = np.arange(32, dtype=np.uint32)
    lowest = v & (np.uint32(0) - v)
    np.testing.assert_array_equal(
        lowest, np.broadcast_to(np.uint32(1) << (31 - j), v.shape)
    )
    np.testing.assert_array_equal(v[0], np.uint32(1) << (31 - j))


def test_sobol_matches_scipy_unscrambled() -> None:
    """Point i of scipy's Sobol(d, scramble=False, bits=32) is sobol(i, dim) / 2^32, in
    every dimension (both Gray-code ordered, from the same Joe–Kuo numbers)."""
    m = 12
    ref = scipy_qmc.Sobol(qmc.MAX_DIM, scramble=False, bits=32).random_base2(m)
    ref_bits = (ref * 2.0**32).astype(np.uint64)
    assert ref_bits.max() < 2**32
    index = np.arange(2**m, dtype=np.uint32)
    ours = np.stack([qmc.sobol_numpy(index, d) for d in range(qmc.MAX_DIM)], axis=-1)
    np.testing.assert_array_equal(ours, ref_bits.astype(np.uint32))
    got = jax.jit(qmc.sobol_plain, static_argnums=1)(jnp.asarray(index), qmc.MAX_DIM)
    np.testing.assert_array_equal(np.asarray(got), ours)
    for d in (0, 3, qmc.MAX_DIM - 1):  # compiled as in the next test (same shapes)
        np.testing.assert_array_equal(np.asarray(_sobol_jit(index, d)), ours[:, d])


def test_sobol_dimension_zero_is_van_der_corput() -> None:
    index = _words(np.random.default_rng(1), 4096)
    gray = index ^ (index >> np.uint32(1))
    np.testing.assert_array_equal(
        qmc.sobol_numpy(index, 0), qmc.reverse_bits_numpy(gray)
    )


def test_sobol_twin_jit_and_vmap_agree() -> None:
    index = _words(np.random.default_rng(2), 4096)
    for dim in (0, 3, qmc.MAX_DIM - 1):
        want = qmc.sobol_numpy(index, dim)
        jitted = np.asarray(_sobol_jit(index, dim))
        mapped = np.asarray(jax.jit(jax.vmap(lambda i, d=dim: qmc.sobol(i, d)))(index))
        for got in (jitted, mapped):
            assert got.dtype == np.uint32 and got.shape == index.shape
            np.testing.assert_array_equal(got, want)
    eager = np.asarray(qmc.sobol(index[:100], 3))
    np.testing.assert_array_equal(eager, qmc.sobol_numpy(index[:100], 3))
    block = qmc.sobol_plain_numpy(index.reshape(64, 64), 5)
    assert block.shape == (64, 64, 5)
    np.testing.assert_array_equal(
        block[..., 3], qmc.sobol_numpy(index, 3).reshape(64, 64)
    )


def test_static_arguments_are_checked() -> None:
    for bad in (-1, qmc.MAX_DIM):
        with pytest.raises(ValueError):
            qmc.sobol(0, bad)
    for bad in (0, qmc.MAX_DIM + 1):
        with pytest.raises(ValueError):
            qmc.sobol_owen(0, bad, 1)
        with pytest.raises(ValueError):
            qmc.sobol_plain_numpy(0, bad)


# --- bit reversal, Laine–Karras, Owen scrambling -----------------------------------


def test_reverse_bits() -> None:
    x = _words(np.random.default_rng(3), 10_000)
    r = qmc.reverse_bits_numpy(x)
    np.testing.assert_array_equal(qmc.reverse_bits_numpy(r), x)
    np.testing.assert_array_equal(np.asarray(qmc.reverse_bits(x)), r)
    k = np.arange(32, dtype=np.uint32)
    np.testing.assert_array_equal(
        qmc.reverse_bits_numpy(np.uint32(1) << k), np.uint32(1) << (31 - k)
    )


def test_laine_karras_bijection_and_prefix_dependence() -> None:
    rng = np.random.default_rng(4)
    x = np.unique(_words(rng, 100_000))
    low = np.arange(2**16, dtype=np.uint32)
    for seed in SEEDS:
        y = qmc.laine_karras_numpy(x, seed)
        assert np.unique(y).size == x.size  # injective on the sample
        # output bits < 16 depend on input bits < 16 only: a bijection of [0, 2^16)
        z = qmc.laine_karras_numpy(low, seed) & np.uint32(0xFFFF)
        np.testing.assert_array_equal(np.sort(z), low)
        np.testing.assert_array_equal(np.asarray(_lk_jit(x, np.uint32(seed))), y)
        for k in range(32):
            flipped = qmc.laine_karras_numpy(x ^ np.uint32(1 << k), seed)
            below = np.uint32((1 << k) - 1)
            np.testing.assert_array_equal(flipped & below, y & below)  # unchanged
            assert np.all(((flipped ^ y) >> np.uint32(k)) & np.uint32(1))  # bit k flips


def test_owen_scramble_digit_nesting() -> None:
    """Digit j of a scrambled fraction depends only on digits 1..j: flipping digit j
    flips it and leaves digits 1..j-1 unchanged."""
    x = _words(np.random.default_rng(5), 20_000)
    for seed in SEEDS:
        y = qmc.owen_scramble_numpy(x, seed)
        np.testing.assert_array_equal(np.asarray(_owen_jit(x, np.uint32(seed))), y)
        for bit in range(32):
            flipped = qmc.owen_scramble_numpy(x ^ np.uint32(1 << bit), seed)
            above = np.uint32(~((1 << (bit + 1)) - 1) & 0xFFFFFFFF)
            np.testing.assert_array_equal(flipped & above, y & above)
            assert np.all(((flipped ^ y) >> np.uint32(bit)) & np.uint32(1))


@pytest.mark.parametrize("m", [1, 4, 8, 11])
def test_owen_scramble_preserves_nets(m: int) -> None:
    rng = np.random.default_rng(6 + m)
    for block in (0, 1, 37):
        index = np.arange(block * 2**m, (block + 1) * 2**m, dtype=np.uint32)
        x, y = qmc.sobol_numpy(index, 0), qmc.sobol_numpy(index, 1)
        assert _is_net(x, y, m)
        for s0, s1 in rng.integers(0, 2**32, size=(4, 2), dtype=np.uint64):
            assert _is_net(
                qmc.owen_scramble_numpy(x, s0), qmc.owen_scramble_numpy(y, s1), m
            )


def test_shuffle_index_maps_prefixes_to_aligned_blocks() -> None:
    for seed in SEEDS:
        for m in range(0, 17):
            for start in (0, 5 * 2**m):
                index = np.arange(start, start + 2**m, dtype=np.uint32)
                out = np.sort(qmc.shuffle_index_numpy(index, seed)).astype(np.int64)
                first = out[0]
                assert first % 2**m == 0, (seed, m, start)
                np.testing.assert_array_equal(out, first + np.arange(2**m))
        index = np.arange(4096, dtype=np.uint32)
        np.testing.assert_array_equal(
            np.asarray(_shuffle_jit(index, np.uint32(seed))),
            qmc.shuffle_index_numpy(index, seed),
        )


# --- padded blocks -------------------------------------------------------------------


@pytest.mark.parametrize("m", [2, 6, 10, 13])
def test_padded_blocks_are_nets(m: int) -> None:
    """After the index shuffle, the first 2^m points of a block are still a
    (0, m, 2)-net in dims (0, 1), and every dimension is stratified in 2^m strata."""
    index = np.arange(2**m, dtype=np.uint32)
    for seed in (3, 2**31 + 7, 2**32 - 1):
        for block in (
            qmc.sobol_owen_numpy(index, 6, seed),
            qmc.sobol_xor_numpy(index, 6, seed),
        ):
            assert block.shape == (2**m, 6) and block.dtype == np.uint32
            assert _is_net(block[:, 0], block[:, 1], m)
            for d in range(6):
                strata = np.sort(block[:, d] >> np.uint32(32 - m))
                np.testing.assert_array_equal(strata, np.arange(2**m))


def test_negative_control_plain_blocks_are_not_randomised() -> None:
    """Negative control: unrandomised blocks are identical for every block (no seed
    reaches them), while two seeds of the scrambled blocks share almost no word."""
    index = np.arange(1024, dtype=np.uint32)
    a, b = qmc.sobol_plain_numpy(index, 4), qmc.sobol_plain_numpy(index, 4)
    np.testing.assert_array_equal(a, b)
    for fn in (qmc.sobol_owen_numpy, qmc.sobol_xor_numpy):
        x, y = fn(index, 4, 1), fn(index, 4, 2)
        assert np.mean(x == y) < 0.01, fn.__name__
        np.testing.assert_array_equal(x, fn(index, 4, 1))  # deterministic per seed
        assert np.mean(x == a) < 0.01


def test_padded_blocks_twins_jit_vmap_and_broadcasting() -> None:
    rng = np.random.default_rng(8)
    index = _words(rng, 4096)
    seeds = _words(rng, 4096)
    for name in ("sobol_owen", "sobol_xor"):
        fn, twin, jitted = (
            getattr(qmc, name),
            getattr(qmc, name + "_numpy"),
            _block_jit[name],
        )
        for dims in (1, 5):
            want = twin(index, dims, seeds)
            assert want.shape == (4096, dims) and want.dtype == np.uint32
            np.testing.assert_array_equal(np.asarray(jitted(index, dims, seeds)), want)
        mapped = jax.jit(jax.vmap(lambda i, s, f=fn: f(i, 5, s)))(index, seeds)
        np.testing.assert_array_equal(np.asarray(mapped), twin(index, 5, seeds))
        if name == "sobol_owen":  # eager (op by op: slow to dispatch the first time)
            eager = np.asarray(fn(index[:64], 2, seeds[:64]))
            np.testing.assert_array_equal(eager, twin(index[:64], 2, seeds[:64]))
        # a scalar seed broadcasts; [2, 1] seeds against [1, 3] indices give [2, 3]
        np.testing.assert_array_equal(
            twin(index[:10], 3, 77), twin(index[:10], 3, np.full(10, 77, np.uint32))
        )
        grid = np.asarray(jitted(index[:3].reshape(1, 3), 2, seeds[:2].reshape(2, 1)))
        assert grid.shape == (2, 3, 2)
        np.testing.assert_array_equal(grid[1, 2], twin(index[2], 2, seeds[1]))


def test_padded_blocks_compile_once_for_all_seeds() -> None:
    traces = []

    @jax.jit
    def block(index, seed):
        traces.append(None)
        return qmc.sobol_owen(index, 4, seed)

    index = jnp.arange(64, dtype=jnp.uint32)
    outs = [np.asarray(block(index, jnp.uint32(s))) for s in SEEDS]
    assert len(traces) == 1
    assert not np.array_equal(outs[0], outs[1])


def test_to_unit_matches_streams() -> None:
    bits = np.array([0, 255, 256, 2**31, 2**32 - 1], np.uint32)
    want = np.asarray(streams._to_unit(jnp.asarray(bits)))
    got = np.asarray(qmc.to_unit(bits))
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
    np.testing.assert_array_equal(
        qmc.to_unit_numpy(bits).view(np.uint32), want.view(np.uint32)
    )
    assert got.dtype == np.float32 and got[-1] == np.float32(1 - 2.0**-24)


def test_discrepancy_close_to_scipy_scrambled_sobol() -> None:
    """Centred L2 discrepancy of 2^10 points in 4 dims, mean over 8 seeds: within a
    factor 1.5 of scipy's scrambled Sobol; the negative control (independent uniforms,
    ~100 times larger) fails the same bound."""
    n, dims, reps = 1024, 4, 8
    index = np.arange(n, dtype=np.uint32)

    def mean_cd(points) -> float:
        return float(np.mean([scipy_qmc.discrepancy(p) for p in points]))

    ref = mean_cd(
        scipy_qmc.Sobol(dims, scramble=True, rng=s).random_base2(10)
        for s in range(reps)
    )
    owen = mean_cd(
        qmc.sobol_owen_numpy(index, dims, s).astype(np.float64) / 2**32
        for s in range(reps)
    )
    shift = mean_cd(
        qmc.sobol_xor_numpy(index, dims, s).astype(np.float64) / 2**32
        for s in range(reps)
    )
    rng = np.random.default_rng(9)
    iid = mean_cd(rng.random((n, dims)) for _ in range(reps))
    for name, value in (("owen", owen), ("xor", shift)):
        assert ref / 1.5 < value < 1.5 * ref, (name, value, ref)
    assert iid > 10 * ref  # the bound can fail


# --- Kensler: permute and CMJ --------------------------------------------------------


def test_permute_is_a_bijection() -> None:
    lengths = (1, 2, 3, 7, 16, 100, 1000, 4097)
    i, n = _ranges(lengths)
    for seed in SEEDS:
        want = qmc.permute_numpy(i, n, seed)
        np.testing.assert_array_equal(
            np.asarray(_permute_jit(i, n, np.uint32(seed))), want
        )
        for length in lengths:
            np.testing.assert_array_equal(np.sort(want[n == length]), np.arange(length))
    # the seeds differ; n = 0 is treated as n = 1 (it must not cycle-walk for ever)
    i = np.arange(1000, dtype=np.uint32)
    assert (
        np.mean(qmc.permute_numpy(i, 1000, 1) == qmc.permute_numpy(i, 1000, 2)) < 0.05
    )
    assert int(qmc.permute(0, 0, 5)) == 0 and int(qmc.permute_numpy(0, 0, 5)) == 0


def test_permute_rotation_does_not_wrap() -> None:
    """Kensler's final ``(i + p) % n`` in uint32 wraps for large seeds and is then not
    a bijection (e.g. n = 3, p = 2^32 - 1 maps 0 and 1 to 0); ours is."""
    n, p = 3, 2**32 - 1
    wrapped = {((i + p) % 2**32) % n for i in range(n)}
    assert len(wrapped) < n  # the bug, in exact arithmetic
    np.testing.assert_array_equal(
        np.sort(qmc.permute_numpy(np.arange(n), n, p)), np.arange(n)
    )


def test_permute_under_vmap_with_traced_lengths() -> None:
    i, n = _ranges([1, 2, 3, 5, 17, 64, 65, 1000])
    seed = np.uint32(424242)
    got = np.asarray(jax.jit(jax.vmap(qmc.permute, in_axes=(0, 0, None)))(i, n, seed))
    np.testing.assert_array_equal(got, qmc.permute_numpy(i, n, seed))


def test_cmj_latin_hypercube() -> None:
    lengths = (1, 5, 16, 100, 257)
    s, n = _ranges(lengths)
    for seed in SEEDS:
        p = qmc.cmj_numpy(s, n, seed)
        assert p.shape == (s.size, 2) and p.dtype == np.float32
        assert np.all(p >= 0.0) and np.all(p < 1.0)
        grid = p.astype(np.float64) * 2.0**24
        np.testing.assert_array_equal(grid, np.round(grid))  # on the 2^-24 grid
        for length in lengths:
            part = p[n == length]
            assert _is_latin(part[:, 0], length), (length, seed)
            assert _is_latin(part[:, 1], length), (length, seed)
        got = np.asarray(_cmj_jit(s, n, np.uint32(seed)))
        np.testing.assert_array_equal(got.view(np.uint32), p.view(np.uint32))


def test_cmj_full_grids_are_multi_jittered() -> None:
    """For n = m * ceil(n/m) (m = floor(sqrt(n))) each cell of the m x n/m grid holds
    one point: Kensler's correlated multi-jittered pattern."""
    for n in (4, 12, 16, 20, 100):
        m = int(np.sqrt(n))
        rows = n // m
        assert m * rows == n
        for seed in SEEDS:
            p = qmc.cmj_numpy(np.arange(n), n, seed).astype(np.float64)
            cell = np.floor(p[:, 0] * m) * rows + np.floor(p[:, 1] * rows)
            np.testing.assert_array_equal(np.sort(cell), np.arange(n))


def test_cmj_under_vmap_with_traced_counts() -> None:
    s, n = _ranges([1, 2, 5, 9, 30, 257])
    seed = np.full(s.shape, 99, np.uint32)
    got = np.asarray(jax.jit(jax.vmap(qmc.cmj))(s, n, seed))
    want = qmc.cmj_numpy(s, n, seed)
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
