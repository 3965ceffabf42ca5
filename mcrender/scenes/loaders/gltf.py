"""glTF 2.0 (``.gltf``, external or embedded buffers; ``.glb``) to :class:`MeshData`.

The scene's node hierarchy is flattened to world space (a mirroring transform
reverses the winding, as the spec says).  Albedo = ``baseColorFactor`` (RGB, spec
default 1) times the triangle's mean ``COLOR_0``; emission = ``emissiveFactor`` times
``KHR_materials_emissive_strength.emissiveStrength`` where present.  Metallic,
roughness, ``doubleSided`` and alpha are ignored (surfaces are one-sided Lambertian);
textures are ignored with a warning.  A primitive with neither a material nor
``COLOR_0`` is an error.  Triangle modes 4, 5, 6 are read; points and lines are
skipped.  ``NORMAL`` orients the faces.  Files that *require* an extension other than
``KHR_materials_emissive_strength`` / ``KHR_mesh_quantization`` (Draco, meshopt) and
sparse accessors are not supported.  trimesh's glTF loader is not used because it
rounds ``baseColorFactor`` to 8 bits and drops the emissive-strength extension.
"""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np

from mcrender.scenes.base import SceneError
from mcrender.scenes.loaders.common import (
    MAX_VERTICES,
    is_file,
    local_file,
    read_bytes,
)
from mcrender.scenes.tables import (
    MAX_TRIANGLES,
    MeshData,
    check_count,
    normalize_rows,
)

__all__ = ["read", "triangle_indices"]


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
    """(the JSON document, the GLB BIN chunk or None) of a .gltf or .glb file."""
    data = read_bytes(path)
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
        doc = json.loads(text.decode("utf-8-sig"))  # a byte-order mark is skipped
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SceneError(f"{path}: invalid glTF JSON ({err})") from None
    except RecursionError:
        raise SceneError(f"{path}: invalid glTF JSON (nested too deeply)") from None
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


def _uri_file(path: Path, uri, what: str) -> Path | None:
    """The local file a buffer or image ``uri`` names, None for a ``data:`` URI.

    Raises:
        SceneError: ``uri`` is not a string, or is absolute or leads outside the
            folder of ``path`` (:func:`~mcrender.scenes.loaders.common.local_file`).
    """
    if not isinstance(uri, str):
        raise SceneError(f"{path}: {what} must be a string, got {uri!r}")
    if uri.startswith("data:"):
        return None
    return local_file(path, uri, what, uri=True)


def _gltf_buffers(doc: dict, binary: bytes | None, path: Path) -> list[bytes]:
    """The bytes of every buffer: the GLB BIN chunk, a data URI or a file beside.

    Image URIs are checked too, though images are not read (textures are ignored):
    a document that points outside its folder is refused whatever it points at.
    """
    for i, image in enumerate(doc.get("images", [])):
        if "uri" in image:
            _uri_file(path, image["uri"], f"image {i} uri")
    buffers = []
    for i, buf in enumerate(doc.get("buffers", [])):
        if "uri" not in buf:
            if binary is None:
                raise SceneError(
                    f"{path}: buffer {i} has no uri and there is no GLB BIN"
                )
            data = binary
        elif (target := _uri_file(path, buf["uri"], f"buffer {i} uri")) is None:
            try:
                data = base64.b64decode(buf["uri"].split(",", 1)[1])
            except (IndexError, ValueError):
                raise SceneError(f"{path}: buffer {i} has a bad data URI") from None
        elif is_file(target):
            data = read_bytes(target)
        else:
            raise SceneError(
                f"{path}: buffer {i} file {target} is missing or unreadable"
            )
        if len(data) < buf.get("byteLength", 0):
            raise SceneError(f"{path}: buffer {i} is shorter than its byteLength")
        buffers.append(data)
    return buffers


def _integer(value, what: str, path: Path, size: int | None = None) -> int:
    """A glTF integer field (a count, an offset) or, given ``size``, an index into a
    list of ``size``: JSON gives floats, booleans and negative numbers as well, and
    Python's indexing would take -1 as the last entry and True as 1."""
    whole = isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    if isinstance(value, bool) or not whole or value < 0:
        kind = "an index (an integer >= 0)" if size is not None else "an integer >= 0"
        raise SceneError(f"{path}: {what} must be {kind}, got {value!r}")
    value = int(value)
    if size is not None and value >= size:
        raise SceneError(
            f"{path}: {what} {value} does not exist "
            + (f"(there are {size}: 0..{size - 1})" if size else "(there are none)")
        )
    return value


def _gltf_accessor(
    doc: dict, buffers: list[bytes], index: int, path: Path
) -> np.ndarray:
    """[count, width] accessor values: float64 for float/normalized, int64 else."""
    accessors = doc.get("accessors", [])
    if not isinstance(accessors, list):
        raise SceneError(f"{path}: 'accessors' must be a list")
    index = _integer(index, "accessor", path, len(accessors))
    where = f"{path}: accessor {index}"
    try:
        acc = accessors[index]
        dtype = np.dtype("<" + _GL_COMPONENTS[acc["componentType"]])
        width = _GL_WIDTH[acc["type"]]
        count = acc["count"]
    except (KeyError, IndexError, TypeError, ValueError):
        raise SceneError(f"{where} is missing or malformed") from None
    # "count": 6.5 or 1e400 (an infinite float in JSON) is not a count
    count = _integer(count, f"accessor {index} count", path)
    if not 0 <= count <= MAX_VERTICES:
        raise SceneError(f"{where}: count {count:,} is not in 0..{MAX_VERTICES:,}")
    if "sparse" in acc:
        raise SceneError(f"{where}: sparse accessors are not supported")
    if "bufferView" not in acc:
        values = np.zeros((count, width), dtype)
    else:
        views = doc.get("bufferViews", [])
        if not isinstance(views, list):
            raise SceneError(f"{path}: 'bufferViews' must be a list")
        what = f"accessor {index} bufferView"
        v = _integer(acc["bufferView"], what, path, len(views))
        view = views[v]
        if not isinstance(view, dict):
            raise SceneError(f"{where}: bad bufferView")

        def field(table, key, what):
            return _integer(table.get(key, 0), f"{what} {key}", path)

        b = _integer(view.get("buffer"), f"bufferView {v} buffer", path, len(buffers))
        data = buffers[b]
        view_offset = field(view, "byteOffset", f"bufferView {v}")
        start = view_offset + field(acc, "byteOffset", f"accessor {index}")
        element = dtype.itemsize * width
        stride = field(view, "byteStride", f"bufferView {v}") or element
        end = view_offset + field(view, "byteLength", f"bufferView {v}")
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
    """3x3 rotation of a unit quaternion (x, y, z, w), glTF's order."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _node_matrix(node: dict) -> np.ndarray:
    """4x4 local transform of a node: its ``matrix`` (column-major), else T R S."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    q = np.asarray(node.get("rotation", [0, 0, 0, 1]), dtype=np.float64)
    q = q / (np.linalg.norm(q) or 1.0)
    m[:3, :3] = _quat_matrix(q) * np.asarray(node.get("scale", [1, 1, 1]), np.float64)
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def triangle_indices(mode: int, idx: np.ndarray) -> np.ndarray:
    """[N, 3] corner indices of mode 4 (triangles), 5 (strip) or 6 (fan), each
    triangle wound like the first."""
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


def read(path: Path, notes: list[str]) -> MeshData:
    """The triangles of a .gltf or .glb file (see the module docstring); a GLB is
    told by its magic, whatever its suffix.

    Raises:
        SceneError: the file and what is wrong in it (a malformed document too).
    """
    try:
        return _read_gltf_document(path, notes)
    except SceneError:
        raise
    except (KeyError, IndexError, TypeError, AttributeError, ValueError,
            OverflowError) as err:  # fmt: skip
        raise SceneError(
            f"{path}: malformed glTF ({type(err).__name__}: {err})"
        ) from None


def _read_gltf_document(path: Path, notes: list[str]) -> MeshData:
    """:func:`read` without its net for malformed JSON structures."""
    doc, binary = _gltf_document(path)
    buffers = _gltf_buffers(doc, binary, path)
    nodes = doc.get("nodes", [])
    meshes = doc.get("meshes", [])
    materials = doc.get("materials", [])

    # --- scene graph -> (mesh, world matrix, name) ---
    scenes = doc.get("scenes", [])
    if not all(isinstance(x, list) for x in (nodes, meshes, materials, scenes)):
        raise SceneError(
            f"{path}: 'nodes', 'meshes', 'materials' and 'scenes' must be lists"
        )

    def node_index(value, what: str) -> int:
        return _integer(value, what, path, len(nodes))

    if scenes:
        chosen = scenes[_integer(doc.get("scene", 0), "scene", path, len(scenes))]
        roots = [node_index(r, "a scene's node") for r in chosen.get("nodes", [])]
    else:
        children = {
            node_index(c, f"node {i}'s child")
            for i, n in enumerate(nodes)
            for c in n.get("children", [])
        }
        roots = [i for i in range(len(nodes)) if i not in children]
    instances = []
    stack = [(r, np.eye(4)) for r in reversed(roots)]
    reached: set[int] = set()
    while stack:
        i, parent = stack.pop()
        if i in reached:
            # The spec asks for disjoint trees; a cycle, or a shared node (whose
            # instances could multiply exponentially), is refused.
            raise SceneError(
                f"{path}: node {i} is reached twice (the node hierarchy must be "
                "disjoint trees: no cycles, no shared nodes)"
            )
        reached.add(i)
        node = nodes[i]
        local = _node_matrix(node)
        if not np.all(np.isfinite(local)):
            raise SceneError(f"{path}: node {i} has a non-finite transform")
        world = parent @ local
        if "mesh" in node:
            m = _integer(node["mesh"], f"node {i}'s mesh", path, len(meshes))
            mesh_name = meshes[m].get("name")
            instances.append((m, world, node.get("name") or mesh_name or f"node{i}"))
        kids = [node_index(c, f"node {i}'s child") for c in node.get("children", [])]
        stack.extend((c, world) for c in reversed(kids))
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
    n_triangles = 0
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
            tri = triangle_indices(mode, idx.astype(np.int64))
            if len(tri) == 0:
                continue
            n_triangles += len(tri)
            check_count(str(path), "triangles", n_triangles, MAX_TRIANGLES)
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
                what = f"mesh {mesh_index} primitive {p_index}'s material"
                m = _integer(prim["material"], what, path, len(materials))
                if m not in cache:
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
                n = normalize_rows(n @ normal_matrix.T)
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
    return MeshData(
        vertices=np.concatenate(vertex_blocks),
        albedo=np.concatenate(albedo_blocks),
        emission=np.concatenate(emission_blocks),
        normals=np.where(np.isfinite(normals), normals, 0.0),
        names=names,
        materials=mat_names,
    )
