"""Other mesh formats (STL, OFF, ...) through trimesh: geometry and colours only.

These formats carry no emitted radiance (nothing emits) and often no colour: a mesh
without colours is an error, since its albedo is unknown.  trimesh is imported only
here and only when such a file is read or the formats are listed (it is slow to
import).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrender.scenes.base import SceneError
from mcrender.scenes.loaders.common import read_bytes
from mcrender.scenes.tables import MeshData

__all__ = ["read", "suffixes"]


def suffixes() -> tuple[str, ...]:
    """The suffixes of every format trimesh reads (``.stl``, ``.off``, ...)."""
    import trimesh

    return tuple(f".{f}" for f in trimesh.available_formats())


def read(path: Path, notes: list[str]) -> MeshData:
    """Geometry through trimesh; albedo from its per-face or per-vertex colours
    (8-bit, taken as linear); no emission.

    Raises:
        SceneError: the file, unreadable as a mesh, without triangles or colours.
    """
    import trimesh

    read_bytes(path)  # the file's own errors (missing, unreadable) first
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for malformed files
        raise SceneError(f"{path}: cannot read as a mesh ({err})") from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if faces.size == 0:
        raise SceneError(f"{path}: no triangles")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)[faces]
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind == "face":
        colours = np.asarray(visual.face_colors, dtype=np.float64)[:, :3] / 255.0
    elif kind == "vertex":
        per_vertex = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        colours = per_vertex[faces].mean(axis=1)
    else:
        raise SceneError(
            f"{path}: no colours, so no albedo (use OBJ+MTL, PLY or glTF to give "
            "materials)"
        )
    notes.append(f"{path}: read through trimesh; colours taken as linear albedo")
    return MeshData(
        vertices=vertices,
        albedo=colours,
        emission=np.zeros_like(colours),
        normals=None,
        names=[path.stem] * len(faces),
        materials=["colour"] * len(faces),
    )

