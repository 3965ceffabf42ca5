"""Triangle meshes from files (OBJ/MTL, PLY, glTF 2.0) to a :class:`TriangleScene`.

Host side only: numpy, no tracing.  :func:`load` reads a file, a scene directory or a
built-in scene (:func:`builtin_scenes`); :func:`from_arrays` builds every table of a
:class:`~mcrender.scenes.triangles.TriangleScene` from per-triangle arrays.

Materials are one-sided Lambertian: each triangle carries a linear-RGB diffuse albedo
(in [0, 1]) and an emitted radiance ``L_e`` (>= 0, constant over the triangle's front
side and over directions).  What each format contributes:

* **OBJ + MTL** -- ``Kd`` is the albedo (a material used by a face must have one),
  ``Ke`` the emitted radiance (default 0); ``usemtl`` applies to the faces that follow
  it, ``o``/``g`` name them.  Polygons are fan-triangulated ``(0, k, k+1)``; negative
  (relative) indices are supported.  Texture maps (``map_Kd``, ...) are ignored with a
  warning.  The MTL is parsed here: trimesh's OBJ loader drops ``Ke`` and the object
  names and regroups faces by material.
* **PLY** (ascii, binary little/big endian) -- albedo from the face colour
  (``red``/``green``/``blue``, or ``r``/``g``/``b``, ``diffuse_red``...), else the mean
  of the three vertex colours.  Integer colours are divided by their type's maximum
  (uchar: 255) and taken as *linear* reflectance (no sRGB decoding); float colours are
  used as they are.  **Emission convention:** optional float face properties
  ``emission_red``, ``emission_green``, ``emission_blue`` hold the emitted radiance;
  without them nothing emits.  Vertex normals ``nx``/``ny``/``nz`` orient faces (see
  ``face_normals``).  A PLY without colours is an error (the albedo is unknown).
  Parsed here too: trimesh's PLY loader reorders the triangles of mixed polygons,
  rejects binary files with them, and does not map face properties to triangles.
* **glTF 2.0** (``.gltf`` with external or embedded buffers, ``.glb``) -- the scene's
  node hierarchy is flattened to world space (a mirroring transform reverses the
  winding, as the spec says).  Albedo = ``baseColorFactor`` (RGB, spec default 1)
  times the triangle's mean ``COLOR_0``; emission = ``emissiveFactor`` times
  ``KHR_materials_emissive_strength.emissiveStrength`` where present.  Metallic,
  roughness, ``doubleSided`` and alpha are ignored (surfaces are one-sided
  Lambertian); textures are ignored with a warning.  A primitive with neither a
  material nor ``COLOR_0`` is an error.  Triangle modes 4, 5, 6 are read; points and
  lines are skipped.  Files that *require* an extension other than
  ``KHR_materials_emissive_strength`` / ``KHR_mesh_quantization`` (Draco, meshopt)
  and sparse accessors are not supported.  trimesh's glTF loader is not used because
  it rounds ``baseColorFactor`` to 8 bits and drops the emissive-strength extension.

Orientation (``face_normals``): the front side of a triangle is the one its vertices
wind counter-clockwise around, ``n = normalize((v1 - v0) x (v2 - v0))``.  With
``face_normals="file"`` (default), a triangle whose file normals (OBJ ``vn``, PLY
``nx..``, glTF ``NORMAL``; the mean of its three corners) point the other way has its
``v1`` and ``v2`` swapped, so the stored winding always agrees with ``normal``.  With
``"winding"`` the file's normals are ignored.

Degenerate triangles -- twice the area at most ``1e-7 * (longest edge)^2``, which
includes exactly zero, or an area that is zero in float32 -- are dropped by
:func:`load`, counted in ``LoadedScene.dropped_degenerate`` and reported with a
:class:`SceneWarning`.  :func:`from_arrays` rejects them instead.

Light selection (the rows of ``light_cdf``/``light_pmf``, in ``LIGHT_SELECTION``
order): ``"power"`` in proportion to the emitted power of a one-sided Lambertian
emitter, ``Phi = pi * A * L_e``, measured by the Rec. 709 luminance of ``L_e``
(weights 0.2126, 0.7152, 0.0722; the constant pi cancels); ``"uniform"`` 1/E per
emitting triangle; ``"area"`` in proportion to A.  Every CDF ends at exactly 1.0.
A scene with no emitter carries one dummy entry (``emitters = [0]``, ``light_cdf`` =
1, ``light_pmf`` = 0 everywhere), so its shapes stay valid and every emitter pdf is 0.
"""

from __future__ import annotations

import base64
import json
import math
import struct
import urllib.parse
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mcrender import types
from mcrender.scenes.base import SceneError
from mcrender.scenes.camera import Camera
from mcrender.scenes.triangles import LIGHT_SELECTION, TriangleScene

__all__ = [
    "LoadedScene",
    "SceneWarning",
    "load",
    "from_arrays",
    "builtin_scenes",
    "luminance",
    "LUMINANCE_WEIGHTS",
    "SUPPORTED_SUFFIXES",
    "SCENE_FILE_NAMES",
]

#: Rec. 709 / sRGB-primaries luminance weights of linear RGB.
LUMINANCE_WEIGHTS = types.LUMINANCE

#: File suffixes :func:`load` reads.
SUPPORTED_SUFFIXES = (".obj", ".ply", ".gltf", ".glb")

#: Files a scene directory is searched for, in this order.
SCENE_FILE_NAMES = (
    "scene.obj",
    "scene.ply",
    "scene.glb",
    "scene.gltf",
    "cornell_box.obj",
)

_FACE_NORMALS = ("file", "winding")
_DEGENERATE_REL = 1e-7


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


def luminance(rgb) -> np.ndarray:
    """Rec. 709 luminance ``0.2126 R + 0.7152 G + 0.0722 B`` of linear RGB [..., 3]."""
    return np.asarray(rgb, dtype=np.float64) @ np.asarray(LUMINANCE_WEIGHTS)


# --- the tables ------------------------------------------------------------------


@dataclass
class _Triangles:
    """Per-triangle host arrays, before validation."""

    vertices: np.ndarray  # [T, 3, 3] float64
    albedo: np.ndarray  # [T, 3]
    emission: np.ndarray  # [T, 3]
    normals: np.ndarray | None  # [T, 3] reference normal (zero: none), or None
    names: list[str] = field(default_factory=list)
    materials: list[str] = field(default_factory=list)


def _label(tris: _Triangles, t: int) -> str:
    parts = []
    if tris.names:
        parts.append(f"object {tris.names[t]!r}")
    if tris.materials:
        parts.append(f"material {tris.materials[t]!r}")
    return f"triangle {t}" + (f" ({', '.join(parts)})" if parts else "")


def _validate(tris: _Triangles, where: str) -> None:
    """Finite coordinates; albedo in [0, 1] and emission >= 0, finite."""
    if len(tris.vertices) == 0:
        raise SceneError(f"{where}: no triangles")
    bad = ~np.all(np.isfinite(tris.vertices), axis=(1, 2))
    if bad.any():
        t = int(np.flatnonzero(bad)[0])
        raise SceneError(
            f"{where}: NaN or infinite vertex coordinate in {int(bad.sum())} "
            f"triangle(s), first {_label(tris, t)}: {tris.vertices[t].tolist()}"
        )
    for what, values, upper in (
        ("albedo", tris.albedo, 1.0),
        ("emission", tris.emission, None),
    ):
        ok = np.isfinite(values) & (values >= 0.0)
        if upper is not None:
            ok &= values <= upper
        bad = ~np.all(ok, axis=1)
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            domain = "[0, 1]" if upper is not None else ">= 0 and finite"
            raise SceneError(
                f"{where}: {what} must be {domain} in every channel, "
                f"{_label(tris, t)} has {values[t].tolist()}"
            )


def _orient(vertices: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """Swap v1, v2 where the winding normal disagrees with the reference normal."""
    if normals is None:
        return vertices
    cross = np.cross(vertices[:, 1] - vertices[:, 0], vertices[:, 2] - vertices[:, 0])
    flip = np.einsum("ij,ij->i", cross, normals) < 0.0
    if not flip.any():
        return vertices
    out = vertices.copy()
    out[flip, 1] = vertices[flip, 2]
    out[flip, 2] = vertices[flip, 1]
    return out


def _degenerate(vertices: np.ndarray) -> np.ndarray:
    """bool [T]: twice the area <= 1e-7 (longest edge)^2, or zero area in float32."""
    e1 = vertices[:, 1] - vertices[:, 0]
    e2 = vertices[:, 2] - vertices[:, 0]
    e3 = vertices[:, 2] - vertices[:, 1]
    twice_area = np.linalg.norm(np.cross(e1, e2), axis=1)
    longest_sq = np.max(np.stack([np.sum(e * e, axis=1) for e in (e1, e2, e3)]), axis=0)
    return (twice_area <= _DEGENERATE_REL * longest_sq) | (
        np.float32(0.5 * twice_area) == 0.0
    )


def _normalize_rows(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0.0, v / np.where(n > 0.0, n, 1.0), 0.0)


def _tables(
    vertices: np.ndarray,
    albedo: np.ndarray,
    emission: np.ndarray,
    *,
    require_emitter: bool,
    where: str,
    pair_quads: bool = True,
) -> TriangleScene:
    """Every table of a TriangleScene from validated, oriented, non-degenerate input."""
    v0 = vertices[:, 0]
    e1 = vertices[:, 1] - v0
    e2 = vertices[:, 2] - v0
    cross = np.cross(e1, e2)
    twice_area = np.linalg.norm(cross, axis=1)
    normal = cross / twice_area[:, None]
    area = 0.5 * twice_area
    total_area = float(area.sum())
    area_cdf = np.cumsum(area) / total_area
    area_cdf[-1] = 1.0

    n_tri = len(vertices)
    emitters = np.flatnonzero(np.any(emission > 0.0, axis=1))
    light_pmf = np.zeros((len(LIGHT_SELECTION), n_tri))
    if emitters.size:
        area_e = area[emitters]
        weights = {
            # pi * A * luminance(L_e); the constant pi cancels in the normalisation.
            "power": area_e * luminance(emission[emitters]),
            "uniform": np.ones(emitters.size),
            "area": area_e,
        }
        for row, strategy in enumerate(LIGHT_SELECTION):
            w = weights[strategy]
            light_pmf[row, emitters] = w / w.sum()
        light_cdf = np.cumsum(light_pmf[:, emitters], axis=1)
        light_cdf /= light_cdf[:, -1:]
        light_cdf[:, -1] = 1.0
    else:
        if require_emitter:
            raise SceneError(
                f"{where}: no emitter (no triangle has emission > 0), but one is "
                "required"
            )
        emitters = np.zeros(1, dtype=np.int64)
        light_cdf = np.ones((len(LIGHT_SELECTION), 1))

    scale = max(1.0, float(np.abs(vertices).max()))
    rows, prim_tris, tri_prim = intersection_table(vertices, pair=pair_quads)
    f32 = jnp.float32
    return TriangleScene(
        v0=jnp.asarray(v0, f32),
        e1=jnp.asarray(e1, f32),
        e2=jnp.asarray(e2, f32),
        normal=jnp.asarray(normal, f32),
        albedo=jnp.asarray(albedo, f32),
        emission=jnp.asarray(emission, f32),
        area=jnp.asarray(area, f32),
        area_cdf=jnp.asarray(area_cdf, f32),
        emitters=jnp.asarray(emitters, jnp.int32),
        light_cdf=jnp.asarray(light_cdf, f32),
        light_pmf=jnp.asarray(light_pmf, f32),
        eps_offset=jnp.asarray(1e-4 * scale, f32),
        total_area=jnp.asarray(total_area, f32),
        rows=jnp.asarray(rows, f32),
        prim_tris=jnp.asarray(prim_tris, jnp.int32),
        tri_prim=jnp.asarray(tri_prim, jnp.int32),
    )


#: Two triangles sharing an edge form a parallelogram when their opposite corners r, s
#: and the edge's ends p, q satisfy |r + s - p - q| <= this times the scene scale.
PARALLELOGRAM_TOL = 1e-7


def _parallelogram_pairs(vertices: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Greedy pairs (t1, t2, c1, c2) of triangles that share an edge and together are a
    parallelogram; c1 is the corner of t1 opposite the edge, c2 the corner of t2."""
    scale = max(1.0, float(np.abs(vertices).max()))
    edges: dict[tuple, list[tuple[int, int]]] = {}
    keys = [[tuple(c) for c in tri] for tri in vertices.tolist()]
    for t, tri in enumerate(keys):
        for c in range(3):  # the edge opposite corner c
            a, b = tri[(c + 1) % 3], tri[(c + 2) % 3]
            edges.setdefault((min(a, b), max(a, b)), []).append((t, c))
    paired = np.zeros(len(vertices), bool)
    pairs = []
    for (a, b), sharing in edges.items():
        if len(sharing) != 2:
            continue
        (t1, c1), (t2, c2) = sharing
        if t1 == t2 or paired[t1] or paired[t2]:
            continue
        gap = vertices[t1, c1] + vertices[t2, c2] - np.asarray(a) - np.asarray(b)
        if np.abs(gap).max() <= PARALLELOGRAM_TOL * scale:
            paired[[t1, t2]] = True
            pairs.append((t1, t2, c1, c2))
    return pairs


def intersection_table(vertices, pair: bool = True):
    """The primitives that rays are tested against, as rows for ``triangles._test``.

    Two triangles that share an edge and form a parallelogram are tested as *one*
    parallelogram (half the tests for meshes of quads, such as the Cornell box: every
    one of its 36 triangles pairs up); the others as triangles.  Each primitive is an
    origin p and edges a, b, hit where p + b1 a + b2 b with b1, b2 >= 0 and
    max(b1, b2) + s min(b1, b2) <= 1: s = 1 for a triangle (b1 + b2 <= 1), s = 0 for a
    parallelogram.  Computed in float64 on the host (the Havel–Herout rows of
    ``triangles``), then stored in float32.

    Args:
        vertices: [T, 3, 3] oriented triangles.
        pair: False tests every triangle on its own (the baseline of the benchmark).

    Returns:
        ``rows`` [13, P] (p, n0 = a x b, n1 = (b x n0)/|n0|², n2 = (n0 x a)/|n0|², s),
        ``prim_tris`` int32 [2, P] (the triangle hit where b1 >= b2, and where b2 > b1),
        ``tri_prim`` int32 [T] (the primitive each triangle belongs to).
    """
    v = np.asarray(vertices, np.float64)
    n_tri = len(v)
    pairs = _parallelogram_pairs(v) if pair else []
    in_pair = np.zeros(n_tri, bool)
    origin, edge_a, edge_b, shape, tris = [], [], [], [], []
    for t1, t2, c1, c2 in pairs:
        # the shared edge runs p -> q; t1 = (p, r, q) holds b1 >= b2, t2 = (p, q, s)
        p = v[t1, (c1 + 1) % 3]
        origin.append(p)
        edge_a.append(v[t1, c1] - p)
        edge_b.append(v[t2, c2] - p)
        shape.append(0.0)
        tris.append((t1, t2))
        in_pair[[t1, t2]] = True
    for t in np.flatnonzero(~in_pair):
        origin.append(v[t, 0])
        edge_a.append(v[t, 1] - v[t, 0])
        edge_b.append(v[t, 2] - v[t, 0])
        shape.append(1.0)
        tris.append((t, t))
    o, a, b = np.array(origin), np.array(edge_a), np.array(edge_b)
    n0 = np.cross(a, b)
    inv = 1.0 / np.sum(n0 * n0, axis=1, keepdims=True)
    n1 = np.cross(b, n0) * inv
    n2 = np.cross(n0, a) * inv
    rows = np.concatenate([o.T, n0.T, n1.T, n2.T, np.array(shape)[None]], axis=0)
    prim_tris = np.array(tris, np.int64).T
    tri_prim = np.empty(n_tri, np.int64)
    for i, (t1, t2) in enumerate(tris):
        tri_prim[[t1, t2]] = i
    return rows, prim_tris, tri_prim


def _rgb_rows(value, n: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(
            f"from_arrays: {name} must be numbers, got {value!r}"
        ) from None
    if arr.shape == (3,):
        arr = np.broadcast_to(arr, (n, 3))
    if arr.shape != (n, 3):
        raise SceneError(
            f"from_arrays: {name} must have shape [T, 3] or [3] with T = {n}, "
            f"got {arr.shape}"
        )
    return np.array(arr)


def from_arrays(
    vertices,
    albedo,
    emission,
    normals=None,
    *,
    require_emitter: bool = False,
    pair_quads: bool = True,
) -> TriangleScene:
    """A :class:`TriangleScene` from world-space triangles and their materials.

    Builds e1/e2, the unit front normals, areas, the area CDF, the emitter list and
    the light-selection pmfs/CDFs of every strategy (see the module docstring), the
    ray offset ``eps_offset = 1e-4 * max(1, max |coordinate|)`` and the total area.

    Args:
        vertices: [T, 3, 3] corners of each triangle.
        albedo: [T, 3] (or [3] for all) linear-RGB diffuse reflectance in [0, 1].
        emission: [T, 3] (or [3]) emitted radiance L_e >= 0 of the front side; a
            triangle with any channel > 0 is an emitter.
        normals: optional [T, 3] (per triangle) or [T, 3, 3] (per corner, averaged)
            normals: a triangle whose winding normal points away from them is
            re-wound (v1 and v2 swapped).  Without them the winding decides.
        require_emitter: raise when no triangle emits (otherwise one dummy light
            entry with zero probability is stored).
        pair_quads: test pairs of triangles that form a parallelogram as one
            primitive (:func:`intersection_table`); False: every triangle alone.

    Returns:
        The scene; float32 arrays, ``emitters`` int32.

    Raises:
        SceneError: wrong shapes, no triangles, non-finite coordinates, albedo outside
            [0, 1] or negative emission, degenerate (zero-area) triangles, or no
            emitter where one is required.
    """
    where = "from_arrays"
    try:
        v = np.array(vertices, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: vertices must be numbers") from None
    if v.ndim != 3 or v.shape[1:] != (3, 3):
        raise SceneError(f"{where}: vertices must have shape [T, 3, 3], got {v.shape}")
    n = len(v)
    ref = None
    if normals is not None:
        ref = np.asarray(normals, dtype=np.float64)
        if ref.shape == (n, 3, 3):
            ref = _normalize_rows(ref).sum(axis=1)
        if ref.shape != (n, 3):
            raise SceneError(
                f"{where}: normals must have shape [T, 3] or [T, 3, 3] with T = {n}, "
                f"got {ref.shape}"
            )
        ref = np.where(np.isfinite(ref), ref, 0.0)
    tris = _Triangles(
        v, _rgb_rows(albedo, n, "albedo"), _rgb_rows(emission, n, "emission"), ref
    )
    _validate(tris, where)
    bad = _degenerate(tris.vertices)
    if bad.any():
        raise SceneError(
            f"{where}: {int(bad.sum())} degenerate (zero-area) triangle(s), first "
            f"index {int(np.flatnonzero(bad)[0])}; drop them before building"
        )
    return _tables(
        _orient(tris.vertices, ref),
        tris.albedo,
        tris.emission,
        require_emitter=require_emitter,
        where=where,
        pair_quads=pair_quads,
    )


# --- loading ----------------------------------------------------------------------


def _scenes_root():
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

    suffix = scene_file.suffix.lower()
    readers = {".obj": _read_obj, ".ply": _read_ply, ".gltf": _read_gltf}
    readers[".glb"] = _read_gltf  # the same reader: it tells GLB by its magic
    for other in _trimesh_suffixes():
        readers.setdefault(other, _read_trimesh)
    if suffix not in readers:
        raise SceneError(
            f"{scene_file}: unsupported format {suffix or '(no suffix)'!r}; "
            f"supported: {', '.join(SUPPORTED_SUFFIXES)} (materials), and through "
            f"trimesh {', '.join(sorted(_trimesh_suffixes()))}"
        )
    where = str(scene_file)
    tris = readers[suffix](scene_file, notes)
    _validate(tris, where)

    ref = tris.normals if face_normals == "file" else None
    vertices = _orient(tris.vertices, ref)
    bad = _degenerate(vertices)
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
    scene = _tables(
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


def _trimesh_suffixes() -> tuple[str, ...]:
    """Other mesh formats trimesh reads (STL, OFF, 3MF, ...): geometry and colours."""
    import trimesh

    own = {s.lstrip(".") for s in SUPPORTED_SUFFIXES}
    return tuple(f".{f}" for f in trimesh.available_formats() if f not in own)


def _read_trimesh(path: Path, notes: list[str]) -> _Triangles:
    """Geometry through trimesh; albedo from its per-face or per-vertex colours.

    These formats carry no emitted radiance (nothing emits) and often no colour: a
    mesh without colours is an error, since its albedo is unknown.
    """
    import trimesh

    _read_bytes(path)  # the file's own errors (missing, unreadable) first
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
    return _Triangles(
        vertices=vertices,
        albedo=colours,
        emission=np.zeros_like(colours),
        normals=None,
        names=[path.stem] * len(faces),
        materials=["colour"] * len(faces),
    )


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a directory, not a file") from None
    except OSError as err:
        raise SceneError(f"{path}: cannot read ({err.strerror or err})") from None


def _read_text(path: Path) -> str:
    data = _read_bytes(path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _floats(tokens, where: str, what: str, count: int) -> list[float]:
    if len(tokens) < count:
        raise SceneError(f"{where}: {what} needs {count} numbers, got {tokens}")
    try:
        return [float(t) for t in tokens[:count]]
    except ValueError:
        raise SceneError(f"{where}: {what} must be numbers, got {tokens}") from None


# --- OBJ / MTL ----------------------------------------------------------------------


def _logical_lines(text: str):
    """(line number, tokens) of each non-empty line; comments and ``\\`` joins."""
    pending = ""
    start = 0
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].rstrip()
        if not pending:
            start = number
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line = pending + line
        pending = ""
        tokens = line.split()
        if tokens:
            yield start, tokens


@dataclass
class _Material:
    name: str
    source: Path
    line: int
    kd: list[str] | None = None
    ke: list[str] | None = None
    textures: list[str] = field(default_factory=list)


def _read_mtl(path: Path, into: dict[str, _Material]) -> None:
    current = None
    for number, tokens in _logical_lines(_read_text(path)):
        key = tokens[0]
        if key == "newmtl":
            name = " ".join(tokens[1:])
            current = _Material(name, path, number)
            into.setdefault(name, current)
        elif current is None:
            continue
        elif key == "Kd":
            current.kd = tokens[1:]
        elif key == "Ke":
            current.ke = tokens[1:]
        elif key in ("map_Kd", "map_Ke"):
            current.textures.append(key)


def _mtl_rgb(material: _Material, key: str, tokens: list[str]) -> np.ndarray:
    where = f"{material.source}: material {material.name!r}"
    if tokens and tokens[0] in ("spectral", "xyz"):
        raise SceneError(f"{where}: '{key} {tokens[0]}' is not supported (use RGB)")
    if len(tokens) == 1:
        tokens = tokens * 3  # "Kd r" means grey r (MTL spec)
    values = np.array(_floats(tokens, where, key, 3))
    if not np.all(np.isfinite(values)):
        raise SceneError(f"{where}: {key} must be finite, got {tokens}")
    return values


def _material_values(material: _Material, notes: list[str]):
    where = f"{material.source}: material {material.name!r}"
    if material.kd is None:
        raise SceneError(f"{where} has no Kd (diffuse albedo)")
    kd = _mtl_rgb(material, "Kd", material.kd)
    if np.any(kd < 0.0) or np.any(kd > 1.0):
        raise SceneError(f"{where}: Kd {kd.tolist()} must lie in [0, 1] per channel")
    ke = np.zeros(3) if material.ke is None else _mtl_rgb(material, "Ke", material.ke)
    if np.any(ke < 0.0):
        raise SceneError(f"{where}: Ke {ke.tolist()} must be >= 0 per channel")
    if material.textures:
        notes.append(
            f"{where}: texture maps ({', '.join(material.textures)}) ignored, "
            "using the constant Kd/Ke"
        )
    return kd, ke


def _obj_index(token: str, count: int, where: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise SceneError(f"{where}: bad index {token!r}") from None
    if i > 0:
        return i - 1
    if i < 0 and count + i >= 0:
        return count + i
    raise SceneError(f"{where}: index {i} is out of range")


def _read_obj(path: Path, notes: list[str]) -> _Triangles:
    positions: list[list[float]] = []
    normals: list[list[float]] = []
    corners: list[tuple[int, int, int]] = []
    corner_normals: list[tuple[int, int, int]] = []
    tri_line: list[int] = []
    tri_group: list[str] = []
    tri_material: list[str | None] = []
    libraries: list[tuple[int, str]] = []
    group = path.stem
    material: str | None = None

    for number, tokens in _logical_lines(_read_text(path)):
        key = tokens[0]
        where = f"{path}: line {number}"
        if key == "v":
            xyz = _floats(tokens[1:], where, "vertex 'v'", 3)
            if not all(math.isfinite(c) for c in xyz):
                raise SceneError(f"{where}: NaN or infinite vertex coordinate {xyz}")
            positions.append(xyz)
        elif key == "vn":
            normals.append(_floats(tokens[1:], where, "normal 'vn'", 3))
        elif key in ("f", "fo"):
            if len(tokens) < 4:
                raise SceneError(f"{where}: a face needs at least 3 vertices")
            vs, ns = [], []
            for corner in tokens[1:]:
                parts = corner.split("/")
                vs.append(_obj_index(parts[0], len(positions), where))
                has_n = len(parts) > 2 and parts[2] != ""
                ns.append(_obj_index(parts[2], len(normals), where) if has_n else -1)
            for k in range(1, len(vs) - 1):
                corners.append((vs[0], vs[k], vs[k + 1]))
                corner_normals.append((ns[0], ns[k], ns[k + 1]))
                tri_line.append(number)
                tri_group.append(group)
                tri_material.append(material)
        elif key in ("o", "g"):
            group = " ".join(tokens[1:]) or "default"
        elif key == "usemtl":
            material = " ".join(tokens[1:])
        elif key == "mtllib":
            libraries.append((number, " ".join(tokens[1:])))

    if not corners:
        raise SceneError(f"{path}: no triangles (no 'f' faces)")
    idx = np.asarray(corners, dtype=np.int64)
    nidx = np.asarray(corner_normals, dtype=np.int64)
    for what, array, count in (
        ("vertex", idx, len(positions)),
        ("normal", nidx, len(normals)),
    ):
        out = np.any(array >= count, axis=1)
        if out.any():
            t = int(np.flatnonzero(out)[0])
            raise SceneError(
                f"{path}: line {tri_line[t]}: face refers to {what} "
                f"{int(array[t].max()) + 1}, but only {count} are defined"
            )

    # --- materials ---
    library: dict[str, _Material] = {}
    lib_files: list[Path] = []
    for number, spec in libraries:
        candidate = path.parent / spec
        files = (
            [candidate]
            if candidate.is_file()
            else [path.parent / s for s in spec.split()]
        )
        for f in files:
            if not f.is_file():
                raise SceneError(
                    f"{path}: line {number}: material library {f} not found"
                )
            lib_files.append(f)
            _read_mtl(f, library)
    values: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    n_tri = len(corners)
    albedo = np.empty((n_tri, 3))
    emission = np.empty((n_tri, 3))
    for t, name in enumerate(tri_material):
        if name is None:
            raise SceneError(
                f"{path}: line {tri_line[t]}: face has no material (no 'usemtl' "
                "before it), so its albedo (Kd) is unknown"
            )
        if name not in values:
            if name not in library:
                libs = ", ".join(str(f) for f in lib_files) or "no mtllib"
                raise SceneError(
                    f"{path}: line {tri_line[t]}: material {name!r} is not defined "
                    f"({libs})"
                )
            values[name] = _material_values(library[name], notes)
        albedo[t], emission[t] = values[name]

    p = np.asarray(positions, dtype=np.float64)
    ref = None
    if normals and np.any(nidx >= 0):
        nrm = _normalize_rows(np.asarray(normals, dtype=np.float64))
        per_corner = np.where((nidx >= 0)[..., None], nrm[np.maximum(nidx, 0)], 0.0)
        # A triangle with a corner missing its normal keeps its winding.
        ref = np.where(np.all(nidx >= 0, axis=1)[:, None], per_corner.sum(axis=1), 0.0)
    return _Triangles(
        vertices=p[idx],
        albedo=albedo,
        emission=emission,
        normals=ref,
        names=tri_group,
        materials=[str(m) for m in tri_material],
    )


# --- PLY -------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip

_COLOUR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)
_PLY_EMISSION = ("emission_red", "emission_green", "emission_blue")


@dataclass
class _PlyProperty:
    name: str
    dtype: np.dtype
    count_dtype: np.dtype | None = None  # list property


def _ply_header(data: bytes, path: Path):
    if not data.startswith(b"ply"):
        raise SceneError(f"{path}: not a PLY file (it does not start with 'ply')")
    end = data.find(b"end_header")
    if end < 0:
        raise SceneError(f"{path}: PLY header has no 'end_header'")
    body = data.find(b"\n", end) + 1 or len(data)
    fmt = None
    elements: list[tuple[str, int, list[_PlyProperty]]] = []
    lines = data[:end].decode("ascii", errors="replace").splitlines()[1:]
    for line in lines:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        try:
            if tokens[0] == "format":
                fmt = tokens[1]
            elif tokens[0] == "element":
                elements.append((tokens[1], int(tokens[2]), []))
            elif tokens[0] == "property" and tokens[1] == "list":
                elements[-1][2].append(
                    _PlyProperty(
                        tokens[4],
                        np.dtype(_PLY_TYPES[tokens[3]]),
                        np.dtype(_PLY_TYPES[tokens[2]]),
                    )
                )
            elif tokens[0] == "property":
                elements[-1][2].append(
                    _PlyProperty(tokens[2], np.dtype(_PLY_TYPES[tokens[1]]))
                )
            else:
                raise ValueError
        except (IndexError, KeyError, ValueError):
            raise SceneError(f"{path}: bad PLY header line {line!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise SceneError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, body


def _ply_ascii(text: bytes, elements, path: Path) -> dict[str, dict]:
    tokens = text.split()
    pos = 0
    out: dict[str, dict] = {}
    try:
        for name, count, props in elements:
            columns: dict[str, list] = {p.name: [] for p in props}
            if all(p.count_dtype is None for p in props):
                n = len(props)
                block = tokens[pos : pos + n * count]
                if len(block) < n * count:
                    raise IndexError
                arr = np.array(block).astype(np.float64).reshape(count, n)
                pos += n * count
                out[name] = {p.name: arr[:, k] for k, p in enumerate(props)}
                continue
            for _ in range(count):
                for p in props:
                    if p.count_dtype is None:
                        columns[p.name].append(float(tokens[pos]))
                        pos += 1
                    else:
                        m = int(tokens[pos])
                        items = tokens[pos + 1 : pos + 1 + m]
                        if len(items) < m:
                            raise IndexError
                        columns[p.name].append(np.array(items).astype(np.float64))
                        pos += 1 + m
            out[name] = {
                p.name: (
                    np.asarray(columns[p.name])
                    if p.count_dtype is None
                    else columns[p.name]
                )
                for p in props
            }
    except (IndexError, ValueError):
        raise SceneError(f"{path}: PLY data ends early or is not numeric") from None
    return out


def _ply_binary(data: bytes, offset: int, elements, endian: str, path: Path):
    out: dict[str, dict] = {}

    def short():
        return SceneError(f"{path}: PLY data ends early (truncated file?)")

    for name, count, props in elements:
        # Fast path: every list of the element has the length it has in row 0.
        fields, probe = [], offset
        try:
            for p in props:
                if p.count_dtype is None:
                    fields.append((p.name, p.dtype.newbyteorder(endian)))
                    probe += p.dtype.itemsize
                else:
                    cdt = p.count_dtype.newbyteorder(endian)
                    m = int(np.frombuffer(data, cdt, 1, probe)[0]) if count else 0
                    fields.append(("__n_" + p.name, cdt))
                    fields.append((p.name, p.dtype.newbyteorder(endian), (m,)))
                    probe += cdt.itemsize + m * p.dtype.itemsize
        except ValueError:
            raise short() from None
        row = np.dtype(fields)
        # The first row whose list lengths differ has its counts read at the right
        # place, so a mismatch is always detected.
        uniform = offset + row.itemsize * count <= len(data)
        if uniform:
            table = np.frombuffer(data, row, count, offset)
            uniform = all(
                np.all(table["__n_" + p.name] == table[p.name].shape[1])
                for p in props
                if p.count_dtype is not None
            )
        if uniform:
            out[name] = {p.name: table[p.name] for p in props}
            offset += row.itemsize * count
            continue
        # Slow path: lists of varying length, row by row.
        columns: dict[str, list] = {p.name: [] for p in props}
        try:
            for _ in range(count):
                for p in props:
                    if p.count_dtype is None:
                        dt = p.dtype.newbyteorder(endian)
                        columns[p.name].append(np.frombuffer(data, dt, 1, offset)[0])
                        offset += dt.itemsize
                    else:
                        cdt = p.count_dtype.newbyteorder(endian)
                        m = int(np.frombuffer(data, cdt, 1, offset)[0])
                        offset += cdt.itemsize
                        dt = p.dtype.newbyteorder(endian)
                        columns[p.name].append(np.frombuffer(data, dt, m, offset))
                        offset += m * dt.itemsize
        except ValueError:
            raise short() from None
        out[name] = {
            p.name: (
                np.asarray(columns[p.name])
                if p.count_dtype is None
                else columns[p.name]
            )
            for p in props
        }
    return out


def _ply_colour(columns: dict, props: list[_PlyProperty], path: Path, element: str):
    """[N, 3] linear colour from the first colour triple present, or None."""
    types = {p.name: p.dtype for p in props}
    for names in _COLOUR_NAMES:
        if all(n in columns for n in names):
            rgb = np.stack([np.asarray(columns[n], np.float64) for n in names], -1)
            dt = types[names[0]]
            if dt.kind == "u":
                rgb = rgb / float(np.iinfo(dt).max)
            elif dt.kind == "i":
                raise SceneError(
                    f"{path}: {element} colours of signed type {dt} are not supported"
                )
            return rgb
    return None


def _read_ply(path: Path, notes: list[str]) -> _Triangles:
    del notes
    data = _read_bytes(path)
    fmt, elements, body = _ply_header(data, path)
    if fmt == "ascii":
        parsed = _ply_ascii(data[body:], elements, path)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        parsed = _ply_binary(data, body, elements, endian, path)
    props = {name: p for name, _, p in elements}
    vertex = parsed.get("vertex")
    face = parsed.get("face")
    if vertex is None or not all(k in vertex for k in "xyz"):
        raise SceneError(f"{path}: PLY has no vertex element with x, y, z")
    positions = np.stack([np.asarray(vertex[k], np.float64) for k in "xyz"], -1)
    key = next(
        (k for k in ("vertex_indices", "vertex_index") if face and k in face), None
    )
    if face is None or key is None or len(face[key]) == 0:
        raise SceneError(f"{path}: no triangles (no faces with vertex_indices)")

    # Fan-triangulate: (0, k, k+1) of each polygon, in file order.
    lists = face[key]
    if isinstance(lists, np.ndarray) and lists.ndim == 2:
        m = lists.shape[1]
        if m < 3:
            raise SceneError(f"{path}: faces need at least 3 vertices, got {m}")
        lists = lists.astype(np.int64)
        tri = np.stack(
            [
                np.stack([lists[:, 0], lists[:, k], lists[:, k + 1]], -1)
                for k in range(1, m - 1)
            ],
            axis=1,
        ).reshape(-1, 3)
        face_of = np.repeat(np.arange(len(lists)), m - 2)
    else:
        rows, owners = [], []
        for f, poly in enumerate(lists):
            poly = np.asarray(poly).astype(np.int64)
            if len(poly) < 3:
                raise SceneError(f"{path}: face {f} has fewer than 3 vertices")
            for k in range(1, len(poly) - 1):
                rows.append((poly[0], poly[k], poly[k + 1]))
                owners.append(f)
        tri = np.asarray(rows, dtype=np.int64)
        face_of = np.asarray(owners, dtype=np.int64)
    if tri.min() < 0 or tri.max() >= len(positions):
        f = int(
            face_of[np.flatnonzero(np.any((tri < 0) | (tri >= len(positions)), 1))[0]]
        )
        raise SceneError(
            f"{path}: face {f} refers to a vertex outside 0..{len(positions) - 1}"
        )

    face_rgb = _ply_colour(face, props["face"], path, "face")
    vertex_rgb = _ply_colour(vertex, props["vertex"], path, "vertex")
    if face_rgb is not None:
        albedo = face_rgb[face_of]
        material = "face colour"
    elif vertex_rgb is not None:
        albedo = vertex_rgb[tri].mean(axis=1)
        material = "vertex colour"
    else:
        raise SceneError(
            f"{path}: no albedo: the PLY has no face or vertex colours "
            "(red, green, blue)"
        )
    present = [n for n in _PLY_EMISSION if n in face]
    if present and len(present) != 3:
        raise SceneError(
            f"{path}: face emission needs all of {', '.join(_PLY_EMISSION)}, "
            f"found only {', '.join(present)}"
        )
    if present:
        emission = np.stack(
            [np.asarray(face[n], np.float64) for n in _PLY_EMISSION], -1
        )
        emission = emission[face_of]
    else:
        emission = np.zeros_like(albedo)

    ref = None
    if all(k in vertex for k in ("nx", "ny", "nz")):
        vn = np.stack(
            [np.asarray(vertex[k], np.float64) for k in ("nx", "ny", "nz")], -1
        )
        ref = _normalize_rows(vn)[tri].sum(axis=1)
        ref = np.where(np.isfinite(ref), ref, 0.0)
    return _Triangles(
        vertices=positions[tri],
        albedo=albedo,
        emission=emission,
        normals=ref,
        names=[path.stem] * len(tri),
        materials=[material] * len(tri),
    )


# --- glTF 2.0 ------------------------------------------------------------------------

_GL_COMPONENTS = {
    5120: "i1",
    5121: "u1",
    5122: "i2",
    5123: "u2",
    5125: "u4",
    5126: "f4",
}
_GL_WIDTH = {
    "SCALAR": 1,
    "VEC2": 2,
    "VEC3": 3,
    "VEC4": 4,
    "MAT2": 4,
    "MAT3": 9,
    "MAT4": 16,
}
_GLTF_SUPPORTED_REQUIRED = {"KHR_materials_emissive_strength", "KHR_mesh_quantization"}
_GLB_MAGIC = b"glTF"
_GLB_JSON = 0x4E4F534A
_GLB_BIN = 0x004E4942


def _gltf_document(path: Path) -> tuple[dict, bytes | None]:
    data = _read_bytes(path)
    binary = None
    if data[:4] == _GLB_MAGIC:
        if len(data) < 20:
            raise SceneError(f"{path}: GLB file is truncated")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise SceneError(f"{path}: GLB version {version} is not supported (need 2)")
        offset, text = 12, None
        while offset + 8 <= min(length, len(data)):
            size, kind = struct.unpack_from("<II", data, offset)
            chunk = data[offset + 8 : offset + 8 + size]
            if len(chunk) < size:
                raise SceneError(f"{path}: GLB chunk is truncated")
            if kind == _GLB_JSON and text is None:
                text = chunk
            elif kind == _GLB_BIN and binary is None:
                binary = chunk
            offset += 8 + size
        if text is None:
            raise SceneError(f"{path}: GLB file has no JSON chunk")
    elif path.suffix.lower() == ".glb":
        raise SceneError(f"{path}: not a GLB file (no 'glTF' magic)")
    else:
        text = data
    try:
        doc = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SceneError(f"{path}: invalid glTF JSON ({err})") from None
    if not isinstance(doc, dict):
        raise SceneError(f"{path}: invalid glTF JSON (not an object)")
    version = str(doc.get("asset", {}).get("version", ""))
    if not version.startswith("2"):
        raise SceneError(
            f"{path}: glTF version {version!r} is not supported (need 2.x)"
        )
    missing = set(doc.get("extensionsRequired", [])) - _GLTF_SUPPORTED_REQUIRED
    if missing:
        raise SceneError(
            f"{path}: requires glTF extension(s) {', '.join(sorted(missing))}, "
            "which are not supported"
        )
    return doc, binary


def _gltf_buffers(doc: dict, binary: bytes | None, path: Path) -> list[bytes]:
    buffers = []
    for i, buf in enumerate(doc.get("buffers", [])):
        uri = buf.get("uri")
        if uri is None:
            if binary is None:
                raise SceneError(
                    f"{path}: buffer {i} has no uri and there is no GLB BIN"
                )
            data = binary
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1])
            except (IndexError, ValueError):
                raise SceneError(f"{path}: buffer {i} has a bad data URI") from None
        else:
            target = path.parent / urllib.parse.unquote(uri)
            try:
                data = target.read_bytes()
            except OSError:
                raise SceneError(
                    f"{path}: buffer {i} file {target} is missing or unreadable"
                ) from None
        if len(data) < buf.get("byteLength", 0):
            raise SceneError(f"{path}: buffer {i} is shorter than its byteLength")
        buffers.append(data)
    return buffers


def _gltf_accessor(
    doc: dict, buffers: list[bytes], index: int, path: Path
) -> np.ndarray:
    """[count, width] accessor values: float64 for float/normalized, int64 else."""
    where = f"{path}: accessor {index}"
    try:
        acc = doc["accessors"][index]
        dtype = np.dtype("<" + _GL_COMPONENTS[acc["componentType"]])
        width = _GL_WIDTH[acc["type"]]
        count = int(acc["count"])
    except (KeyError, IndexError, TypeError):
        raise SceneError(f"{where} is missing or malformed") from None
    if "sparse" in acc:
        raise SceneError(f"{where}: sparse accessors are not supported")
    if "bufferView" not in acc:
        values = np.zeros((count, width), dtype)
    else:
        try:
            view = doc["bufferViews"][acc["bufferView"]]
            data = buffers[view["buffer"]]
        except (KeyError, IndexError, TypeError):
            raise SceneError(f"{where}: bad bufferView") from None
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        element = dtype.itemsize * width
        stride = view.get("byteStride") or element
        end = view.get("byteOffset", 0) + view.get("byteLength", 0)
        if count and (start + stride * (count - 1) + element > min(end, len(data))):
            raise SceneError(f"{where} reaches past the end of its bufferView")
        values = np.ndarray(
            (count, width), dtype, buffer=data, offset=start,
            strides=(stride, dtype.itemsize),
        ).copy()  # fmt: skip
    if dtype.kind == "f":
        return values.astype(np.float64)
    if acc.get("normalized", False):
        scale = float(np.iinfo(dtype).max)
        return np.maximum(values.astype(np.float64) / scale, -1.0)
    return values.astype(np.int64)


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    q = np.asarray(node.get("rotation", [0, 0, 0, 1]), dtype=np.float64)
    q = q / (np.linalg.norm(q) or 1.0)
    m[:3, :3] = _quat_matrix(q) * np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def _gltf_triangle_indices(mode: int, idx: np.ndarray) -> np.ndarray:
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    k = np.arange(max(len(idx) - 2, 0))
    if mode == 5:  # strip: every other triangle reversed, to keep the winding
        even = k % 2 == 0
        a = idx[k]
        b = np.where(even, idx[k + 1], idx[k + 2])
        c = np.where(even, idx[k + 2], idx[k + 1])
        return np.stack([a, b, c], -1)
    return np.stack([np.full_like(k, idx[0]), idx[k + 1], idx[k + 2]], -1)  # fan


def _read_gltf(path: Path, notes: list[str]) -> _Triangles:
    try:
        return _read_gltf_document(path, notes)
    except (KeyError, IndexError, TypeError, AttributeError) as err:
        raise SceneError(
            f"{path}: malformed glTF ({type(err).__name__}: {err})"
        ) from None


def _read_gltf_document(path: Path, notes: list[str]) -> _Triangles:
    doc, binary = _gltf_document(path)
    buffers = _gltf_buffers(doc, binary, path)
    nodes = doc.get("nodes", [])
    meshes = doc.get("meshes", [])
    materials = doc.get("materials", [])

    # --- scene graph -> (mesh, world matrix, name) ---
    scenes = doc.get("scenes", [])
    if scenes:
        roots = scenes[doc.get("scene", 0)].get("nodes", [])
    else:
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    instances = []
    stack = [(r, np.eye(4), 0) for r in reversed(roots)]
    while stack:
        i, parent, depth = stack.pop()
        if depth > len(nodes):
            raise SceneError(f"{path}: the node hierarchy has a cycle")
        node = nodes[i]
        world = parent @ _node_matrix(node)
        if "mesh" in node:
            mesh_name = meshes[node["mesh"]].get("name")
            instances.append(
                (node["mesh"], world, node.get("name") or mesh_name or f"node{i}")
            )
        stack.extend((c, world, depth + 1) for c in reversed(node.get("children", [])))
    if not nodes and meshes:
        instances = [
            (m, np.eye(4), meshes[m].get("name") or f"mesh{m}")
            for m in range(len(meshes))
        ]

    # --- materials ---
    def material_values(index: int):
        mat = materials[index]
        name = mat.get("name") or f"material{index}"
        where = f"{path}: material {name!r}"
        pbr = mat.get("pbrMetallicRoughness", {})
        base_rgba = pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])  # spec default
        base = np.asarray(base_rgba, np.float64)[:3]
        emissive = np.asarray(mat.get("emissiveFactor", [0.0, 0.0, 0.0]), np.float64)
        strength = (
            mat.get("extensions", {})
            .get("KHR_materials_emissive_strength", {})
            .get("emissiveStrength", 1.0)
        )
        emissive = emissive * float(strength)
        if base.shape != (3,) or not np.all(np.isfinite(base)):
            raise SceneError(f"{where}: bad baseColorFactor {base.tolist()}")
        if np.any(base < 0.0) or np.any(base > 1.0):
            raise SceneError(
                f"{where}: baseColorFactor {base.tolist()} must lie in [0, 1]"
            )
        if (
            emissive.shape != (3,)
            or not np.all(np.isfinite(emissive))
            or np.any(emissive < 0)
        ):
            raise SceneError(
                f"{where}: emission {emissive.tolist()} must be >= 0 and finite"
            )
        textures = [k for k in ("baseColorTexture",) if k in pbr]
        textures += [k for k in ("emissiveTexture",) if k in mat]
        if textures:
            notes.append(f"{where}: {', '.join(textures)} ignored, using the factors")
        return name, base, emissive

    cache: dict[int, tuple] = {}
    vertex_blocks, albedo_blocks, emission_blocks, normal_blocks = [], [], [], []
    names: list[str] = []
    mat_names: list[str] = []
    skipped_modes = set()
    for mesh_index, world, inst_name in instances:
        linear = world[:3, :3]
        mirror = np.linalg.det(linear) < 0.0
        try:
            normal_matrix = np.linalg.inv(linear).T
        except np.linalg.LinAlgError:
            normal_matrix = np.zeros((3, 3))
        for p_index, prim in enumerate(meshes[mesh_index].get("primitives", [])):
            mode = prim.get("mode", 4)
            if mode not in (4, 5, 6):
                skipped_modes.add(mode)
                continue
            attributes = prim.get("attributes", {})
            if "POSITION" not in attributes:
                raise SceneError(
                    f"{path}: mesh {mesh_index} primitive {p_index} has no POSITION"
                )
            pos = _gltf_accessor(doc, buffers, attributes["POSITION"], path)[:, :3]
            if "indices" in prim:
                idx = _gltf_accessor(doc, buffers, prim["indices"], path)[:, 0]
            else:
                idx = np.arange(len(pos))
            tri = _gltf_triangle_indices(mode, idx.astype(np.int64))
            if len(tri) == 0:
                continue
            if tri.min() < 0 or tri.max() >= len(pos):
                raise SceneError(
                    f"{path}: mesh {mesh_index} primitive {p_index}: an index is out "
                    f"of range 0..{len(pos) - 1}"
                )
            if mirror:
                tri = tri[:, [0, 2, 1]]
            world_pos = pos @ linear.T + world[:3, 3]
            colour = None
            if "COLOR_0" in attributes:
                colour = _gltf_accessor(doc, buffers, attributes["COLOR_0"], path)
                colour = colour[:, :3]  # RGBA -> RGB: alpha is ignored
            if "material" in prim:
                m = prim["material"]
                if m not in cache:
                    if not (isinstance(m, int) and 0 <= m < len(materials)):
                        raise SceneError(
                            f"{path}: a primitive refers to material {m!r}, "
                            "which does not exist"
                        )
                    cache[m] = material_values(m)
                mat_name, base, emissive = cache[m]
            elif colour is not None:
                mat_name, base, emissive = "COLOR_0", np.ones(3), np.zeros(3)
            else:
                raise SceneError(
                    f"{path}: mesh {meshes[mesh_index].get('name') or mesh_index!r} "
                    f"primitive {p_index} has no material and no COLOR_0, so its "
                    "albedo is unknown"
                )
            albedo = np.broadcast_to(base, (len(tri), 3))
            if colour is not None:
                albedo = albedo * colour[tri].mean(axis=1)
            vertex_blocks.append(world_pos[tri])
            albedo_blocks.append(albedo)
            emission_blocks.append(np.broadcast_to(emissive, (len(tri), 3)))
            if "NORMAL" in attributes:
                n = _gltf_accessor(doc, buffers, attributes["NORMAL"], path)[:, :3]
                n = _normalize_rows(n @ normal_matrix.T)
                normal_blocks.append(n[tri].sum(axis=1))
            else:
                normal_blocks.append(np.zeros((len(tri), 3)))
            names += [inst_name] * len(tri)
            mat_names += [mat_name] * len(tri)
    if skipped_modes:
        notes.append(
            f"{path}: skipped primitives of mode(s) {sorted(skipped_modes)} "
            "(points/lines)"
        )
    if not vertex_blocks:
        raise SceneError(f"{path}: no triangles")
    normals = np.concatenate(normal_blocks)
    return _Triangles(
        vertices=np.concatenate(vertex_blocks),
        albedo=np.concatenate(albedo_blocks),
        emission=np.concatenate(emission_blocks),
        normals=np.where(np.isfinite(normals), normals, 0.0),
        names=names,
        materials=mat_names,
    )
