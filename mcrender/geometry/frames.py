"""Vectors and orthonormal frames (pure jnp, single vectors; vmap for batches)."""

from __future__ import annotations

import jax.numpy as jnp


def dot(a, b):
    """Dot product over the last axis."""
    return jnp.sum(a * b, axis=-1)


def normalize(v):
    """``v / |v|`` over the last axis (zero stays zero)."""
    n = jnp.sqrt(dot(v, v))
    return v / jnp.where(n > 0.0, n, 1.0)[..., None]


def face_forward(n, v):
    """``n`` flipped, if needed, to lie in the hemisphere of ``v``."""
    return jnp.where((dot(n, v) < 0.0)[..., None], -n, n)


def frame_from_normal(n):
    """Tangent and bitangent completing unit ``n`` to a right-handed orthonormal frame.

    Branchless construction of Duff et al., "Building an Orthonormal Basis, Revisited"
    (JCGT 2017): exact for every unit n, including n = -z.
    """
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    sign = jnp.where(z >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = jnp.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=-1)
    s = jnp.stack([b, sign + y * y * a, -y], axis=-1)
    return t, s


def to_world(local, n):
    """Local direction (z along ``n``) to world coordinates."""
    t, s = frame_from_normal(n)
    return local[..., 0:1] * t + local[..., 1:2] * s + local[..., 2:3] * n


def to_local(w, n):
    """World direction to the local frame of ``n`` (inverse of :func:`to_world`)."""
    t, s = frame_from_normal(n)
    return jnp.stack([dot(w, t), dot(w, s), dot(w, n)], axis=-1)
