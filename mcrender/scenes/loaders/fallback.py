"""Other mesh formats (STL, OFF, ...) through trimesh: geometry and colours only.

These formats carry no emitted radiance (nothing emits) and often no colour: a mesh
without colours is an error, since its albedo is unknown.  Compressed archives
(``.zip``, ``.bz2``, ``.tar.gz``, ...) are not read: trimesh unpacks them in memory,
and their unpacked size is unknown until then.  trimesh is imported only here and
only when such a file is read or the formats are listed (it is slow to import).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrender.scenes.base import SceneError
from mcrender.scenes.loaders.common import read_bytes
from mcrender.scenes.tables import MAX_TRIANGLES, MeshData, check_count

__all__ = ["read", "suffixes"]

_ARCHIVES = ("zip", "bz2", "gz", "xz", "tar")


def suffixes() -> tuple[str, ...]:
    """The suffixes of every format trimesh reads (``.stl``, ``.off``, ...), but
    compressed archives."""
    import trimesh

    return tuple(
        f".{f}"
        for f in trimesh.available_formats()
        if not any(part in _ARCHIVES for part in f.split("."))
    )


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
        reason = " ".join(str(err).split()) or type(err).__name__  # one line
        raise SceneError(
            f"{path}: trimesh cannot read it as a mesh ({reason})"
        ) from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if faces.size == 0:
        raise SceneError(f"{path}: no triangles")
    check_count(str(path), "triangles", len(faces), MAX_TRIANGLES)
    points = np.asarray(mesh.vertices, dtype=np.float64)
    if faces.min() < 0 or faces.max() >= len(points):
        raise SceneError(
            f"{path}: a face refers to a vertex outside 0..{len(points) - 1}"
        )
    vertices = points[faces]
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

