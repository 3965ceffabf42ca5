"""The ZSobol stream: Morton-ordered pixels of one image-wide scrambled Sobol sequence.

What makes it ZSobol (Ahmed & Wonka 2020) rather than per-pixel Sobol: the N points
of a pixel are a (0, m, 2)-net of each 2D pair, *and so are the 4N points of every
aligned 2x2 block of pixels* (consecutive on the Z curve), where per-pixel
scrambles (``Sobol("owen")``) give a union of unrelated nets.  Then: each point
uniform over the replicate seeds, the resolution hook, batch-layout independence,
compile-once, and the CLI.  The unbiasedness of rendered estimates is in
tests/statistical/test_qmc_cornell.py.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy import stats as scipy_stats

from mcrender import cli, render, termination
from mcrender.estimators import path
from mcrender.sampling import samplers, sequences, streams
from mcrender.scenes import analytic
from mcrender.stats import harness
from mcrender.types import Ray

SCENE = analytic.cap_sphere(1.0, 0.5, 1.0, 0.25)
ESTIMATOR = path.build(path.PathOptions(nee=True))
WIDTH = 4  # a 4 x 4 image of queries


def _points(stream, n, seed=5, bounce=1, block=2, pixels=WIDTH * WIDTH):
    """uniforms [pixels, n, 4] of samples 0..n-1 of every pixel (points = n)."""
    q = np.repeat(np.arange(pixels), n).astype(np.uint32)
    s = np.tile(np.arange(n), pixels).astype(np.uint32)
    key = streams.make_key(seed, q, s, points=n, stream=stream)
    u = jax.vmap(lambda k: streams.uniforms(k, bounce, block))(key)
    return np.asarray(u).reshape(pixels, n, 4)


def _is_net(points, m: int) -> bool:
    """One point of [0, 1)^2 in each elementary interval of area 2^-m, every shape."""
    for a in range(m + 1):
        b = m - a
        cells = np.floor(points[:, 0] * 2**a) * 2**b + np.floor(points[:, 1] * 2**b)
        if len(np.unique(cells)) != 2**m:
            return False
    return True


def _block(u, x0, y0, size):
    """The points of the size x size pixels from (x0, y0), stacked."""
    pixels = [(y0 + dy) * WIDTH + x0 + dx for dy in range(size) for dx in range(size)]
    return np.concatenate([u[p] for p in pixels])


# --- the ordering --------------------------------------------------------------------


def test_morton_interleaves_x_in_the_even_bits():
    x = np.array([0, 1, 0, 1, 2, 3, 0xFFFF, 12345], np.uint32)
    y = np.array([0, 0, 1, 1, 2, 3, 0xFFFF, 54321], np.uint32)
    expected = [
        sum(((int(a) >> i) & 1) << (2 * i) | ((int(b) >> i) & 1) << (2 * i + 1)
            for i in range(16))
        for a, b in zip(x, y, strict=True)
    ]  # fmt: skip
    assert np.asarray(sequences.morton2(x, y)).tolist() == expected


@pytest.mark.parametrize("n", [1, 2, 8, 16, 64])
def test_pixels_and_aligned_blocks_of_pixels_are_nets(n):
    m = int(np.log2(n))
    stream = sequences.ZSobol().for_image(WIDTH, WIDTH)
    u = _points(stream, n)
    for pair in (slice(0, 2), slice(2, 4)):
        # every pixel: a (0, m, 2)-net (N strata of every shape)
        assert all(_is_net(u[p][:, pair], m) for p in range(WIDTH * WIDTH))
        # every aligned 2x2 block of pixels: one net of 4N points; the whole 4x4
        # image: one net of 16N points
        for x0 in (0, 2):
            for y0 in (0, 2):
                assert _is_net(_block(u, x0, y0, 2)[:, pair], m + 2), (x0, y0)
        assert _is_net(u.reshape(-1, 4)[:, pair], m + 4)
    # a 2x2 block that is not aligned on the Z curve is no net
    assert not _is_net(_block(u, 1, 0, 2)[:, :2], m + 2)


def test_per_pixel_scrambles_give_no_net_across_pixels():
    # the contrast: Sobol("owen") stratifies each pixel as well, but the 4 pixels
    # of a 2x2 block are 4 unrelated scrambles
    n, m = 16, 4
    u = _points(sequences.Sobol("owen"), n)
    assert all(_is_net(u[p][:, :2], m) for p in range(WIDTH * WIDTH))
    blocks = [_block(u, x0, y0, 2)[:, :2] for x0 in (0, 2) for y0 in (0, 2)]
    assert not any(_is_net(b, m + 2) for b in blocks)


def test_neighbouring_pixels_read_consecutive_morton_ranges():
    stream = sequences.ZSobol().for_image(WIDTH, WIDTH)
    n = 8
    u = _points(stream, n)
    for y in range(WIDTH):
        for x in range(WIDTH):
            q = y * WIDTH + x
            key = streams.make_key(3, q, np.arange(n, dtype=np.uint32), points=n,
                                   stream=stream)  # fmt: skip
            index, odd, tile, passes = (np.asarray(v) for v in stream.index(key))
            morton = int(sequences.morton2(x, y))
            assert index.tolist() == list(range(morton * n, (morton + 1) * n))
            assert odd.tolist() == [1] * n and not tile.any() and not passes.any()
    # the digit permutation maps each pixel's range onto one aligned range
    index = np.arange(1 << 12, dtype=np.uint32)
    permuted = np.asarray(sequences._permute_digits(index, np.uint32(1), np.uint32(99)))
    base = int(permuted.min())  # a bijection onto one aligned block of 2^12
    assert base % (1 << 12) == 0
    assert sorted((permuted - base).tolist()) == list(range(1 << 12))
    for start in range(0, 1 << 12, n):
        block = permuted[start : start + n]
        assert len(set(block // n)) == 1 and sorted(block % n) == list(range(n))
    assert u.shape == (WIDTH * WIDTH, n, 4)


def test_queries_that_are_no_image_use_the_query_as_morton_index():
    plain = sequences.ZSobol()
    assert plain.width == 0
    assert np.asarray(plain.morton(np.arange(5))).tolist() == [0, 1, 2, 3, 4]
    wide = plain.for_image(3, 2)
    assert wide.width == 3 and wide.name == "zsobol"
    assert np.asarray(wide.morton(np.arange(6))).tolist() == [0, 1, 4, 2, 3, 6]
    # every other stream ignores the resolution
    for other in (streams.INDEPENDENT, sequences.Sobol(), sequences.Stratified()):
        assert other.for_image(3, 2) is other


def test_samples_past_n_and_unknown_n_read_fresh_scrambles():
    stream = sequences.ZSobol()
    n = 16
    key = streams.make_key(2, 0, np.arange(2 * n, dtype=np.uint32), points=n,
                           stream=stream)  # fmt: skip
    u = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 0, 0))(key))
    assert _is_net(u[:n, :2], 4) and _is_net(u[n:, :2], 4)  # two passes: two nets
    assert not np.allclose(u[:n], u[n:])
    unknown = streams.make_key(2, 0, np.arange(n, dtype=np.uint32), stream=stream)
    v = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 0, 0))(unknown))
    assert np.all((v >= 0) & (v < 1)) and len(np.unique(v[:, 0])) == n


# --- randomisation -------------------------------------------------------------------


def test_each_point_is_uniform_over_the_replicate_seeds():
    # chi2 of 16 x 16 cells of each pair, 4096 seeds; fixed seeds: deterministic,
    # alpha = 1e-4 per pair (Sidak over the 4 pairs x addresses tested)
    stream = sequences.ZSobol().for_image(WIDTH, WIDTH)
    seeds = np.array([streams.replicate_seed(1, r) for r in range(4096)], np.uint32)
    alpha = 1 - (1 - 1e-4) ** (1 / 4)
    for q, s in ((5, 3), (10, 0)):
        key = streams.make_key(seeds, q, s, points=16, stream=stream)
        u = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 2, 1))(key))
        for pair in (slice(0, 2), slice(2, 4)):
            cells = np.floor(u[:, pair] * 16).astype(int) @ np.array([16, 1])
            counts = np.bincount(cells, minlength=256)
            assert scipy_stats.chisquare(counts).pvalue > alpha, (q, s, pair)
        # two pairs of one block, and two replicates, are uncorrelated
        assert abs(np.corrcoef(u[:, 0], u[:, 2])[0, 1]) < 0.07
        assert abs(np.corrcoef(u[:-1, 0], u[1:, 0])[0, 1]) < 0.07


# --- the harness and the renderer ----------------------------------------------------


def _rays(n):
    return Ray(np.zeros((n, 3), np.float32),
               np.tile(np.array([0.0, 0.0, 1.0], np.float32), (n, 1)))  # fmt: skip


def test_results_do_not_depend_on_the_batch_layout():
    stream = sequences.ZSobol().for_image(WIDTH, WIDTH)
    params = path.PathParams(termination.RussianRoulette(0.4))
    runs = [
        harness.run(ESTIMATOR, SCENE, _rays(WIDTH * WIDTH), params, 32, seed=4,
                    replicates=2, stream=stream, chunk=chunk, lanes=lanes,
                    record_depth=1)
        for chunk, lanes in ((1 << 20, 1 << 12), (64, 32))
    ]  # fmt: skip
    a, b = runs
    assert np.allclose(a.estimate.mean, b.estimate.mean, rtol=1e-6, atol=0)
    assert np.allclose(a.estimate.m2, b.estimate.m2, rtol=1e-4, atol=1e-12)
    # the bits themselves are a function of the address alone
    key = streams.make_key(9, np.arange(16) % 5, np.arange(16), points=64,
                           stream=stream)  # fmt: skip
    whole = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 3, 1))(key))
    one = streams.make_key(9, 7 % 5, 7, points=64, stream=stream)
    assert np.array_equal(whole[7], np.asarray(streams.uniforms(one, 3, 1)))


def test_a_sweep_compiles_once():
    stream = sequences.ZSobol().for_image(WIDTH, WIDTH)
    before = harness.trace_count()
    for q, seed in ((0.2, 1), (0.5, 1), (0.5, 7)):
        harness.run(ESTIMATOR, SCENE, _rays(WIDTH * WIDTH),
                    path.PathParams(termination.RussianRoulette(q)), 16, seed=seed,
                    replicates=2, stream=stream, record_depth=1, lanes=64)  # fmt: skip
    assert harness.trace_count() - before == 1


def test_render_gives_the_stream_its_resolution(monkeypatch):
    seen = []

    def run(*args, stream=None, **kwargs):
        seen.append(stream)
        raise RuntimeError("stop")

    monkeypatch.setattr(render.harness, "run", run)
    cam = type("Cam", (), {"width": 6, "height": 3})()
    with pytest.raises(RuntimeError, match="stop"):
        render.render(ESTIMATOR, SCENE, cam, None, 4, stream=sequences.ZSobol())
    assert seen == [sequences.ZSobol(width=6)]


def test_the_sampler_is_registered_with_replicates():
    from mcrender import plugins

    cls = plugins.SAMPLERS.get("zsobol")
    assert cls is samplers.ZSobolConfig and cls().replicates == 16
    assert cls().build() == sequences.ZSobol() and cls(replicates=4).label == (
        "zsobol R=4"
    )


def test_render_cornell_box_with_zsobol(tmp_path, capsys):
    out = tmp_path / "image.exr"
    argv = ["render", "cornell-box", "--width", "8", "--height", "8", "--spp", "8",
            "--sampler", "zsobol", "--replicates", "2", "-o", str(out),
            "-q"]  # fmt: skip
    assert cli.main(argv) == 0
    assert "zsobol R=2" in capsys.readouterr().out and out.stat().st_size > 0
