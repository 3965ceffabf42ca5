"""Unit tests of mcrender.geometry: frames and the ray–sphere intersection.

References are computed in float64 with numpy from the same float32 inputs, so the
tolerances measure only the library's float32 arithmetic.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.geometry import (
    dot,
    face_forward,
    frame_from_normal,
    intersect_sphere_inside,
    normalize,
    to_local,
    to_world,
)
from mcrender.scenes import analytic, base
from mcrender.types import Ray


def _normals() -> np.ndarray:
    """Random unit normals plus the axes and the neighbourhood of ±z."""
    rng = np.random.default_rng(10)
    v = rng.normal(size=(5000, 3))
    special = [
        [0, 0, 1],
        [0, 0, -1],
        [1, 0, 0],
        [-1, 0, 0],
        [0, 1, 0],
        [0, -1, 0],
        [1e-4, 0, -1],
        [0, 1e-4, -1],
        [1e-4, 1e-4, 1],
        [1e-7, 0, -1],
        [0, 1e-7, 1],
        [1, 1, 1e-8],
        [1, 1, -1e-8],
    ]
    v = np.concatenate([np.asarray(special, float), v])
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


_frame = jax.jit(jax.vmap(frame_from_normal))


def test_frames_orthonormal_and_right_handed() -> None:
    n = _normals()
    t, s = (np.asarray(x, np.float64) for x in _frame(jnp.asarray(n)))
    n64 = n.astype(np.float64)
    assert np.all(np.isfinite(t)) and np.all(np.isfinite(s))
    for a in (t, s):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, rtol=0, atol=1e-6)
    for a, b in ((t, s), (t, n64), (s, n64)):
        np.testing.assert_allclose(np.sum(a * b, axis=1), 0.0, rtol=0, atol=1e-6)
    # right-handed: t × s = n
    np.testing.assert_allclose(np.cross(t, s), n64, rtol=0, atol=2e-6)


def test_frame_at_poles_exact() -> None:
    t, s = frame_from_normal(jnp.asarray([0.0, 0.0, 1.0]))
    np.testing.assert_array_equal(np.cross(t, s), [0.0, 0.0, 1.0])
    t, s = frame_from_normal(jnp.asarray([0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(np.cross(t, s), [0.0, 0.0, -1.0])


def test_to_local_to_world_are_inverse() -> None:
    rng = np.random.default_rng(11)
    n = _normals()
    v = rng.normal(size=n.shape).astype(np.float32)
    world = jax.jit(jax.vmap(to_world))
    local = jax.jit(jax.vmap(to_local))
    v_round = np.asarray(world(local(v, n), n), np.float64)
    np.testing.assert_allclose(v_round, v, rtol=0, atol=5e-6 * np.abs(v).max())
    v_round = np.asarray(local(world(v, n), n), np.float64)
    np.testing.assert_allclose(v_round, v, rtol=0, atol=5e-6 * np.abs(v).max())
    # the local z axis is the normal; lengths are kept
    ez = np.broadcast_to(np.float32([0, 0, 1]), n.shape)
    np.testing.assert_allclose(world(ez, n), n, rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(world(v, n)), axis=1),
        np.linalg.norm(v, axis=1),
        rtol=2e-6,
    )


def test_vector_helpers() -> None:
    v = jnp.asarray([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(normalize(v), [[0.6, 0.8, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(dot(v, v), [25.0, 0.0])
    n = jnp.asarray([0.0, 0.0, 1.0])
    np.testing.assert_array_equal(face_forward(n, jnp.asarray([0.3, 0.0, -1.0])), -n)
    np.testing.assert_array_equal(face_forward(n, jnp.asarray([0.3, 0.0, 1.0])), n)


# --- ray–sphere intersection -------------------------------------------------------

CENTER = np.float32([0.3, -1.2, 2.0])
RADIUS = np.float32(2.5)

_intersect = jax.jit(
    jax.vmap(intersect_sphere_inside, in_axes=(0, 0, None, None)),
)


def _far_root_f64(o, d, center, radius):
    """Larger root of |o + t d - c| = R in float64 (NaN where the ray misses)."""
    o = np.asarray(o, np.float64) - np.asarray(center, np.float64)
    d = np.asarray(d, np.float64)
    a = np.sum(d * d, axis=-1)
    b = np.sum(o * d, axis=-1)
    c = np.sum(o * o, axis=-1) - float(radius) ** 2
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        return (-b + np.sqrt(disc)) / a


def _assert_far_root(t, o, d) -> None:
    """t equals the float64 far root of the same float32 inputs, to the conditioning
    of the problem: c' = |o - c|² - R² carries a rounding of ~1e-7 (|o| + R)², which
    moves the root by δc' / (2 sqrt(b² - c'))."""
    oc = np.asarray(o, np.float64) - CENTER.astype(np.float64)
    b = np.sum(oc * np.asarray(d, np.float64), axis=1)
    c = np.sum(oc * oc, axis=1) - float(RADIUS) ** 2
    scale = (np.linalg.norm(np.asarray(o, np.float64), axis=1) + float(RADIUS)) ** 2
    tol = 1e-6 * float(RADIUS) + 3e-7 * scale / (
        2 * np.sqrt(np.maximum(b * b - c, 1e-30))
    )
    err = np.abs(np.asarray(t, np.float64) - _far_root_f64(o, d, CENTER, RADIUS))
    assert np.all(err <= tol + 2e-6 * np.abs(t)), f"max excess {np.max(err - tol):.3g}"


def _random_directions(n, rng):
    d = rng.normal(size=(n, 3))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def test_from_the_centre() -> None:
    rng = np.random.default_rng(12)
    d = _random_directions(2000, rng)
    o = np.broadcast_to(CENTER, d.shape)
    t, valid = _intersect(o, d, CENTER, RADIUS)
    assert np.all(np.asarray(valid))
    np.testing.assert_allclose(t, RADIUS, rtol=1e-6)


def test_from_interior_points() -> None:
    rng = np.random.default_rng(13)
    n = 5000
    d = _random_directions(n, rng)
    # off-centre points at radii from 0 to 0.999 R
    r = RADIUS * rng.uniform(0.0, 0.999, size=(n, 1)) ** (1 / 3)
    o = (CENTER + r * _random_directions(n, rng)).astype(np.float32)
    t, valid = (np.asarray(x) for x in _intersect(o, d, CENTER, RADIUS))
    assert np.all(valid)
    _assert_far_root(t, o, d)
    hit = o + t[:, None] * d
    np.testing.assert_allclose(np.linalg.norm(hit - CENTER, axis=1), RADIUS, rtol=2e-6)


@pytest.mark.parametrize("min_cos", [0.5, 1e-2, 1e-3])
def test_from_the_sphere_towards_the_interior(min_cos: float) -> None:
    """A ray leaving a surface point inwards finds the far side (t = 2 R cos θ),
    never its own origin (t ~ 0), although the origin is on the sphere only to
    float32 rounding."""
    rng = np.random.default_rng(14)
    n = 5000
    w = _random_directions(n, rng)
    o = (CENTER + RADIUS * w).astype(np.float32)
    inward = -w.astype(np.float64)
    # directions at cos θ in [min_cos, 1] from the inward normal
    cos = rng.uniform(min_cos, 1.0, size=n)
    tangent = np.cross(inward, _random_directions(n, rng))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    d = cos[:, None] * inward + np.sqrt(1 - cos**2)[:, None] * tangent
    d = d.astype(np.float32)
    t, valid = (np.asarray(x, np.float64) for x in _intersect(o, d, CENTER, RADIUS))
    assert np.all(valid.astype(bool))
    chord = 2.0 * RADIUS * np.sum(inward * d, axis=1)
    # the origin is off the sphere by ~1e-7 R: the chord moves by ~|c'| / (2 R cos θ)
    atol = 4e-7 * RADIUS / np.maximum(np.sum(inward * d, axis=1), 1e-12)
    np.testing.assert_allclose(t, chord, rtol=3e-6, atol=float(np.max(atol)))
    assert np.all(t >= 0.5 * chord)


def test_grazing_rays() -> None:
    """Tangent and nearly tangent rays: inside a closed sphere a ray never escapes,
    and where a far root exists it is found accurately."""
    rng = np.random.default_rng(15)
    n = 2000
    w = _random_directions(n, rng)
    o = (CENTER + RADIUS * w).astype(np.float32)
    tangent = np.cross(w, _random_directions(n, rng)).astype(np.float64)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    for eps in (1e-6, 1e-4, 1e-2):
        # cos θ = eps from the tangent plane, inwards: b² = (eps R)² ≲ |c'| ~ 1e-6
        d = (tangent - eps * w).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        t, valid = (np.asarray(x) for x in _intersect(o, d, CENTER, RADIUS))
        assert np.all(valid), f"eps={eps}: a grazing ray escaped the sphere"
        assert np.all(t > 0.0)
        assert np.all(t <= 2.0 * RADIUS * eps * 1.01 + 2e-3 * RADIUS)
    # exactly tangent (degenerate: the far root is 0): finite, and t ~ 0 where valid
    t, valid = (
        np.asarray(x) for x in _intersect(o, tangent.astype(np.float32), CENTER, RADIUS)
    )
    assert np.all(np.isfinite(t))
    assert np.all(np.abs(t[valid]) <= 2e-3 * RADIUS)
    # an interior point and a ray tangent to a concentric sphere through it: the far
    # hit is at grazing incidence for points close to the surface
    for depth in (1e-1, 1e-2, 1e-3):
        r = RADIUS * (1.0 - depth)
        o = (CENTER + r * w).astype(np.float32)
        d = tangent.astype(np.float32)
        t, valid = (np.asarray(x) for x in _intersect(o, d, CENTER, RADIUS))
        assert np.all(valid)
        _assert_far_root(t, o, d)


def test_outside_pointing_away_is_invalid() -> None:
    rng = np.random.default_rng(16)
    n = 2000
    w = _random_directions(n, rng)
    o = (CENTER + RADIUS * rng.uniform(1.01, 3.0, size=(n, 1)) * w).astype(np.float32)
    # directions away from the centre (b > 0)
    d = _random_directions(n, rng)
    d = np.where(np.sum(d * w, axis=1, keepdims=True) < 0, -d, d)
    _, valid = _intersect(o, d, CENTER, RADIUS)
    assert not np.any(np.asarray(valid))
    # pointing past the sphere (a clear miss) is invalid too
    far = (CENTER + np.float32([0, 0, 10]) * RADIUS).astype(np.float32)
    _, valid = intersect_sphere_inside(far, jnp.float32([1, 0, 0]), CENTER, RADIUS)
    assert not bool(valid)
    # pointing at it from outside: the far side (the root a closed sphere sees)
    t, valid = intersect_sphere_inside(far, jnp.float32([0, 0, -1]), CENTER, RADIUS)
    assert bool(valid) and float(t) == pytest.approx(11.0 * RADIUS, rel=1e-6)


def test_scene_hit_normal_faces_inward() -> None:
    """Hit.normal is the inward unit normal, facing the ray's origin, at a point on
    the sphere; Hit is populated consistently."""
    scene = analytic.cap_sphere(
        radius=float(RADIUS),
        albedo=0.4,
        emission=2.0,
        area_fraction=0.3,
        center=tuple(float(c) for c in CENTER),
    )
    rng = np.random.default_rng(17)
    n = 3000
    d = _random_directions(n, rng)
    r = RADIUS * rng.uniform(0.0, 0.99, size=(n, 1))
    o = (CENTER + r * _random_directions(n, rng)).astype(np.float32)
    ops = base.ops(scene)
    hit = jax.jit(jax.vmap(ops.intersect, in_axes=(None, 0)))(scene, Ray(o, d))
    assert np.all(np.asarray(hit.valid))
    p = np.asarray(hit.point, np.float64)
    nrm = np.asarray(hit.normal, np.float64)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(p - CENTER, axis=1), RADIUS, rtol=1e-6)
    outward = (p - CENTER) / RADIUS
    np.testing.assert_allclose(nrm, -outward, rtol=0, atol=2e-6)
    assert np.all(np.sum(nrm * -d, axis=1) >= 0.0)  # faces the origin
    # emission: L_e inside the cap {z - c_z >= R cos α}, 0 elsewhere
    in_cap = (p[:, 2] - CENTER[2]) >= float(scene.cap_cos) * RADIUS
    margin = np.abs((p[:, 2] - CENTER[2]) - float(scene.cap_cos) * RADIUS) > 1e-4
    e = np.asarray(hit.emission)
    np.testing.assert_array_equal(
        e[margin], np.where(in_cap[margin, None], 2.0, 0.0) + 0 * e[margin]
    )
    np.testing.assert_array_equal(
        np.asarray(hit.albedo), np.full((n, 3), np.float32(0.4))
    )
    np.testing.assert_array_equal(np.asarray(hit.prim), 0)
