"""Benchmark scenes: the Cornell box with tessellated objects and many lights.

:func:`cornell_objects` returns the triangles of the shipped Cornell box (36
triangles, its camera) with ``objects`` tessellated objects floating in the room,
alternately icospheres (``20 * 4^level`` triangles) and boxes subdivided ``level``
times (``12 * 4^level`` triangles, quads: they pair into parallelograms), made with
trimesh; and ``lights`` small square emitters in a grid under the ceiling besides
the room's own light.  :data:`SIZES` names the benchmark sizes (about 36, 1k, 10k
and 100k triangles).  Only the generator is shipped, not the meshes.

    from benchmarks.tessellated import SIZES, cornell_objects
    scene, camera = cornell_objects(**SIZES["10k"])
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh

from mcrender.scenes import mesh, tables
from mcrender.scenes.loaders import reader_for

__all__ = ["SIZES", "cornell_objects", "triangles"]

#: name -> keyword arguments of :func:`cornell_objects`
SIZES = {
    "36": {"objects": 0, "level": 0},
    "1k": {"objects": 4, "level": 2},  # 1,060 triangles, 882 primitives
    "10k": {"objects": 10, "level": 3},  # 10,276; 8,538
    "100k": {"objects": 24, "level": 4},  # 98,340; 81,666
    "10k-lights": {"objects": 10, "level": 3, "lights": 64},  # 10,404, 65 lights
    # between, for the dense/BVH threshold (primitives: parallelograms count once)
    "56": {"objects": 1, "level": 0},  # 38 primitives
    "88": {"objects": 3, "level": 0},  # 64
    "164": {"objects": 2, "level": 1},  # 126
    "356": {"objects": 1, "level": 2},  # 338
    "548": {"objects": 2, "level": 2},  # 450
    "868": {"objects": 3, "level": 2},  # 770
}

_PALETTE = ((0.8, 0.8, 0.8), (0.2, 0.4, 0.8), (0.8, 0.6, 0.2), (0.3, 0.7, 0.3))


def _object(k: int, level: int, centre, size: float, rng) -> np.ndarray:
    """[F, 3, 3] corners of object k: an icosphere (even k) or a subdivided box."""
    if k % 2 == 0:
        m = trimesh.creation.icosphere(subdivisions=level, radius=size / 2)
    else:
        m = trimesh.creation.box(extents=(0.8 * size,) * 3)
        for _ in range(level):
            m = m.subdivide()
        m.apply_transform(trimesh.transformations.random_rotation_matrix(rng.random(3)))
    return np.asarray(m.triangles, np.float64) + np.asarray(centre)


def triangles(objects: int = 0, level: int = 0, lights: int = 0, seed: int = 0):
    """(vertices [T, 3, 3], albedo [T, 3], emission [T, 3]) of the scene."""
    room = Path(mesh.load("cornell-box").source)
    data = reader_for(room)(room, [])
    parts = [(tables.orient(data.vertices, data.normals), data.albedo, data.emission)]
    rng = np.random.default_rng(seed)
    per_axis = max(1, math.ceil(objects ** (1 / 3)))
    cell = 1.6 / per_axis
    for k in range(objects):
        i, j, m = k % per_axis, (k // per_axis) % per_axis, k // per_axis**2
        centre = np.array([-0.8, -0.75, -0.8]) + cell * (np.array([i, m, j]) + 0.5)
        centre[1] = min(centre[1], 0.6)
        v = _object(k, level, centre, 0.6 * cell, rng)
        albedo = np.broadcast_to(_PALETTE[k % len(_PALETTE)], (len(v), 3))
        parts.append((v, albedo, np.zeros((len(v), 3))))
    side = max(1, math.ceil(math.sqrt(lights)))
    light_e = data.emission[np.any(data.emission > 0, axis=1)][0]
    for k in range(lights):
        i, j = k % side, k // side
        c = np.array(
            [-0.9 + 1.8 * (i + 0.5) / side, 0.97, -0.9 + 1.8 * (j + 0.5) / side]
        )
        h = 0.3 / side
        a, b, cc, d = (c + [-h, 0, -h], c + [h, 0, -h], c + [h, 0, h], c + [-h, 0, h])
        v = np.array([[a, b, cc], [a, cc, d]])  # faces -y (down)
        parts.append((v, np.zeros((2, 3)), np.broadcast_to(light_e, (2, 3))))
    return tuple(np.concatenate([p[n] for p in parts]) for n in range(3))


def cornell_objects(objects: int = 0, level: int = 0, lights: int = 0, seed: int = 0,
                    accel: str = "auto"):  # fmt: skip
    """(TriangleScene, Camera) of the room with its objects and lights."""
    v, albedo, emission = triangles(objects, level, lights, seed)
    camera = mesh.load("cornell-box").camera
    return mesh.from_arrays(v, albedo, emission, accel=accel), camera
