"""Triangle scenes from files: scene discovery and :func:`load`.

Host side only: numpy, no tracing.  :func:`load` reads a built-in scene
(:func:`builtin_scenes`), a scene directory or a mesh file into a
:class:`LoadedScene`: the :class:`~mcrender.scenes.triangles.TriangleScene` pytree,
its camera, and the names of its objects and materials.

Discovery: a directory's mesh file is the first of :data:`SCENE_FILE_NAMES`, else
its one ``scene.*`` file, else its only file in a format :func:`load` reads, whatever
its name (:func:`find_scene_file`; several candidates are an error that lists them).
The camera is the ``camera.json`` in the scene's folder -- the directory, or the
folder of a scene given as a file -- unless :func:`load` is given one.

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
from mcrender.scenes.loaders import SUPPORTED_SUFFIXES, reader_for, readers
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
    "CAMERA_FILE_NAME",
    "find_scene_file",
]

#: Files a scene directory is searched for first, in this order.  Without any of
#: them, a directory's only mesh file is its scene (:func:`find_scene_file`).
SCENE_FILE_NAMES = (
    "scene.obj",
    "scene.ply",
    "scene.glb",
    "scene.gltf",
    "cornell_box.obj",
)

#: The camera file looked for beside a scene.
CAMERA_FILE_NAME = "camera.json"

_FACE_NORMALS = ("file", "winding")


class SceneWarning(UserWarning):
    """Something in a scene file was dropped or ignored (degenerate triangles, ...)."""


class LoadedScene(NamedTuple):
    """A scene read by :func:`load` (host-side record; ``scene`` is the pytree).

    Attributes:
        scene: the triangles and their sampling tables.
        camera: the camera given to :func:`load`, else the ``camera.json`` in the
            scene's folder, else None.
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


# --- discovery --------------------------------------------------------------------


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


def find_scene_file(directory: Path) -> Path:
    """The mesh file of a scene directory.

    The first of :data:`SCENE_FILE_NAMES` present; else the one file named
    ``scene.*`` in a format :func:`load` reads; else the directory's only file in
    such a format, whatever its name (MTL libraries, glTF buffers, ``camera.json``
    and other files are not candidates).

    Raises:
        SceneError: no candidate, or several and none named ``scene.*`` (the message
            lists them).
    """
    for name in SCENE_FILE_NAMES:
        if (directory / name).is_file():
            return directory / name
    formats = readers()
    candidates = sorted(
        f for f in directory.iterdir() if f.suffix.lower() in formats and f.is_file()
    )
    named = [f for f in candidates if f.stem.lower() == "scene"]
    if len(named) == 1:
        return named[0]
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise SceneError(
            f"{directory}: directory holds no scene file (looked for "
            f"{', '.join(SCENE_FILE_NAMES)}, or a single file of a supported "
            f"format: {', '.join(sorted(formats))})"
        )
    raise SceneError(
        f"{directory}: directory holds {len(candidates)} mesh files "
        f"({', '.join(f.name for f in candidates)}) and none of "
        f"{', '.join(SCENE_FILE_NAMES)}: give the file to load, or name it "
        "scene.<suffix>"
    )


# --- loading ----------------------------------------------------------------------


def load(
    path_or_name,
    *,
    face_normals: str = "file",
    require_emitter: bool = False,
    camera=None,
    accel: str = "auto",
) -> LoadedScene:
    """Read a triangle scene: a built-in name, a scene directory or a mesh file.

    A ``str`` naming a built-in scene (:func:`builtin_scenes`, e.g. ``"cornell-box"``)
    loads it from the package data; anything else is a path.  A directory's mesh
    file is found by :func:`find_scene_file`; a file is read by its suffix
    (:data:`SUPPORTED_SUFFIXES` with their materials, other formats through
    trimesh).  The camera is ``camera`` where given, else the ``camera.json`` in the
    scene's folder (the directory, or the folder holding the file), else None.
    Formats and conventions: see the module docstring and :mod:`.loaders`.

    Args:
        path_or_name: built-in name, directory or file.
        face_normals: ``"file"`` orients triangles by the file's normals where present,
            ``"winding"`` by the vertex order only.
        require_emitter: raise when nothing emits.
        camera: a ``camera.json`` path (or a :class:`Camera`) that overrides the
            scene's own.
        accel: ``"auto"`` (a BVH from :data:`~mcrender.scenes.tables.BVH_FROM`
            primitives on), ``"bvh"`` or ``"dense"`` (every ray tests every
            primitive); see :func:`~mcrender.scenes.tables.acceleration_table`.

    Returns:
        :class:`LoadedScene`.

    Raises:
        SceneError: (one line naming the file) missing or unreadable file, too large
            a file or too many triangles, unsupported format, a directory without
            one clear scene file, malformed content, a reference outside the
            scene's folder, no triangles, NaN, infinite or too large coordinates,
            a material without albedo, albedo outside [0, 1], negative emission, no
            emitter where one is required, or a bad camera file.

    Warns:
        SceneWarning: degenerate triangles were dropped (file and count), or textures
            were ignored.
    """
    if face_normals not in _FACE_NORMALS:
        raise SceneError(
            f"face_normals must be one of {_FACE_NORMALS}, got {face_normals!r}"
        )
    if camera is not None and not isinstance(camera, Camera):
        camera = Camera.from_json(Path(camera).expanduser())
    notes: list[str] = []
    if isinstance(path_or_name, str) and path_or_name in builtin_scenes():
        with resources.as_file(_scenes_root() / path_or_name) as directory:
            result = _load_path(
                Path(directory), path_or_name, face_normals, require_emitter, notes,
                camera, accel,
            )  # fmt: skip
    else:
        path = Path(path_or_name).expanduser()
        try:
            found = path.exists()
        except OSError as err:  # a name too long for the file system, ...
            raise SceneError(f"{path}: cannot be read ({err.strerror})") from None
        if not found:
            hint = ""
            if (
                isinstance(path_or_name, str)
                and not path.suffix
                and "/" not in str(path_or_name)
            ):
                hint = f" (built-in scenes: {', '.join(builtin_scenes()) or 'none'})"
            raise SceneError(f"{path}: no such file or directory{hint}")
        result = _load_path(
            path, None, face_normals, require_emitter, notes, camera, accel
        )
    for note in notes:
        warnings.warn(note, SceneWarning, stacklevel=2)
    return result


def _load_path(
    path: Path,
    name: str | None,
    face_normals: str,
    require_emitter: bool,
    notes: list[str],
    camera: Camera | None,
    accel: str = "auto",
) -> LoadedScene:
    """:func:`load` of a path that exists (``name``: the built-in's, or None;
    ``camera``: the one given, or None to look for the scene's own)."""
    if path.is_dir():
        scene_file = find_scene_file(path)
        name = name or path.name
    else:
        scene_file = path
        name = name or path.stem
    camera_file = scene_file.parent / CAMERA_FILE_NAME
    if camera is None and camera_file.is_file():
        camera = Camera.from_json(camera_file)

    read = reader_for(scene_file)
    where = str(scene_file)
    # Hostile numbers overflow or turn NaN on their way (huge coordinates, zero
    # normals); validate() refuses what results, so numpy's warnings would only
    # repeat it as noise.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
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
        accel=accel,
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
