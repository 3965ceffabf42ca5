"""The BVH: its host build, and the same hits as every primitive tested (dense).

The dense loop of ``triangles`` is the reference: both layouts run the same
primitive test on the same rows, so a ray must hit the same primitive at the same
t, except where two primitives give the same point (a shared edge, coplanar
faces), and every segment must get the same visibility.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from mcrender.scenes import bvh, mesh, tables, triangles
from mcrender.scenes.base import SceneError, ops
from mcrender.types import Ray


def _random_boxes(n, seed=0):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, (n, 3))
    h = rng.uniform(0.0, 0.05, (n, 3))
    h[: n // 4, 1] = 0.0  # flat boxes too
    return c - h, c + h


@pytest.mark.parametrize("n", [1, 2, 5, 37, 500])
def test_build_is_a_tree_over_every_primitive(n):
    lo, hi = _random_boxes(n)
    tree = bvh.build(lo, hi, leaf_size=1, pad=1e-6)
    n_nodes = len(tree.second)
    assert n_nodes == 2 * n - 1
    assert sorted(tree.order.tolist()) == list(range(n))
    leaf = tree.count > 0
    assert np.all(tree.count[leaf] == 1) and np.all(tree.second[leaf] == -1)
    prim = tree.order[tree.first[leaf]]
    assert np.all(lo[prim] > tree.lo[leaf]) and np.all(hi[prim] < tree.hi[leaf])
    for i in np.flatnonzero(~leaf):  # children inside their parent, sizes add up
        for c in (i + 1, tree.second[i]):
            assert np.all(tree.lo[c] >= tree.lo[i]) and np.all(tree.hi[c] <= tree.hi[i])
        assert tree.size[i] == 1 + tree.size[i + 1] + tree.size[tree.second[i]]
    for axis, sign in bvh.ORDERINGS:
        node, skip = bvh.thread(tree, axis, sign)
        assert sorted(node.tolist()) == list(range(n_nodes)) and node[0] == 0
        assert np.all(skip > np.arange(n_nodes)) and np.all(skip <= n_nodes)
        # the nearer child first: its box centre is not beyond the other's
        pos = np.empty(n_nodes, np.int64)
        pos[node] = np.arange(n_nodes)
        centre = (tree.lo[:, axis] + tree.hi[:, axis]) * sign
        for i in np.flatnonzero(~leaf):
            a, b = i + 1, tree.second[i]
            first, other = (a, b) if pos[a] < pos[b] else (b, a)
            assert pos[first] == pos[i] + 1 and centre[first] <= centre[other]


def test_accel_choice_and_override():
    v = np.random.default_rng(1).normal(size=(tables.BVH_FROM + 5, 3, 3))
    flat = mesh.from_arrays(v[: tables.BVH_FROM - 1], [0.5] * 3, [0.0] * 3)
    assert not triangles.has_bvh(flat) and flat.bvh.shape == (0, 16)
    auto = mesh.from_arrays(v, [0.5] * 3, [0.0] * 3)
    assert triangles.has_bvh(auto) and auto.bvh.dtype == jnp.float32
    assert auto.bvh.shape == (6 * (2 * auto.rows.shape[1] - 1), 16)
    forced = mesh.from_arrays(v[:3], [0.5] * 3, [0.0] * 3, accel="bvh")
    assert forced.bvh.shape == (6 * 5, 16)
    assert not triangles.has_bvh(mesh.from_arrays(v, [0.5] * 3, [0.0] * 3,
                                                  accel="dense"))  # fmt: skip
    assert triangles.has_bvh(mesh.load("cornell-box", accel="bvh").scene)
    with pytest.raises(SceneError, match="accel"):
        mesh.from_arrays(v, [0.5] * 3, [0.0] * 3, accel="grid")


# --- the same hits as the dense loop -------------------------------------------------


def _cornell():
    return mesh.load("cornell-box").scene


def _vertices(scene):
    return np.stack([scene.v0, scene.v0 + scene.e1, scene.v0 + scene.e2], 1)


def _soup(n=400, seed=2):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, (n, 1, 3))
    return c + 0.15 * rng.normal(size=(n, 3, 3))


def _tessellated():
    """The Cornell box with an icosphere and a subdivided, rotated box in it."""
    room = _vertices(_cornell()).astype(np.float64)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    box = trimesh.creation.box(extents=(0.4, 0.4, 0.4)).subdivide().subdivide()
    box.apply_transform(trimesh.transformations.rotation_matrix(0.5, [1, 1, 0]))
    parts = [room, np.asarray(sphere.triangles) + [-0.3, 0.2, 0.1],
             np.asarray(box.triangles) + [0.4, -0.3, -0.2]]  # fmt: skip
    return np.concatenate(parts)


SCENES = {
    "cornell": lambda: _vertices(_cornell()),
    "soup": _soup,
    "tessellated": _tessellated,
}


def _pair(name, pair_quads=True):
    v = SCENES[name]()
    return tuple(mesh.from_arrays(v, [0.5] * 3, [0.0] * 3, pair_quads=pair_quads,
                                  accel=a) for a in ("dense", "bvh"))  # fmt: skip


def _rays(n, seed):
    rng = np.random.default_rng(seed)
    o = rng.uniform(-0.98, 0.98, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3))
    d[: n // 16] = np.eye(3)[rng.integers(0, 3, n // 16)] * rng.choice([-1, 1], (
        n // 16, 1))  # axis-aligned directions: zero components  # fmt: skip
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    q = rng.uniform(-0.98, 0.98, (n, 3)).astype(np.float32)
    return o, d, q


def _assert_same_hits(dense, fast, o, d, hits_dense, hits_fast):
    valid = np.asarray(hits_dense.valid)
    np.testing.assert_array_equal(np.asarray(hits_fast.valid), valid)
    t_d, t_f = np.asarray(hits_dense.t), np.asarray(hits_fast.t)
    np.testing.assert_allclose(t_f[valid], t_d[valid], rtol=1e-6, atol=1e-7)
    p_d, p_f = np.asarray(hits_dense.prim), np.asarray(hits_fast.prim)
    differ = np.flatnonzero(valid & (p_d != p_f))
    assert len(differ) <= 0.01 * max(1, valid.sum())
    v = _vertices(dense).astype(np.float64)
    for i in differ:  # the point lies on both triangles: a shared edge
        point = o[i].astype(np.float64) + t_f[i] * d[i]
        for k in (p_d[i], p_f[i]):
            a, e1, e2 = v[k, 0], v[k, 1] - v[k, 0], v[k, 2] - v[k, 0]
            b = np.linalg.lstsq(np.stack([e1, e2], 1), point - a, rcond=None)[0]
            assert b.min() > -1e-4 and b.sum() < 1 + 1e-4


@pytest.mark.parametrize("name", list(SCENES))
@pytest.mark.parametrize("pair_quads", [True, False])
def test_bvh_gives_the_dense_hits(name, pair_quads):
    dense, fast = _pair(name, pair_quads)
    o, d, q = _rays(8192, seed=len(name))

    def cast(scene):
        hit = jax.jit(jax.vmap(lambda a, b: triangles.intersect(scene, Ray(a, b))))
        blocked = jax.jit(jax.vmap(lambda a, b: triangles.occluded(scene, a, b)))
        return hit(o, d), np.asarray(blocked(o, q))

    (h_d, b_d), (h_f, b_f) = cast(dense), cast(fast)
    assert np.asarray(h_d.valid).mean() > 0.3
    _assert_same_hits(dense, fast, o, d, h_d, h_f)
    np.testing.assert_array_equal(b_f, b_d)
    assert 0.05 < b_d.mean() < 0.95


@pytest.mark.parametrize("name", ["cornell", "tessellated"])
def test_rays_leaving_surfaces_skip_their_own_primitive(name):
    """Rays spawned on every surface (the epsilon offset, the origin's primitive
    skipped), and shadow rays between such points, as the estimators cast them."""
    dense, fast = _pair(name)
    u = jax.random.uniform(jax.random.key(3), (6000, 4))
    point, normal, _, _, prim, _ = jax.vmap(
        lambda uu: ops(dense).sample_surface(dense, uu)
    )(u)
    w = jax.random.normal(jax.random.key(4), (6000, 3))
    w = w / jnp.linalg.norm(w, axis=1, keepdims=True)
    w = jnp.where(jnp.sum(w * normal, 1, keepdims=True) < 0, -w, w)
    origin = jax.vmap(lambda p, n, d: ops(dense).spawn(dense, p, n, d))(
        point, normal, w
    )
    other = jnp.roll(point, 1, axis=0)

    def cast(scene):
        hit = jax.vmap(lambda a, b, s: triangles.intersect(scene, Ray(a, b), s))
        vis = jax.vmap(
            lambda a, b, s, t: triangles.occluded(scene, a, b, s, t)
        )  # fmt: skip
        blocked = jax.jit(vis)(point, other, prim, jnp.roll(prim, 1))
        return jax.jit(hit)(origin, w, prim), np.asarray(blocked)

    (h_d, b_d), (h_f, b_f) = cast(dense), cast(fast)
    _assert_same_hits(dense, fast, np.asarray(origin), np.asarray(w), h_d, h_f)
    assert not np.any(np.asarray(h_f.prim) == np.asarray(prim))
    np.testing.assert_array_equal(b_f, b_d)


def test_no_leak_through_shared_edges_with_the_bvh():
    """Rays aimed exactly at a diagonal shared by two triangles, and at the edges
    between the walls of the Cornell box, hit (padded boxes, inclusive tests)."""
    scene = mesh.load("cornell-box", accel="bvh").scene
    s = jnp.linspace(-0.999, 0.999, 4001)
    targets = jnp.concatenate([
        jnp.stack([s, -s, jnp.full_like(s, -1.0)], -1),  # the back wall's diagonal
        jnp.stack([jnp.full_like(s, 1.0), s, jnp.full_like(s, -1.0)], -1),  # corner
        jnp.stack([s, jnp.full_like(s, -1.0), jnp.full_like(s, -1.0)], -1),
    ])  # fmt: skip
    origin = jnp.array([0.1, 0.3, 0.9])
    d = targets - origin[None, :]
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    hits = jax.jit(jax.vmap(lambda dd: triangles.intersect(scene, Ray(origin, dd))))(d)
    assert bool(jnp.all(hits.valid))


def test_one_ray_and_nested_vmap():
    """The walk sees the whole batch through custom_vmap: a single ray, a batch of
    batches and a batch of scenes give the dense hits too."""
    dense, fast = _pair("tessellated")
    o, d, q = _rays(256, seed=9)
    one = triangles.intersect(fast, Ray(jnp.asarray(o[0]), jnp.asarray(d[0])))
    ref = triangles.intersect(dense, Ray(jnp.asarray(o[0]), jnp.asarray(d[0])))
    assert bool(one.valid) == bool(ref.valid) and int(one.prim) == int(ref.prim)

    def cast(scene):
        f = jax.vmap(jax.vmap(lambda a, b: triangles.intersect(scene, Ray(a, b)).t))
        g = jax.vmap(jax.vmap(lambda a, b: triangles.occluded(scene, a, b)))
        shape = (16, 16, 3)
        return f(o.reshape(shape), d.reshape(shape)), g(
            o.reshape(shape), q.reshape(shape)
        )

    (t_d, b_d), (t_f, b_f) = cast(dense), cast(fast)
    np.testing.assert_allclose(np.asarray(t_f), np.asarray(t_d), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(b_f), np.asarray(b_d))
    both = jax.tree.map(lambda x: jnp.stack([x, x]), fast)  # a batch of scenes
    t2 = jax.vmap(lambda s, a, b: triangles.intersect(s, Ray(a, b)).t)(
        both, o[:2], d[:2]
    )
    np.testing.assert_allclose(
        np.asarray(t2), np.asarray(t_d).reshape(-1)[:2], rtol=1e-6
    )
