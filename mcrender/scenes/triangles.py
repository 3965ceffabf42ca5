"""Triangle scenes: a pytree of padded arrays and its jit-side operations.

A :class:`TriangleScene` holds world-space triangles with one-sided Lambertian
materials (black seen from the back, as in Mitsuba), per-triangle RGB albedo and
emitted radiance, and the tables to sample points by area (over all surfaces) and on
the emitters (each emitting triangle is one light; it is chosen with a probability
proportional to its emitted power, uniformly, or in proportion to its area, then a
point is drawn uniformly on it).  Host-side loading (trimesh, OBJ/MTL, PLY, glTF) lives
in :mod:`mcrender.scenes.mesh`; this module only needs jax.

Intersection is a dense test of each ray against every triangle (Möller–Trumbore), which
suits the small scenes of the toolkit (up to a few thousand triangles).

Epsilon policy (written down, tested):

* A ray leaving a surface starts at ``p + eps_offset * n_side`` where ``n_side`` is the
  geometric normal turned to the side the ray leaves towards, and
  ``eps_offset = 1e-4 * scene_scale`` (``scene_scale`` = largest coordinate magnitude,
  at least 1): far above float32 rounding of the hit point (~1e-7 * scale), far below
  any feature of the scenes (the Cornell box's smallest gap is 0.01).  No acne.
* The origin's own triangle is excluded from the test (``skip`` primitive), so a ray
  never re-hits the triangle it leaves even at grazing angles.
* Barycentric tests are inclusive with a margin of 1e-6 (relative), so a ray through a
  shared edge hits one of the two triangles: no light leaks through edges.
* A shadow ray between x and y is unoccluded when no triangle (other than the two
  endpoints' own, where given) is hit at eps_offset < t < |y - x| - 2 eps_offset:
  the surfaces the endpoints lie on (and coplanar neighbours) never occlude them.

References:
    T. Möller, B. Trumbore. Fast, Minimum Storage Ray/Triangle Intersection. JGT 1997.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mcrender.geometry import dot
from mcrender.sampling import warps
from mcrender.scenes import base
from mcrender.types import EmitterSample, Hit, Ray

__all__ = ["TriangleScene", "LIGHT_SELECTION", "intersect", "occluded"]

#: Light-selection strategies, in the order of the rows of ``light_cdf``.
LIGHT_SELECTION = ("power", "uniform", "area")

_BARY_EPS = 1e-6


class TriangleScene(NamedTuple):
    """World-space triangles with one-sided Lambertian materials (arrays, traced).

    Shapes: T triangles, E emitting triangles (E >= 1 where an estimator needs a
    light; scenes with no emitter carry one dummy entry with zero probability).
    """

    v0: jax.Array  # [T, 3] first vertex
    e1: jax.Array  # [T, 3] v1 - v0
    e2: jax.Array  # [T, 3] v2 - v0
    normal: jax.Array  # [T, 3] unit geometric normal of the front side
    albedo: jax.Array  # [T, 3] diffuse reflectance (front side)
    emission: jax.Array  # [T, 3] radiance emitted on the front side
    area: jax.Array  # [T]
    area_cdf: jax.Array  # [T] cumulative area fraction (uniform point on all surfaces)
    emitters: jax.Array  # int32 [E] triangle index of each light
    light_cdf: jax.Array  # [3, E] cumulative pmf per strategy (LIGHT_SELECTION order)
    light_pmf: jax.Array  # [3, T] probability of choosing triangle t as the light
    eps_offset: jax.Array  # [] origin offset of rays leaving a surface
    total_area: jax.Array  # []


def _selection_index(selection: str) -> int:
    try:
        return LIGHT_SELECTION.index(selection)
    except ValueError:
        raise ValueError(
            f"light selection must be one of {LIGHT_SELECTION}, got {selection!r}"
        ) from None


_LAYOUT = {
    "intersect": "dense", "occluded": "dense", "unroll": 4, "kernel": "mt", "unroll_occ": 4,
    "block": 64,
}


def _components(a):
    return a[:, 0], a[:, 1], a[:, 2]


def _planes(scene: TriangleScene):
    """[12, T] precomputed rows (Havel & Herout 2010): n0 = e1 x e2 and
    d0 = n0 . v0, then n1 = (e2 x n0) / |n0|^2, d1 = -n1 . v0 and
    n2 = (n0 x e1) / |n0|^2, d2 = -n2 . v0, so that for a ray o + t d:
    det = d . n0, t = (d0 - o . n0) / det, and with P = det o + (d0 - o . n0) d,
    b1 = (P . n1 + det d1) / det, b2 = (P . n2 + det d2) / det."""
    v0, e1, e2 = scene.v0, scene.e1, scene.e2
    n0 = jnp.cross(e1, e2)
    inv = 1.0 / jnp.sum(n0 * n0, axis=-1, keepdims=True)
    n1 = jnp.cross(e2, n0) * inv
    n2 = jnp.cross(n0, e1) * inv
    d0 = jnp.sum(n0 * v0, axis=-1)
    d1 = -jnp.sum(n1 * v0, axis=-1)
    d2 = -jnp.sum(n2 * v0, axis=-1)
    return jnp.concatenate([n0.T, d0[None], n1.T, d1[None], n2.T, d2[None]], axis=0)


def _mt_table(scene: TriangleScene):
    return jnp.concatenate([scene.v0.T, scene.e1.T, scene.e2.T], axis=0)


def _mt_rows(c, o, d):
    """Möller–Trumbore on component rows c = (v0, e1, e2) (each [..] per component):
    (t, b1, b2, det != 0)."""
    vx, vy, vz, e1x, e1y, e1z, e2x, e2y, e2z = (c[i] for i in range(9))
    ox, oy, oz = o
    dx, dy, dz = d
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    inv_det = 1.0 / jnp.where(det != 0.0, det, 1.0)
    tx, ty, tz = ox - vx, oy - vy, oz - vz
    b1 = (tx * px + ty * py + tz * pz) * inv_det
    qx = ty * e1z - tz * e1y
    qy = tz * e1x - tx * e1z
    qz = tx * e1y - ty * e1x
    b2 = (dx * qx + dy * qy + dz * qz) * inv_det
    t = (e2x * qx + e2y * qy + e2z * qz) * inv_det
    return t, b1, b2, det != 0.0


def _hh_rows(c, o, d):
    ox, oy, oz = o
    dx, dy, dz = d
    det = dx * c[0] + dy * c[1] + dz * c[2]
    tt = c[3] - (ox * c[0] + oy * c[1] + oz * c[2])
    px, py, pz = det * ox + tt * dx, det * oy + tt * dy, det * oz + tt * dz
    u = px * c[4] + py * c[5] + pz * c[6] + det * c[7]
    v = px * c[8] + py * c[9] + pz * c[10] + det * c[11]
    inv_det = 1.0 / jnp.where(det != 0.0, det, 1.0)
    return tt * inv_det, u * inv_det, v * inv_det, det != 0.0


def _planes2(scene: TriangleScene):
    v0, e1, e2 = scene.v0, scene.e1, scene.e2
    n0 = jnp.cross(e1, e2)
    inv = 1.0 / jnp.sum(n0 * n0, axis=-1, keepdims=True)
    n1 = jnp.cross(e2, n0) * inv
    n2 = jnp.cross(n0, e1) * inv
    return jnp.concatenate([v0.T, n0.T, n1.T, n2.T], axis=0)


def _hh2_rows(c, o, d):
    ox, oy, oz = o
    dx, dy, dz = d
    rx, ry, rz = ox - c[0], oy - c[1], oz - c[2]
    det = dx * c[3] + dy * c[4] + dz * c[5]
    tt = -(rx * c[3] + ry * c[4] + rz * c[5])
    px, py, pz = det * rx + tt * dx, det * ry + tt * dy, det * rz + tt * dz
    u = px * c[6] + py * c[7] + pz * c[8]
    v = px * c[9] + py * c[10] + pz * c[11]
    inv_det = 1.0 / jnp.where(det != 0.0, det, 1.0)
    return tt * inv_det, u * inv_det, v * inv_det, det != 0.0


def _table(scene):
    k = _LAYOUT["kernel"]
    return {"hh": _planes, "hh2": _planes2, "mt": _mt_table}[k](scene)


def _rows(c, o, d):
    k = _LAYOUT["kernel"]
    return {"hh": _hh_rows, "hh2": _hh2_rows, "mt": _mt_rows}[k](c, o, d)


def _inside(t, b1, b2, nonzero):
    return (
        nonzero
        & (b1 >= -_BARY_EPS)
        & (b2 >= -_BARY_EPS)
        & (b1 + b2 <= 1.0 + _BARY_EPS)
        & (t > 0.0)
    )


def _hits(scene: TriangleScene, origin, direction):
    """Möller–Trumbore against every triangle: (t [T], b1 [T], b2 [T], ok [T]).

    Written per component (structure of arrays): every intermediate is a [T] array
    (a [rays, T] array under ``vmap``) and no op reduces over a length-3 axis.
    """
    o = (origin[0], origin[1], origin[2])
    d = (direction[0], direction[1], direction[2])
    t, b1, b2, nonzero = _rows(_table(scene), o, d)
    return t, b1, b2, _inside(t, b1, b2, nonzero)


def _nearest_dense(scene, origin, direction, skip):
    t, _, _, ok = _hits(scene, origin, direction)
    idx = jnp.arange(t.shape[0], dtype=jnp.int32)
    t = jnp.where(ok & (idx != skip), t, jnp.inf)
    t_min = jnp.min(t)
    return t_min, jnp.min(jnp.where(t == t_min, idx, t.shape[0] - 1))


def _nearest_scan(scene, origin, direction, skip):
    table = _table(scene)
    o = (origin[0], origin[1], origin[2])
    d = (direction[0], direction[1], direction[2])

    def body(i, carry):
        t_best, prim = carry
        c = jax.lax.dynamic_index_in_dim(table, i, axis=1, keepdims=False)
        t, b1, b2, nonzero = _rows(c, o, d)
        closer = _inside(t, b1, b2, nonzero) & (t < t_best) & (i != skip)
        return jnp.where(closer, t, t_best), jnp.where(closer, i, prim)

    init = (jnp.float32(jnp.inf), jnp.int32(0))
    return jax.lax.fori_loop(0, table.shape[1], body, init, unroll=_LAYOUT["unroll"])


def _nearest_scan_barrier(scene, origin, direction, skip):
    table = _table(scene)
    o = (origin[0], origin[1], origin[2])
    d = (direction[0], direction[1], direction[2])

    def body(i, carry):
        t_best, prim = carry
        c = jax.lax.dynamic_index_in_dim(table, i, axis=1, keepdims=False)
        t, b1, b2, nonzero = _rows(c, o, d)
        t = jnp.where(_inside(t, b1, b2, nonzero) & (i != skip), t, jnp.inf)
        t = jax.lax.optimization_barrier(t)
        closer = t < t_best
        return jnp.where(closer, t, t_best), jnp.where(closer, i, prim)

    init = (jnp.float32(jnp.inf), jnp.int32(0))
    return jax.lax.fori_loop(0, table.shape[1], body, init, unroll=_LAYOUT["unroll"])


def _nearest_scan_2pass(scene, origin, direction, skip):
    table = _table(scene)
    o = (origin[0], origin[1], origin[2])
    d = (direction[0], direction[1], direction[2])

    def t_of(i):
        c = jax.lax.dynamic_index_in_dim(table, i, axis=1, keepdims=False)
        t, b1, b2, nonzero = _rows(c, o, d)
        return jnp.where(_inside(t, b1, b2, nonzero) & (i != skip), t, jnp.inf)

    n = table.shape[1]
    t_best = jax.lax.fori_loop(
        0,
        n,
        lambda i, tb: jnp.minimum(tb, t_of(i)),
        jnp.float32(jnp.inf),
        unroll=_LAYOUT["unroll"],
    )
    prim = jax.lax.fori_loop(
        0,
        n,
        lambda i, p: jnp.where((t_of(i) == t_best) & (i < p), i, p),
        jnp.int32(n - 1),
        unroll=_LAYOUT["unroll"],
    )
    return t_best, prim


def _nearest_scan_key(scene, origin, direction, skip):
    table = _table(scene)
    o = (origin[0], origin[1], origin[2])
    d = (direction[0], direction[1], direction[2])
    n = table.shape[1]
    bits = max(1, (n - 1).bit_length())
    mask = jnp.int32((1 << bits) - 1)
    miss = jnp.int32(0x7F800000)

    def body(i, key):
        c = jax.lax.dynamic_index_in_dim(table, i, axis=1, keepdims=False)
        t, b1, b2, nonzero = _rows(c, o, d)
        k = (jax.lax.bitcast_convert_type(t, jnp.int32) & ~mask) | i
        ok = _inside(t, b1, b2, nonzero) & (i != skip)
        return jnp.minimum(key, jnp.where(ok, k, miss))

    key = jax.lax.fori_loop(0, n, body, miss, unroll=_LAYOUT["unroll"])
    prim = key & mask
    c = jnp.take(table, prim, axis=1, mode="clip")
    t, _, _, _ = _rows(c, o, d)
    return jnp.where(key < miss, t, jnp.inf), jnp.where(key < miss, prim, 0)


def _nearest_blocked(scene, origin, direction, skip):
    table = _planes2(scene)
    n = table.shape[1]
    block = min(_LAYOUT["block"], n)
    nb = -(-n // block)
    pad = nb * block - n
    if pad:
        table = jnp.pad(table, ((0, 0), (0, pad)))  # n0 = 0: det = 0, never hit
    bits = max(1, (block - 1).bit_length())
    mask = jnp.int32((1 << bits) - 1)
    miss = jnp.int32(0x7F800000)
    o = (origin[0], origin[1], origin[2])
    d = (direction[0], direction[1], direction[2])

    def block_body(b, carry):
        t_best, prim = carry
        base = b * block

        def body(j, key):
            i = base + j
            c = jax.lax.dynamic_index_in_dim(table, i, axis=1, keepdims=False)
            t, b1, b2, nonzero = _hh2_rows(c, o, d)
            k = (jax.lax.bitcast_convert_type(t, jnp.int32) & ~mask) | j
            ok = _inside(t, b1, b2, nonzero) & (i != skip)
            return jnp.minimum(key, jnp.where(ok, k, miss))

        key = jax.lax.fori_loop(0, block, body, miss, unroll=min(block, _LAYOUT["unroll"]))
        i = base + (key & mask)
        c = jnp.take(table, i, axis=1, mode="clip")
        t, _, _, _ = _hh2_rows(c, o, d)
        closer = (key < miss) & (t < t_best)
        return jnp.where(closer, t, t_best), jnp.where(closer, i, prim)

    init = (jnp.float32(jnp.inf), jnp.int32(0))
    if nb == 1:
        return block_body(0, init)
    return jax.lax.fori_loop(0, nb, block_body, init)


def _occluded_dense(scene, p, direction, t_max, skip_p, skip_q):
    t, _, _, ok = _hits(scene, p, direction)
    idx = jnp.arange(t.shape[0])
    ok = ok & (idx != skip_p) & (idx != skip_q)
    return jnp.any(ok & (t > scene.eps_offset) & (t < t_max))


def _occluded_scan(scene, p, direction, t_max, skip_p, skip_q):
    table = _table(scene)
    o = (p[0], p[1], p[2])
    d = (direction[0], direction[1], direction[2])
    eps = scene.eps_offset

    def body(i, blocked):
        c = jax.lax.dynamic_index_in_dim(table, i, axis=1, keepdims=False)
        t, b1, b2, nonzero = _rows(c, o, d)
        hit = _inside(t, b1, b2, nonzero) & (t > eps) & (t < t_max)
        return blocked | (hit & (i != skip_p) & (i != skip_q))

    return jax.lax.fori_loop(
        0, table.shape[1], body, jnp.bool_(False), unroll=_LAYOUT["unroll"]
    )


def _occluded_nodiv(scene, p, direction, t_max, skip_p, skip_q):
    table = _planes2(scene)
    ox, oy, oz = p[0], p[1], p[2]
    dx, dy, dz = direction[0], direction[1], direction[2]
    eps = scene.eps_offset

    def body(i, blocked):
        c = jax.lax.dynamic_index_in_dim(table, i, axis=1, keepdims=False)
        rx, ry, rz = ox - c[0], oy - c[1], oz - c[2]
        det = dx * c[3] + dy * c[4] + dz * c[5]
        sign = jnp.where(det < 0.0, -1.0, 1.0)
        a = jnp.abs(det)
        tt = -(rx * c[3] + ry * c[4] + rz * c[5])
        px, py, pz = det * rx + tt * dx, det * ry + tt * dy, det * rz + tt * dz
        u = (px * c[6] + py * c[7] + pz * c[8]) * sign
        v = (px * c[9] + py * c[10] + pz * c[11]) * sign
        ts = tt * sign
        hit = (
            (a > 0.0)
            & (u >= -_BARY_EPS * a)
            & (v >= -_BARY_EPS * a)
            & (u + v <= (1.0 + _BARY_EPS) * a)
            & (ts > eps * a)
            & (ts < t_max * a)
        )
        return blocked | (hit & (i != skip_p) & (i != skip_q))

    return jax.lax.fori_loop(
        0, table.shape[1], body, jnp.bool_(False), unroll=_LAYOUT["unroll_occ"]
    )


def _take(a, prim):
    return jnp.take(a, prim, axis=0, mode="clip")


def intersect(scene: TriangleScene, ray: Ray, skip=-1) -> Hit:
    """First triangle hit along ``ray``, ignoring triangle ``skip`` (the origin's)."""
    nearest = {
        "scan": _nearest_scan,
        "dense": _nearest_dense,
        "barrier": _nearest_scan_barrier,
        "2pass": _nearest_scan_2pass,
        "key": _nearest_scan_key,
        "blocked": _nearest_blocked,
    }[_LAYOUT["intersect"]]
    t_hit, prim = nearest(scene, ray.origin, ray.direction, skip)
    valid = jnp.isfinite(t_hit)
    n = _take(scene.normal, prim)
    front = dot(n, ray.direction) < 0.0
    point = ray.origin + jnp.where(valid, t_hit, 0.0) * ray.direction
    # One-sided materials: the back of a surface is black (neither reflects nor emits).
    lit = valid & front
    return Hit(
        valid=valid,
        t=jnp.where(valid, t_hit, 0.0),
        point=point,
        normal=jnp.where(front, n, -n),
        albedo=jnp.where(lit, _take(scene.albedo, prim), 0.0),
        emission=jnp.where(lit, _take(scene.emission, prim), 0.0),
        prim=jnp.where(valid, prim, -1),
    )


def occluded(scene: TriangleScene, p, q, skip_p=-1, skip_q=-1):
    """Whether the open segment p–q is blocked (endpoints' own triangles ignored)."""
    d = q - p
    dist = jnp.sqrt(dot(d, d))
    direction = d / jnp.where(dist > 0.0, dist, 1.0)
    test = {
        "scan": _occluded_scan,
        "dense": _occluded_dense,
        "nodiv": _occluded_nodiv,
    }[_LAYOUT["occluded"]]
    return test(scene, p, direction, dist - 2.0 * scene.eps_offset, skip_p, skip_q)


# --- scene operations -------------------------------------------------------------


def _intersect(scene: TriangleScene, ray: Ray) -> Hit:
    return intersect(scene, ray)


def _visible(scene: TriangleScene, p, q):
    return ~occluded(scene, p, q)


def _pick(cdf, u):
    i = jnp.searchsorted(cdf, u, side="right")
    return jnp.clip(i, 0, cdf.shape[0] - 1).astype(jnp.int32)


def _point_on(scene: TriangleScene, prim, u2):
    b = warps.sample_uniform_triangle(u2)
    return scene.v0[prim] + b[1] * scene.e1[prim] + b[2] * scene.e2[prim]


def _sample_emitter(scene: TriangleScene, u, ref_point, selection: str = "power"):
    del ref_point
    row = _selection_index(selection)
    light = _pick(scene.light_cdf[row], u[2])
    prim = scene.emitters[light]
    pmf = scene.light_pmf[row, prim]
    return EmitterSample(
        point=_point_on(scene, prim, u[:2]),
        normal=scene.normal[prim],
        emission=scene.emission[prim],
        pdf_area=pmf / scene.area[prim],
        prim=prim,
    )


def _emitter_pdf_area(scene: TriangleScene, hit: Hit, ref_point, selection="power"):
    del ref_point
    row = _selection_index(selection)
    prim = jnp.maximum(hit.prim, 0)
    pdf = scene.light_pmf[row, prim] / scene.area[prim]
    emits = hit.valid & jnp.any(hit.emission > 0.0)
    return jnp.where(emits, pdf, 0.0)


def _spawn(scene: TriangleScene, point, normal, direction):
    side = jnp.where(dot(normal, direction) >= 0.0, 1.0, -1.0)
    return point + (side * scene.eps_offset) * normal


def _total_area(scene: TriangleScene):
    return scene.total_area


def _sample_surface(scene: TriangleScene, u):
    prim = _pick(scene.area_cdf, u[2])
    point = _point_on(scene, prim, u[:2])
    return (
        point,
        scene.normal[prim],
        scene.albedo[prim],
        scene.emission[prim],
        prim,
        1.0 / scene.total_area,
    )


base.register(
    TriangleScene,
    base.SceneOps(
        intersect=_intersect,
        visible=_visible,
        sample_emitter=_sample_emitter,
        emitter_pdf_area=_emitter_pdf_area,
        spawn=_spawn,
        total_area=_total_area,
        sample_surface=_sample_surface,
    ),
)
