"""OBJ + MTL: Wavefront meshes with their materials, to :class:`MeshData`.

``Kd`` is the albedo (a material used by a face must have one), ``Ke`` the emitted
radiance (default 0); ``usemtl`` applies to the faces that follow it, ``o``/``g`` name
them.  Polygons are fan-triangulated ``(0, k, k+1)``; negative (relative) indices are
supported.  Vertex normals (``vn``, referenced as ``f v//n``) orient the faces.
Texture maps (``map_Kd``, ...) are ignored with a warning.  The MTL is parsed here:
trimesh's OBJ loader drops ``Ke`` and the object names and regroups faces by material.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mcrender.scenes.base import SceneError
from mcrender.scenes.loaders.common import (
    MAX_VERTICES,
    is_file,
    local_file,
    read_text,
)
from mcrender.scenes.loaders.common import integer as _integer
from mcrender.scenes.loaders.common import number as _number
from mcrender.scenes.tables import (
    MAX_TRIANGLES,
    MeshData,
    check_count,
    normalize_rows,
)

__all__ = ["read"]


def _floats(tokens, where: str, what: str, count: int) -> list[float]:
    """The first ``count`` tokens as floats (``what`` names them in errors)."""
    if len(tokens) < count:
        raise SceneError(f"{where}: {what} needs {count} numbers, got {tokens}")
    try:
        return [_number(t) for t in tokens[:count]]
    except ValueError:
        raise SceneError(f"{where}: {what} must be numbers, got {tokens}") from None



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
    """A ``newmtl`` block: its raw ``Kd``/``Ke`` tokens, parsed when a face uses it."""

    name: str
    source: Path
    line: int
    kd: list[str] | None = None
    ke: list[str] | None = None
    textures: list[str] = field(default_factory=list)


def _read_mtl(path: Path, into: dict[str, _Material]) -> None:
    """Add the materials of an MTL file to ``into`` (the first definition wins)."""
    current = None
    for number, tokens in _logical_lines(read_text(path)):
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
    """An MTL colour statement's RGB (one number: grey); finite, else SceneError."""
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
    """(albedo Kd, emission Ke) of a material, checked; textures noted as ignored."""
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
    """0-based index of an OBJ index (1-based, or negative: from the end).

    A positive index may refer to a vertex defined later (checked once the file is
    read), but none beyond :data:`MAX_VERTICES`.
    """
    try:
        i = _integer(token)
    except ValueError:
        raise SceneError(f"{where}: bad index {token!r}") from None
    if 0 < i <= MAX_VERTICES:
        return i - 1
    if i < 0 and count + i >= 0:
        return count + i
    raise SceneError(f"{where}: index {i} is out of range")


def read(path: Path, notes: list[str]) -> MeshData:
    """The triangles of an OBJ file and of its MTL libraries (see the module docstring).

    Raises:
        SceneError: the file (and line) and what is wrong in it.
    """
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

    for number, tokens in _logical_lines(read_text(path)):
        key = tokens[0]
        where = f"{path}: line {number}"
        if key == "v":
            xyz = _floats(tokens[1:], where, "vertex 'v'", 3)
            if not all(math.isfinite(c) for c in xyz):
                raise SceneError(f"{where}: NaN or infinite vertex coordinate {xyz}")
            positions.append(xyz)
            check_count(str(path), "vertices", len(positions), MAX_VERTICES)
        elif key == "vn":
            normals.append(_floats(tokens[1:], where, "normal 'vn'", 3))
            check_count(str(path), "normals", len(normals), MAX_VERTICES)
        elif key in ("f", "fo"):
            if len(tokens) < 4:
                raise SceneError(f"{where}: a face needs at least 3 vertices")
            n_tri = len(corners) + len(tokens) - 3
            check_count(str(path), "triangles", n_tri, MAX_TRIANGLES)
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
        where = f"line {number}: material library"
        candidate = local_file(path, spec, where, uri=False)
        files = (
            [candidate]
            if is_file(candidate)
            else [local_file(path, s, where, uri=False) for s in spec.split()]
        )
        for f in files:
            if not is_file(f):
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
        nrm = normalize_rows(np.asarray(normals, dtype=np.float64))
        per_corner = np.where((nidx >= 0)[..., None], nrm[np.maximum(nidx, 0)], 0.0)
        # A triangle with a corner missing its normal keeps its winding.
        ref = np.where(np.all(nidx >= 0, axis=1)[:, None], per_corner.sum(axis=1), 0.0)
    return MeshData(
        vertices=p[idx],
        albedo=albedo,
        emission=emission,
        normals=ref,
        names=tri_group,
        materials=[str(m) for m in tri_material],
    )

