"""Independence of the random streams and of the renders built on them (issue 3).

An earlier measurement (``benchmarks/README.md``) found the whole-image means of 24
Cornell-box renders with different seeds spread 1.3x more than their per-sample
standard errors predict (p ~ 0.02).  Three families of tests check the assumptions
behind those standard errors, each at family-wise level ALPHA = 1e-3, Sidak-split
over its comparisons, each with a negative control that the same test, at the same
level, must reject:

1. **Neighbouring stream addresses are uncorrelated.**  From N random base addresses
   (seed, query, sample, bounce, block), the uniforms of each lane are paired with
   those at a neighbouring address: query + 1 (the next pixel), sample + 1,
   seed + 1 (the next render), bounce + 1, block + 1 and the next lane of the same
   block.  Each pair family is tested with Pearson's r (Fisher z:
   ``atanh(r) sqrt(N - 3)`` ~ N(0, 1)), Spearman's rho (``rho sqrt(N - 1)``) and a
   two-sided chi2 of the 2-D histogram of the pairs (16 x 16 cells, 255 dof); random
   bases, unlike the consecutive counters of ``test_streams_chi2.py``, probe the
   whole address space.  Negative control: a weak hash ``u = frac(a phi)``, ``a`` a
   linear function of the address and phi the golden ratio (a Weyl sequence:
   perfectly uniform, but a neighbour is a fixed shift of ``u``), must be rejected
   in every family.
2. **Whole-image means of S renders spread as their standard errors say.**  S = 192
   renders of a 16 x 16 Cornell box at 16 spp (NEE, throughput roulette after 5
   bounces, the benchmark's estimator), seeds ``seed + i``: with ``M_i`` the mean
   luminance over the pixels and ``se_i = sqrt(sum_p var_p / spp) / P`` its
   standard error from the per-sample variances, ``T = sum_i (M_i - M_w)^2 / se_i^2``
   about the inverse-variance weighted mean ``M_w`` is chi2(S - 1) for independent
   renders with finite variance (the means of 4096 samples are near normal and the
   ``se_i`` are known to ~7%); two-sided test.  Power: a spread 1.3x the predicted
   one (the earlier finding) gives T ~ 1.69 chi2(191), mean 323, against the
   critical value 269: rejected with probability 0.95 (1.2x: 0.57; 24 renders would
   find 1.3x with probability 0.08).  Negative controls: renders that share one
   seed (T = 0: too small) and the true renders with their standard errors halved
   (T x 4).
3. **Neighbouring pixels of a render are uncorrelated beyond the scene.**  Across
   the same S renders, the Spearman correlation of the means of two adjacent pixels
   (ranks across renders: the scene's image cancels, heavy-tailed pixel means do
   not dominate) is averaged over all horizontally (vertically) adjacent pairs:
   under independence ``mean_r sqrt((S - 1) pairs)`` ~ N(0, 1) (each r has variance
   1 / (S - 1) and overlapping pairs are uncorrelated), the Fisher z of the pooled
   correlation.  (Not the Pearson correlation of the raw means pooled over pairs:
   it is dominated by the few pixels on the edge of the light, whose samples are
   L_e or 0; at 16 x 16 x 16 spp over 400 renders three horizontal pairs there held
   98% of it, naive z = 4.6, self-normalised 0.7, Spearman -0.2.)  Negative
   control: the same renders blurred by a 2-pixel box along the pair direction
   (adjacent correlation ~1/2) must be rejected.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as st

from mcrender import termination
from mcrender.estimators import path
from mcrender.render import render
from mcrender.sampling import streams
from mcrender.scenes import mesh
from mcrender.stats import moments, sidak

pytestmark = pytest.mark.statistical

ALPHA = 1e-3

# --- 1. stream addresses ------------------------------------------------------------

N_PAIRS = 1 << 15
BINS = 16
FAMILIES = (
    "query + 1", "sample + 1", "seed + 1", "bounce + 1", "block + 1", "lane + 1",
)  # fmt: skip
STATISTICS = ("pearson", "spearman", "chi2")
LANES = 4


@jax.jit
def _library(seed, query, sample, bounce):
    """Uniforms [n, 4 blocks, 4 lanes] at addresses (seed, query, sample, bounce)."""

    def one(a, q, s, b):
        key = streams.make_key(a, q, s)
        return jnp.stack([streams.uniforms(key, b, k) for k in range(4)])

    return jax.vmap(one)(seed, query, sample, bounce)


def library(seed, query, sample, bounce) -> np.ndarray:
    u32 = functools.partial(jnp.asarray, dtype=jnp.uint32)
    out = _library(u32(seed), u32(query), u32(sample), u32(bounce))
    return np.asarray(out, np.float64)


GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


def weyl(seed, query, sample, bounce) -> np.ndarray:
    """Bad stream: ``frac(a phi)`` of a linear address ``a`` (every lane and block
    its own offset).  Uniform in 1-D, but a neighbour is ``u`` shifted by a constant."""
    a = (
        np.asarray(sample, np.float64)
        + 7.0 * np.asarray(query, np.float64)
        + 13.0 * np.asarray(seed, np.float64)
        + 17.0 * np.asarray(bounce, np.float64)
    )
    offset = 3.0 * np.arange(4)[:, None] + 5.0 * np.arange(4)[None, :]  # block, lane
    return np.mod((a[:, None, None] + offset) * GOLDEN, 1.0)


def _bases(rng: np.random.Generator):
    seed = rng.integers(0, 2**32 - 1, N_PAIRS, dtype=np.uint64)
    query = rng.integers(0, 1 << 20, N_PAIRS, dtype=np.uint64)
    sample = rng.integers(0, 1 << 24, N_PAIRS, dtype=np.uint64)
    bounce = rng.integers(0, 63, N_PAIRS, dtype=np.uint64)
    block = rng.integers(0, 3, N_PAIRS)  # block + 1 stays in the bounce
    return seed, query, sample, bounce, block


def _pairs(gen, bases):
    """{family: (u [N, 4 lanes], v [N, 4 lanes])} of neighbouring addresses."""
    seed, query, sample, bounce, block = bases
    rows = np.arange(N_PAIRS)
    base = gen(seed, query, sample, bounce)  # [N, block, lane]

    def at(u, b):
        return u[rows, b]

    u = at(base, block)
    return {
        "query + 1": (u, at(gen(seed, query + 1, sample, bounce), block)),
        "sample + 1": (u, at(gen(seed, query, sample + 1, bounce), block)),
        "seed + 1": (u, at(gen(seed + 1, query, sample, bounce), block)),
        "bounce + 1": (u, at(gen(seed, query, sample, bounce + 1), block)),
        "block + 1": (u, at(base, block + 1)),
        "lane + 1": (u, np.roll(u, -1, axis=1)),
    }


def _p_values(u: np.ndarray, v: np.ndarray) -> dict[str, float]:
    """Two-sided p-values of the three independence tests of pairs (u, v)."""
    n = u.size
    r = np.corrcoef(u, v)[0, 1]
    z_pearson = np.arctanh(r) * np.sqrt(n - 3.0)
    rho = st.spearmanr(u, v).statistic
    z_spearman = rho * np.sqrt(n - 1.0)
    i = np.minimum((u * BINS).astype(int), BINS - 1)
    j = np.minimum((v * BINS).astype(int), BINS - 1)
    counts = np.bincount(i * BINS + j, minlength=BINS * BINS).astype(np.float64)
    expected = n / counts.size
    chi2 = np.sum((counts - expected) ** 2) / expected
    dof = counts.size - 1
    return {
        "pearson": 2.0 * st.norm.sf(abs(z_pearson)),
        "spearman": 2.0 * st.norm.sf(abs(z_spearman)),
        "chi2": min(1.0, 2.0 * min(st.chi2.sf(chi2, dof), st.chi2.cdf(chi2, dof))),
    }


def _stream_rejections(gen, seed: int) -> dict[tuple[str, int], list[str]]:
    """{(family, lane): the statistics that reject}, at the Sidak-split level."""
    level = sidak(ALPHA, len(FAMILIES) * LANES * len(STATISTICS))
    pairs = _pairs(gen, _bases(np.random.default_rng(seed)))
    out = {}
    for family, (u, v) in pairs.items():
        for lane in range(LANES):
            p = _p_values(u[:, lane], v[:, lane])
            out[family, lane] = [k for k in STATISTICS if p[k] <= level]
    return out


def test_neighbouring_addresses_are_uncorrelated(seed):
    """alpha = 1e-3 over 6 families x 4 lanes x 3 statistics (Sidak), N = 2^15."""
    rejected = {k: v for k, v in _stream_rejections(library, seed).items() if v}
    assert not rejected, rejected


def test_negative_control_a_weyl_hash_is_rejected_in_every_family(seed):
    """The same tests and level reject ``frac(a phi)`` for every family and lane."""
    result = _stream_rejections(weyl, seed)
    missed = [k for k, v in result.items() if not v]
    assert not missed, missed


# --- 2 and 3. renders ---------------------------------------------------------------

SIZE, SPP, RENDERS = 16, 16, 192


@functools.cache
def _setup():
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(SIZE, SIZE)
    est = path.build(path.PathOptions(nee=True))
    params = path.PathParams(termination.ThroughputRoulette(5, 0.95))
    return est, loaded.scene, cam, params


def _render_y(seed: int):
    """(pixel means [H, W], per-sample variances [H, W]) of the luminance."""
    est, scene, cam, params = _setup()
    image = render(est, scene, cam, params, SPP, seed=seed)
    fields = (np.asarray(f, np.float64)[:, 3] for f in image.result.estimate)
    y = moments.Moments(*fields)
    shape = (SIZE, SIZE)
    variance = np.asarray(moments.variance(y)).reshape(shape)
    return np.asarray(y.mean).reshape(shape), variance


@pytest.fixture(scope="module")
def renders(seed_for):
    base = seed_for("stream-independence renders")
    out = [_render_y((base + i) % 2**32) for i in range(RENDERS)]
    return np.array([m for m, _ in out]), np.array([v for _, v in out])


def _whole_image(means, variances):
    """(M_i, se_i) of each render: mean over the pixels and its standard error."""
    pixels = means[0].size
    m = means.reshape(len(means), -1).mean(axis=1)
    se = np.sqrt(variances.reshape(len(means), -1).sum(axis=1) / SPP) / pixels
    return m, se


def _spread_test(m, se):
    """(T, two-sided p): T = sum (M_i - M_w)^2 / se_i^2 against chi2(S - 1)."""
    w = 1.0 / se**2
    grand = np.sum(w * m) / np.sum(w)
    t = float(np.sum(w * (m - grand) ** 2))
    dof = len(m) - 1
    p = 2.0 * min(st.chi2.sf(t, dof), st.chi2.cdf(t, dof))
    return t, min(1.0, p)


#: three spread tests (renders, shared seed, halved errors) share the level
SPREAD_LEVEL = sidak(ALPHA, 3)


def test_whole_image_means_spread_as_their_standard_errors_predict(renders):
    """alpha = 1e-3 (Sidak over this test and its two controls), S = 192, 191 dof."""
    m, se = _whole_image(*renders)
    t, p = _spread_test(m, se)
    ratio = np.sqrt(t / (len(m) - 1))
    assert p > SPREAD_LEVEL, f"T = {t:.1f} (191 dof), spread/predicted = {ratio:.2f}"


def test_negative_control_renders_sharing_a_seed_do_not_spread(renders, seed_for):
    mean, var = _render_y(seed_for("stream-independence renders"))
    same = (np.repeat(mean[None], RENDERS, 0), np.repeat(var[None], RENDERS, 0))
    t, p = _spread_test(*_whole_image(*same))
    assert t < 1e-12 and p <= SPREAD_LEVEL, (t, p)  # zero up to rounding


def test_negative_control_halved_standard_errors_are_rejected(renders):
    m, se = _whole_image(*renders)
    t, p = _spread_test(m, 0.5 * se)
    assert p <= SPREAD_LEVEL, (t, p)


def _adjacent_z(means: np.ndarray, axis: int) -> float:
    """Pooled Spearman correlation of adjacent pixels across renders, as N(0, 1).

    Pixels that take the same value in every render (inside the light) have no rank
    order; pairs with one are left out."""
    s = means.shape[0]
    rank = st.rankdata(means, axis=0)
    sd = rank.std(axis=0)
    rank = (rank - rank.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    a = np.moveaxis(rank, axis + 1, 1)
    ok = np.moveaxis(sd > 0, axis, 0)
    ok = ok[:-1] & ok[1:]
    r = np.mean(a[:, :-1] * a[:, 1:], axis=0)[ok]  # per pair: Spearman's rho exactly
    assert r.size > 0.9 * ok.size, "most pixels should vary across renders"
    return float(np.mean(r) * np.sqrt((s - 1) * r.size))


#: horizontal and vertical pairs, the renders and the blurred control: 4 tests
ADJACENT_LEVEL = sidak(ALPHA, 4)


@pytest.mark.parametrize("axis", [1, 0], ids=["horizontal", "vertical"])
def test_adjacent_pixels_are_uncorrelated_across_renders(renders, axis):
    """alpha = 1e-3 (Sidak over 2 directions x renders/control), pooled Spearman."""
    z = _adjacent_z(renders[0], axis)
    assert 2.0 * st.norm.sf(abs(z)) > ADJACENT_LEVEL, z


@pytest.mark.parametrize("axis", [1, 0], ids=["horizontal", "vertical"])
def test_negative_control_blurred_renders_are_correlated(renders, axis):
    means = renders[0]
    shifted = np.roll(means, -1, axis=axis + 1)
    blurred = 0.5 * (means + shifted)
    z = _adjacent_z(blurred, axis)
    assert 2.0 * st.norm.sf(abs(z)) <= ADJACENT_LEVEL and z > 0, z
