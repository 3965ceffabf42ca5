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


def floor_and_light(pair_quads=True):
    floor = quad([-2, -2, 0], [4, 0, 0], [0, 4, 0])  # faces +z
    light = quad([-0.25, 0.25, 1], [0.5, 0, 0], [0, -0.5, 0])  # faces -z
    vertices = np.array(floor + light)
    albedo = np.array([[0.5] * 3] * 2 + [[0.0] * 3] * 2)
    emission = np.array([[0.0] * 3] * 2 + [[1.0, 2.0, 3.0]] * 2)
    return mesh.from_arrays(vertices, albedo, emission, pair_quads=pair_quads)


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


@pytest.mark.parametrize("pair_quads", [True, False])
def test_no_leak_through_shared_edges(pair_quads):
    """Rays aimed exactly at the diagonal shared by the floor's two triangles hit
    (tested as one parallelogram, or as two triangles)."""
    scene = floor_and_light(pair_quads)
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


def thin_gap(far, accel="auto"):
    """A floor (z = 0, faces +z) with a panel 0.02 above it (faces -z), and, with
    ``far``, one quad far away (coordinates up to ``far``) that no ray here reaches."""
    v = quad([-1, -1, 0], [2, 0, 0], [0, 2, 0]) + quad(
        [-0.5, 0.5, 0.02], [1, 0, 0], [0, -1, 0]
    )
    if far:
        v += quad([-far, -far, -50], [2 * far, 0, 0], [0, 2 * far, 0])
    n = len(v)
    return mesh.from_arrays(np.array(v), np.full((n, 3), 0.5), np.zeros((n, 3)),
                            accel=accel)  # fmt: skip


@pytest.mark.parametrize("accel", ["dense", "bvh"])
@pytest.mark.parametrize("far", [0.0, 1000.0])
def test_ray_offsets_are_local_not_scene_wide(far, accel):
    """The offset of a ray leaving a point scales with that point's magnitude (as in
    Mitsuba 3), not with the scene's largest coordinate: a quad at 1000 units made
    every offset 0.1, so a ray leaving the floor started above a panel 0.02 over it
    and a shadow ray ignored it (light leaked under the panel)."""
    scene = thin_gap(far, accel)
    assert triangles.has_bvh(scene) == (accel == "bvh")
    p = jnp.array([0.1, 0.2, 0.0])
    n = jnp.array([0.0, 0.0, 1.0])
    for d in ([0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.9, 0.1]):
        d = jnp.array(d) / np.linalg.norm(d)
        o = ops(scene).spawn(scene, p, n, d)
        hit = triangles.intersect(scene, Ray(o, d))
        assert bool(hit.valid) and int(hit.prim) in (2, 3)  # the panel's back
        np.testing.assert_allclose(float(hit.t) * float(d[2]), 0.02, atol=2e-3)
        q = p + 0.5 * d
        assert not bool(ops(scene).visible(scene, p, q))
        assert bool(triangles.occluded(scene, p, q))
    # beside the panel the floor sees up, and sees the far corner of the room
    p2 = jnp.array([0.8, 0.8, 0.0])
    assert bool(ops(scene).visible(scene, p2, p2 + jnp.array([0.0, 0.0, 1.0])))


def test_closed_box_render_ignores_geometry_outside_it():
    """Transport inside a closed box cannot depend on a quad outside it: the path
    tracer's image of the box (a light 0.02 below its ceiling, a block on its floor)
    is the same, to float32 noise, with a ground quad 1000 units wide outside
    (deterministic: same seed; with the scene-wide offset of 0.1 it was 6 %
    brighter)."""
    from mcrender import termination
    from mcrender.estimators import path
    from mcrender.render import render
    from mcrender.scenes.camera import Camera

    def box(lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        dx, dy, dz = np.diag(hi - lo)
        f = quad(lo, dy, dx) + quad(lo + dz, dx, dy) + quad(lo, dx, dz)
        f += quad(lo + dy, dz, dx) + quad(lo, dz, dy) + quad(lo + dx, dy, dz)
        return np.array(f)  # normals outward

    room = box([-1, 0, -1], [1, 2, 1])[:, [0, 2, 1]]  # normals inward
    light = np.array(quad([-0.2, 1.98, -0.2], [0.4, 0, 0], [0, 0, 0.4]))  # faces -y
    block = box([-0.5, 0, -0.4], [0.1, 0.8, 0.2])
    ground = np.array(quad([-1000, -1, 1000], [2000, 0, 0], [0, 0, -2000]))
    cam = Camera((0.6, 1.5, 0.95), (-0.3, 0.6, -0.7), (0, 1, 0), 70.0, 8, 6)
    est = path.build(path.PathOptions(nee=True))
    params = path.PathParams(termination.ThroughputRoulette(5, 0.95))
    means = []
    for parts in ([room, light, block], [room, light, block, ground]):
        v = np.concatenate(parts)
        alb = np.full((len(v), 3), 0.9)
        em = np.zeros((len(v), 3))
        em[len(room) : len(room) + 2] = [12.0, 10.0, 8.0]
        img = render(est, mesh.from_arrays(v, alb, em), cam, params, 256, seed=3)
        means.append(img.rgb.mean(axis=(0, 1)))
    np.testing.assert_allclose(means[1], means[0], rtol=2e-3)


# --- parallelograms and a float64 reference ----------------------------------------


def test_pairs_of_triangles_become_parallelograms():
    scene = mesh.load("cornell-box").scene
    assert scene.rows.shape == (13, 18)  # 36 triangles, 18 rectangles
    assert np.all(np.asarray(scene.rows[12]) == 0.0)
    tris = np.asarray(scene.prim_tris)
    assert sorted(tris.ravel().tolist()) == list(range(36))
    np.testing.assert_array_equal(np.asarray(scene.tri_prim)[tris[0]], np.arange(18))
    # a kite (two triangles sharing an edge, not a parallelogram) stays two triangles
    kite = np.array([[[0, 0, 0], [1, 0, 0], [0.3, 1, 0]], [[0, 0, 0], [0.3, 1, 0],
                     [-1, 0.2, 0]]], float)  # fmt: skip
    alone = mesh.from_arrays(kite, [0.5] * 3, [0.0] * 3)
    assert alone.rows.shape == (13, 2) and np.all(np.asarray(alone.rows[12]) == 1.0)
    assert mesh.from_arrays(
        np.array(quad([0, 0, 0], [1, 0, 0], [0.2, 1, 0])), [0.5] * 3, [0.0] * 3
    ).rows.shape == (13, 1)
    flat = mesh.load("cornell-box").scene
    unpaired = mesh.from_arrays(
        np.stack([flat.v0, flat.v0 + flat.e1, flat.v0 + flat.e2], 1),
        flat.albedo, flat.emission, pair_quads=False,
    )  # fmt: skip
    assert unpaired.rows.shape == (13, 36)


def _reference_hits(v, origin, direction):
    """Float64 Möller–Trumbore against every triangle: (t, triangle), inf/-1 if none."""
    v0, e1, e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    p = np.cross(direction[:, None, :], e2[None])
    det = np.einsum("rtk,tk->rt", p, e1)
    s = origin[:, None, :] - v0[None]
    inv = 1.0 / np.where(det != 0.0, det, 1.0)
    b1 = np.einsum("rtk,rtk->rt", s, p) * inv
    qv = np.cross(s, e1[None])
    b2 = np.einsum("rk,rtk->rt", direction, qv) * inv
    t = np.einsum("rtk,tk->rt", qv, e2) * inv
    ok = (det != 0.0) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)
    t = np.where(ok, t, np.inf)
    tri = np.argmin(t, axis=1)
    t_min = t[np.arange(len(t)), tri]
    return t_min, np.where(np.isfinite(t_min), tri, -1)


@pytest.mark.parametrize("pair_quads", [True, False])
def test_intersection_and_visibility_agree_with_float64(pair_quads):
    """20,000 random rays and segments inside the Cornell box (36 triangles paired into
    18 parallelograms, or not) against a float64 triangle-by-triangle reference."""
    loaded = mesh.load("cornell-box").scene
    v = np.stack(
        [loaded.v0, loaded.v0 + loaded.e1, loaded.v0 + loaded.e2], 1
    ).astype(np.float64)
    scene = mesh.from_arrays(v, loaded.albedo, loaded.emission, pair_quads=pair_quads)
    rng = np.random.default_rng(3)
    n = 20_000
    origin = rng.uniform(-0.98, 0.98, (n, 3))
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    o32, d32 = origin.astype(np.float32), direction.astype(np.float32)
    hits = jax.jit(jax.vmap(lambda o, d: triangles.intersect(scene, Ray(o, d))))(
        o32, d32
    )
    t_ref, tri_ref = _reference_hits(v, o32.astype(np.float64), d32.astype(np.float64))
    t = np.asarray(hits.t)
    valid = np.asarray(hits.valid)
    prim = np.asarray(hits.prim)
    inside_boxes = ~np.isfinite(t_ref)  # origins drawn inside a box: no hit is fine
    np.testing.assert_array_equal(valid, np.isfinite(t_ref) | (valid & inside_boxes))
    both = valid & np.isfinite(t_ref)
    np.testing.assert_allclose(t[both], t_ref[both], rtol=2e-5, atol=2e-6)
    # the same triangle, except where the hit point is on two triangles: a shared edge,
    # or the small box's bottom, coplanar with the floor
    same = prim[both] == tri_ref[both]
    assert same.mean() > 0.995
    point = o32[both] + t[both, None] * d32[both]
    for i in np.flatnonzero(~same):  # the point lies on the reported triangle too
        k = prim[both][i]
        a, e1, e2 = v[k, 0], v[k, 1] - v[k, 0], v[k, 2] - v[k, 0]
        b = np.linalg.lstsq(np.stack([e1, e2], 1), point[i] - a, rcond=None)[0]
        assert b.min() > -1e-5 and b.sum() < 1 + 1e-5
    # visibility of random segments, against the reference's nearest hit
    target = rng.uniform(-0.98, 0.98, (n, 3)).astype(np.float32)
    blocked = jax.jit(jax.vmap(lambda p, q: triangles.occluded(scene, p, q)))(
        o32, target
    )
    seg = target.astype(np.float64) - o32
    dist = np.linalg.norm(seg, axis=1)
    t_seg, _ = _reference_hits(v, o32.astype(np.float64), seg / dist[:, None])
    eps = float(scene.eps_offset)
    clear = (t_seg > dist - eps) | (t_seg < 2 * eps)
    certain = np.abs(t_seg - dist) > 4 * eps
    np.testing.assert_array_equal(np.asarray(blocked)[certain], ~clear[certain])


@pytest.mark.parametrize("scale", [10.0, 1e5])
def test_rays_leave_large_tilted_triangles_without_acne(scale):
    """Rays spawned at grazing angles from a tilted quad of half-width ``scale`` never
    re-hit it, and shadow rays between it and points off it are not occluded by it
    (both ways): the offset floor
    (``EPS_FLOOR``) stays above the rounding of a test against so large a triangle
    (a purely per-point offset re-hit it with 3 rays in 4 at 1e5)."""
    rng = np.random.default_rng(0)
    n = np.array([0.3, 1.0, 0.45]) / np.linalg.norm([0.3, 1.0, 0.45])
    a = np.cross(n, [0.2, 0.1, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = -scale * (a + b)
    big = quad(c, 2 * scale * a, 2 * scale * b)
    if np.dot(np.cross(big[0][1] - big[0][0], big[0][2] - big[0][0]), n) < 0:
        big = [t[[0, 2, 1]] for t in np.asarray(big)]
    light = [np.array([[0, 10, 0], [1, 10, 0], [0, 10, 1]], float) * scale]  # no ray's
    v = np.array(list(big) + light)
    emission = np.array([[0, 0, 0]] * 2 + [[1, 1, 1]], float)
    for accel in ("dense", "bvh"):
        s = mesh.from_arrays(v, np.full((3, 3), 0.5), emission, accel=accel)
        m = 4096
        for spread in (1.0, 0.5 * scale):
            uv = rng.uniform(-spread, spread, (m, 2))
            p = (uv[:, :1] * a + uv[:, 1:] * b).astype(np.float32)
            cos = rng.uniform(0, 1, m) ** 4  # many grazing directions
            phi = rng.uniform(0, 2 * np.pi, m)
            sin = np.sqrt(1 - cos**2)
            d = (np.cos(phi)[:, None] * sin[:, None] * a
                 + np.sin(phi)[:, None] * sin[:, None] * b
                 + cos[:, None] * n).astype(np.float32)  # fmt: skip
            normals = np.tile(n.astype(np.float32), (m, 1))

            def leave(p, normal, d, s=s):
                return triangles.intersect(s, Ray(ops(s).spawn(s, p, normal, d), d))

            hit = jax.jit(jax.vmap(leave))(p, normals, d)
            assert not np.any(np.asarray(hit.valid) & (np.asarray(hit.prim) < 2))
            # shadow rays off the surface (not grazing: along a ray at cosine c the
            # rounding of the point is 1/c times larger in t than off the plane)
            q = p + d * rng.uniform(0.1, 3.0, (m, 1)) * spread
            q = np.where(cos[:, None] > 0.1, q, p + n * spread).astype(np.float32)
            blocked = jax.jit(jax.vmap(lambda p, q, s=s: triangles.occluded(s, p, q)))
            assert not np.any(np.asarray(blocked(p, q)))
            assert not np.any(np.asarray(blocked(q, p)))
