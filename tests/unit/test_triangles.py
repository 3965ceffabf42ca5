"""Ray–triangle intersection, visibility and emitter sampling on triangle scenes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.scenes import mesh, triangles
from mcrender.scenes.base import ops
from mcrender.types import Ray


def quad(corner, u, v):
    """Two triangles (counter-clockwise seen from u x v) of the parallelogram."""
    c, u, v = (np.asarray(x, float) for x in (corner, u, v))
    return [[c, c + u, c + u + v], [c, c + u + v, c + v]]


def floor_and_light():
    floor = quad([-2, -2, 0], [4, 0, 0], [0, 4, 0])  # faces +z
    light = quad([-0.25, 0.25, 1], [0.5, 0, 0], [0, -0.5, 0])  # faces -z
    vertices = np.array(floor + light)
    albedo = np.array([[0.5] * 3] * 2 + [[0.0] * 3] * 2)
    emission = np.array([[0.0] * 3] * 2 + [[1.0, 2.0, 3.0]] * 2)
    return mesh.from_arrays(vertices, albedo, emission)


def test_hits_the_nearest_front_face():
    scene = floor_and_light()
    hit = triangles.intersect(
        scene, Ray(jnp.array([0.1, 0.1, 0.5]), jnp.array([0.0, 0.0, 1.0]))
    )
    assert bool(hit.valid) and int(hit.prim) in (2, 3)
    np.testing.assert_allclose(hit.point, [0.1, 0.1, 1.0], atol=1e-6)
    np.testing.assert_allclose(hit.emission, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(hit.normal, [0.0, 0.0, -1.0])


def test_back_faces_are_black():
    scene = floor_and_light()
    hit = triangles.intersect(
        scene, Ray(jnp.array([0.0, 0.0, 2.0]), jnp.array([0.0, 0.0, -1.0]))
    )
    assert bool(hit.valid) and int(hit.prim) in (2, 3)  # the light's back
    np.testing.assert_allclose(hit.emission, 0.0)
    np.testing.assert_allclose(hit.albedo, 0.0)
    np.testing.assert_allclose(hit.normal, [0.0, 0.0, 1.0])  # faces the ray


def test_no_leak_through_shared_edges():
    """Rays aimed exactly at the diagonal shared by the floor's two triangles hit."""
    scene = floor_and_light()
    s = jnp.linspace(-1.9, 1.9, 2001)
    targets = jnp.stack([s, s, jnp.zeros_like(s)], axis=-1)
    origin = jnp.array([0.3, -0.7, 0.5])
    d = targets - origin[None, :]
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    hits = jax.vmap(lambda dd: triangles.intersect(scene, Ray(origin, dd)))(d)
    assert bool(jnp.all(hits.valid))
    assert set(np.unique(np.asarray(hits.prim))) <= {0, 1}


def test_shadow_rays():
    scene = floor_and_light()
    p = jnp.array([0.0, 0.0, 0.0])
    assert bool(ops(scene).visible(scene, p, jnp.array([0.1, 0.0, 1.0])))
    # a point on the floor next to the shared edge sees the light: no acne, no leak
    assert bool(
        ops(scene).visible(
            scene, jnp.array([0.3, 0.3, 0.0]), jnp.array([0.0, 0.1, 1.0])
        )
    )
    # a blocker between floor and light
    blocker = quad([-1, -1, 0.5], [2, 0, 0], [0, 2, 0])
    v = np.concatenate(
        [
            np.array(quad([-2, -2, 0], [4, 0, 0], [0, 4, 0])),
            np.array(blocker),
            np.array(quad([-0.25, 0.25, 1], [0.5, 0, 0], [0, -0.5, 0])),
        ]
    )
    alb = np.full((6, 3), 0.5)
    em = np.zeros((6, 3))
    em[4:] = 1.0
    blocked = mesh.from_arrays(v, alb, em)
    assert not bool(ops(blocked).visible(blocked, p, jnp.array([0.1, 0.0, 1.0])))


@pytest.mark.parametrize("selection", triangles.LIGHT_SELECTION)
def test_emitter_samples_lie_on_lights_with_consistent_pdf(selection):
    ls = mesh.load("cornell-box")
    scene = ls.scene
    u = jax.random.uniform(jax.random.key(0), (512, 4))
    s = jax.vmap(
        lambda uu: ops(scene).sample_emitter(scene, uu, jnp.zeros(3), selection)
    )(u)
    np.testing.assert_allclose(s.point[:, 1], 0.99, atol=1e-6)
    assert bool(jnp.all(jnp.abs(s.point[:, 0]) <= 0.2301))
    np.testing.assert_allclose(s.normal, np.tile([0.0, -1.0, 0.0], (512, 1)), atol=1e-6)
    # one light made of two equal triangles: the density is uniform, 1 / area
    np.testing.assert_allclose(s.pdf_area, 1.0 / 0.1748, rtol=2e-3)


def test_spawned_rays_do_not_self_intersect():
    scene = floor_and_light()
    point = jnp.array([0.3, 0.3, 0.0])
    normal = jnp.array([0.0, 0.0, 1.0])
    # nearly grazing directions leaving the floor upwards find nothing but the light
    for angle in (1e-3, 1e-2, 0.3):
        d = jnp.array([np.cos(angle), 0.0, np.sin(angle)])
        o = ops(scene).spawn(scene, point, normal, d)
        hit = triangles.intersect(scene, Ray(o, d))
        assert not bool(hit.valid) or int(hit.prim) >= 2
