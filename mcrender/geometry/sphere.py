"""Ray–sphere intersection from inside the sphere."""

from __future__ import annotations

import jax.numpy as jnp

from mcrender.geometry.frames import dot


def intersect_sphere_inside(origin, direction, center, radius):
    """Distance to the far intersection of a ray with a sphere seen from inside.

    Solves |o + t d - c| = R for the larger root, written without cancellation:
    with b = (o - c)·d and c' = |o - c|^2 - R^2 (<= 0 inside), the far root is
    -b + sqrt(b^2 - c') when b < 0 and c' / (-b - sqrt(b^2 - c')) otherwise.  A ray
    leaving a point *on* the sphere towards the interior (b < 0) thus finds the
    opposite side, never its own origin, with no epsilon.

    Returns:
        (t, valid): ``valid`` is false when the ray misses (origin outside and
        pointing away) or the far root is not positive.
    """
    oc = origin - center
    b = dot(oc, direction)
    c = dot(oc, oc) - radius * radius
    disc = b * b - c
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    denom = -b - root
    t_far = jnp.where(b < 0.0, -b + root, c / jnp.where(denom != 0.0, denom, -1.0))
    # An origin on the sphere is only on it to float32 rounding (|c'| ~ 1e-7 R^2): a
    # grazing ray (b^2 ~ |c'|) may then see a slightly negative discriminant and would
    # escape a closed sphere.  Accept it as tangent (root 0) within that rounding.
    tolerance = 1e-5 * radius * radius
    valid = (disc >= -tolerance) & (t_far > 0.0)
    return t_far, valid
