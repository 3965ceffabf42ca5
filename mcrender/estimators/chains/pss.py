"""The bounce-k path contribution as a function of its primary samples.

Primary sample space (Kelemen et al. 2002): an estimator is a deterministic map from
the uniforms it consumes to its value, so for a fixed path length k

    L_k = ∫_{[0,1)^d} f(u) du,     f(u) = L̂_k(u) = the per-term (area formulation)
                                   estimate of :mod:`mcrender.estimators.area` given u,

and E_{u~U}[f(u)] = L_k.  A Markov chain with stationary density π(u) = f_Y(u) / b,
f_Y the luminance of f and b = ∫ f_Y du, then estimates

    L_k = b · E_π[f(u) / f_Y(u)]                     (RGB; luminance: b itself),

and an image pixel j as  I_j = P · b · E_π[1{pixel(u) = j} f(u) / f_Y(u)]  for an
image of P pixels whose pixel coordinates are two more dimensions of u (a pixel has
measure 1/P in them).

Layout of u (static, decided by :class:`PrimarySampleSpace`):

* pixel dimensions: 2 for a camera query (the sub-pixel offset of one pixel, exactly
  the uniforms :func:`~mcrender.estimators.camera.through_camera` consumes; or, for a
  whole image, the point on the image plane), none for a fixed query ray;
* then, per vertex y_j (j = 1 … k), the uniforms its mixture sampler
  w·lights + (1 - w)·area consumes: ``n`` for the surface sample if w < 1, ``n`` for
  the light sample if w > 0, and one for the choice between them if 0 < w < 1, with
  n = 2 (a point on a sphere) or 3 (a point and a triangle, on triangle scenes).

So the dimension is 2k for the spheres with one sampler per vertex, 3k on triangle
scenes, + 2 through a camera.  :func:`from_stream` reads those uniforms from the
area estimator's own stream addresses, so ``f(from_stream(key))`` is the area
estimator's L̂_k for that key (the unit tests check the values are the same).

References:
    C. Kelemen, L. Szirmay-Kalos, G. Antal, F. Csonka. A Simple and Robust Mutation
    Strategy for the Metropolis Light Transport Algorithm. CGF 21(3), 2002.
    E. Veach. Robust Monte Carlo Methods for Light Transport Simulation. PhD thesis,
    Stanford, 1997, §11 (Metropolis light transport, normalization b).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mcrender import termination
from mcrender.estimators import area
from mcrender.sampling import streams
from mcrender.scenes import base
from mcrender.scenes import camera as camera_lib
from mcrender.scenes.analytic import SphereScene
from mcrender.types import LUMINANCE, Ray

__all__ = [
    "PrimarySampleSpace",
    "PathValue",
    "build",
    "contribution",
    "contributions",
    "from_stream",
    "luminance",
    "LUMINANCE_WEIGHTS",
]

#: Rec. 709 weights of the luminance target (the harness's 4th channel).
LUMINANCE_WEIGHTS = LUMINANCE


class PathValue(NamedTuple):
    """f(u): the RGB contribution, its luminance and the pixel it lands in."""

    rgb: jax.Array  # [..., 3] float32
    luminance: jax.Array  # [...] float32
    pixel: jax.Array  # [...] int32 (0 for a single query)


@dataclass(frozen=True)
class _Vertex:
    """Static layout of one vertex's uniforms in u."""

    surface: int  # offset of the surface-sample dims, -1 if unused (w = 1)
    light: int  # offset of the light-sample dims, -1 if unused (w = 0)
    choice: int  # offset of the choice dim, -1 if w is 0 or 1


@dataclass(frozen=True)
class PrimarySampleSpace:
    """A static description of u -> L̂_k(u) (hashable: jitted code captures it).

    Build it with :func:`build`.  Attributes:
        k: path length (number of vertices after x_0), >= 1.
        dim: dimension d of u.
        n_pixels: P, the number of pixels the chain's histogram has (1 for one query).
        emitter_weight, last_emitter_weight: the mixture weights of area.AreaParams.
        light_selection: as :class:`~mcrender.estimators.area.AreaOptions`.
        query: the fixed query ray (origin, direction) or None with a camera.
        camera: the camera, or None.
        pixel: the camera pixel (single-pixel mode), or None for the whole image.
        point_dims: uniforms a surface or light sample takes (2 spheres, 3 triangles).
        vertices: the per-vertex layouts.
    """

    k: int
    dim: int
    n_pixels: int
    emitter_weight: float
    last_emitter_weight: float
    light_selection: str
    query: tuple[tuple[float, ...], tuple[float, ...]] | None
    camera: camera_lib.Camera | None
    pixel: int | None
    point_dims: int
    vertices: tuple[_Vertex, ...]

    @property
    def pixel_dims(self) -> int:
        return 0 if self.camera is None else 2

    def area_params(self) -> area.AreaParams:
        return area.AreaParams.make(
            termination.FixedDepth(self.k),
            self.emitter_weight,
            self.last_emitter_weight,
        )


def _weight_ok(name: str, w) -> float:
    w = float(w)
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"{name} must be a number in [0, 1], got {w!r}")
    return float(np.float32(w))


def build(
    scene: Any,
    k: int,
    *,
    query: Ray | None = None,
    camera: camera_lib.Camera | None = None,
    pixel: int | None = None,
    emitter_weight: float = 0.0,
    last_emitter_weight: float = 1.0,
    light_selection: str = "power",
) -> PrimarySampleSpace:
    """The primary sample space of L_k for one query ray, one pixel or one image.

    Args:
        scene: a scene (its type decides the point dimensions).
        k: path length >= 1 (L_0 has no integral).
        query: a fixed query ray (analytic scenes); exclusive with ``camera``.
        camera: a camera; with ``pixel`` one pixel, without it the whole image.
        pixel: pixel index in row-major order (needs ``camera``).
        emitter_weight, last_emitter_weight, light_selection: the area estimator's
            vertex sampler (see :mod:`mcrender.estimators.area`).

    Raises:
        ValueError: k < 1, both or neither of query/camera, a pixel outside the
            image or without a camera, a weight outside [0, 1].
    """
    if int(k) != k or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    if (query is None) == (camera is None):
        raise ValueError("give exactly one of query (a ray) and camera")
    if pixel is not None:
        if camera is None:
            raise ValueError("pixel needs a camera")
        if not 0 <= int(pixel) < camera.num_pixels:
            raise ValueError(
                f"pixel must lie in [0, {camera.num_pixels}), got {pixel!r}"
            )
    area.AreaOptions(light_selection=light_selection)  # validates the name
    w_mid = _weight_ok("emitter_weight", emitter_weight)
    w_last = _weight_ok("last_emitter_weight", last_emitter_weight)
    point_dims = 2 if isinstance(scene, SphereScene) else 3
    offset = 0 if camera is None else 2
    vertices = []
    for j in range(1, k + 1):
        w = w_last if j == k else w_mid
        surface = light = choice = -1
        if w < 1.0:
            surface, offset = offset, offset + point_dims
        if w > 0.0:
            light, offset = offset, offset + point_dims
        if 0.0 < w < 1.0:
            choice, offset = offset, offset + 1
        vertices.append(_Vertex(surface, light, choice))
    n_pixels = 1 if camera is None or pixel is not None else camera.num_pixels
    q = None
    if query is not None:
        q = (
            tuple(float(x) for x in np.asarray(query.origin, np.float64)),
            tuple(float(x) for x in np.asarray(query.direction, np.float64)),
        )
    return PrimarySampleSpace(
        k=int(k),
        dim=offset,
        n_pixels=n_pixels,
        emitter_weight=w_mid,
        last_emitter_weight=w_last,
        light_selection=light_selection,
        query=q,
        camera=camera,
        pixel=None if pixel is None else int(pixel),
        point_dims=point_dims,
        vertices=tuple(vertices),
    )


def _pad4(parts) -> jax.Array:
    v = jnp.concatenate([jnp.reshape(p, (-1,)) for p in parts] or [jnp.zeros(0)])
    return jnp.concatenate([v, jnp.zeros(4 - v.shape[0], jnp.float32)])


def _vertex_uniforms(space: PrimarySampleSpace, u) -> tuple[jax.Array, jax.Array]:
    """[k, 4] u and u_light arrays of the area estimator's vertex sampler."""
    n = space.point_dims
    zeros = jnp.zeros(n, jnp.float32)
    rows, rows_light = [], []
    for v in space.vertices:
        surf = u[v.surface : v.surface + n] if v.surface >= 0 else zeros
        choice = u[v.choice : v.choice + 1] if v.choice >= 0 else jnp.zeros(1)
        # u[3] < w picks the light: 0 < 1 (light only) and 0 < 0 is false (area only)
        surf = surf if n == 3 else jnp.concatenate([surf, jnp.zeros(1)])
        rows.append(jnp.concatenate([surf, choice.astype(jnp.float32)]))
        light = u[v.light : v.light + n] if v.light >= 0 else zeros
        rows_light.append(_pad4([light]))
    return jnp.stack(rows), jnp.stack(rows_light)


def _query_ray(space: PrimarySampleSpace, u) -> tuple[Ray, jax.Array]:
    """The query ray of u and the pixel it belongs to."""
    if space.camera is None:
        origin, direction = space.query
        ray = Ray(jnp.asarray(origin, jnp.float32), jnp.asarray(direction, jnp.float32))
        return ray, jnp.zeros((), jnp.int32)
    cam = space.camera
    if space.pixel is not None:
        pixel = jnp.asarray(space.pixel, jnp.int32)
        return camera_lib.ray(cam, pixel, u[:2]), jnp.zeros((), jnp.int32)
    # whole image: u[:2] is a point of the image plane, pixel + offset within it
    sx = u[0] * cam.width
    sy = u[1] * cam.height
    col = jnp.minimum(jnp.floor(sx), cam.width - 1)
    row = jnp.minimum(jnp.floor(sy), cam.height - 1)
    offset = jnp.stack([sx - col, sy - row])
    pixel = (row * cam.width + col).astype(jnp.int32)
    return camera_lib.ray(cam, pixel, offset), pixel


def contribution(space: PrimarySampleSpace, scene, u) -> PathValue:
    """f(u) = L̂_k(u): one path's contribution given its primary samples.

    ``E_{u ~ U[0,1)^d}[f(u)] = L_k`` (of the query ray or pixel; for a whole image
    the mean of the pixel values).  Pure and jit/vmap-safe; ``space`` is static,
    ``scene`` an ordinary pytree argument.  u outside [0, 1)^d is the caller's
    business (the samplers keep it on the torus).

    Args:
        space: the static layout from :func:`build`.
        scene: the scene it was built for.
        u: float [d] primary samples.

    Returns:
        :class:`PathValue` (RGB [3], luminance [], pixel [] int32).
    """
    u = jnp.asarray(u, jnp.float32)
    options = area.AreaOptions(light_selection=space.light_selection)
    params = space.area_params()
    ray, pixel = _query_ray(space, u)
    x0 = base.ops(scene).intersect(scene, ray)
    rows, rows_light = _vertex_uniforms(space, u)

    def vertex_uniforms(j):
        return rows[j - 1], rows_light[j - 1]

    rgb = area.term_from_uniforms(options, scene, params, vertex_uniforms, x0, space.k)
    return PathValue(rgb, luminance(rgb), pixel)


def luminance(rgb) -> jax.Array:
    """Rec. 709 luminance Y of RGB [..., 3] (the harness's 4th channel)."""
    w = LUMINANCE
    return rgb[..., 0] * w[0] + rgb[..., 1] * w[1] + rgb[..., 2] * w[2]


@functools.partial(jax.jit, static_argnums=0)
def contributions(space: PrimarySampleSpace, scene, u) -> PathValue:
    """:func:`contribution` over a batch u [n, d] (jit-compiled, vmapped)."""
    return jax.vmap(lambda x: contribution(space, scene, x))(u)


def from_stream(space: PrimarySampleSpace, key: streams.SampleKey) -> jax.Array:
    """The u [d] the area estimator consumes for L̂_k at address ``key``.

    Vertex j reads the stream blocks (T(k-1) + j, 0) and (T(k-1) + j, 1) as in
    :mod:`mcrender.estimators.area`; a camera pixel reads (0, 0)[:2] as
    :func:`~mcrender.estimators.camera.through_camera` does (for a whole image the
    same two uniforms are the image-plane point).  Hence
    ``contribution(space, scene, from_stream(space, key))`` is the area estimator's
    ``per_bounce[k]`` for ``key`` (query ``key.query`` is the pixel in pixel mode).
    """
    k = space.k
    first = (k - 1) * k // 2
    n = space.point_dims
    parts = []
    if space.camera is not None:
        parts.append(streams.uniforms(key, 0, 0)[:2])
    for j, v in enumerate(space.vertices, start=1):
        u = streams.uniforms(key, first + j, 0)
        u_light = streams.uniforms(key, first + j, 1)
        if v.surface >= 0:
            parts.append(u[:n])
        if v.light >= 0:
            parts.append(u_light[:n])
        if v.choice >= 0:
            parts.append(u[3:4])
    return jnp.concatenate(parts)
