"""Triangle scenes from files: scene discovery and :func:`load`.

Host side only: numpy, no tracing.  :func:`load` reads a built-in scene
(:func:`builtin_scenes`), a scene directory or a mesh file into a
:class:`LoadedScene`: the :class:`~mcrender.scenes.triangles.TriangleScene` pytree,
its camera, and the names of its objects and materials.

Where things live:

* :mod:`mcrender.scenes.loaders` -- one reader per format (OBJ + MTL, PLY, glTF 2.0,
  and the others through trimesh), each documenting what it takes from its format;
* :mod:`mcrender.scenes.tables` -- validation, orientation, degenerate triangles and
  every table of the scene (light selection, the intersection rows), and
  :func:`from_arrays` for triangles given as arrays.

Materials are one-sided Lambertian: each triangle carries a linear-RGB diffuse albedo
(in [0, 1]) and an emitted radiance ``L_e`` (>= 0, constant over the triangle's front
side and over directions).

Orientation (``face_normals``): with ``"file"`` (default), a triangle whose file
normals (OBJ ``vn``, PLY ``nx..``, glTF ``NORMAL``; the mean of its three corners)
point away from its winding normal is re-wound (see :mod:`~mcrender.scenes.tables`);
with ``"winding"`` the file's normals are ignored.

Degenerate (zero-area) triangles are dropped by :func:`load`, counted in
``LoadedScene.dropped_degenerate`` and reported with a :class:`SceneWarning`.

This module re-exports the names of :mod:`~mcrender.scenes.tables` that its users
need (:func:`from_arrays`, :func:`intersection_table`, :func:`luminance`, ...), so
``mesh.from_arrays`` keeps working.
"""

from __future__ import annotations

import warnings
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mcrender.scenes.base import SceneError
from mcrender.scenes.camera import Camera
from mcrender.scenes.loaders import SUPPORTED_SUFFIXES, reader_for
from mcrender.scenes.tables import (
    LUMINANCE_WEIGHTS,
    PARALLELOGRAM_TOL,
    build,
    from_arrays,
    intersection_table,
    is_degenerate,
    luminance,
    orient,
    validate,
)
from mcrender.scenes.triangles import TriangleScene

__all__ = [
    "LoadedScene",
    "SceneError",
    "SceneWarning",
    "load",
    "from_arrays",
    "intersection_table",
    "builtin_scenes",
    "luminance",
    "LUMINANCE_WEIGHTS",
    "PARALLELOGRAM_TOL",
    "SUPPORTED_SUFFIXES",
    "SCENE_FILE_NAMES",
]

#: Files a scene directory is searched for, in this order.
SCENE_FILE_NAMES = (
    "scene.obj",
    "scene.ply",
    "scene.glb",
    "scene.gltf",
    "cornell_box.obj",
)

_FACE_NORMALS = ("file", "winding")


class SceneWarning(UserWarning):
    """Something in a scene file was dropped or ignored (degenerate triangles, ...)."""


class LoadedScene(NamedTuple):
    """A scene read by :func:`load` (host-side record; ``scene`` is the pytree).

    Attributes:
        scene: the triangles and their sampling tables.
        camera: the scene directory's ``camera.json``, or None.
        name: built-in name, directory name or file stem.
        source: the file the triangles were read from.
        dropped_degenerate: number of zero-area triangles left out.
        triangle_names: object (OBJ ``o``/``g``, glTF node) name of each triangle.
        material_names: material name of each triangle.
    """

    scene: TriangleScene
    camera: Camera | None
    name: str
    source: str
    dropped_degenerate: int
    triangle_names: tuple[str, ...]
    material_names: tuple[str, ...]


# --- loading ----------------------------------------------------------------------


def _scenes_root():
    """The package folder of the built-in scenes (a Traversable)."""
    return resources.files("mcrender") / "data" / "scenes"


def builtin_scenes() -> tuple[str, ...]:
    """Names of the scenes shipped in ``mcrender/data/scenes`` (sorted)."""
    root = _scenes_root()
    if not root.is_dir():
        return ()
    names = []
    for entry in root.iterdir():
        if entry.is_dir() and any((entry / f).is_file() for f in SCENE_FILE_NAMES):
            names.append(entry.name)
    return tuple(sorted(names))


def load(
    path_or_name,
    *,
    face_normals: str = "file",
    require_emitter: bool = False,
) -> LoadedScene:
    """Read a triangle scene: a built-in name, a scene directory or a mesh file.

    A ``str`` naming a built-in scene (:func:`builtin_scenes`, e.g. ``"cornell-box"``)
    loads it from the package data; anything else is a path.  A directory is searched
    for :data:`SCENE_FILE_NAMES` and its ``camera.json`` (if any) becomes
    ``LoadedScene.camera``; a file is read by its suffix (:data:`SUPPORTED_SUFFIXES`)
    and has no camera.  Formats and conventions: see the module docstring.

    Args:
        path_or_name: built-in name, directory or file.
        face_normals: ``"file"`` orients triangles by the file's normals where present,
            ``"winding"`` by the vertex order only.
        require_emitter: raise when nothing emits.

    Returns:
        :class:`LoadedScene`.

    Raises:
        SceneError: (one message naming the file) missing or unreadable file,
            unsupported format, malformed content, no triangles, NaN or infinite
            coordinates, a material without albedo, albedo outside [0, 1], negative
            emission, or no emitter where one is required.

    Warns:
        SceneWarning: degenerate triangles were dropped (file and count), or textures
            were ignored.
    """
    if face_normals not in _FACE_NORMALS:
        raise SceneError(
            f"face_normals must be one of {_FACE_NORMALS}, got {face_normals!r}"
        )
    notes: list[str] = []
    if isinstance(path_or_name, str) and path_or_name in builtin_scenes():
        with resources.as_file(_scenes_root() / path_or_name) as directory:
            result = _load_path(
                Path(directory), path_or_name, face_normals, require_emitter, notes
            )
    else:
        path = Path(path_or_name).expanduser()
        if not path.exists():
            hint = ""
            if (
                isinstance(path_or_name, str)
                and not path.suffix
                and "/" not in str(path_or_name)
            ):
                hint = f" (built-in scenes: {', '.join(builtin_scenes()) or 'none'})"
            raise SceneError(f"{path}: no such file or directory{hint}")
        result = _load_path(path, None, face_normals, require_emitter, notes)
    for note in notes:
        warnings.warn(note, SceneWarning, stacklevel=2)
    return result


def _load_path(
    path: Path,
    name: str | None,
    face_normals: str,
    require_emitter: bool,
    notes: list[str],
) -> LoadedScene:
    """:func:`load` of a path that exists (``name``: the built-in's, or None)."""
    camera = None
    if path.is_dir():
        scene_file = next(
            (path / f for f in SCENE_FILE_NAMES if (path / f).is_file()), None
        )
        if scene_file is None:
            raise SceneError(
                f"{path}: directory holds no scene file (looked for "
                f"{', '.join(SCENE_FILE_NAMES)})"
            )
        if (path / "camera.json").is_file():
            camera = Camera.from_json(path / "camera.json")
        name = name or path.name
    else:
        scene_file = path
        name = name or path.stem

    read = reader_for(scene_file)
    where = str(scene_file)
    tris = read(scene_file, notes)
    validate(tris, where)

    ref = tris.normals if face_normals == "file" else None
    vertices = orient(tris.vertices, ref)
    bad = is_degenerate(vertices)
    dropped = int(bad.sum())
    if dropped:
        if dropped == len(vertices):
            raise SceneError(
                f"{where}: no triangles (all {dropped} are degenerate, zero-area)"
            )
        notes.insert(
            0, f"{where}: dropped {dropped} degenerate (zero-area) triangle(s)"
        )
    keep = ~bad
    scene = build(
        vertices[keep],
        tris.albedo[keep],
        tris.emission[keep],
        require_emitter=require_emitter,
        where=where,
    )
    idx = np.flatnonzero(keep)
    return LoadedScene(
        scene=scene,
        camera=camera,
        name=name,
        source=where,
        dropped_degenerate=dropped,
        triangle_names=tuple(tris.names[i] for i in idx),
        material_names=tuple(tris.materials[i] for i in idx),
    )


