"""Geometry: vectors, orthonormal frames, ray–sphere intersection."""

from mcrender.geometry.frames import (
    dot,
    face_forward,
    frame_from_normal,
    normalize,
    to_local,
    to_world,
)
from mcrender.geometry.sphere import intersect_sphere_inside

__all__ = [
    "dot",
    "normalize",
    "face_forward",
    "frame_from_normal",
    "to_local",
    "to_world",
    "intersect_sphere_inside",
]
