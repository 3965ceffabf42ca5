"""Warps: maps from uniforms in [0,1)^2 to samples, with their pdf and inverse.

Each warp is a triplet ``sample_*(u) -> x``, ``*_pdf(...)`` and ``invert_*(x) -> u``.
Directions are in the local frame (z is the normal); pdfs of directions are per unit
solid angle, pdfs of points per unit area (the measure is in the name where it could be
ambiguous).  Warps take uniforms, never keys (see :mod:`mcrender.sampling.streams`).

References:
    M. Pharr, W. Jakob, G. Humphreys. Physically Based Rendering, 4th ed., ch. A.5.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

__all__ = [
    "cos_sin_turns",
    "sample_uniform_hemisphere",
    "uniform_hemisphere_pdf",
    "invert_uniform_hemisphere",
    "sample_cosine_hemisphere",
    "cosine_hemisphere_pdf",
    "invert_cosine_hemisphere",
    "sample_uniform_sphere",
    "uniform_sphere_pdf",
    "invert_uniform_sphere",
    "sample_uniform_cap",
    "uniform_cap_pdf",
    "invert_uniform_cap",
    "sample_uniform_triangle",
    "uniform_triangle_pdf_area",
    "invert_uniform_triangle",
]

_TWO_PI = 2.0 * jnp.pi
_INV_TWO_PI = 1.0 / (2.0 * jnp.pi)


#: Taylor series of sin(r pi/2) / r and cos(r pi/2) in r^2, to r^12: on |r| <= 1/2
#: the first term left out is below 2e-11 of the result (float32 rounds at 6e-8).
#: In r rather than in a = r pi/2: a separate product by pi/2 was rounded
#: differently in different programs (below).
_SIN = tuple((-1.0) ** k * (math.pi / 2) ** (2 * k + 1) / math.factorial(2 * k + 1)
             for k in range(6))  # fmt: skip
_COS = tuple((-1.0) ** k * (math.pi / 2) ** (2 * k) / math.factorial(2 * k)
             for k in range(7))  # fmt: skip


def _horner(coefficients, x):
    out = jnp.float32(coefficients[-1])
    for c in coefficients[-2::-1]:
        out = out * x + jnp.float32(c)
    return out


def cos_sin_turns(u):
    """(cos 2 pi u, sin 2 pi u) of float32 ``u`` (any real; one turn per unit).

    The reduction is exact: y = 4 (u - round(u)) counts quarter turns, q = round(y),
    and r = y - q in [-1/2, 1/2] (both differences are exact in float32), so the
    polynomials see the angle r pi / 2 in [-pi/4, pi/4] and q picks the quadrant.
    Errors are those of float32 rounding (within 2.4e-7 of float64 sin and cos,
    tested).  A vectorised program and a one-sample program give the same bits
    (tested: a sample replays), which a product by pi / 2 before the polynomials
    did not.

    Why not ``jnp.sin`` and ``jnp.cos``: XLA:CPU computes each with its own range
    reduction for any argument.  In the furnace walk, which samples one azimuth per
    bounce, this function makes the harness 1.3-1.4x faster (23-26 -> 33 M
    vertices/s; ``benchmarks/README.md``, "Azimuths without jnp.sin and jnp.cos").
    """
    u = jnp.asarray(u, jnp.float32)
    y = 4.0 * (u - jnp.round(u))
    q = jnp.round(y)
    r = y - q
    r2 = r * r
    s = r * _horner(_SIN, r2)
    c = _horner(_COS, r2)
    quadrant = q.astype(jnp.int32) & 3  # -2 .. 2 -> 2, 3, 0, 1, 2
    cos = jnp.where(quadrant == 0, c, jnp.where(quadrant == 1, -s,
                    jnp.where(quadrant == 2, -c, s)))  # fmt: skip
    sin = jnp.where(quadrant == 0, s, jnp.where(quadrant == 1, c,
                    jnp.where(quadrant == 2, -s, -c)))  # fmt: skip
    return _once(cos), _once(sin)


def _once(x):
    """``x``, computed once per lane in XLA:CPU programs.

    XLA:CPU fuses cheap element-wise producers into each consumer, so a value read
    by several fusions is recomputed by each (the polynomials above, in every
    component of a direction and of the next ray's origin: the Cornell box render
    got slower than with ``jnp.cos``).  A division is not duplicated into several
    consumers, and dividing by a traced 1 is exact.  (Not a general tool: applied
    to the uniforms of :mod:`~mcrender.sampling.streams`, it made the Cornell box
    1.6x slower, as every lane then computes all four uniforms of a block.)
    """
    one = jnp.where(jnp.isnan(x), jnp.float32(2.0), jnp.float32(1.0))
    return x / one


def _from_z_phi(z, u1):
    # Direction with cosine z and azimuth 2*pi*u1.
    r = jnp.sqrt(jnp.maximum(0.0, 1.0 - z * z))
    cos, sin = cos_sin_turns(u1)
    return jnp.stack([r * cos, r * sin, z], axis=-1)


def _azimuth_fraction(w):
    # atan2 in [-pi, pi] -> [0, 1)
    frac = jnp.arctan2(w[..., 1], w[..., 0]) * _INV_TWO_PI
    return jnp.where(frac < 0.0, frac + 1.0, frac)


# --- uniform hemisphere: pdf 1/(2 pi) per unit solid angle -------------------------


def sample_uniform_hemisphere(u):
    """Direction uniform over the hemisphere z >= 0 (solid angle measure)."""
    return _from_z_phi(u[..., 0], u[..., 1])


def uniform_hemisphere_pdf(cos_theta):
    """pdf_solid_angle of :func:`sample_uniform_hemisphere`: 1/(2 pi) for cos >= 0."""
    return jnp.where(cos_theta >= 0.0, _INV_TWO_PI, 0.0)


def invert_uniform_hemisphere(w):
    """Uniforms that :func:`sample_uniform_hemisphere` maps to ``w``."""
    return jnp.stack([w[..., 2], _azimuth_fraction(w)], axis=-1)


# --- cosine-weighted hemisphere: pdf cos(theta)/pi (Malley, polar form) ------------


def sample_cosine_hemisphere(u):
    """Direction with density cos(theta)/pi over the hemisphere (solid angle)."""
    return _from_z_phi(jnp.sqrt(jnp.maximum(0.0, 1.0 - u[..., 0])), u[..., 1])


def cosine_hemisphere_pdf(cos_theta):
    """pdf_solid_angle of :func:`sample_cosine_hemisphere`: max(cos, 0)/pi."""
    return jnp.maximum(cos_theta, 0.0) / jnp.pi


def invert_cosine_hemisphere(w):
    """Uniforms that :func:`sample_cosine_hemisphere` maps to ``w``."""
    z = w[..., 2]
    return jnp.stack([1.0 - z * z, _azimuth_fraction(w)], axis=-1)


# --- uniform sphere: pdf 1/(4 pi) --------------------------------------------------


def sample_uniform_sphere(u):
    """Direction uniform over the whole unit sphere (solid angle measure)."""
    return _from_z_phi(1.0 - 2.0 * u[..., 0], u[..., 1])


def uniform_sphere_pdf(w=None):
    """pdf_solid_angle of :func:`sample_uniform_sphere`: 1/(4 pi)."""
    del w
    return jnp.float32(1.0 / (4.0 * jnp.pi))


def invert_uniform_sphere(w):
    """Uniforms that :func:`sample_uniform_sphere` maps to ``w``."""
    return jnp.stack([(1.0 - w[..., 2]) * 0.5, _azimuth_fraction(w)], axis=-1)


# --- uniform spherical cap z >= cos_max: pdf 1/(2 pi (1 - cos_max)) ---------------


def sample_uniform_cap(u, cos_max):
    """Direction uniform over the cap {z >= cos_max} of the unit sphere.

    With ``cos_max = -1`` this is the whole sphere; scaled by a radius R the points are
    uniform *by area* on the cap, with pdf_area = pdf / R^2.
    """
    z = 1.0 - u[..., 0] * (1.0 - cos_max)
    return _from_z_phi(z, u[..., 1])


def uniform_cap_pdf(cos_theta, cos_max):
    """pdf_solid_angle of :func:`sample_uniform_cap` (0 outside the cap)."""
    inside = cos_theta >= cos_max
    return jnp.where(inside, 1.0 / (_TWO_PI * (1.0 - cos_max)), 0.0)


def invert_uniform_cap(w, cos_max):
    """Uniforms that :func:`sample_uniform_cap` maps to ``w``."""
    u0 = (1.0 - w[..., 2]) / (1.0 - cos_max)
    return jnp.stack([u0, _azimuth_fraction(w)], axis=-1)


# --- uniform triangle by area ------------------------------------------------------


def sample_uniform_triangle(u):
    """Barycentrics (b0, b1, b2) of a point uniform by area on a triangle."""
    s = jnp.sqrt(u[..., 0])
    b0 = 1.0 - s
    b1 = u[..., 1] * s
    return jnp.stack([b0, b1, 1.0 - b0 - b1], axis=-1)


def uniform_triangle_pdf_area(area):
    """pdf_area of :func:`sample_uniform_triangle` on a triangle of this area."""
    return 1.0 / area


def invert_uniform_triangle(b):
    """Uniforms that :func:`sample_uniform_triangle` maps to barycentrics ``b``."""
    one_minus_b0 = 1.0 - b[..., 0]
    u0 = one_minus_b0 * one_minus_b0
    u1 = jnp.where(
        one_minus_b0 > 0.0, b[..., 1] / jnp.maximum(one_minus_b0, 1e-30), 0.0
    )
    return jnp.stack([u0, u1], axis=-1)
