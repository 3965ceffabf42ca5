"""Triangle-mesh loading: the built-in Cornell box, the tables of from_arrays, every
loader error with its message, and PLY/GLB round trips through trimesh's exporters."""

import json
import re
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from mcrender.scenes import mesh
from mcrender.scenes.base import SceneError
from mcrender.scenes.camera import Camera
from mcrender.scenes.loaders import gltf
from mcrender.scenes.mesh import SceneWarning
from mcrender.scenes.triangles import LIGHT_SELECTION

SHARED = Path("/work/shared/scenes/cornell-box")

WHITE = (0.885809, 0.698859, 0.666422)
RED = (0.570068, 0.0430135, 0.0443706)
GREEN = (0.105421, 0.37798, 0.076425)
LIGHT_KE = (18.387, 13.9873, 6.75357)


def _np(x):
    return np.asarray(x, dtype=np.float64)


@pytest.fixture(scope="module")
def cornell():
    return mesh.load("cornell-box")


def _first(loaded, name):
    return loaded.triangle_names.index(name)


# --- the built-in Cornell box ----------------------------------------------------


def test_builtin_scenes_lists_cornell_box():
    assert "cornell-box" in mesh.builtin_scenes()


def test_cornell_box_counts_and_light(cornell):
    s = cornell.scene
    assert s.v0.shape == (36, 3) and cornell.dropped_degenerate == 0
    assert len(cornell.triangle_names) == 36
    emitters = np.asarray(s.emitters)
    assert emitters.shape == (2,) and s.emitters.dtype == np.int32
    assert {cornell.triangle_names[i] for i in emitters} == {"light"}
    np.testing.assert_allclose(_np(s.emission)[emitters], [LIGHT_KE] * 2, rtol=1e-6)
    np.testing.assert_allclose(_np(s.normal)[emitters], [(0, -1, 0)] * 2, atol=1e-7)
    assert abs(_np(s.area)[emitters].sum() - 0.1748) < 1e-4
    # Only the light emits.
    others = np.setdiff1d(np.arange(36), emitters)
    assert np.all(_np(s.emission)[others] == 0.0)
    # Light albedo is white's (it also reflects).
    np.testing.assert_allclose(_np(s.albedo)[emitters], [WHITE] * 2, rtol=1e-6)


@pytest.mark.parametrize(
    "name, albedo, normal",
    [
        ("red-wall", RED, (1, 0, 0)),
        ("green-wall", GREEN, (-1, 0, 0)),
        ("floor", WHITE, (0, 1, 0)),
        ("ceiling", WHITE, (0, -1, 0)),
        ("back", WHITE, (0, 0, 1)),
        ("small-box", WHITE, None),
        ("large-box", WHITE, None),
    ],
)
def test_cornell_box_walls(cornell, name, albedo, normal):
    idx = [i for i, n in enumerate(cornell.triangle_names) if n == name]
    assert len(idx) == (12 if "box" in name else 2)
    np.testing.assert_allclose(_np(cornell.scene.albedo)[idx], [albedo] * len(idx))
    if normal is not None:
        np.testing.assert_allclose(
            _np(cornell.scene.normal)[idx], [normal] * len(idx), atol=1e-7
        )


def test_cornell_box_materials_camera_and_tables(cornell):
    assert cornell.name == "cornell-box"
    assert cornell.source.endswith("cornell_box.obj")
    assert set(cornell.material_names) == {"white", "red", "green", "light"}
    assert isinstance(cornell.camera, Camera)
    assert cornell.camera.origin == (0.0, 0.0, 3.9) and cornell.camera.width == 128
    s = cornell.scene
    walls = 5 * 4.0
    light = 0.46 * 0.38
    small = 2 * 0.36 + 4 * 0.36
    large = 2 * 0.36 + 4 * 0.6 * 1.22
    np.testing.assert_allclose(float(s.total_area), walls + light + small + large, 1e-5)
    assert float(s.area_cdf[-1]) == 1.0
    np.testing.assert_allclose(float(s.eps_offset), 1e-4 * 1.01, rtol=1e-6)
    # Two equal light triangles: every strategy picks each with probability 1/2.
    np.testing.assert_allclose(_np(s.light_cdf), [[0.5, 1.0]] * 3, atol=1e-7)


def test_cornell_box_box_faces_point_into_the_room(cornell):
    s = cornell.scene
    centre = {"small-box": (0.335, -0.7, 0.38), "large-box": (-0.33, -0.4, -0.28)}
    for name, c in centre.items():
        idx = [i for i, n in enumerate(cornell.triangle_names) if n == name]
        tri_centre = _np(s.v0)[idx] + (_np(s.e1)[idx] + _np(s.e2)[idx]) / 3.0
        outward = np.einsum("ij,ij->i", _np(s.normal)[idx], tri_centre - np.array(c))
        assert np.all(outward > 0.0)


def test_cornell_box_from_directory_file_and_winding_agree(cornell):
    for other in (
        mesh.load(SHARED),
        mesh.load(SHARED / "cornell_box.obj"),
        mesh.load("cornell-box", face_normals="winding"),
    ):
        for a, b in zip(cornell.scene, other.scene, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A scene given as a file has the camera.json beside it, as its folder does.
    assert mesh.load(SHARED / "cornell_box.obj").camera == cornell.camera
    assert mesh.load(SHARED).camera == cornell.camera


def test_single_object_file(cornell):
    light = mesh.load(SHARED / "light.obj")
    assert light.scene.v0.shape == (2, 3) and light.triangle_names == ("light",) * 2
    np.testing.assert_allclose(float(light.scene.total_area), 0.1748, rtol=1e-6)


# --- from_arrays tables ----------------------------------------------------------


def _quad_free_scene():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(7, 3, 3))
    albedo = rng.uniform(0, 1, size=(7, 3))
    emission = np.zeros((7, 3))
    emission[1] = (1.0, 2.0, 3.0)
    emission[4] = (0.0, 0.5, 0.0)
    emission[6] = (10.0, 0.0, 0.1)
    return v, albedo, emission


def test_from_arrays_tables():
    v, albedo, emission = _quad_free_scene()
    s = mesh.from_arrays(v, albedo, emission)
    for leaf in s:
        ints = (s.emitters, s.prim_tris, s.tri_prim)
        assert leaf.dtype == (np.int32 if any(leaf is x for x in ints) else np.float32)
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    np.testing.assert_allclose(_np(s.area), area, rtol=1e-6)
    np.testing.assert_allclose(
        _np(s.normal), cross / np.linalg.norm(cross, axis=1)[:, None], atol=1e-6
    )
    np.testing.assert_allclose(_np(s.e1), v[:, 1] - v[:, 0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(float(s.total_area), area.sum(), rtol=1e-6)
    np.testing.assert_allclose(_np(s.area_cdf), np.cumsum(area) / area.sum(), 1e-6)
    assert float(s.area_cdf[-1]) == 1.0
    np.testing.assert_allclose(float(s.eps_offset), 1e-4 * np.abs(v).max(), 1e-6)

    assert np.asarray(s.emitters).tolist() == [1, 4, 6]
    pmf = _np(s.light_pmf)
    cdf = _np(s.light_cdf)
    assert pmf.shape == (3, 7) and cdf.shape == (3, 3)
    np.testing.assert_allclose(pmf.sum(axis=1), 1.0, atol=1e-6)
    assert np.all(cdf[:, -1] == 1.0)
    assert np.all(pmf[:, [0, 2, 3, 5]] == 0.0)
    np.testing.assert_allclose(
        np.diff(cdf, prepend=0.0, axis=1), pmf[:, [1, 4, 6]], 1e-6
    )
    lum = emission @ np.array([0.2126, 0.7152, 0.0722])
    rows = dict(zip(LIGHT_SELECTION, pmf, strict=True))
    power = area * lum
    np.testing.assert_allclose(rows["power"], power / power.sum(), rtol=1e-6)
    np.testing.assert_allclose(rows["uniform"][[1, 4, 6]], 1.0 / 3.0, rtol=1e-6)
    area_e = np.where(lum > 0, area, 0.0)
    np.testing.assert_allclose(rows["area"], area_e / area_e.sum(), rtol=1e-6)


def test_from_arrays_normals_rewind_triangles():
    v = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]] * 2, dtype=float)
    s = mesh.from_arrays(
        v, 0.5 * np.ones(3), np.zeros(3), normals=[(0, 0, 1), (0, 0, -1)]
    )
    np.testing.assert_allclose(_np(s.normal), [(0, 0, 1), (0, 0, -1)])
    # The winding is swapped too: cross(e1, e2) agrees with the stored normal.
    cross = np.cross(_np(s.e1), _np(s.e2))
    assert np.all(np.einsum("ij,ij->i", cross, _np(s.normal)) > 0)
    per_corner = np.broadcast_to(np.array([0, 0, -1.0]), (2, 3, 3))
    s2 = mesh.from_arrays(v, 0.5 * np.ones(3), np.zeros(3), normals=per_corner)
    np.testing.assert_allclose(_np(s2.normal), [(0, 0, -1)] * 2)


def test_from_arrays_without_emitter_has_a_dummy_light():
    v = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=float)
    s = mesh.from_arrays(v, [0.5, 0.5, 0.5], [0.0, 0.0, 0.0])
    assert np.asarray(s.emitters).tolist() == [0]
    assert np.all(_np(s.light_pmf) == 0.0) and np.all(_np(s.light_cdf) == 1.0)
    with pytest.raises(SceneError, match="no emitter"):
        mesh.from_arrays(v, [0.5] * 3, [0.0] * 3, require_emitter=True)


@pytest.mark.parametrize(
    "albedo, emission, message",
    [
        ([1.2, 0.5, 0.5], [0, 0, 0], r"albedo must be \[0, 1\]"),
        ([-0.1, 0.5, 0.5], [0, 0, 0], r"albedo must be \[0, 1\]"),
        ([0.5, 0.5, 0.5], [0, -1, 0], "emission must be >= 0"),
        ([0.5, 0.5, np.nan], [0, 0, 0], "albedo"),
    ],
)
def test_from_arrays_rejects_bad_materials(albedo, emission, message):
    v = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=float)
    with pytest.raises(SceneError, match=message):
        mesh.from_arrays(v, albedo, emission)


def test_from_arrays_rejects_bad_geometry():
    good = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    with pytest.raises(SceneError, match="degenerate"):
        mesh.from_arrays([good, [[0, 0, 0], [1, 1, 1], [2, 2, 2]]], [0.5] * 3, [1] * 3)
    with pytest.raises(SceneError, match="NaN or infinite"):
        mesh.from_arrays([[[0, 0, np.inf], [1, 0, 0], [0, 1, 0]]], [0.5] * 3, [1] * 3)
    with pytest.raises(SceneError, match=r"shape \[T, 3, 3\]"):
        mesh.from_arrays(np.zeros((2, 3)), [0.5] * 3, [1] * 3)
    with pytest.raises(SceneError, match="no triangles"):
        mesh.from_arrays(np.zeros((0, 3, 3)), [0.5] * 3, [1] * 3)


# --- loader errors ----------------------------------------------------------------

MTL = """newmtl white
Kd 0.5 0.5 0.5
newmtl lamp
Kd 0.5 0.5 0.5
Ke 4 4 4
"""

OBJ = """mtllib scene.mtl
o tri
usemtl white
v 0 0 0
v 1 0 0
v 0 1 0
v 0 0 1
f 1 2 3
usemtl lamp
f 1 3 4
"""


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def _named(path):
    return re.escape(str(path))


def test_small_obj_loads(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "scene.obj", OBJ)
    loaded = mesh.load(path)
    assert loaded.material_names == ("white", "lamp")
    assert np.asarray(loaded.scene.emitters).tolist() == [1]
    np.testing.assert_allclose(_np(loaded.scene.emission)[1], [4, 4, 4])
    # A directory with scene.obj loads the same.
    assert mesh.load(tmp_path).scene.v0.shape == (2, 3)


@pytest.mark.parametrize("first", ["mtllib", "v"])
def test_obj_and_mtl_with_a_byte_order_mark(tmp_path, first):
    """A UTF-8 BOM made the first line's keyword unknown: the 'mtllib' line was lost
    ("material 'white' is not defined (no mtllib)"), or the first vertex."""
    text = OBJ if first == "mtllib" else OBJ.replace("v 0 0 0\n", "").replace(
        "mtllib scene.mtl\n", "v 0 0 0\nmtllib scene.mtl\n")
    assert text.startswith(first)
    (tmp_path / "scene.mtl").write_text("\ufeff" + MTL, encoding="utf-8")
    path = tmp_path / "scene.obj"
    path.write_text("\ufeff" + text.replace("\n", "\r\n"), encoding="utf-8")
    loaded = mesh.load(path)
    assert loaded.material_names == ("white", "lamp")
    np.testing.assert_allclose(_np(loaded.scene.v0)[0], [0, 0, 0])


def test_missing_file(tmp_path):
    path = tmp_path / "nothing.obj"
    with pytest.raises(SceneError, match=_named(path) + ".*no such file"):
        mesh.load(path)
    with pytest.raises(SceneError, match="built-in scenes: .*cornell-box"):
        mesh.load("no-such-scene")


def test_unsupported_extension(tmp_path):
    path = _write(tmp_path, "scene.abc", "solid x\nendsolid x\n")
    with pytest.raises(SceneError, match=_named(path) + ".*unsupported format '.abc'"):
        mesh.load(path)


def test_empty_obj(tmp_path):
    path = _write(tmp_path, "empty.obj", "# nothing here\n")
    with pytest.raises(SceneError, match=_named(path) + ".*no triangles"):
        mesh.load(path)


def test_nan_vertex(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "nan.obj", OBJ.replace("v 0 1 0", "v 0 nan 0"))
    with pytest.raises(SceneError, match=_named(path) + ": line 6: NaN or infinite"):
        mesh.load(path)
    # Formats without line numbers name the triangle.
    ply = PLY_ASCII.replace("1 1 0\n", "1 inf 0\n")
    path = _write(tmp_path, "nan.ply", ply)
    with pytest.raises(
        SceneError, match=_named(path) + ": NaN or infinite .*triangle 0"
    ):
        mesh.load(path)


def test_degenerate_triangle_dropped_with_count_and_warning(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    text = OBJ + "v 2 2 2\nf 1 1 2\nf 1 5 5\n"
    path = _write(tmp_path, "degenerate.obj", text)
    with pytest.warns(SceneWarning, match=_named(path) + ".*dropped 2 degenerate"):
        loaded = mesh.load(path)
    assert loaded.dropped_degenerate == 2
    assert loaded.scene.v0.shape == (2, 3) and len(loaded.triangle_names) == 2


def test_no_warning_without_degenerate_triangles(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "scene.obj", OBJ)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mesh.load(path)


def test_only_degenerate_triangles(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(
        tmp_path, "flat.obj", "mtllib scene.mtl\nusemtl white\nv 0 0 0\nf 1 1 1\n"
    )
    with pytest.raises(SceneError, match=_named(path) + ".*all 1 are degenerate"):
        mesh.load(path)


def test_material_without_kd(tmp_path):
    mtl = _write(
        tmp_path, "scene.mtl", MTL.replace("Kd 0.5 0.5 0.5\nnewmtl lamp", "newmtl lamp")
    )
    path = _write(tmp_path, "scene.obj", OBJ)
    with pytest.raises(SceneError, match=_named(mtl) + ".*'white' has no Kd"):
        mesh.load(path)


@pytest.mark.parametrize(
    "mtl_text, message",
    [
        (MTL.replace("Kd 0.5 0.5 0.5\nnewmtl lamp", "Kd 1.5 0.5 0.5\nnewmtl lamp"),
         r"'white': Kd .* must lie in \[0, 1\]"),
        (MTL.replace("Ke 4 4 4", "Ke 4 -4 4"), "'lamp': Ke .* must be >= 0"),
        (MTL.replace("Kd 0.5 0.5 0.5\nnewmtl lamp", "Kd spectral a.spd\nnewmtl lamp"),
         "not supported"),
    ],
)  # fmt: skip
def test_bad_mtl_values(tmp_path, mtl_text, message):
    mtl = _write(tmp_path, "scene.mtl", mtl_text)
    with pytest.raises(SceneError, match=_named(mtl) + ".*" + message):
        mesh.load(_write(tmp_path, "scene.obj", OBJ))


def test_obj_material_problems(tmp_path):
    path = _write(tmp_path, "a.obj", OBJ)  # scene.mtl is absent
    with pytest.raises(SceneError, match=_named(path) + ".*line 1: material library"):
        mesh.load(path)
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "b.obj", OBJ.replace("usemtl lamp", "usemtl gold"))
    with pytest.raises(SceneError, match=_named(path) + ".*'gold' is not defined"):
        mesh.load(path)
    path = _write(tmp_path, "c.obj", OBJ.replace("usemtl white\n", ""))
    with pytest.raises(
        SceneError, match=_named(path) + ".*line 7: face has no material"
    ):
        mesh.load(path)


def test_obj_syntax_problems(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "a.obj", OBJ + "f 1 2 9\n")
    with pytest.raises(SceneError, match=_named(path) + ".*line 11: .*vertex 9"):
        mesh.load(path)
    path = _write(tmp_path, "b.obj", OBJ.replace("v 0 0 1", "v 0 zero 1"))
    with pytest.raises(SceneError, match=_named(path) + ".*line 7: vertex 'v'"):
        mesh.load(path)


def test_obj_polygons_negative_indices_and_vn_orientation(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    text = (
        "mtllib scene.mtl\nusemtl lamp\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 -1\n"
        "f -4//1 -3//1 -2//1 -1//1\n"
    )
    path = _write(tmp_path, "quad.obj", text)
    by_file = mesh.load(path)
    assert by_file.scene.v0.shape == (2, 3)
    np.testing.assert_allclose(float(by_file.scene.total_area), 1.0, rtol=1e-6)
    np.testing.assert_allclose(_np(by_file.scene.normal), [(0, 0, -1)] * 2)
    by_winding = mesh.load(path, face_normals="winding")
    np.testing.assert_allclose(_np(by_winding.scene.normal), [(0, 0, 1)] * 2)
    with pytest.raises(SceneError, match="face_normals"):
        mesh.load(path, face_normals="smooth")


def test_require_emitter(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "dark.obj", OBJ.replace("usemtl lamp\n", ""))
    assert np.all(_np(mesh.load(path).scene.light_pmf) == 0.0)
    with pytest.raises(SceneError, match=_named(path) + ".*no emitter"):
        mesh.load(path, require_emitter=True)


# --- PLY and glTF round trips (trimesh's exporters) ----------------------------------


def _sorted(vertices, *arrays):
    """Rows sorted by triangle centroid, so exporters may reorder."""
    key = np.round(vertices.mean(axis=1), 6)
    order = np.lexsort(key.T[::-1])
    return [vertices[order]] + [a[order] for a in arrays]


def _triangles(loaded):
    s = loaded.scene
    v0, e1, e2 = _np(s.v0), _np(s.e1), _np(s.e2)
    return np.stack([v0, v0 + e1, v0 + e2], axis=1)


def _two_meshes():
    import trimesh

    rng = np.random.default_rng(0)
    box = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    box.apply_translation((0.5, 0, 0))
    tet = trimesh.Trimesh(
        vertices=[[0, 0, 3], [1, 0, 3], [0, 1, 3], [0, 0, 4]],
        faces=[[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        process=False,
    )
    # Colours that 8 bits hold exactly (k / 255).
    box_rgb = rng.integers(0, 256, size=(len(box.faces), 3))
    return box, tet, box_rgb


def test_ply_round_trip_face_colours(tmp_path):
    import trimesh

    box, _, rgb = _two_meshes()
    box.visual.face_colors = np.column_stack([rgb, np.full(len(rgb), 255)])
    path = tmp_path / "box.ply"
    path.write_bytes(box.export(file_type="ply"))
    loaded = mesh.load(path)
    want = box.vertices[box.faces]
    got = _triangles(loaded)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(_np(loaded.scene.albedo), rgb / 255.0, atol=1e-7)
    assert np.all(_np(loaded.scene.emission) == 0.0)
    # Outward normals of the (closed, consistently wound) box.
    np.testing.assert_allclose(_np(loaded.scene.normal), box.face_normals, atol=1e-6)
    # ascii export reads the same.
    path_ascii = tmp_path / "box_ascii.ply"
    path_ascii.write_bytes(trimesh.exchange.ply.export_ply(box, encoding="ascii"))
    ascii_loaded = mesh.load(path_ascii)
    np.testing.assert_allclose(_triangles(ascii_loaded), want, atol=1e-6)
    np.testing.assert_array_equal(
        _np(ascii_loaded.scene.albedo), _np(loaded.scene.albedo)
    )


def test_ply_round_trip_vertex_colours(tmp_path):
    _, tet, _ = _two_meshes()
    vrgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [51, 102, 153]])
    tet.visual.vertex_colors = np.column_stack([vrgb, np.full(4, 255)])
    path = _write_bytes(tmp_path / "tet.ply", tet.export(file_type="ply"))
    loaded = mesh.load(path)
    np.testing.assert_allclose(_triangles(loaded), tet.vertices[tet.faces], atol=1e-6)
    np.testing.assert_allclose(
        _np(loaded.scene.albedo), (vrgb / 255.0)[tet.faces].mean(axis=1), atol=1e-6
    )


PLY_ASCII = """ply
format ascii 1.0
comment quad and triangle; emission as face properties
element vertex 5
property float x
property float y
property float z
element face 2
property list uchar int vertex_indices
property uchar red
property uchar green
property uchar blue
property float emission_red
property float emission_green
property float emission_blue
end_header
0 0 0
1 0 0
1 1 0
0 1 0
0 0 1
4 0 1 2 3 255 0 51 0 0 0
3 0 4 1 10 10 10 1.5 2.5 3.5
"""


def test_ply_polygons_and_emission_convention(tmp_path):
    loaded = mesh.load(_write(tmp_path, "lamp.ply", PLY_ASCII))
    s = loaded.scene
    assert s.v0.shape == (3, 3)
    assert np.asarray(s.emitters).tolist() == [2]
    np.testing.assert_allclose(_np(s.emission)[2], [1.5, 2.5, 3.5])
    np.testing.assert_allclose(_np(s.albedo)[:2], [[1.0, 0.0, 0.2]] * 2)
    np.testing.assert_allclose(_np(s.area), [0.5, 0.5, 0.5], rtol=1e-6)


def test_ply_binary_variable_polygons_big_endian(tmp_path):
    header = (
        b"ply\nformat binary_big_endian 1.0\nelement vertex 5\n"
        b"property double x\nproperty double y\nproperty double z\n"
        b"property float red\nproperty float green\nproperty float blue\n"
        b"element face 2\nproperty list uchar uint vertex_indices\nend_header\n"
    )
    verts = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1)]
    body = b"".join(struct.pack(">3d3f", *v, 0.25, 0.5, 0.75) for v in verts)
    body += struct.pack(">B4I", 4, 0, 1, 2, 3) + struct.pack(">B3I", 3, 0, 4, 1)
    loaded = mesh.load(_write_bytes(tmp_path / "mixed.ply", header + body))
    assert loaded.scene.v0.shape == (3, 3)
    np.testing.assert_allclose(_np(loaded.scene.albedo), [[0.25, 0.5, 0.75]] * 3)


def _write_bytes(path, data):
    path.write_bytes(data)
    return path


def test_ply_errors(tmp_path):
    no_colour = PLY_ASCII.replace(
        "property uchar red\nproperty uchar green\nproperty uchar blue\n", ""
    )
    no_colour = no_colour.replace(" 255 0 51", "").replace(" 10 10 10", "")  # fmt: skip
    path = _write(tmp_path, "grey.ply", no_colour)
    with pytest.raises(SceneError, match=_named(path) + ".*no albedo"):
        mesh.load(path)
    path = _write(tmp_path, "short.ply", PLY_ASCII[: PLY_ASCII.rindex("3 0 4")])
    with pytest.raises(SceneError, match=_named(path) + ".*ends early"):
        mesh.load(path)
    path = _write(tmp_path, "bad.ply", "plx\n")
    with pytest.raises(SceneError, match=_named(path) + ".*not a PLY"):
        mesh.load(path)


def _glb_json(data: bytes) -> dict:
    (n,) = struct.unpack_from("<I", data, 12)
    return json.loads(data[20 : 20 + n])


def _glb_with_json(data: bytes, doc: dict) -> bytes:
    (n,) = struct.unpack_from("<I", data, 12)
    rest = data[20 + n :]
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def test_glb_round_trip_materials_colours_and_transforms(tmp_path):
    import trimesh
    from trimesh.visual.material import PBRMaterial

    box, tet, _ = _two_meshes()
    box.visual = trimesh.visual.TextureVisuals(
        material=PBRMaterial(
            name="lamp",
            baseColorFactor=[51, 102, 204, 255],
            emissiveFactor=[0.5, 0.25, 1.0],
        )
    )
    vrgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [51, 102, 153]])
    tet.visual.vertex_colors = np.column_stack([vrgb, np.full(4, 255)])
    scene = trimesh.Scene()
    scene.add_geometry(box, geom_name="box", node_name="lamp-box")
    moved = np.eye(4)
    moved[:3, 3] = (0.0, 5.0, 0.0)
    moved[0, 0] = -1.0  # a mirror: the winding must be reversed
    scene.add_geometry(tet, geom_name="tet", node_name="tet-node", transform=moved)
    data = scene.export(file_type="glb")
    loaded = mesh.load(_write_bytes(tmp_path / "scene.glb", data))

    tet_world = tet.vertices[tet.faces] @ moved[:3, :3].T + moved[:3, 3]
    want_v = np.concatenate([box.vertices[box.faces], tet_world])
    want_albedo = np.concatenate(
        [
            np.broadcast_to(np.array([51, 102, 204]) / 255.0, (len(box.faces), 3)),
            (vrgb / 255.0)[tet.faces].mean(axis=1),
        ]
    )
    want_emission = np.concatenate(
        [np.broadcast_to([0.5, 0.25, 1.0], (len(box.faces), 3)), np.zeros((4, 3))]
    )
    got = _triangles(loaded)
    # Same triangles up to the order of each triangle's corners (mirror rewinds).
    got_s, got_a, got_e = _sorted(
        got, _np(loaded.scene.albedo), _np(loaded.scene.emission)
    )
    want_s, want_a, want_e = _sorted(want_v, want_albedo, want_emission)
    np.testing.assert_allclose(
        np.sort(got_s, axis=1), np.sort(want_s, axis=1), atol=1e-5
    )
    np.testing.assert_allclose(got_a, want_a, atol=1e-6)
    np.testing.assert_allclose(got_e, want_e, atol=1e-7)
    assert set(loaded.triangle_names) == {"lamp-box", "tet-node"}
    # The mirrored tetrahedron still has outward normals.
    idx = [i for i, n in enumerate(loaded.triangle_names) if n == "tet-node"]
    centre = tet_world.reshape(-1, 3).mean(axis=0)
    s = loaded.scene
    tri_centre = _np(s.v0)[idx] + (_np(s.e1)[idx] + _np(s.e2)[idx]) / 3.0
    assert np.all(np.einsum("ij,ij->i", _np(s.normal)[idx], tri_centre - centre) > 0)

    # KHR_materials_emissive_strength multiplies emissiveFactor.
    doc = _glb_json(data)
    doc["materials"][0]["extensions"] = {
        "KHR_materials_emissive_strength": {"emissiveStrength": 8.0}
    }
    doc["extensionsUsed"] = ["KHR_materials_emissive_strength"]
    strong = mesh.load(_write_bytes(tmp_path / "strong.glb", _glb_with_json(data, doc)))
    np.testing.assert_allclose(
        _np(strong.scene.emission).max(axis=0), [4.0, 2.0, 8.0], rtol=1e-6
    )
    # A required extension that is not supported is an error naming it.
    doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    path = _write_bytes(tmp_path / "draco.glb", _glb_with_json(data, doc))
    with pytest.raises(SceneError, match=_named(path) + ".*KHR_draco_mesh_compression"):
        mesh.load(path)


def test_gltf_without_albedo_is_an_error(tmp_path):
    import trimesh

    _, tet, _ = _two_meshes()
    data = trimesh.Scene({"tet": tet}).export(file_type="glb")
    doc = _glb_json(data)
    doc["meshes"][0]["primitives"][0].pop("material", None)
    doc["meshes"][0]["primitives"][0]["attributes"].pop("COLOR_0", None)
    path = _write_bytes(tmp_path / "plain.glb", _glb_with_json(data, doc))
    with pytest.raises(SceneError, match=_named(path) + ".*albedo is unknown"):
        mesh.load(path)


@pytest.mark.parametrize("embed", [False, True])
def test_gltf_with_external_or_embedded_buffers(tmp_path, embed):
    import trimesh

    box, _, _ = _two_meshes()
    box.visual.face_colors = [51, 102, 153, 255]
    files = trimesh.Scene({"box": box}).export(file_type="gltf", embed_buffers=embed)
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    loaded = mesh.load(tmp_path / "model.gltf")
    np.testing.assert_allclose(_triangles(loaded), box.vertices[box.faces], atol=1e-6)
    np.testing.assert_allclose(
        _np(loaded.scene.albedo), [[0.2, 0.4, 0.6]] * len(box.faces), atol=1e-7
    )
    if not embed:
        (tmp_path / "gltf_buffer_0.bin").unlink()
        with pytest.raises(SceneError, match="gltf_buffer_0.bin is missing"):
            mesh.load(tmp_path / "model.gltf")


def test_gltf_strips_and_fans_keep_the_winding():
    quad = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    strip = gltf.triangle_indices(5, np.array([0, 1, 2, 3]))
    fan = gltf.triangle_indices(6, np.array([0, 1, 3, 2]))
    for tri in (strip, fan):
        v = quad[tri]
        cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        np.testing.assert_allclose(cross, [(0, 0, 1)] * 2)


def test_other_formats_go_through_trimesh(tmp_path):
    """An STL (read by trimesh) has geometry but no colours: refused, naming it."""
    import trimesh

    path = tmp_path / "box.stl"
    trimesh.creation.box().export(path)
    with pytest.raises(SceneError, match="box.stl: no colours, so no albedo"):
        mesh.load(path)


# --- references outside the scene's folder (glTF buffers and images, MTL) ---------

_TRIANGLE = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)


def _gltf_doc(uri):
    """A one-triangle emitting glTF whose buffer is ``uri``."""
    return {
        "asset": {"version": "2.0"},
        "buffers": [{"uri": uri, "byteLength": 36}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}
        ],
        "materials": [{"emissiveFactor": [1, 1, 1]}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "material": 0}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
    }


def _data_uri(data: bytes) -> str:
    import base64

    return "data:application/octet-stream;base64," + base64.b64encode(data).decode()


def _scene_dir(tmp_path):
    """tmp_path/scene/ (the scene's folder) beside tmp_path/secret.bin."""
    (tmp_path / "secret.bin").write_bytes(_TRIANGLE)
    folder = tmp_path / "scene"
    folder.mkdir()
    return folder


def test_gltf_relative_and_data_uris_load(tmp_path):
    folder = _scene_dir(tmp_path)
    (folder / "buffers").mkdir()
    (folder / "buffers" / "tri.bin").write_bytes(_TRIANGLE)
    for name, uri in (
        ("beside.gltf", "buffers/tri.bin"),
        ("escaped.gltf", "buffers/%74ri.bin"),
        ("inline.gltf", _data_uri(_TRIANGLE)),
    ):
        path = _write(folder, name, json.dumps(_gltf_doc(uri)))
        assert mesh.load(path).scene.v0.shape == (1, 3)


@pytest.mark.parametrize(
    "uri, why",
    [
        ("/etc/passwd", "is an absolute path"),
        ("/dev/zero", "is an absolute path"),
        ("../secret.bin", "leads outside the scene's folder"),
        ("../../secret.bin", "leads outside the scene's folder"),
        ("buffers/../../secret.bin", "leads outside the scene's folder"),
        ("%2e%2e/secret.bin", "leads outside the scene's folder"),
        ("file:///etc/passwd", "is an absolute URI"),
        ("http://example.com/tri.bin", "is an absolute URI"),
        ("//server/share/tri.bin", "is an absolute URI"),
        ("tri%00.bin", "holds a NUL character"),
    ],
)
def test_gltf_buffer_uri_outside_the_folder_is_refused(tmp_path, uri, why):
    path = _write(_scene_dir(tmp_path), "scene.gltf", json.dumps(_gltf_doc(uri)))
    message = _named(path) + ": buffer 0 uri " + re.escape(repr(uri)) + " " + why
    with pytest.raises(SceneError, match=message):
        mesh.load(path)


def test_gltf_uri_through_a_symlink_out_of_the_folder_is_refused(tmp_path):
    folder = _scene_dir(tmp_path)
    (folder / "link.bin").symlink_to(tmp_path / "secret.bin")
    (folder / "linked").symlink_to(tmp_path, target_is_directory=True)
    for uri in ("link.bin", "linked/secret.bin"):
        path = _write(folder, "scene.gltf", json.dumps(_gltf_doc(uri)))
        with pytest.raises(SceneError, match=re.escape(repr(uri)) + " leads outside"):
            mesh.load(path)


def test_gltf_image_uri_outside_the_folder_is_refused(tmp_path):
    """Images are not read (textures are ignored), but a hostile URI is refused."""
    doc = _gltf_doc(_data_uri(_TRIANGLE))
    doc["images"] = [{"uri": "texture.png"}, {"uri": "/etc/shadow"}]
    path = _write(_scene_dir(tmp_path), "scene.gltf", json.dumps(doc))
    with pytest.raises(SceneError, match=_named(path) + ": image 1 uri '/etc/shadow'"):
        mesh.load(path)


def test_glb_external_buffer_outside_the_folder_is_refused(tmp_path):
    """A .glb may name external buffers too; the same rule applies."""
    text = json.dumps(_gltf_doc("../secret.bin")).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    data = b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body
    path = _write_bytes(_scene_dir(tmp_path) / "scene.glb", data)
    with pytest.raises(SceneError, match=_named(path) + ".*'../secret.bin' leads"):
        mesh.load(path)


def test_obj_material_library_outside_the_folder_is_refused(tmp_path):
    folder = _scene_dir(tmp_path)
    _write(tmp_path, "scene.mtl", MTL)
    for spec in ("../scene.mtl", str(tmp_path / "scene.mtl")):
        path = _write(folder, "scene.obj", OBJ.replace("scene.mtl", spec))
        with pytest.raises(
            SceneError, match=_named(path) + ": line 1: material library .*refused"
        ):
            mesh.load(path)


def test_a_referenced_name_too_long_for_the_file_system_is_not_found(tmp_path):
    # Path.is_file() raises on ENAMETOOLONG (Python 3.11): the loaders say "not found"
    long = "x" * 300
    path = _write(tmp_path, "scene.obj", OBJ.replace("scene.mtl", long + ".mtl"))
    with pytest.raises(SceneError, match=_named(path) + ": line 1: .* not found"):
        mesh.load(path)
    gltf = _write(tmp_path, "scene.gltf", json.dumps(_gltf_doc(long + ".bin")))
    with pytest.raises(SceneError, match=_named(gltf) + ": buffer 0 file .* missing"):
        mesh.load(gltf)


# --- hostile files: one SceneError line naming the file ----------------------------

_GARBAGE = np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes()
_PLY_HEAD = PLY_ASCII.split("end_header\n")[0] + "end_header\n"
_BINARY_PLY = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
    b"property float y\nproperty float z\nelement face {faces}\n"
    b"property list uchar int vertex_indices\nproperty float red\n"
    b"property float green\nproperty float blue\nend_header\n"
)


def _gltf_edit(edit):
    doc = _gltf_doc(_data_uri(_TRIANGLE))
    edit(doc)
    return json.dumps(doc)


def _binary_ply(corner, faces=b"1"):
    face = struct.pack("<B3i3f", 3, 0, 1, corner, 0.5, 0.5, 0.5)
    return _BINARY_PLY.replace(b"{faces}", faces) + _TRIANGLE + face


HOSTILE = {
    # empty files and binary garbage, in every format
    **{f"empty.{ext}": b"" for ext in ("obj", "ply", "gltf", "glb", "stl", "off")},
    **{f"garbage.{ext}": _GARBAGE for ext in ("obj", "ply", "gltf", "glb", "stl")},
    "zeros.obj": b"\0" * 1000,
    "utf16.obj": OBJ.encode("utf-16"),
    # NaN, infinite and too large coordinates
    "nan.obj": OBJ.replace("v 0 1 0", "v 0 nan 0"),
    "inf.obj": OBJ.replace("v 0 1 0", "v 0 1e999 0"),
    "far.obj": OBJ.replace("v 0 1 0", "v 0 1e300 0"),
    "beyond_float32.obj": OBJ.replace("v 0 1 0", "v 0 1e39 0"),
    "nan.ply": _PLY_HEAD + "0 0 0\n1 nan 0\n1 1 0\n0 1 0\n0 0 1\n"
    + PLY_ASCII.split("0 0 1\n", 1)[1],
    "nan_transform.gltf": _gltf_edit(
        lambda d: d["nodes"][0].update(matrix=[1e999] * 16)
    ),
    # indices out of range
    "index_high.obj": OBJ + "f 1 2 99\n",
    "index_negative.obj": OBJ + "f 1 2 -99\n",
    "index_zero.obj": OBJ + "f 0 1 2\n",
    "index_huge.obj": OBJ + "f 1 2 99999999999999999999999\n",
    "index_high.ply": PLY_ASCII.replace("3 0 4 1", "3 0 4 9"),
    "index_negative.ply": PLY_ASCII.replace("3 0 4 1", "3 0 4 -1"),
    "index_high_binary.ply": _binary_ply(2**31 - 1),
    "index_negative_binary.ply": _binary_ply(-2),
    "index_high.gltf": _gltf_edit(
        lambda d: (
            d["buffers"].append({"uri": _data_uri(struct.pack("<3I", 0, 1, 7))}),
            d["bufferViews"].append({"buffer": 1, "byteLength": 12}),
            d["accessors"].append(
                {"bufferView": 1, "componentType": 5125, "count": 3, "type": "SCALAR"}
            ),
            d["meshes"][0]["primitives"][0].update(indices=1),
        )
    ),
    # only degenerate triangles
    "degenerate.obj": "mtllib scene.mtl\nusemtl lamp\nv 0 0 0\nv 1 0 0\nv 2 0 0\n"
    "f 1 2 3\nf 1 1 2\n",
    "tiny.obj": "mtllib scene.mtl\nusemtl lamp\nv 0 0 0\nv 1e-30 0 0\nv 0 1e-30 0\n"
    "f 1 2 3\n",
    "degenerate.ply": _PLY_HEAD.replace("vertex 5", "vertex 3")
    .replace("face 2", "face 1")
    + "0 0 0\n1 0 0\n2 0 0\n3 0 1 2 255 255 255 1 1 1\n",
    "degenerate.gltf": _gltf_edit(lambda d: d["nodes"][0].update(scale=[0, 0, 0])),
    # counts that would exhaust memory or time
    "huge_count.ply": _PLY_HEAD.replace("vertex 5", "vertex 1000000000000") + "0 0 0\n",
    "huge_faces_binary.ply": _binary_ply(2, faces=b"4000000000"),
    "rows_beyond_data.ply": _PLY_HEAD.replace("face 2", "face 900000") + "0 0 0\n" * 5,
    "huge_count.gltf": _gltf_edit(lambda d: d["accessors"][0].update(count=10**12)),
    "huge_zero_accessor.gltf": _gltf_edit(
        lambda d: (
            d["accessors"][0].pop("bufferView"),
            d["accessors"][0].update(count=10**12),
        )
    ),
    "negative_count.gltf": _gltf_edit(lambda d: d["accessors"][0].update(count=-3)),
    # "count": 1e400 is an infinite float: int() raised OverflowError, a traceback
    "infinite_count.gltf": _gltf_edit(
        lambda d: d["accessors"][0].update(count=float("inf"))
    ),
    "negative_offset.gltf": _gltf_edit(
        lambda d: d["bufferViews"][0].update(byteOffset=-12)
    ),
    "node_bomb.gltf": _gltf_edit(
        lambda d: d.update(
            nodes=[{"children": [1] * 50}]
            + [{"children": [i + 2] * 50} for i in range(30)]
            + [{"mesh": 0}]
        )
    ),
    "node_cycle.gltf": _gltf_edit(
        lambda d: d.update(nodes=[{"mesh": 0, "children": [1]}, {"children": [0]}])
    ),
    "deep.gltf": '{"asset": {"version": "2.0"}, "x": '
    + "[" * 100000
    + "]" * 100000
    + "}",
    # malformed structures
    "bad_colour.gltf": _gltf_edit(
        lambda d: d["materials"][0].update(
            pbrMetallicRoughness={"baseColorFactor": "red"}
        )
    ),
    "bad_rotation.gltf": _gltf_edit(lambda d: d["nodes"][0].update(rotation=[1])),
    "bad_strength.gltf": _gltf_edit(
        lambda d: d["materials"][0].update(
            extensions={"KHR_materials_emissive_strength": {"emissiveStrength": "x"}}
        )
    ),
    "uri_not_a_string.gltf": _gltf_edit(lambda d: d["buffers"][0].update(uri=5)),
    # indices that Python's lists would take (-1: the last entry, True: 1)
    **{
        f"{what}_{label}.gltf": _gltf_edit(edit(value))
        for what, edit in {
            "mesh": lambda v: lambda d: d["nodes"][0].update(mesh=v),
            "position": lambda v: lambda d: d["meshes"][0]["primitives"][0][
                "attributes"
            ].update(POSITION=v),
            "buffer_view": lambda v: lambda d: d["accessors"][0].update(bufferView=v),
            "buffer": lambda v: lambda d: d["bufferViews"][0].update(buffer=v),
            "scene_node": lambda v: lambda d: d["scenes"][0].update(nodes=[v]),
            "scene": lambda v: lambda d: d.update(scene=v),
        }.items()
        for label, value in (("minus_one", -1), ("true", True), ("half", 0.5))
    },
    # numbers that Python's float and int take, but no mesh format writes
    "underscore.obj": OBJ.replace("v 0 1 0", "v 0 1_0 0"),
    "arabic_index.obj": OBJ + "f 1 2 \u0663\n",
    "underscore.ply": PLY_ASCII.replace("1 1 0", "1_0 1 0", 1),
    # PLY values outside their declared type, lists of negative or absurd length
    "colour_beyond_uchar.ply": PLY_ASCII.replace("255 0 51", "300 0 51"),
    "list_negative.ply": PLY_ASCII.replace("3 0 4 1 10", "-2 0 4 1 10"),
    "index_not_whole.ply": PLY_ASCII.replace("3 0 4 1 10", "3 0 4 0.5 10"),
    "index_not_whole_binary.ply": _BINARY_PLY.replace(b"{faces}", b"1").replace(
        b"list uchar int", b"list uchar float"
    ) + _TRIANGLE + struct.pack("<B3f3f", 3, 0, 1, 1.5, 0.5, 0.5, 0.5),
    "list_negative_binary.ply": _BINARY_PLY.replace(b"{faces}", b"1").replace(
        b"list uchar int", b"list int int"
    ) + _TRIANGLE + struct.pack("<i3i3f", -5, 0, 1, 2, 0.5, 0.5, 0.5),
    "list_huge_binary.ply": _BINARY_PLY.replace(b"{faces}", b"1").replace(
        b"list uchar int", b"list int int"
    ) + _TRIANGLE + struct.pack("<i3i3f", 2**31 - 1, 0, 1, 2, 0.5, 0.5, 0.5),
    "count_not_whole.gltf": _gltf_edit(lambda d: d["accessors"][0].update(count=2.5)),
    "byte_length_infinite.gltf": _gltf_edit(
        lambda d: d["bufferViews"][0].update(byteLength=float("inf"))
    ),
    "stride_negative.gltf": _gltf_edit(
        lambda d: d["bufferViews"][0].update(byteStride=-12)
    ),
    "truncated.glb": b"glTF" + struct.pack("<IIII", 2, 10**9, 10**9, 0x4E4F534A),
    "hot_emission.obj": OBJ.replace("scene.mtl", "hot.mtl"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_file_gives_one_scene_error_naming_it(tmp_path, name):
    _write(tmp_path, "scene.mtl", MTL)
    _write(tmp_path, "hot.mtl", MTL.replace("Ke 4 4 4", "Ke 1e35 1 1"))
    data = HOSTILE[name]
    data = data if isinstance(data, bytes) else data.encode()
    path = _write_bytes(tmp_path / name, data)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no numpy noise on the way
        with pytest.raises(SceneError) as caught:
            mesh.load(path)
    message = str(caught.value)
    assert message.startswith(str(path))
    assert "\n" not in message


def test_a_file_too_large_is_refused_before_it_is_read(tmp_path):
    from mcrender.scenes.loaders import common

    path = tmp_path / "huge.obj"
    with open(path, "wb") as f:  # sparse: no disk space used
        f.truncate(common.MAX_FILE_BYTES + 1)
    size = f"{common.MAX_FILE_BYTES + 1:,} bytes, more than the 256 MiB"
    with pytest.raises(SceneError, match=_named(path) + ": " + size):
        mesh.load(path)


def test_a_fifo_is_refused_without_waiting(tmp_path):
    import os

    path = tmp_path / "pipe.obj"
    os.mkfifo(path)
    with pytest.raises(SceneError, match=_named(path) + ": not a regular file"):
        mesh.load(path)


def test_too_many_triangles_are_refused(tmp_path, monkeypatch):
    """The bound is checked while reading, before arrays are made for the triangles
    (a smaller bound here, so that the test file stays small)."""
    from mcrender.scenes import tables
    from mcrender.scenes.loaders import obj

    monkeypatch.setattr(obj, "MAX_TRIANGLES", 3)
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "many.obj", OBJ + "f 1 2 4\nf 2 3 4\n")
    with pytest.raises(SceneError, match=_named(path) + ": 4 triangles, more than"):
        mesh.load(path)
    monkeypatch.setattr(tables, "MAX_TRIANGLES", 1)  # every format, after reading
    path = _write(tmp_path, "two.ply", PLY_ASCII)
    with pytest.raises(SceneError, match=_named(path) + ": 3 triangles, more than"):
        mesh.load(path)


# --- scene discovery and the camera ----------------------------------------------

def _camera_file(folder, name="camera.json", **edits):
    """The Cornell box's camera.json at 8 x 6 pixels, with ``edits``."""
    doc = json.loads((SHARED / "camera.json").read_text())
    return _write(folder, name, json.dumps({**doc, "resolution_wh": [8, 6], **edits}))


def test_a_scene_file_has_the_camera_beside_it(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "multi_light.obj", OBJ)
    assert mesh.load(path).camera is None
    _camera_file(tmp_path)
    assert mesh.load(path).camera == Camera.from_json(tmp_path / "camera.json")


def test_a_folder_with_one_mesh_file_of_any_name_loads(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    _write(tmp_path, "multi_light.obj", OBJ)
    _camera_file(tmp_path)
    _write(tmp_path, "README.md", "notes")
    loaded = mesh.load(tmp_path)
    assert loaded.source == str(tmp_path / "multi_light.obj")
    assert loaded.name == tmp_path.name and loaded.camera.width == 8
    # Without camera.json it loads too, with no camera.
    (tmp_path / "camera.json").unlink()
    assert mesh.load(tmp_path).camera is None


def test_a_folder_with_several_mesh_files_lists_them(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    _write(tmp_path, "a.obj", OBJ)
    _write(tmp_path, "b.ply", PLY_ASCII)
    listed = r": directory holds 2 mesh files \(a.obj, b.ply\)"
    with pytest.raises(SceneError, match=_named(tmp_path) + listed):
        mesh.load(tmp_path)
    # One of them named scene.* decides.
    _write(tmp_path, "scene.ply", PLY_ASCII)
    assert mesh.load(tmp_path).source == str(tmp_path / "scene.ply")


def test_a_folder_without_mesh_files(tmp_path):
    _camera_file(tmp_path)
    with pytest.raises(SceneError, match=_named(tmp_path) + ": directory holds no"):
        mesh.load(tmp_path)


def test_camera_argument_overrides_the_scene_camera(tmp_path):
    _write(tmp_path, "scene.mtl", MTL)
    path = _write(tmp_path, "scene.obj", OBJ)
    _write(tmp_path, "camera.json", "{broken")  # not read when one is given
    other = _camera_file(tmp_path, "other.json", resolution_wh=[4, 2])
    for scene in (path, tmp_path):
        assert mesh.load(scene, camera=other).camera.width == 4
    assert mesh.load("cornell-box", camera=other).camera.height == 2
    broken = _named(tmp_path / "camera.json")
    with pytest.raises(SceneError, match=broken + ": invalid"):
        mesh.load(path)
    missing = tmp_path / "nope.json"
    with pytest.raises(SceneError, match=_named(missing) + ": camera file not found"):
        mesh.load(path, camera=missing)
