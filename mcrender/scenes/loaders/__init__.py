"""Mesh file readers, one module per format, each ``read(path, notes) -> MeshData``.

:mod:`~mcrender.scenes.loaders.obj` (OBJ + MTL), :mod:`~mcrender.scenes.loaders.ply`
and :mod:`~mcrender.scenes.loaders.gltf` (.gltf, .glb) read materials and emission
themselves; :mod:`~mcrender.scenes.loaders.fallback` hands every other format trimesh
knows to trimesh (geometry and colours only).  A reader returns the triangles as the
file gives them (:class:`~mcrender.scenes.tables.MeshData`) and appends to ``notes``
what it ignored; :func:`mcrender.scenes.mesh.load` validates, orients and tabulates
them the same way for every format.  Readers raise
:class:`~mcrender.scenes.base.SceneError` with a message naming the file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mcrender.scenes.base import SceneError
from mcrender.scenes.loaders import fallback, gltf, obj, ply
from mcrender.scenes.tables import MeshData

__all__ = ["Reader", "SUPPORTED_SUFFIXES", "readers", "reader_for"]

#: ``read(path, notes) -> MeshData``: the interface of every format module.
Reader = Callable[[Path, list[str]], MeshData]

#: File suffixes read with their materials (the other formats go through trimesh).
SUPPORTED_SUFFIXES = (".obj", ".ply", ".gltf", ".glb")

# .glb has the same reader as .gltf: it tells GLB by its magic.
_OWN: dict[str, Reader] = {
    ".obj": obj.read,
    ".ply": ply.read,
    ".gltf": gltf.read,
    ".glb": gltf.read,
}


def readers() -> dict[str, Reader]:
    """Suffix -> reader of every format :func:`reader_for` accepts: the formats of
    :data:`SUPPORTED_SUFFIXES`, then the others trimesh reads."""
    table = dict(_OWN)
    for suffix in fallback.suffixes():
        table.setdefault(suffix, fallback.read)
    return table


def reader_for(path: Path) -> Reader:
    """The reader of ``path``, by its (case-insensitive) suffix.

    Raises:
        SceneError: no reader for the suffix (the message lists those there are).
    """
    suffix = path.suffix.lower()
    if suffix in _OWN:  # without importing trimesh (0.8 s) to list its formats
        return _OWN[suffix]
    table = readers()
    if suffix not in table:
        others = sorted(s for s in table if s not in _OWN)
        raise SceneError(
            f"{path}: unsupported format {suffix or '(no suffix)'!r}; "
            f"supported: {', '.join(SUPPORTED_SUFFIXES)} (materials), and through "
            f"trimesh {', '.join(others)}"
        )
    return table[suffix]
