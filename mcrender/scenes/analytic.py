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
from mcrender.types import LUMINANCE, EmitterSample, Hit, Ray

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
    # The estimators run in float32: a value valid in float64 may not be once stored
    # (albedo 0.999999999 rounds to 1, a radius of 1e50 overflows, ...).
    with np.errstate(over="ignore", under="ignore"):
        r32 = np.float32(radius)
        a32 = np.asarray(albedo, np.float32)
        e32 = np.asarray(emission, np.float32)
        cap32 = np.float32(1.0 - 2.0 * fraction)
    if not (np.isfinite(r32) and r32 > 0 and np.isfinite(r32 * r32) and r32 * r32 > 0):
        raise base.SceneError(f"radius {radius!r} is not representable in float32")
    if np.any(a32 >= 1.0):
        raise base.SceneError(f"albedo {albedo} rounds to 1 in float32: must be < 1")
    if not np.all(np.isfinite(e32)):
        raise base.SceneError(f"emission {emission} overflows float32")
    if not cap32 < 1.0:
        raise base.SceneError(f"area_fraction {fraction!r} rounds to 0 in float32")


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


def _sample_emitter(scene: SphereScene, u, ref_point, selection="power"):
    # One emitter (the cap): every light-selection strategy picks it.
    del ref_point, selection
    w = warps.sample_uniform_cap(u[..., :2], scene.cap_cos)
    point = scene.center + scene.radius * w
    return EmitterSample(
        point=point,
        normal=-w,
        emission=scene.emission,
        pdf_area=1.0 / _cap_area(scene),
        prim=jnp.zeros((), jnp.int32),
    )


def _emitter_pdf_area(scene: SphereScene, hit: Hit, ref_point, selection="power"):
    del ref_point, selection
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


def polygon_irradiance(point, normal, vertices, radiance=1.0) -> np.ndarray:
    """Irradiance at ``point`` (surface normal ``normal``) from a uniform polygon light.

    Lambert's formula (1760): with r_i = v_i - p, the vector irradiance of a polygon of
    constant radiance L is Φ = (L/2) Σ_i θ_i u_i, θ_i the angle between r_i and
    r_{i+1}, u_i = (r_i × r_{i+1}) / |r_i × r_{i+1}|; then E = |n · Φ| when the whole
    polygon lies above the receiver's tangent plane (no clipping is done here).  The
    radiance a Lambertian receiver of albedo ρ reflects is ρ E / π, which is exactly
    the single-bounce term L_1 of a diffuse point under an unoccluded polygon light.

    Args:
        point, normal: receiver position and unit normal, [3].
        vertices: [V, 3] polygon corners in order (either winding).
        radiance: emitted radiance (a number or RGB).

    Returns:
        E (same shape as ``radiance``), float64.

    References:
        J. Arvo. Applications of Irradiance Tensors to the Simulation of Non-Lambertian
        Phenomena. SIGGRAPH 1995, §2 (Lambert's formula).
    """
    p = np.asarray(point, np.float64)
    n = np.asarray(normal, np.float64)
    v = np.asarray(vertices, np.float64) - p
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ValueError("vertices must have shape [V >= 3, 3]")
    total = np.zeros(3)
    for i in range(v.shape[0]):
        a, b = v[i], v[(i + 1) % v.shape[0]]
        cross = np.cross(a, b)
        norm = np.linalg.norm(cross)
        if norm == 0.0:
            continue
        theta = math.atan2(norm, float(a @ b))
        total += theta * cross / norm
    return np.abs(0.5 * float(n @ total)) * np.asarray(radiance, np.float64)


# --- exact moments of the path estimator on the spheres (variance-vs-q theory) ---


class EstimatorMoments(NamedTuple):
    """Closed-form moments of one sample of the path estimator (luminance units)."""

    mean: float
    second_moment: float  # inf where the variance is infinite
    variance: float  # inf where infinite
    rays_per_sample: float  # query ray + extension rays (+ shadow rays with NEE)
    path_length: float  # expected number of bounces
    finite_variance: bool


def estimator_moments(
    scene: SphereScene,
    survival: np.ndarray,
    direction_sampling: str = "cosine",
    nee: bool = False,
    scoring: str = "collision",
    in_cap: bool = True,
) -> EstimatorMoments:
    """Exact mean, second moment, variance and cost of the path estimator.

    Valid for the sphere scenes with MIS off, when the walk's future does not depend on
    where it is: in the furnace for both direction samplers; on the cap sphere with
    cosine sampling (each next vertex is then uniform by area, so the emission met is
    L_e·Bernoulli(a), independent of the past) or with NEE (the NEE estimate
    ρ a L_e is then the same at every point, and emission met by BSDF rays is not
    scored).  The per-bounce weight m = f_r cos / pdf has E[m] = ρ and
    E[m²] = κ ρ², κ = 1 (cosine) or 4/3 (uniform: m = 2ρ cos θ, cos θ ~ U(0, 1)).

    The moments follow from a backward recursion over the depth k with the survival
    probabilities p_k of ``survival`` (constant beyond its end):

    * collision, no NEE:  V_k = e_k + D_k m_k V_{k+1}
    * collision, NEE:     U_k = D_k (ν + m_k U_{k+1})
    * terminal:           the term of vertex k is kept when the walk stops there
      (divided by 1 - p_k) or when the decision is certain,

    with D_k = 1[survive]/p_k, so E[D] = 1 and E[D²] = 1/p_k; in the stationary tail
    (constant p) the second moment solves M2 = c + κρ²/p M2: it is finite iff
    κ ρ² < p — for the furnace with cosine sampling, the DESIGN's s > ρ².

    Splitting (collision scoring).  ``survival`` may hold factors r_k > 1: the walk
    makes n_k = floor(r_k) or floor(r_k) + 1 continuations (E[n] = r), each weighted
    1/r, each with its own direction (and NEE sample), independent given the vertex
    (on the spheres each next vertex is independent of the past, as above).  With
    Y_j = m_j V_{k+1}^{(j)} iid,

        V_k = e_k + (1/r) Σ_{j < n} Y_j,
        E[V_k]  = ē + ρ E[V_{k+1}]                                (r does not matter)
        E[V_k²] = E[e²] + 2 ē ρ E[V_{k+1}] + (κρ²/r) E[V_{k+1}²]
                  + c(r) ρ² E[V_{k+1}]²,    c(r) = E[n(n-1)]/r² = w(2r - w - 1)/r²,

    w = floor(r) (c = 0 for r <= 1: the roulette recursion); with NEE the same holds
    for Z_j = ν + m_j U_{k+1}^{(j)}: E[U_k²] = E[Z²]/r + c(r) E[Z]².  Cost: every
    continuation finds a vertex (the spheres are closed), so the expected number of
    vertices at depth k is N_k = r_0 … r_{k-1} (a branching process) and the
    bounces are Σ_{k>=1} N_k, rays 1 + bounces (x 2 with NEE: one shadow ray per
    continuation).  Where the closed forms are finite: the mean always (ρ < 1); the
    cost iff the tail factor r_t < 1 (so a constant r >= 1 from N0 on costs
    infinitely: refused here, and by the policies); the second moment iff also
    r_t > κ ρ².  With a constant r from N0 (no truncation), for example,
    bounces = N0 + r/(1 - r) and the variance is finite iff κρ² < r < 1.  Terminal
    scoring is not defined for a split walk (refused).

    Returns:
        :class:`EstimatorMoments` (luminance of the RGB scene values).

    Raises:
        ValueError: for a case outside the validity domain above.
    """
    rho = float(np.dot(_LUM, np.asarray(scene.albedo, np.float64)))
    le = float(np.dot(_LUM, np.asarray(scene.emission, np.float64)))
    a = area_fraction(scene)
    if direction_sampling not in ("cosine", "uniform"):
        raise ValueError(f"unknown direction sampling {direction_sampling!r}")
    if direction_sampling == "uniform" and not nee and a < 1.0:
        raise ValueError(
            "no closed form for the cap sphere with uniform sampling and no NEE "
            "(the next vertex is not uniform by area)"
        )
    kappa = 1.0 if direction_sampling == "cosine" else 4.0 / 3.0
    p = np.asarray(survival, np.float64)
    if p.ndim != 1 or p.size < 1 or np.any(~np.isfinite(p) | (p < 0)):
        raise ValueError("survival must be a 1-D array of factors >= 0")
    if scoring != "collision" and np.any(p > 1):
        raise ValueError("terminal scoring has no closed form for a split walk")
    e_mean, e_sq = a * le, a * le * le  # emission met at a vertex k >= 1
    e0 = le if in_cap else 0.0
    nu = rho * a * le  # the NEE estimate, the same everywhere
    m1, m2 = rho, kappa * rho * rho

    def keep_moments(pk):
        # (E[keep], E[keep^2], E[keep * D]) of the terminal rule at one decision.
        if pk >= 1.0 or pk <= 0.0:
            return 1.0, 1.0, 1.0 if pk >= 1.0 else 0.0
        return 1.0, 1.0 / (1.0 - pk), 0.0

    def pairs(pk):
        # c(r) = E[n(n-1)] / r²: the correlation of two continuations of one split
        whole = math.floor(pk)
        return whole * (2.0 * pk - whole - 1.0) / (pk * pk) if pk > 1.0 else 0.0

    def step(pk, nxt1, nxt2, first: bool):
        """Moments at vertex k from those at k+1 (units: see the docstring)."""
        alive = pk > 0.0
        d2 = 1.0 / pk if alive else 0.0
        ea, eb = (e0, e0 * e0) if first else (e_mean, e_sq)
        if scoring == "collision" and not nee:
            r1 = ea + (m1 * nxt1 if alive else 0.0)
            r2 = eb + (
                2 * ea * m1 * nxt1 + m2 * d2 * nxt2 + pairs(pk) * (m1 * nxt1) ** 2
                if alive
                else 0.0
            )
        elif scoring == "collision":
            r1 = (nu + m1 * nxt1) if alive else 0.0
            r2 = (
                d2 * (nu * nu + 2 * nu * m1 * nxt1 + m2 * nxt2)
                + pairs(pk) * (nu + m1 * nxt1) ** 2
                if alive
                else 0.0
            )
        elif not nee:
            k1, k2, kd = keep_moments(pk)
            r1 = ea + (m1 * nxt1 if alive else 0.0)
            r2 = eb * k2 + (2 * ea * kd * m1 * nxt1 + m2 * d2 * nxt2 if alive else 0.0)
        else:
            # Z_k = P keep_k + m_{k-1} D_k Z_{k+1}: pending term P = ν (k >= 1),
            # m_{k-1} the weight of the bounce that reached vertex k.
            k1, k2, kd = keep_moments(pk)
            pa, pb = (e0, e0 * e0) if first else (nu, nu * nu)
            # vertex 0 was reached by the query ray, not by a sampled bounce: no m
            g1, g2 = (1.0, 1.0) if first else (m1, m2)
            r1 = pa + (g1 * nxt1 if alive else 0.0)
            r2 = pb * k2 + (2 * pa * kd * g1 * nxt1 + g2 * d2 * nxt2 if alive else 0.0)
        return r1, r2

    # --- stationary tail: constant p beyond the end of the sequence ----------------
    pt = p[-1]
    if pt <= 0.0:
        tail1, tail2 = 0.0, 0.0
        if scoring == "terminal" and nee:
            tail1, tail2 = nu, nu * nu
        elif not nee:
            tail1, tail2 = e_mean, e_sq
        finite = True
    else:
        growth = m2 / pt
        finite = growth < 1.0
        # solve M1 = c1 + m1 M1, M2 = c2 + b M1 + growth M2 with step()'s coefficients
        c1, _ = step(pt, 0.0, 0.0, False)
        tail1 = c1 / (1.0 - m1)
        c2_only = step(pt, tail1, 0.0, False)[1]
        tail2 = c2_only / (1.0 - growth) if finite else math.inf
    nxt1, nxt2 = tail1, tail2
    for k in range(p.size - 1, -1, -1):
        nxt1, nxt2 = step(p[k], nxt1, nxt2, k == 0)
    mean = nxt1 + (e0 if (scoring == "collision" and nee) else 0.0)
    second = nxt2
    if scoring == "collision" and nee:
        # X = e0 + U_0 with e0 deterministic: E[X^2] = e0^2 + 2 e0 E[U] + E[U^2]
        second = e0 * e0 + 2 * e0 * nxt1 + nxt2
    variance = second - mean * mean if math.isfinite(second) else math.inf
    survive_all = np.cumprod(p)
    tail_p = p[-1]
    extra = survive_all[-1] * tail_p / (1.0 - tail_p) if 0.0 < tail_p < 1.0 else 0.0
    if tail_p >= 1.0:
        raise ValueError(
            "the walk never ends (expected cost infinite): the survival sequence "
            "must end below 1"
        )
    bounces = float(survive_all.sum() + extra)
    rays = 1.0 + bounces * (2.0 if nee else 1.0)
    return EstimatorMoments(
        mean=mean,
        second_moment=second,
        variance=max(variance, 0.0),
        rays_per_sample=rays,
        path_length=bounces,
        finite_variance=bool(finite),
    )


_LUM = np.asarray(LUMINANCE)
