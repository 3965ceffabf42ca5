"""PLY (ascii, binary little/big endian) to :class:`MeshData`.

Albedo from the face colour (``red``/``green``/``blue``, or ``r``/``g``/``b``,
``diffuse_red``...), else the mean of the three vertex colours.  Integer colours are
divided by their type's maximum (uchar: 255) and taken as *linear* reflectance (no
sRGB decoding); float colours are used as they are.  **Emission convention:**
optional float face properties ``emission_red``, ``emission_green``,
``emission_blue`` hold the emitted radiance; without them nothing emits.  Vertex
normals ``nx``/``ny``/``nz`` orient faces.  A PLY without colours is an error (the
albedo is unknown).  Polygons are fan-triangulated ``(0, k, k+1)`` in file order.
Parsed here: trimesh's PLY loader reorders the triangles of mixed polygons, rejects
binary files with them, and does not map face properties to triangles.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcrender.scenes.base import SceneError
from mcrender.scenes.loaders.common import (
    MAX_VERTICES,
    check_numbers,
    integer,
    number,
    read_bytes,
)
from mcrender.scenes.tables import (
    MAX_TRIANGLES,
    MeshData,
    check_count,
    normalize_rows,
)

__all__ = ["read"]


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
    """One ``property`` line of the header: a scalar, or a list with its count type."""

    name: str
    dtype: np.dtype
    count_dtype: np.dtype | None = None  # list property


def _ply_header(data: bytes, path: Path):
    """(format, [(element, count, properties)], offset of the body) of a PLY file."""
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
                count = integer(tokens[2])
                if count < 0:
                    raise ValueError
                elements.append((tokens[1], count, []))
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
    for name, count, _ in elements:
        if name == "vertex":
            check_count(str(path), "vertices", count, MAX_VERTICES)
        elif name == "face":  # every face is at least one triangle
            check_count(str(path), "faces", count, MAX_TRIANGLES)
    return fmt, elements, body


def _rows_fit(elements, available: int, size, path: Path) -> None:
    """Refuse, before anything is allocated or looped over, row counts that the data
    cannot hold: each row takes at least ``size(property)`` of the ``available``
    units (bytes or tokens) per property."""
    need = 0
    for name, count, props in elements:
        need += count * sum(size(p) for p in props)
        if need > available:
            raise SceneError(
                f"{path}: PLY data ends early: the header declares {count:,} "
                f"{name!r} rows, more than the data holds"
            )


def _element(columns: dict[str, list], props: list[_PlyProperty]) -> dict:
    """An element read row by row: scalar columns as arrays, lists as they are."""
    return {
        p.name: (
            np.asarray(columns[p.name]) if p.count_dtype is None else columns[p.name]
        )
        for p in props
    }


def _ply_ascii(text: bytes, elements, path: Path) -> dict[str, dict]:
    """{element: {property: values}} of an ascii body (lists: one array a row)."""
    tokens = text.split()
    _rows_fit(elements, len(tokens), lambda p: 1, path)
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
                check_numbers(block)
                arr = np.array(block).astype(np.float64).reshape(count, n)
                pos += n * count
                out[name] = {p.name: arr[:, k] for k, p in enumerate(props)}
                for k, p in enumerate(props):
                    _check_values(arr[:, k], p.dtype, f"{name} {p.name}", path)
                continue
            for _ in range(count):
                for p in props:
                    if p.count_dtype is None:
                        columns[p.name].append(number(tokens[pos].decode("latin-1")))
                        pos += 1
                    else:
                        m = integer(tokens[pos].decode("latin-1"))
                        if m < 0:  # the slice would step back over read words
                            raise SceneError(f"{path}: {name} row has a list of {m}")
                        items = tokens[pos + 1 : pos + 1 + m]
                        if len(items) < m:
                            raise IndexError
                        check_numbers(items)
                        columns[p.name].append(np.array(items).astype(np.float64))
                        pos += 1 + m
            out[name] = _element(columns, props)
            for p in props:
                values = columns[p.name]
                if p.count_dtype is not None:
                    lengths = [len(v) for v in values]
                    _check_values(lengths, p.count_dtype, f"{name} {p.name} counts",
                                  path)  # fmt: skip
                    values = np.concatenate(values) if values else []
                _check_values(values, p.dtype, f"{name} {p.name}", path)
    except SceneError:
        raise
    except (IndexError, ValueError):
        raise SceneError(f"{path}: PLY data ends early or is not numeric") from None
    return out


def _check_list(m: int, p: _PlyProperty, left: int, element: str, row: int,
                path: Path) -> None:  # fmt: skip
    """A binary list's length ``m``: not negative (numpy would read the rest of the
    file for -1), and within the ``left`` bytes of the file."""
    if m < 0:
        raise SceneError(f"{path}: {element} {row}: {p.name} has {m} items")
    if m * p.dtype.itemsize > left:
        raise SceneError(f"{path}: PLY data ends early (truncated file?)")


def _check_values(values, dtype: np.dtype, what: str, path: Path) -> None:
    """Ascii values of an integer ``dtype`` must be integers of its range (``300``
    as a uchar colour was wrapped to 44)."""
    if dtype.kind not in "iu" or not len(values):
        return
    info = np.iinfo(dtype)
    v = np.asarray(values, np.float64)
    if not (np.all(v == np.floor(v)) and v.min() >= info.min and v.max() <= info.max):
        raise SceneError(
            f"{path}: {what} must be integers in [{info.min}, {info.max}] ({dtype})"
        )


def _ply_binary(data: bytes, offset: int, elements, endian: str, path: Path):
    """{element: {property: values}} of a binary body, read from ``offset``."""
    out: dict[str, dict] = {}
    _rows_fit(
        elements,
        len(data) - offset,
        lambda p: (p.dtype if p.count_dtype is None else p.count_dtype).itemsize,
        path,
    )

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
                    _check_list(m, p, len(data) - probe - cdt.itemsize, name, 0, path)
                    fields.append(("__n_" + p.name, cdt))
                    fields.append((p.name, p.dtype.newbyteorder(endian), (m,)))
                    probe += cdt.itemsize + m * p.dtype.itemsize
        except SceneError:
            raise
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
            for i in range(count):
                for p in props:
                    if p.count_dtype is None:
                        dt = p.dtype.newbyteorder(endian)
                        columns[p.name].append(np.frombuffer(data, dt, 1, offset)[0])
                        offset += dt.itemsize
                    else:
                        cdt = p.count_dtype.newbyteorder(endian)
                        m = int(np.frombuffer(data, cdt, 1, offset)[0])
                        offset += cdt.itemsize
                        _check_list(m, p, len(data) - offset, name, i, path)
                        dt = p.dtype.newbyteorder(endian)
                        columns[p.name].append(np.frombuffer(data, dt, m, offset))
                        offset += m * dt.itemsize
        except SceneError:
            raise
        except ValueError:
            raise short() from None
        out[name] = _element(columns, props)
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


def read(path: Path, notes: list[str]) -> MeshData:
    """The triangles of a PLY file (see the module docstring).

    Raises:
        SceneError: the file and what is wrong in it.
    """
    del notes  # nothing in a PLY is ignored with a note
    data = read_bytes(path)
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
    flat = lists if isinstance(lists, np.ndarray) else (
        np.concatenate([np.asarray(v).ravel() for v in lists]) if len(lists) else []
    )  # fmt: skip
    flat = np.asarray(flat)
    if flat.dtype.kind == "f" and not np.all(
        np.isfinite(flat) & (flat == np.floor(flat))
    ):
        raise SceneError(f"{path}: face {key} must be whole numbers (vertex indices)")
    if isinstance(lists, np.ndarray) and lists.ndim == 2:
        m = lists.shape[1]
        if m < 3:
            raise SceneError(f"{path}: faces need at least 3 vertices, got {m}")
        check_count(str(path), "triangles", len(lists) * (m - 2), MAX_TRIANGLES)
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
        n_tri = sum(max(len(poly) - 2, 0) for poly in lists)
        check_count(str(path), "triangles", n_tri, MAX_TRIANGLES)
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
        ref = normalize_rows(vn)[tri].sum(axis=1)
        ref = np.where(np.isfinite(ref), ref, 0.0)
    return MeshData(
        vertices=positions[tri],
        albedo=albedo,
        emission=emission,
        normals=ref,
        names=[path.stem] * len(tri),
        materials=[material] * len(tri),
    )

