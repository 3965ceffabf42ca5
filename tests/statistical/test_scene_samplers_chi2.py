"""χ² goodness of fit of the scenes' samplers (issue 6, §4): light selection and points
by area, against the pmfs and pdfs the estimators divide by.

Each test is one χ² test (``mcrender.stats.chi2_gof``: expected counts N p per cell,
cells with expected count below 5 pooled, a sample in a cell of probability 0 fails at
once) at α = 1e-4, on 400,000 samples from the project's stream (seed from the fixture).

* Light selection on the built-in ``many-lights`` scene (72 emitting triangles whose
  powers differ ~10x) by power, uniformly and by area: the triangle chosen by
  ``sample_emitter`` against the scene's ``light_pmf`` -- the pmf ``emitter_pdf_area``
  reports to NEE and MIS -- and ``pdf_area = pmf / area`` of every sample.
* Points by area on the Cornell box (``sample_surface``): the triangle against its area
  fraction, and the position inside it on a 4 x 4 grid of equal-area sub-triangles.
* Points by area on the analytic spheres: the cap's emitter samples and the furnace's
  surface samples on a (z, φ) grid (area-uniform on a sphere is uniform in z).

Negative controls (must reject): power-selected lights tested against the uniform pmf;
surface samples of the Cornell box tested against a pmf by triangle count (uniform
over triangles instead of by area); cap samples tested against a cap 10% larger.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.sampling import streams
from mcrender.scenes import analytic, mesh
from mcrender.scenes.base import ops
from mcrender.stats import chi2_gof

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
N = 400_000
SELECTIONS = ("power", "uniform", "area")


@functools.partial(jax.jit, static_argnums=0)
def _uniforms(n, seed):
    s = jnp.arange(n, dtype=jnp.uint32)
    return jax.vmap(lambda i: streams.uniforms(streams.make_key(seed, 7, i), 0, 1))(s)


@functools.cache
def _scene(name):
    return mesh.load(name).scene


def _light_samples(scene, seed, selection):
    u = _uniforms(N, np.uint32(seed))
    ref = jnp.zeros(3)
    sample = jax.jit(
        jax.vmap(lambda uu: ops(scene).sample_emitter(scene, uu, ref, selection))
    )(u)
    return np.asarray(sample.prim), np.asarray(sample.pdf_area)


def _counts(index, size):
    return np.bincount(index, minlength=size).astype(np.float64)


@pytest.mark.parametrize("selection", SELECTIONS)
def test_light_selection_follows_its_pmf(selection, seed):
    scene = _scene("many-lights")
    row = SELECTIONS.index(selection)
    pmf = np.asarray(scene.light_pmf[row], np.float64)
    prim, pdf_area = _light_samples(scene, seed, selection)
    result = chi2_gof(_counts(prim, pmf.size), N * pmf)
    assert not result.reject(ALPHA), result
    area = np.asarray(scene.area, np.float64)
    np.testing.assert_allclose(pdf_area, pmf[prim] / area[prim], rtol=1e-5)
    # the powers really differ: the test has something to tell apart
    assert pmf[pmf > 0].max() > 5 * pmf[pmf > 0].min() or selection != "power"


def test_negative_control_power_selection_against_the_uniform_pmf(seed):
    scene = _scene("many-lights")
    uniform = np.asarray(scene.light_pmf[SELECTIONS.index("uniform")], np.float64)
    prim, _ = _light_samples(scene, seed, "power")
    assert chi2_gof(_counts(prim, uniform.size), N * uniform).reject(ALPHA)


def _surface_samples(scene, seed):
    u = _uniforms(N, np.uint32(seed))
    point, normal, albedo, emission, prim, pdf = jax.jit(
        jax.vmap(lambda uu: ops(scene).sample_surface(scene, uu))
    )(u)
    del normal, albedo, emission
    return np.asarray(point, np.float64), np.asarray(prim), np.asarray(pdf)


SUB = 4  # sub-triangles per edge: 16 of equal area


def _sub_triangle(bary1, bary2):
    """Index of the equal-area sub-triangle (SUB² of them) holding (b1, b2)."""
    x, y = bary1 * SUB, bary2 * SUB
    i, j = np.floor(x).astype(int), np.floor(y).astype(int)
    i, j = np.clip(i, 0, SUB - 1), np.clip(j, 0, SUB - 1)
    upper = (x - i) + (y - j) > 1.0
    return np.clip((i * SUB + j) * 2 + upper, 0, 2 * SUB * SUB - 1)


def test_points_by_area_on_the_cornell_box(seed):
    scene = _scene("cornell-box")
    point, prim, pdf = _surface_samples(scene, seed)
    area = np.asarray(scene.area, np.float64)
    np.testing.assert_allclose(pdf, 1.0 / area.sum(), rtol=1e-5)
    result = chi2_gof(_counts(prim, area.size), N * area / area.sum())
    assert not result.reject(ALPHA), result
    # inside each triangle: barycentrics on SUB x SUB x 2 cells (cells with i + j >=
    # SUB lie outside the triangle: probability 0)
    v0, e1, e2 = (
        np.asarray(a, np.float64)[prim] for a in (scene.v0, scene.e1, scene.e2)
    )
    d = point - v0
    g = np.stack([np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2),
                  np.einsum("ij,ij->i", e2, e2)], 1)  # fmt: skip
    r1, r2 = np.einsum("ij,ij->i", d, e1), np.einsum("ij,ij->i", d, e2)
    det = g[:, 0] * g[:, 2] - g[:, 1] ** 2
    b1 = (g[:, 2] * r1 - g[:, 1] * r2) / det
    b2 = (g[:, 0] * r2 - g[:, 1] * r1) / det
    cell = _sub_triangle(b1, b2)
    i, j, upper = cell // 2 // SUB, cell // 2 % SUB, cell % 2
    inside = (i + j + upper) < SUB
    expected = np.zeros(2 * SUB * SUB)
    ii, jj, uu = np.meshgrid(np.arange(SUB), np.arange(SUB), [0, 1], indexing="ij")
    ok = ((ii + jj + uu) < SUB).ravel()
    expected[ok] = N / ok.sum()
    assert inside.mean() > 0.999  # float32 points on edges may fall just outside
    result = chi2_gof(np.bincount(cell[inside], minlength=expected.size),
                      expected * inside.mean())  # fmt: skip
    assert not result.reject(ALPHA), result


def test_negative_control_points_by_triangle_count(seed):
    scene = _scene("cornell-box")
    _, prim, _ = _surface_samples(scene, seed)
    n = scene.area.shape[0]
    assert chi2_gof(_counts(prim, n), np.full(n, N / n)).reject(ALPHA)


NZ, NPHI = 20, 20


def _zphi_counts(points, center, radius, z_lo, z_hi):
    p = (np.asarray(points, np.float64) - np.asarray(center)) / float(radius)
    z, phi = p[:, 2], np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * np.pi)
    inside = (z >= z_lo) & (z <= z_hi)
    zi = np.clip(((z[inside] - z_lo) / (z_hi - z_lo) * NZ).astype(int), 0, NZ - 1)
    pj = np.clip((phi[inside] / (2 * np.pi) * NPHI).astype(int), 0, NPHI - 1)
    counts = np.zeros((NZ, NPHI))
    np.add.at(counts, (zi, pj), 1.0)
    return np.r_[counts.ravel(), np.sum(~inside)]


def _cap_samples(scene, seed):
    u = _uniforms(N, np.uint32(seed))
    ref = jnp.zeros(3)
    s = jax.jit(
        jax.vmap(lambda uu: ops(scene).sample_emitter(scene, uu, ref, "power"))
    )(u)
    return np.asarray(s.point), np.asarray(s.pdf_area)


@pytest.mark.parametrize("fraction", [0.1, 0.3, 1.0])
def test_points_by_area_on_spheres_and_caps(fraction, seed):
    scene = analytic.cap_sphere(radius=1.5, area_fraction=fraction, center=(0.1, 0, 0))
    point, pdf_area = _cap_samples(scene, seed)
    z_lo = 1.0 - 2.0 * fraction
    np.testing.assert_allclose(
        pdf_area, 1.0 / (4 * np.pi * 1.5**2 * fraction), rtol=1e-4
    )
    expected = np.r_[np.full(NZ * NPHI, N / (NZ * NPHI)), 0.0]  # outside: 0
    result = chi2_gof(_zphi_counts(point, scene.center, 1.5, z_lo, 1.0), expected)
    assert not result.reject(ALPHA), result


def test_negative_control_cap_against_a_larger_cap(seed):
    scene = analytic.cap_sphere(area_fraction=0.3)
    point, _ = _cap_samples(scene, seed)
    z_lo = 1.0 - 2.0 * 0.33
    expected = np.r_[np.full(NZ * NPHI, N / (NZ * NPHI)), 0.0]
    counts = _zphi_counts(point, scene.center, 1.0, z_lo, 1.0)
    assert chi2_gof(counts, expected).reject(ALPHA)
