"""Unit tests of mcrender.scenes: parameter validation and the closed forms."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.scenes import SceneError, analytic, base
from mcrender.types import Ray

NAN = float("nan")
INF = float("inf")


@pytest.mark.parametrize(
    "kwargs,name",
    [
        ({"albedo": 1.0}, "albedo"),
        ({"albedo": 1.5}, "albedo"),
        ({"albedo": -0.1}, "albedo"),
        ({"albedo": (0.5, 1.0, 0.5)}, "albedo"),
        ({"albedo": (0.5, 0.5, -1e-3)}, "albedo"),
        ({"albedo": NAN}, "albedo"),
        ({"albedo": (0.5, NAN, 0.5)}, "albedo"),
        ({"albedo": (0.5, 0.5)}, "albedo"),
        ({"area_fraction": 0.0}, "area_fraction"),
        ({"area_fraction": -0.2}, "area_fraction"),
        ({"area_fraction": 1.0 + 1e-9}, "area_fraction"),
        ({"area_fraction": NAN}, "area_fraction"),
        ({"radius": 0.0}, "radius"),
        ({"radius": -1.0}, "radius"),
        ({"radius": NAN}, "radius"),
        ({"radius": INF}, "radius"),
        ({"emission": -1.0}, "emission"),
        ({"emission": (1.0, -0.01, 1.0)}, "emission"),
        ({"emission": NAN}, "emission"),
        ({"emission": INF}, "emission"),
        ({"center": (0.0, NAN, 0.0)}, "center"),
        ({"center": (0.0, 0.0)}, "center"),
    ],
)
def test_cap_sphere_refuses_bad_parameters(kwargs, name) -> None:
    with pytest.raises(SceneError, match=name):
        analytic.cap_sphere(**kwargs)


@pytest.mark.parametrize(
    "kwargs,name",
    [
        ({"albedo": 1.0}, "albedo"),
        ({"albedo": NAN}, "albedo"),
        ({"radius": -2.0}, "radius"),
        ({"emission": -0.5}, "emission"),
        ({"emission": (NAN, 1.0, 1.0)}, "emission"),
    ],
)
def test_furnace_refuses_bad_parameters(kwargs, name) -> None:
    with pytest.raises(SceneError, match=name):
        analytic.furnace_sphere(**kwargs)


def _float32_problems(kwargs) -> list[str]:
    try:
        s = analytic.cap_sphere(**kwargs)
    except SceneError:
        return []
    problems = []
    if not np.all(np.asarray(s.albedo, np.float64) < 1.0):
        problems.append(f"albedo stored as {np.asarray(s.albedo)}")
    if not 0.0 < analytic.area_fraction(s) <= 1.0:
        problems.append(f"a stored as {analytic.area_fraction(s)}")
    if not 0.0 < float(s.radius) < np.inf:
        problems.append(f"radius stored as {float(s.radius)}")
    if not np.all(np.isfinite(np.asarray(s.emission))):
        problems.append(f"emission stored as {np.asarray(s.emission)}")
    return problems


def test_parameters_stay_valid_in_float32() -> None:
    """The checks are made in float64 but the scene stores float32: a value that is
    valid in float64 and not in float32 must be refused (SceneError), never stored
    as an invalid scene (ρ = 1 gives L = inf, a = 0 an emitter pdf of 1/0)."""
    cases = [
        {"albedo": 1.0 - 1e-9},  # < 1 in float64, rounds to 1.0 in float32
        {"albedo": (0.5, 0.5, 1.0 - 1e-10)},
        {"area_fraction": 1e-9},  # cos α = 1 - 2e-9 rounds to 1: a = 0
        {"radius": 1e-50},  # rounds to 0
        {"radius": 1e50},  # overflows to inf
        {"emission": 1e50},  # overflows to inf
    ]
    with np.errstate(over="ignore"):
        bad = {str(kw): p for kw in cases if (p := _float32_problems(kw))}
    assert not bad, f"accepted and stored invalid float32 scenes: {bad}"


def test_scene_error_is_a_value_error() -> None:
    assert issubclass(SceneError, ValueError)


def test_boundary_values_are_accepted() -> None:
    s = analytic.cap_sphere(albedo=0.0, emission=0.0, area_fraction=1.0, radius=1e-3)
    assert float(s.cap_cos) == -1.0
    s = analytic.cap_sphere(albedo=0.999, area_fraction=1e-3)
    assert s.albedo.dtype == jnp.float32 and s.albedo.shape == (3,)
    assert float(s.albedo[0]) < 1.0 and float(s.cap_cos) < 1.0
    f = analytic.furnace_sphere(albedo=(0.1, 0.2, 0.3), emission=(1.0, 2.0, 3.0))
    np.testing.assert_allclose(f.albedo, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(f.emission, [1.0, 2.0, 3.0])
    assert analytic.area_fraction(f) == 1.0


def test_scene_is_a_pytree_of_float32_arrays() -> None:
    s = analytic.cap_sphere(radius=2.0, albedo=0.3, emission=4.0, area_fraction=0.25)
    for field in s:
        assert isinstance(field, jnp.ndarray) and field.dtype == jnp.float32
    assert s.center.shape == (3,) and s.radius.shape == () and s.cap_cos.shape == ()
    assert float(s.cap_cos) == pytest.approx(0.5)
    assert base.ops(s) is base.ops(analytic.furnace_sphere())
    with pytest.raises(TypeError, match="no scene operations"):
        base.ops(object())


SCENES = {
    "furnace": lambda: analytic.furnace_sphere(albedo=0.7, emission=1.0),
    "furnace_rgb": lambda: analytic.furnace_sphere(
        albedo=(0.2, 0.5, 0.9), emission=(1.0, 2.0, 0.5), radius=3.0
    ),
    "cap": lambda: analytic.cap_sphere(albedo=0.5, emission=1.0, area_fraction=0.3),
    "cap_rgb": lambda: analytic.cap_sphere(
        albedo=(0.3, 0.6, 0.1), emission=(2.0, 1.0, 3.0), area_fraction=0.05
    ),
}


def _params(scene):
    rho = np.asarray(scene.albedo, np.float64)
    le = np.asarray(scene.emission, np.float64)
    return rho, le, analytic.area_fraction(scene)


@pytest.mark.parametrize("name", sorted(SCENES))
@pytest.mark.parametrize("in_cap", [True, False])
def test_closed_forms_are_consistent(name: str, in_cap: bool) -> None:
    scene = SCENES[name]()
    rho, le, a = _params(scene)
    L = analytic.radiance(scene, in_cap)
    assert L.shape == (3,)
    # the terms: L_0 = L_e [in cap], L_k = a rho^k L_e
    np.testing.assert_array_equal(analytic.term(scene, 0, in_cap), le * in_cap)
    for k in range(1, 6):
        np.testing.assert_allclose(analytic.term(scene, k, in_cap), a * rho**k * le)
    # sum of many terms = radiance; the tail is what the partial sums miss
    series = sum(analytic.term(scene, k, in_cap) for k in range(400))
    np.testing.assert_allclose(series, L, rtol=1e-12)
    for first in range(0, 8):
        partial = sum(
            (analytic.term(scene, k, in_cap) for k in range(first)), np.zeros(3)
        )
        np.testing.assert_allclose(
            analytic.tail(scene, first, in_cap), L - partial, rtol=1e-10, atol=1e-15
        )
    # the per-depth layout of EstimatorInfo.per_bounce: rows L_0..L_{K-2}, then tail
    for depth in (1, 2, 6, 9):
        rows = analytic.terms(scene, depth, in_cap)
        assert rows.shape == (depth, 3)
        np.testing.assert_allclose(rows.sum(axis=0), L, rtol=1e-12)
        for k in range(depth - 1):
            np.testing.assert_array_equal(rows[k], analytic.term(scene, k, in_cap))
        np.testing.assert_allclose(
            rows[-1], analytic.tail(scene, depth - 1, in_cap), rtol=1e-12
        )
    # truncation after N bounces misses exactly the terms beyond N
    for n in (0, 1, 3, 6, 20):
        kept = sum(analytic.term(scene, k, in_cap) for k in range(n + 1))
        np.testing.assert_allclose(
            analytic.truncation_bias(scene, n, in_cap), kept - L, rtol=1e-9, atol=1e-15
        )
        np.testing.assert_allclose(
            analytic.truncation_bias(scene, n, in_cap),
            -a * le * rho ** (n + 1) / (1 - rho),
            rtol=1e-12,
        )


def test_furnace_radiance_is_le_over_one_minus_rho() -> None:
    for rho in (0.0, 0.3, 0.7, 0.95, 0.999):
        scene = analytic.furnace_sphere(albedo=rho, emission=2.5)
        rho32 = float(np.float32(rho))
        np.testing.assert_allclose(
            analytic.radiance(scene), 2.5 / (1.0 - rho32), rtol=1e-12
        )
        np.testing.assert_allclose(
            analytic.radiance(scene, in_cap=False), 2.5 * rho32 / (1.0 - rho32)
        )
        for k in range(4):
            np.testing.assert_allclose(analytic.term(scene, k), 2.5 * rho32**k)


def test_cap_area_fraction_and_first_point() -> None:
    scene = analytic.cap_sphere(radius=2.0, area_fraction=0.3, center=(1.0, 0.0, -1.0))
    assert analytic.area_fraction(scene) == pytest.approx(0.3, abs=1e-7)
    c = np.asarray(scene.center)
    up = Ray(jnp.asarray(c), jnp.asarray([0.0, 0.0, 1.0]))
    down = Ray(jnp.asarray(c), jnp.asarray([0.0, 0.0, -1.0]))
    assert analytic.first_point_in_cap(scene, up)
    assert not analytic.first_point_in_cap(scene, down)
    # just inside and just outside the cap boundary (cos α = 0.4), seen from the centre
    for z, expect in ((0.41, True), (0.39, False)):
        d = np.array([math.sqrt(1 - z * z), 0.0, z])
        assert (
            analytic.first_point_in_cap(scene, Ray(jnp.asarray(c), jnp.asarray(d)))
            is expect
        )
    with pytest.raises(SceneError):
        analytic.first_point_in_cap(
            scene, Ray(jnp.asarray(c + [0, 0, 5.0]), jnp.asarray([0.0, 0.0, 1.0]))
        )
    with pytest.raises(ValueError):
        analytic.term(scene, -1)
    with pytest.raises(ValueError):
        analytic.truncation_bias(scene, -1)
