"""Unit tests of mcrender.sampling.warps: normalisation, Jacobians, inverses, domains.

Deterministic (fixed numpy seeds, quadrature); the histogram test of each warp against
its pdf is statistical and lives in tests/statistical/test_warps_chi2.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.sampling import warps as W

CAP_COS = (-1.0, -0.5, 0.0, 0.4, 0.9, 0.99)
ONE_MINUS = np.float32(1.0 - 2.0**-24)  # the largest uniform the streams produce


def _uniforms(n: int, seed: int = 0) -> np.ndarray:
    """Random float32 uniforms in [0, 1)^2 plus the corners of the unit square."""
    rng = np.random.default_rng(seed)
    u = rng.random((n, 2)).astype(np.float32)
    corners = np.array(
        [[0, 0], [ONE_MINUS, ONE_MINUS], [0, ONE_MINUS], [ONE_MINUS, 0], [0.5, 0.0]],
        np.float32,
    )
    return np.concatenate([corners, u])


def _unit_vectors(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def _direction_tolerance(v) -> np.ndarray:
    """Float32 conditioning of w -> u -> w: z is known to ~1.2e-7 after the round
    trip, which moves sin θ by 1.2e-7 cos θ / sin θ near the poles, and the cosine
    warp stores z² (not z), which moves z by ~6e-8 / z near the horizon."""
    v = np.asarray(v, np.float64)
    sin_theta = np.sqrt(np.maximum(1e-30, 1.0 - v[:, 2] ** 2))
    return (2e-6 + 2.5e-7 / sin_theta + 1.3e-7 / np.maximum(np.abs(v[:, 2]), 1e-30))[
        :, None
    ]


def _assert_directions_close(actual, desired) -> None:
    err = np.abs(np.asarray(actual, np.float64) - np.asarray(desired, np.float64))
    tol = _direction_tolerance(desired)
    assert np.all(err <= tol), f"max excess {np.max(err - tol):.3g}"


def _circular_diff(a, b):
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return np.minimum(d, 1.0 - d)


# --- quadrature over the sphere ---------------------------------------------------


def _sphere_integral(pdf_of_w, breaks=(), nodes=48, n_phi=16) -> float:
    """∫_{S²} pdf(w) dω with Gauss–Legendre in z = cos θ (split at the pdf's
    discontinuities ``breaks``) and the periodic trapezoid rule in φ."""
    edges = np.unique(np.clip(np.r_[-1.0, np.asarray(breaks, float), 1.0], -1, 1))
    x, wts = np.polynomial.legendre.leggauss(nodes)
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    total = 0.0
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        z = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
        zz, pp = np.meshgrid(z, phi, indexing="ij")
        r = np.sqrt(np.maximum(0.0, 1.0 - zz * zz))
        w = np.stack([r * np.cos(pp), r * np.sin(pp), zz], axis=-1).astype(np.float32)
        f = np.broadcast_to(np.asarray(pdf_of_w(jnp.asarray(w)), np.float64), zz.shape)
        total += 0.5 * (hi - lo) * np.sum(wts[:, None] * f) * (2 * np.pi / n_phi)
    return float(total)


DIRECTION_PDFS = {
    "uniform_hemisphere": (lambda w: W.uniform_hemisphere_pdf(w[..., 2]), (0.0,)),
    "cosine_hemisphere": (lambda w: W.cosine_hemisphere_pdf(w[..., 2]), (0.0,)),
    "uniform_sphere": (lambda w: W.uniform_sphere_pdf(w), ()),
}


@pytest.mark.parametrize("name", sorted(DIRECTION_PDFS))
def test_direction_pdf_integrates_to_one(name: str) -> None:
    pdf, breaks = DIRECTION_PDFS[name]
    assert _sphere_integral(pdf, breaks) == pytest.approx(1.0, abs=2e-6)


@pytest.mark.parametrize("cos_max", CAP_COS)
def test_cap_pdf_integrates_to_one(cos_max: float) -> None:
    cm = np.float32(cos_max)
    total = _sphere_integral(lambda w: W.uniform_cap_pdf(w[..., 2], cm), (cos_max,))
    assert total == pytest.approx(1.0, abs=5e-6)


def test_pdfs_vanish_outside_their_domain() -> None:
    below = jnp.asarray([-1.0, -0.5, -1e-6], jnp.float32)
    np.testing.assert_array_equal(W.uniform_hemisphere_pdf(below), 0.0)
    np.testing.assert_array_equal(W.cosine_hemisphere_pdf(below), 0.0)
    for cm in CAP_COS[1:]:
        outside = jnp.asarray([-1.0, cm - 1e-3], jnp.float32)
        np.testing.assert_array_equal(W.uniform_cap_pdf(outside, np.float32(cm)), 0.0)


def test_triangle_pdf_integrates_to_one_by_area() -> None:
    """∫_T pdf_area dA over a triangle in 3-D, by a collapsed (Duffy) Gauss rule."""
    rng = np.random.default_rng(2)
    x, wts = np.polynomial.legendre.leggauss(8)
    x, wts = 0.5 * (x + 1.0), 0.5 * wts
    for _ in range(5):
        a, b, c = rng.normal(size=(3, 3)) * rng.uniform(0.1, 10.0)
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
        pdf = float(W.uniform_triangle_pdf_area(jnp.float32(area)))
        total = 0.0
        for s, ws in zip(x, wts, strict=True):
            for _t, wt in zip(x, wts, strict=True):
                # (s, t) in the square -> barycentrics (1 - s, s (1 - t), s t); dA =
                # 2 area s ds dt
                total += ws * wt * pdf * 2.0 * area * s
        assert total == pytest.approx(1.0, rel=2e-6)


# --- Jacobians: pdf(x(u)) |det dx/du| = 1 -----------------------------------------


def _solid_angle_jacobian(warp, u):
    @jax.jit
    def area_element(u):
        jac = jax.vmap(jax.jacfwd(warp))(u)  # [n, 3, 2]
        cross = jnp.cross(jac[..., 0], jac[..., 1])
        return jnp.linalg.norm(cross, axis=-1)

    return np.asarray(area_element(jnp.asarray(u)), np.float64)


@pytest.mark.parametrize(
    "name,warp,pdf",
    [
        (
            "uniform_hemisphere",
            W.sample_uniform_hemisphere,
            lambda w: W.uniform_hemisphere_pdf(w[..., 2]),
        ),
        (
            "cosine_hemisphere",
            W.sample_cosine_hemisphere,
            lambda w: W.cosine_hemisphere_pdf(w[..., 2]),
        ),
        ("uniform_sphere", W.sample_uniform_sphere, W.uniform_sphere_pdf),
        (
            "cap_0.4",
            lambda u: W.sample_uniform_cap(u, jnp.float32(0.4)),
            lambda w: W.uniform_cap_pdf(w[..., 2], jnp.float32(0.4)),
        ),
        (
            "cap_0.99",
            lambda u: W.sample_uniform_cap(u, jnp.float32(0.99)),
            lambda w: W.uniform_cap_pdf(w[..., 2], jnp.float32(0.99)),
        ),
    ],
)
def test_direction_pdf_is_inverse_jacobian(name, warp, pdf) -> None:
    """The pdf in solid angle equals 1 / |∂w/∂u0 × ∂w/∂u1| (change of variables)."""
    rng = np.random.default_rng(3)
    u = rng.uniform(0.02, 0.98, size=(2000, 2)).astype(np.float32)
    jac = _solid_angle_jacobian(warp, u)
    p = np.asarray(jax.jit(lambda u: pdf(warp(u)) + 0.0 * u[..., 0])(jnp.asarray(u)))
    np.testing.assert_allclose(p * jac, 1.0, rtol=2e-4, err_msg=name)


def test_triangle_pdf_is_inverse_jacobian() -> None:
    rng = np.random.default_rng(4)
    a, b, c = (jnp.asarray(v, jnp.float32) for v in rng.normal(size=(3, 3)))
    area = 0.5 * float(jnp.linalg.norm(jnp.cross(b - a, c - a)))

    def point(u):
        bary = W.sample_uniform_triangle(u)
        return bary[0] * a + bary[1] * b + bary[2] * c

    u = rng.uniform(0.02, 0.98, size=(2000, 2)).astype(np.float32)
    jac = _solid_angle_jacobian(point, u)  # area element |∂x/∂u0 × ∂x/∂u1|
    pdf = float(W.uniform_triangle_pdf_area(jnp.float32(area)))
    np.testing.assert_allclose(pdf * jac, 1.0, rtol=2e-4)


# --- inverses ----------------------------------------------------------------------


def _check_round_trip(u, u_back, w, atol0, atol1=1e-6) -> None:
    u = np.asarray(u, np.float64)
    u_back = np.asarray(u_back, np.float64)
    assert np.all(np.isfinite(u_back))
    np.testing.assert_allclose(u_back[:, 0], u[:, 0], rtol=0, atol=atol0)
    # the azimuth is undefined at the poles and wraps around at u1 = 0 ~ 1
    sin_theta = np.sqrt(np.maximum(0.0, 1.0 - np.asarray(w, np.float64)[:, 2] ** 2))
    keep = sin_theta > 1e-3
    assert keep.mean() > 0.99
    assert np.max(_circular_diff(u_back[keep, 1], u[keep, 1])) <= atol1


@pytest.mark.parametrize(
    "warp,invert",
    [
        (W.sample_uniform_hemisphere, W.invert_uniform_hemisphere),
        (W.sample_cosine_hemisphere, W.invert_cosine_hemisphere),
        (W.sample_uniform_sphere, W.invert_uniform_sphere),
    ],
    ids=["uniform_hemisphere", "cosine_hemisphere", "uniform_sphere"],
)
def test_direction_round_trips(warp, invert) -> None:
    u = _uniforms(20_000)
    v = _unit_vectors(20_005)
    if warp is not W.sample_uniform_sphere:
        v[:, 2] = np.abs(v[:, 2])

    @jax.jit
    def trips(u, v):
        w = warp(u)
        return w, invert(w), warp(invert(v))

    w, u_back, v_back = trips(jnp.asarray(u), jnp.asarray(v))
    _check_round_trip(u, u_back, w, atol0=3e-7)
    # and the other way: w -> u -> w for directions of the warp's domain
    _assert_directions_close(v_back, v)


@jax.jit
def _cap_round_trips(u, v, cos_max):
    w = W.sample_uniform_cap(u, cos_max)
    u_back = W.invert_uniform_cap(w, cos_max)
    v_back = W.sample_uniform_cap(W.invert_uniform_cap(v, cos_max), cos_max)
    return w, u_back, v_back


def _directions_in_cap(n: int, cos_max: float, seed: int = 6) -> np.ndarray:
    """Directions of the cap {z >= cos_max}, drawn with numpy (not the library)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(cos_max, 1.0, size=n)
    phi = rng.uniform(0.0, 2 * np.pi, size=n)
    r = np.sqrt(1.0 - z * z)
    v = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1).astype(np.float32)
    v[:, 2] = np.maximum(v[:, 2], np.float32(cos_max))
    return v


@pytest.mark.parametrize("cos_max", CAP_COS)
def test_cap_round_trips(cos_max: float) -> None:
    cm = np.float32(cos_max)
    u = _uniforms(20_000)
    v = _directions_in_cap(20_005, float(cm))
    w, u_back, v_back = _cap_round_trips(jnp.asarray(u), jnp.asarray(v), cm)
    # u0 = (1 - z) / (1 - cos_max): the rounding of z (~6e-8) is amplified by 1/h
    h = 1.0 - float(cm)
    _check_round_trip(u, u_back, w, atol0=1e-7 + 2e-7 / h)
    _assert_directions_close(v_back, v)


def test_triangle_round_trips() -> None:
    u = _uniforms(20_000)
    b = W.sample_uniform_triangle(jnp.asarray(u))
    u_back = np.asarray(W.invert_uniform_triangle(b), np.float64)
    np.testing.assert_allclose(u_back[:, 0], u[:, 0], rtol=0, atol=3e-7)
    # u1 = b1 / (1 - b0), with 1 - b0 = sqrt(u0) known to ~6e-8: error ~ 6e-8 / sqrt(u0)
    s = np.sqrt(u[:, 0].astype(np.float64))
    err = np.abs(u_back[:, 1] - u[:, 1])
    assert np.all(err <= 1e-6 + 2.4e-7 / np.maximum(s, 1e-30))
    rng = np.random.default_rng(5)
    bary = rng.dirichlet([1.0, 1.0, 1.0], size=10_000).astype(np.float32)
    b_back = np.asarray(W.sample_uniform_triangle(W.invert_uniform_triangle(bary)))
    np.testing.assert_allclose(b_back, bary, rtol=0, atol=2e-6)


def test_triangle_inverse_at_the_apex() -> None:
    """b0 = 1 (the vertex onto which the warp collapses u0 = 0) inverts finitely."""
    u = np.asarray(W.invert_uniform_triangle(jnp.asarray([1.0, 0.0, 0.0])))
    np.testing.assert_array_equal(u, [0.0, 0.0])


# --- domains -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "warp,pdf,lower",
    [
        (W.sample_uniform_hemisphere, W.uniform_hemisphere_pdf, 0.0),
        (W.sample_cosine_hemisphere, W.cosine_hemisphere_pdf, 0.0),
        (W.sample_uniform_sphere, lambda z: W.uniform_sphere_pdf() + 0 * z, -1.0),
    ],
    ids=["uniform_hemisphere", "cosine_hemisphere", "uniform_sphere"],
)
def test_direction_samples_lie_in_domain(warp, pdf, lower) -> None:
    w = np.asarray(warp(jnp.asarray(_uniforms(50_000))))
    assert w.dtype == np.float32 and w.shape == (50_005, 3)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, rtol=0, atol=3e-7)
    assert np.all(w[:, 2] >= lower) and np.all(w[:, 2] <= 1.0)
    if warp is W.sample_cosine_hemisphere:
        # u0 < 1 gives z >= 2^-12 > 0: the pdf of every sample is positive
        assert np.all(w[:, 2] > 0.0)
    assert np.all(np.asarray(pdf(jnp.asarray(w[:, 2]))) > 0.0)


@pytest.mark.parametrize("cos_max", CAP_COS)
def test_cap_samples_lie_in_cap(cos_max: float) -> None:
    cm = jnp.float32(cos_max)
    w = np.asarray(W.sample_uniform_cap(jnp.asarray(_uniforms(50_000)), cm))
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, rtol=0, atol=3e-7)
    assert np.all(w[:, 2] >= float(cm)) and np.all(w[:, 2] <= 1.0)
    assert np.all(np.asarray(W.uniform_cap_pdf(jnp.asarray(w[:, 2]), cm)) > 0.0)


def test_triangle_samples_are_barycentric() -> None:
    b = np.asarray(W.sample_uniform_triangle(jnp.asarray(_uniforms(50_000))))
    assert b.shape == (50_005, 3)
    assert np.all(b >= 0.0) and np.all(b <= 1.0)
    np.testing.assert_allclose(b.sum(axis=1), 1.0, rtol=0, atol=2e-7)


def test_warps_batch_and_jit() -> None:
    """Warps act on the last axis of any batch shape and are jit-safe."""
    u = jnp.asarray(_uniforms(24)[:24].reshape(2, 3, 4, 2))
    for warp in (
        W.sample_uniform_hemisphere,
        W.sample_cosine_hemisphere,
        W.sample_uniform_sphere,
        lambda x: W.sample_uniform_cap(x, jnp.float32(0.3)),
        W.sample_uniform_triangle,
    ):
        eager = warp(u)
        assert eager.shape == (2, 3, 4, 3) and eager.dtype == jnp.float32
        np.testing.assert_allclose(jax.jit(warp)(u), eager, rtol=1e-6, atol=1e-7)


def test_cos_sin_turns_is_float32_accurate_everywhere():
    """Within 2.4e-7 (4 float32 ulps of 1) of float64 cos and sin: a fine grid of a
    turn, the exact quarter points, and arguments far outside [0, 1)."""
    import jax

    from mcrender.sampling.warps import cos_sin_turns

    grid = np.linspace(0.0, 1.0, 400_001, dtype=np.float32)
    far = np.random.default_rng(5).uniform(-1e3, 1e3, 100_000).astype(np.float32)
    quarters = np.arange(-8, 9, dtype=np.float32) / 4
    u = np.concatenate([grid, far, quarters, np.float32([1 - 2**-24, 2**-30])])
    cos, sin = jax.jit(cos_sin_turns)(u)
    angle = 2 * np.pi * u.astype(np.float64)
    assert np.abs(np.asarray(cos, np.float64) - np.cos(angle)).max() < 2.4e-7
    assert np.abs(np.asarray(sin, np.float64) - np.sin(angle)).max() < 2.4e-7
    n = len(quarters)
    q = slice(len(grid) + len(far), len(grid) + len(far) + n)
    np.testing.assert_array_equal(
        np.abs(np.asarray(cos)[q]), np.abs(np.rint(np.cos(angle[q])))
    )
