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


def _components(a):
    return a[:, 0], a[:, 1], a[:, 2]


def _hits(scene: TriangleScene, origin, direction):
    """Möller–Trumbore against every triangle: (t [T], b1 [T], b2 [T], ok [T]).

    Written per component (structure of arrays): every intermediate is a [T] array
    (a [rays, T] array under ``vmap``) and no op reduces over a length-3 axis.
    """
    e1x, e1y, e1z = _components(scene.e1)
    e2x, e2y, e2z = _components(scene.e2)
    vx, vy, vz = _components(scene.v0)
    ox, oy, oz = origin[0], origin[1], origin[2]
    dx, dy, dz = direction[0], direction[1], direction[2]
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
    ok = (
        (det != 0.0)
        & (b1 >= -_BARY_EPS)
        & (b2 >= -_BARY_EPS)
        & (b1 + b2 <= 1.0 + _BARY_EPS)
        & (t > 0.0)
    )
    return t, b1, b2, ok


def _nearest(t):
    """(min t, lowest index reaching it): two plain reductions, not a variadic one."""
    t_min = jnp.min(t)
    idx = jnp.arange(t.shape[0], dtype=jnp.int32)
    return t_min, jnp.min(jnp.where(t == t_min, idx, t.shape[0] - 1))


def _take(a, prim):
    return jnp.take(a, prim, axis=0, mode="clip")


def intersect(scene: TriangleScene, ray: Ray, skip=-1) -> Hit:
    """First triangle hit along ``ray``, ignoring triangle ``skip`` (the origin's)."""
    t, _, _, ok = _hits(scene, ray.origin, ray.direction)
    ok = ok & (jnp.arange(t.shape[0]) != skip)
    t = jnp.where(ok, t, jnp.inf)
    t_hit, prim = _nearest(t)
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
    t, _, _, ok = _hits(scene, p, direction)
    idx = jnp.arange(t.shape[0])
    ok = ok & (idx != skip_p) & (idx != skip_q)
    eps = scene.eps_offset
    return jnp.any(ok & (t > eps) & (t < dist - 2.0 * eps))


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
