"""Analytic scenes with closed forms: the furnace sphere, the sphere with a lit cap.

Both are the *inside* of a sphere of radius R with a Lambertian surface of albedo ρ.
The furnace emits L_e everywhere; the cap sphere emits L_e only on the cap
{(p - c)·z >= R cos α} of area fraction a = (1 - cos α)/2.  The furnace is the cap
sphere with a = 1, so one pytree, :class:`SphereScene`, represents both.

Ground truth (DESIGN.md §5).  For two points p, q of a sphere,
cos θ_p = cos θ_q = |p - q| / 2R, so f_r G = ρ / (4πR²) is constant and the bounce
terms are, at every point and in every direction,

    L_0 = L_e [x_0 in cap],      L_k = a ρ^k L_e   (k >= 1),
    L   = L_e [x_0 in cap] + a L_e ρ / (1 - ρ),
    bias of FixedDepth(N) = -Σ_{k>N} L_k = -a L_e ρ^{N+1} / (1 - ρ).

Albedo and emission are arrays (traced), so a sweep over ρ compiles once; they are RGB
(shape [3]) and every closed form holds channel by channel.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mcrender.geometry import intersect_sphere_inside
from mcrender.sampling import warps
from mcrender.scenes import base
from mcrender.types import EmitterSample, Hit, Ray

__all__ = [
    "SphereScene",
    "furnace_sphere",
    "cap_sphere",
    "area_fraction",
    "first_point_in_cap",
    "term",
    "terms",
    "radiance",
    "truncation_bias",
]


class SphereScene(NamedTuple):
    """Inside of a Lambertian sphere, emitting on a cap around +z (all of it if a=1)."""

    center: jnp.ndarray  # [3]
    radius: jnp.ndarray  # []
    albedo: jnp.ndarray  # [3]
    emission: jnp.ndarray  # [3] radiance of the emitting part
    cap_cos: jnp.ndarray  # [] cos α of the cap; -1 for the furnace


def _rgb(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise base.SceneError(
            f"{name} must be a number or 3 numbers (RGB), got {value!r}"
        )
    if not np.all(np.isfinite(arr)):
        raise base.SceneError(f"{name} must be finite, got {value!r}")
    return arr


def _check(radius, albedo, emission, fraction) -> None:
    if not (math.isfinite(radius) and radius > 0.0):
        raise base.SceneError(f"radius must be > 0, got {radius!r}")
    if np.any(albedo < 0.0) or np.any(albedo >= 1.0):
        raise base.SceneError(
            f"albedo must lie in [0, 1) (L = sum of rho^k diverges at 1), got {albedo}"
        )
    if np.any(emission < 0.0):
        raise base.SceneError(f"emission must be >= 0, got {emission}")
    if not (math.isfinite(fraction) and 0.0 < fraction <= 1.0):
        raise base.SceneError(f"area_fraction must lie in (0, 1], got {fraction!r}")


def cap_sphere(
    radius: float = 1.0,
    albedo=0.5,
    emission=1.0,
    area_fraction: float = 0.25,
    center=(0.0, 0.0, 0.0),
) -> SphereScene:
    """Sphere of radius R emitting L_e on a cap of area fraction a around +z.

    Raises:
        SceneError: radius <= 0, albedo outside [0, 1), negative emission or a outside
            (0, 1].
    """
    albedo_rgb = _rgb(albedo, "albedo")
    emission_rgb = _rgb(emission, "emission")
    center_xyz = np.asarray(center, dtype=np.float64)
    if center_xyz.shape != (3,) or not np.all(np.isfinite(center_xyz)):
        raise base.SceneError(f"center must be 3 finite numbers, got {center!r}")
    _check(float(radius), albedo_rgb, emission_rgb, float(area_fraction))
    return SphereScene(
        center=jnp.asarray(center_xyz, jnp.float32),
        radius=jnp.asarray(radius, jnp.float32),
        albedo=jnp.asarray(albedo_rgb, jnp.float32),
        emission=jnp.asarray(emission_rgb, jnp.float32),
        cap_cos=jnp.asarray(1.0 - 2.0 * float(area_fraction), jnp.float32),
    )


def furnace_sphere(
    radius: float = 1.0, albedo=0.8, emission=1.0, center=(0.0, 0.0, 0.0)
) -> SphereScene:
    """White-furnace sphere: uniform emission L_e and albedo ρ over all the surface."""
    return cap_sphere(radius, albedo, emission, 1.0, center)


def area_fraction(scene: SphereScene) -> float:
    """a = A_cap / A of the emitting cap."""
    return (1.0 - float(scene.cap_cos)) / 2.0


# --- scene operations (pure, jit/vmap-safe) ----------------------------------------


def _in_cap(scene: SphereScene, point):
    return (point[..., 2] - scene.center[2]) >= scene.cap_cos * scene.radius


def _intersect(scene: SphereScene, ray: Ray) -> Hit:
    t, valid = intersect_sphere_inside(
        ray.origin, ray.direction, scene.center, scene.radius
    )
    # Project the hit back onto the sphere: without it float32 rounding lets the
    # vertices of a long walk drift off the surface.
    offset = ray.origin + t * ray.direction - scene.center
    normal = -offset / jnp.sqrt(jnp.sum(offset * offset))  # inward: faces the interior
    point = scene.center - scene.radius * normal
    emission = jnp.where(_in_cap(scene, point), 1.0, 0.0) * scene.emission
    return Hit(
        valid=valid,
        t=t,
        point=point,
        normal=normal,
        albedo=scene.albedo,
        emission=jnp.where(valid, emission, 0.0),
        prim=jnp.where(valid, 0, -1).astype(jnp.int32),
    )


def _visible(scene: SphereScene, p, q):
    del scene, q
    # The inside of a sphere is convex: every two points see each other.
    return jnp.ones(p.shape[:-1], dtype=bool)


def _cap_area(scene: SphereScene):
    return 2.0 * jnp.pi * scene.radius * scene.radius * (1.0 - scene.cap_cos)


def _sample_emitter(scene: SphereScene, u, ref_point) -> EmitterSample:
    del ref_point
    w = warps.sample_uniform_cap(u[..., :2], scene.cap_cos)
    point = scene.center + scene.radius * w
    return EmitterSample(
        point=point,
        normal=-w,
        emission=scene.emission,
        pdf_area=1.0 / _cap_area(scene),
        prim=jnp.zeros((), jnp.int32),
    )


def _emitter_pdf_area(scene: SphereScene, hit: Hit, ref_point):
    del ref_point
    return jnp.where(hit.valid & _in_cap(scene, hit.point), 1.0 / _cap_area(scene), 0.0)


def _spawn(scene: SphereScene, point, normal, direction):
    # The far-root intersection never finds the ray's own origin: no offset needed.
    del scene, normal, direction
    return point


def _total_area(scene: SphereScene):
    return 4.0 * jnp.pi * scene.radius * scene.radius


def _sample_surface(scene: SphereScene, u):
    w = warps.sample_uniform_sphere(u[..., :2])
    point = scene.center + scene.radius * w
    emission = jnp.where(_in_cap(scene, point), 1.0, 0.0) * scene.emission
    return (
        point,
        -w,
        scene.albedo,
        emission,
        jnp.zeros((), jnp.int32),
        1.0 / _total_area(scene),
    )


base.register(
    SphereScene,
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


# --- closed forms (host, float64) ---------------------------------------------------


def _params(scene: SphereScene):
    rho = np.asarray(scene.albedo, np.float64)
    le = np.asarray(scene.emission, np.float64)
    return rho, le, area_fraction(scene)


def first_point_in_cap(scene: SphereScene, ray: Ray) -> bool:
    """Whether the first point seen along ``ray`` emits (L_0 != 0), in float64."""
    o = np.asarray(ray.origin, np.float64) - np.asarray(scene.center, np.float64)
    d = np.asarray(ray.direction, np.float64)
    d = d / np.linalg.norm(d)
    r = float(scene.radius)
    b = float(o @ d)
    c = float(o @ o) - r * r
    if c > 0.0:
        raise base.SceneError("the query ray must start inside the sphere")
    t = -b + math.sqrt(max(b * b - c, 0.0))
    z = o[2] + t * d[2]
    return bool(z >= float(scene.cap_cos) * r)


def term(scene: SphereScene, k: int, in_cap: bool = True) -> np.ndarray:
    """Closed form of L_k (RGB): L_e [x_0 in cap] for k = 0, a ρ^k L_e for k >= 1."""
    rho, le, a = _params(scene)
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    if k == 0:
        return le * (1.0 if in_cap else 0.0)
    return a * rho**k * le


def terms(scene: SphereScene, max_depth: int, in_cap: bool = True) -> np.ndarray:
    """[max_depth, 3] closed forms of L_0 … L_{max_depth-2}; the last row is the tail.

    Matches the layout of :class:`~mcrender.types.EstimatorInfo.per_bounce`: the last
    row is Σ_{k >= max_depth-1} L_k.
    """
    rows = [term(scene, k, in_cap) for k in range(max_depth - 1)]
    rows.append(tail(scene, max_depth - 1, in_cap))
    return np.stack(rows)


def tail(scene: SphereScene, first: int, in_cap: bool = True) -> np.ndarray:
    """Σ_{k >= first} L_k in closed form."""
    rho, le, a = _params(scene)
    if first <= 0:
        return radiance(scene, in_cap)
    return a * le * rho**first / (1.0 - rho)


def radiance(scene: SphereScene, in_cap: bool = True) -> np.ndarray:
    """L = Σ_k L_k = L_e [x_0 in cap] + a L_e ρ / (1 - ρ) (RGB)."""
    rho, le, a = _params(scene)
    return le * (1.0 if in_cap else 0.0) + a * le * rho / (1.0 - rho)


def truncation_bias(
    scene: SphereScene, max_depth: int, in_cap: bool = True
) -> np.ndarray:
    """Bias of FixedDepth(N): -Σ_{k>N} L_k = -a L_e ρ^{N+1} / (1 - ρ)."""
    if max_depth < 0:
        raise ValueError(f"N must be >= 0, got {max_depth}")
    return -tail(scene, max_depth + 1, in_cap)
