"""χ² goodness of fit of every warp against its own pdf (family (b) of STYLE §5).

The uniforms are ``mcrender.sampling.streams.uniforms`` at consecutive sample indices
(seed from the fixture, query 0, bounce 0, block 0, lanes 0 and 1), so a test also
checks that the hash feeds the warps well.  Directions are binned on a grid of
cells in (cos θ, φ); the expected count of a cell is N ∫_cell pdf dω, by Gauss–Legendre
quadrature of the library's pdf function (not of a formula written here), and cells
whose expected count is below 5 are pooled into one.  Expected counts are *not*
renormalised, so a pdf whose integral is not 1 is rejected too.  The region outside the
warp's domain is one more cell, whose expected count is that of the pdf there (0): a
sample falling in it gives χ² = inf and fails.

Each test is one χ² test (upper tail) at α = 1e-4.  Negative controls (must reject):
cosine samples tested against the uniform-hemisphere pdf; uniform samples tested
against the uniform pdf reweighted by 1.1 on φ < π and 0.9 on φ >= π (normalised: only
the shape is wrong); the naive triangle warp (no square root) against the uniform pdf.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.sampling import streams
from mcrender.sampling import warps as W
from mcrender.stats import chi2_gof

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
N = 400_000
NZ, NPHI = 20, 20  # 400 cells: 1000 expected per cell for an equal-probability grid


@jax.jit
def _stream_pairs(seed, n_dummy):
    """(u0, u1) of samples 0 … N-1 at (seed, query 0, bounce 0, block 0)."""
    del n_dummy
    s = jnp.arange(N, dtype=jnp.uint32)
    u = jax.vmap(lambda i: streams.uniforms(streams.make_key(seed, 0, i), 0, 0))(s)
    return u[:, :2]


def _uniforms(seed: int) -> jnp.ndarray:
    return _stream_pairs(np.uint32(seed), 0)


def chi2_test(observed: np.ndarray, expected: np.ndarray) -> tuple[float, int, float]:
    """χ² statistic, degrees of freedom and upper-tail p-value, cells with expected
    count < 5 pooled into one (``mcrender.stats.chi2_gof``)."""
    r = chi2_gof(observed, expected)
    return r.statistic, r.dof, r.p_value


def _cell_probabilities(pdf_of_w, z_edges, n_phi: int, nodes: int = 6) -> np.ndarray:
    """∫_cell pdf dω for cells [z_i, z_{i+1}] × [φ_j, φ_{j+1}] (Gauss–Legendre in z
    and φ), shape [len(z_edges) - 1, n_phi]."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    lo, hi = np.asarray(z_edges[:-1]), np.asarray(z_edges[1:])
    z = 0.5 * (hi - lo)[:, None] * x[None, :] + 0.5 * (hi + lo)[:, None]  # [nz, g]
    wz = 0.5 * (hi - lo)[:, None] * w[None, :]
    dphi = 2 * np.pi / n_phi
    phi = (np.arange(n_phi)[:, None] + 0.5 * (x[None, :] + 1.0)) * dphi  # [nphi, g]
    wphi = 0.5 * dphi * w[None, :].repeat(n_phi, 0)
    zz = z[:, None, :, None]
    pp = phi[None, :, None, :]
    r = np.sqrt(np.maximum(0.0, 1.0 - zz * zz))
    dirs = np.stack(
        np.broadcast_arrays(r * np.cos(pp), r * np.sin(pp), zz), axis=-1
    ).astype(np.float32)
    f = np.asarray(pdf_of_w(jnp.asarray(dirs)), np.float64)
    f = np.broadcast_to(f, dirs.shape[:-1])
    weights = wz[:, None, :, None] * wphi[None, :, None, :]
    return np.sum(f * weights, axis=(2, 3))


def _bin_directions(w: np.ndarray, z_edges: np.ndarray, n_phi: int) -> np.ndarray:
    """Counts on the (z, φ) grid, plus the count outside [z_edges[0], z_edges[-1]]."""
    w = np.asarray(w, np.float64)
    z = w[:, 2]
    phi = np.mod(np.arctan2(w[:, 1], w[:, 0]), 2 * np.pi)
    inside = (z >= z_edges[0]) & (z <= z_edges[-1])
    zi = np.clip(
        np.searchsorted(z_edges, z[inside], side="right") - 1, 0, len(z_edges) - 2
    )
    pj = np.minimum((phi[inside] / (2 * np.pi) * n_phi).astype(int), n_phi - 1)
    counts = np.zeros((len(z_edges) - 1, n_phi))
    np.add.at(counts, (zi, pj), 1.0)
    return counts, float(np.sum(~inside))


def direction_fit(w, pdf_of_w, z_edges, z_domain=(-1.0, 1.0)):
    """χ² of directions ``w`` against ``pdf_of_w`` on the grid ``z_edges`` × NPHI;
    the rest of the sphere (outside [z_edges[0], z_edges[-1]]) is one more cell."""
    counts, outside = _bin_directions(w, z_edges, NPHI)
    expected = N * _cell_probabilities(pdf_of_w, z_edges, NPHI)
    rest = [(z_domain[0], z_edges[0]), (z_edges[-1], z_domain[1])]
    p_rest = sum(
        _cell_probabilities(pdf_of_w, np.array([a, b]), 1).sum()
        for a, b in rest
        if b > a
    )
    return chi2_test(
        np.r_[counts.ravel(), outside], np.r_[expected.ravel(), N * p_rest]
    )


def _equal_prob_edges(cdf_inverse) -> np.ndarray:
    return np.asarray([cdf_inverse(i / NZ) for i in range(NZ + 1)], np.float64)


def _assert_fits(stat, dof, p, what: str, seed: int) -> None:
    assert p > ALPHA, (
        f"{what}: χ² = {stat:.1f} with {dof} dof, p = {p:.3g} (seed {seed})"
    )


def _assert_rejected(stat, dof, p, what: str, seed: int) -> None:
    assert p <= ALPHA, (
        f"negative control not rejected: {what}: χ² = {stat:.1f} with {dof} dof, "
        f"p = {p:.3g} (seed {seed})"
    )


# --- direction warps ---------------------------------------------------------------


def test_uniform_hemisphere(seed: int) -> None:
    """α = 1e-4 (one χ² test, 401 cells)."""
    w = np.asarray(W.sample_uniform_hemisphere(_uniforms(seed)))
    edges = np.linspace(0.0, 1.0, NZ + 1)
    res = direction_fit(w, lambda d: W.uniform_hemisphere_pdf(d[..., 2]), edges)
    _assert_fits(*res, "uniform hemisphere", seed)


def test_cosine_hemisphere(seed: int) -> None:
    """α = 1e-4 (one χ² test; z bins of equal probability, P(z <= c) = c²)."""
    w = np.asarray(W.sample_cosine_hemisphere(_uniforms(seed)))
    edges = _equal_prob_edges(np.sqrt)
    res = direction_fit(w, lambda d: W.cosine_hemisphere_pdf(d[..., 2]), edges)
    _assert_fits(*res, "cosine hemisphere", seed)


def test_uniform_sphere(seed: int) -> None:
    """α = 1e-4 (one χ² test, 2·NZ z bins over [-1, 1])."""
    w = np.asarray(W.sample_uniform_sphere(_uniforms(seed)))
    edges = np.linspace(-1.0, 1.0, 2 * NZ + 1)
    res = direction_fit(w, W.uniform_sphere_pdf, edges)
    _assert_fits(*res, "uniform sphere", seed)


@pytest.mark.parametrize("cos_max", [-0.5, 0.4, 0.95])
def test_uniform_cap(cos_max: float, seed: int) -> None:
    """α = 1e-4 (one χ² test per cap; z bins over [cos_max, 1], the rest of the
    sphere one cell that must stay empty)."""
    cm = np.float32(cos_max)
    w = np.asarray(W.sample_uniform_cap(_uniforms(seed), cm))
    edges = np.linspace(float(cm), 1.0, NZ + 1)
    res = direction_fit(w, lambda d: W.uniform_cap_pdf(d[..., 2], cm), edges)
    _assert_fits(*res, f"cap cos_max={cos_max}", seed)


def test_negative_control_cosine_samples_vs_uniform_pdf(seed: int) -> None:
    """Negative control (must reject at α = 1e-4): cosine-weighted samples against the
    uniform-hemisphere pdf (noncentrality N Σ (p - p0)² / p0 ≈ N/3 ≈ 1.3e5)."""
    w = np.asarray(W.sample_cosine_hemisphere(_uniforms(seed)))
    edges = np.linspace(0.0, 1.0, NZ + 1)
    res = direction_fit(w, lambda d: W.uniform_hemisphere_pdf(d[..., 2]), edges)
    _assert_rejected(*res, "cosine samples vs uniform pdf", seed)


def test_negative_control_pdf_off_on_half_the_domain(seed: int) -> None:
    """Negative control (must reject at α = 1e-4): uniform-hemisphere samples against
    its pdf ×1.1 on φ < π and ×0.9 on φ >= π (still normalised; noncentrality
    ≈ N · 0.01 = 4000 against a critical value ≈ 500)."""
    w = np.asarray(W.sample_uniform_hemisphere(_uniforms(seed)))
    edges = np.linspace(0.0, 1.0, NZ + 1)

    def off(d):
        phi = jnp.arctan2(d[..., 1], d[..., 0])
        return W.uniform_hemisphere_pdf(d[..., 2]) * jnp.where(phi >= 0.0, 1.1, 0.9)

    _assert_rejected(*direction_fit(w, off, edges), "pdf ×1.1/×0.9", seed)


def test_negative_control_pdf_off_by_a_constant(seed: int) -> None:
    """Negative control (must reject at α = 1e-4): the cap pdf scaled by 1.1 (the
    expected counts are not renormalised: a pdf that does not integrate to 1 fails)."""
    cm = np.float32(0.4)
    w = np.asarray(W.sample_uniform_cap(_uniforms(seed), cm))
    edges = np.linspace(float(cm), 1.0, NZ + 1)
    res = direction_fit(w, lambda d: 1.1 * W.uniform_cap_pdf(d[..., 2], cm), edges)
    _assert_rejected(*res, "cap pdf × 1.1", seed)


# --- triangle warp -----------------------------------------------------------------

TRIANGLE = np.float64([[0.2, -1.0, 0.5], [2.0, 0.3, -0.4], [-0.7, 1.1, 1.3]])
NT = 24  # the triangle is cut into NT² congruent sub-triangles of equal area


def _triangle_cells(bary: np.ndarray) -> np.ndarray:
    """Counts in the NT² sub-triangles, from the *points* (recovering their
    barycentrics by solving in the triangle's plane, so the test sees positions)."""
    a, b, c = TRIANGLE
    points = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:3] * c
    m = np.stack([b - a, c - a], axis=1)  # 3 x 2
    coef, *_ = np.linalg.lstsq(m, (points - a).T, rcond=None)
    b1, b2 = coef  # barycentrics of B and C
    x, y = b1 * NT, b2 * NT
    i = np.clip(np.floor(x).astype(int), 0, NT - 1)
    j = np.clip(np.floor(y).astype(int), 0, NT - 1)
    upper = (x - i) + (y - j) >= 1.0  # the "down" half of the unit square
    outside = (b1 < -1e-6) | (b2 < -1e-6) | (b1 + b2 > 1 + 1e-6)
    cells = np.zeros((NT, NT, 2))
    ok = ~outside & ((i + j < NT - 1) | ~upper)
    np.add.at(cells, (i[ok], j[ok], upper[ok].astype(int)), 1.0)
    # valid sub-triangles: (i, j, lower) with i + j <= NT - 1, (i, j, upper) with
    # i + j <= NT - 2
    ii, jj = np.meshgrid(np.arange(NT), np.arange(NT), indexing="ij")
    valid = np.stack([ii + jj <= NT - 1, ii + jj <= NT - 2], axis=-1)
    assert valid.sum() == NT * NT
    return cells[valid], float(np.sum(outside | ~ok))


def _triangle_fit(bary: np.ndarray):
    a, b, c = TRIANGLE
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
    pdf = float(W.uniform_triangle_pdf_area(jnp.float32(area)))
    counts, outside = _triangle_cells(np.asarray(bary, np.float64))
    expected = np.full(NT * NT, N * pdf * area / (NT * NT))  # ∫_cell pdf dA
    return chi2_test(np.r_[counts, outside], np.r_[expected, 0.0])


def test_uniform_triangle(seed: int) -> None:
    """α = 1e-4 (one χ² test over 576 equal-area sub-triangles)."""
    bary = W.sample_uniform_triangle(_uniforms(seed))
    _assert_fits(*_triangle_fit(bary), "uniform triangle", seed)


def test_negative_control_naive_triangle_warp(seed: int) -> None:
    """Negative control (must reject at α = 1e-4): barycentrics (1 - u0, u0 u1, ...)
    without the square root crowd the apex (density ∝ 1 / (1 - b0))."""
    u = np.asarray(_uniforms(seed), np.float64)
    bary = np.stack(
        [1.0 - u[:, 0], u[:, 0] * u[:, 1], u[:, 0] * (1.0 - u[:, 1])], axis=1
    )
    _assert_rejected(*_triangle_fit(bary), "naive triangle warp", seed)
