"""L_1 of a diffuse point under unoccluded polygon lights, against Lambert's formula.

A floor (albedo 0.5) under two square lights of different size, power and tilt.  The
query ray looks at one floor point p, so L_0 = 0 and L_1 = (ρ/π) Σ_i E_i(p), with E_i
the exact irradiance of light i (Lambert's formula,
:func:`mcrender.scenes.analytic.polygon_irradiance`).  FixedDepth(1) computes exactly
L_0 + L_1.

Every configuration (direction sampling × NEE off/on × MIS × light selection) is one
two-sided t-test of the luminance; the family-wise level is α = 1e-4, Sidak-split over
the configurations.  Negative control: the same test must reject NEE whose pdf does
not match its sampling (lights drawn by power, weighted by the uniform pmf).
"""

import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import termination
from mcrender.estimators import path
from mcrender.scenes import analytic, mesh, triangles
from mcrender.stats import harness, moments, tests
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
RHO = 0.5
LUM = np.array([0.2126, 0.7152, 0.0722])


def _quad(corner, u, v):
    c, u, v = (np.asarray(x, float) for x in (corner, u, v))
    return [c, c + u, c + u + v, c + v]


FLOOR = _quad([-3, -3, 0], [6, 0, 0], [0, 6, 0])  # faces +z
LIGHT_A = _quad([-0.25, 0.25, 1.0], [0.5, 0, 0], [0, -0.5, 0])  # faces -z
# a smaller, tilted, brighter light: corners ordered so that its normal points down-ish
LIGHT_B = _quad([0.8, -0.6, 0.7], [0, 0.3, 0], [0.25, 0, 0.15])
EMIT_A = np.array([1.0, 2.0, 3.0])
EMIT_B = np.array([6.0, 4.0, 2.0])
P = np.array([0.1, -0.05, 0.0])
ORIGIN = np.array([-0.6, -0.9, 0.45])


def _tris(c):
    return [[c[0], c[1], c[2]], [c[0], c[2], c[3]]]


def _scene():
    v = np.array(_tris(FLOOR) + _tris(LIGHT_A) + _tris(LIGHT_B))
    albedo = np.array([[RHO] * 3] * 2 + [[0.0] * 3] * 4)
    emission = np.array([[0.0] * 3] * 2 + [EMIT_A] * 2 + [EMIT_B] * 2)
    return mesh.from_arrays(v, albedo, emission)


def _exact_l1() -> float:
    n = np.array([0.0, 0.0, 1.0])
    e = analytic.polygon_irradiance(
        P, n, LIGHT_A, EMIT_A
    ) + analytic.polygon_irradiance(P, n, LIGHT_B, EMIT_B)
    return float(LUM @ (RHO / np.pi * e))


CONFIGS = [
    dict(direction_sampling=d, nee=nee, mis=mis, light_selection=sel)
    for d, (nee, mis), sel in itertools.product(
        ("cosine", "uniform"),
        ((False, "none"), (True, "none"), (True, "balance"), (True, "power")),
        triangles.LIGHT_SELECTION,
    )
    if nee or sel == "power"
]


def _run(options: dict, seed: int, n: int = 100_000, scene=None):
    scene = _scene() if scene is None else scene
    d = P - ORIGIN
    ray = Ray(
        jnp.asarray(ORIGIN, jnp.float32),
        jnp.asarray(d / np.linalg.norm(d), jnp.float32),
    )
    est = path.build(path.PathOptions(**options))
    params = path.PathParams(termination.FixedDepth(1))
    result = harness.run(est, scene, ray, params, n, seed=seed, record_depth=2)
    return moments.Moments(*(np.asarray(f)[0, 1, 3] for f in result.per_bounce))


def test_the_lights_face_the_receiver():
    scene = _scene()
    normals = np.asarray(scene.normal)
    assert normals[2, 2] < 0 and normals[4, 2] < 0  # both lights face the floor


@pytest.mark.parametrize(
    "options", CONFIGS, ids=lambda o: "-".join(map(str, o.values()))
)
def test_l1_matches_lambert(options, seed):
    level = tests.sidak(ALPHA, len(CONFIGS))
    m = _run(options, seed)
    result = tests.mean_test(m, _exact_l1(), alpha=level)
    assert not result.reject, (result, _exact_l1())


def test_negative_control_wrong_pdf_is_rejected(seed):
    """Lights drawn by power but weighted by the uniform pmf: the test must reject."""
    scene = _scene()
    wrong = scene._replace(light_pmf=scene.light_pmf[jnp.array([1, 0, 2])])
    m = _run(
        dict(direction_sampling="cosine", nee=True, light_selection="power"),
        seed,
        scene=wrong,
    )
    assert tests.mean_test(m, _exact_l1(), alpha=ALPHA).reject
