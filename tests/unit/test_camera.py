"""Pinhole camera: the pixel -> ray map of camera.json, and camera.json validation."""

import json
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender.scenes import camera as cam_mod
from mcrender.scenes import mesh, triangles
from mcrender.scenes.base import SceneError
from mcrender.scenes.camera import Camera
from mcrender.types import Ray

CORNELL_JSON = mesh._scenes_root() / "cornell-box" / "camera.json"


def _cornell(width=129, height=129):
    return Camera(
        origin=(0.0, 0.0, 3.9),
        target=(0.0, 0.0, 0.0),
        up=(0.0, 1.0, 0.0),
        fov_y_deg=39.3077,
        width=width,
        height=height,
    )


def _dir(cam, row, col, u, v):
    r = cam_mod.ray(cam, row * cam.width + col, jnp.array([u, v]))
    return np.asarray(r.direction, dtype=np.float64), np.asarray(r.origin)


def _angle(a, b):
    c = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def test_centre_pixel_looks_at_target():
    cam = _cornell()
    d, origin = _dir(cam, 64, 64, 0.5, 0.5)
    np.testing.assert_allclose(d, [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(origin, [0.0, 0.0, 3.9], rtol=1e-7)


def test_edges_and_corners_make_the_half_fov():
    cam = _cornell()
    forward = np.array([0.0, 0.0, -1.0])
    half = 39.3077 / 2.0
    top_mid, _ = _dir(cam, 0, 64, 0.5, 0.0)
    assert abs(_angle(top_mid, forward) - half) < 1e-4
    t = math.tan(math.radians(half))
    for row, col, u, v in [
        (0, 0, 0, 0),
        (0, 128, 1, 0),
        (128, 0, 0, 1),
        (128, 128, 1, 1),
    ]:
        d, _ = _dir(cam, row, col, u, v)
        # Seen from the side (projected on the forward-up plane) the corner ray is
        # at half the vertical fov, seen from above at half the horizontal fov.
        assert abs(_angle(d * [0, 1, 1], forward) - half) < 1e-4
        assert abs(_angle(d * [1, 0, 1], forward) - half) < 1e-4
        assert (
            abs(_angle(d, forward) - math.degrees(math.atan(t * math.sqrt(2)))) < 1e-4
        )


def test_row_zero_is_the_top_and_red_wall_is_left():
    cam = _cornell()
    top, _ = _dir(cam, 0, 64, 0.5, 0.5)
    bottom, _ = _dir(cam, 128, 64, 0.5, 0.5)
    left, _ = _dir(cam, 64, 0, 0.5, 0.5)
    right, _ = _dir(cam, 64, 128, 0.5, 0.5)
    assert top[1] > 0 > bottom[1]
    assert left[0] < 0 < right[0]


def test_ray_matches_the_formula_for_a_wide_image():
    cam = _cornell(width=200, height=100)
    forward, right, up = cam.basis()
    t = math.tan(math.radians(cam.fov_y_deg) / 2)
    rng = np.random.default_rng(1)
    idx = rng.integers(0, cam.num_pixels, size=50)
    u2 = rng.uniform(size=(50, 2))
    rays = jax.vmap(lambda i, u: cam_mod.ray(cam, i, u))(
        jnp.asarray(idx), jnp.asarray(u2)
    )
    i, j = idx // 200, idx % 200
    sx = 2 * (j + u2[:, 0]) / 200 - 1
    sy = 1 - 2 * (i + u2[:, 1]) / 100
    d = forward + (sx * t * 2.0)[:, None] * right + (sy * t)[:, None] * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(rays.direction), d, atol=2e-6)
    assert isinstance(rays, Ray) and rays.origin.shape == (50, 3)
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(rays.direction), axis=1), 1, 1e-6
    )
    # Left edge centre: half the horizontal fov, tan = t * W/H.
    left, _ = _dir(cam, 50, 0, 0.0, 0.0)
    assert abs(math.tan(math.radians(_angle(left, forward))) - 2 * t) < 1e-5


def test_camera_is_static_under_jit():
    cam = _cornell(16, 16)
    f = jax.jit(cam_mod.ray, static_argnums=0)
    r = f(cam, jnp.int32(3), jnp.array([0.5, 0.5]))
    np.testing.assert_allclose(
        np.asarray(r.direction), np.asarray(cam_mod.ray(cam, 3, [0.5, 0.5]).direction)
    )
    assert hash(cam) == hash(_cornell(16, 16)) and cam == _cornell(16, 16)


def test_camera_sees_the_red_wall_on_the_left():
    loaded = mesh.load("cornell-box")
    cam = loaded.camera
    hit = triangles.intersect(loaded.scene, cam_mod.ray(cam, 64 * 128 + 10, [0.5, 0.5]))
    assert bool(hit.valid)
    assert loaded.triangle_names[int(hit.prim)] == "red-wall"
    for row, name in [(10, "ceiling"), (18, "light"), (120, "floor")]:
        r = cam_mod.ray(cam, row * 128 + 64, [0.5, 0.5])
        hit = triangles.intersect(loaded.scene, r)
        assert bool(hit.valid) and loaded.triangle_names[int(hit.prim)] == name
    # The top row looks out over the open front of the box (z > 1): no hit.
    hit = triangles.intersect(loaded.scene, cam_mod.ray(cam, 64, [0.5, 0.5]))
    assert not bool(hit.valid)


def test_from_json_reads_the_cornell_box():
    cam = Camera.from_json(CORNELL_JSON)
    assert cam == _cornell(128, 128)
    assert cam.with_resolution(32, 16) == _cornell(32, 16)
    assert cam.with_resolution(32, 16).fov_y_deg == cam.fov_y_deg


def _doc():
    return json.loads(CORNELL_JSON.read_text())


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.pop("origin"), "missing key 'origin'"),
        (lambda d: d.pop("resolution_wh"), "missing key 'resolution_wh'"),
        (lambda d: d.update(fov_y_deg=180), r"fov_y_deg must lie in \(0, 180\)"),
        (lambda d: d.update(fov_y_deg=0.0), r"fov_y_deg must lie in \(0, 180\)"),
        (lambda d: d.update(fov_y_deg="wide"), "fov_y_deg must be a number"),
        (lambda d: d.update(target=[0, float("nan"), 0]), "target must be finite"),
        (lambda d: d.update(up=[0, 1]), "up must be 3 numbers"),
        (lambda d: d.update(up=[0, 0, 1]), "up .* parallel"),
        (lambda d: d.update(target=[0, 0, 3.9]), "target must differ"),
        (lambda d: d.update(resolution_wh=[128.5, 128]), r"resolution_wh\[0\]"),
        (lambda d: d.update(resolution_wh=[128, 0]), r"resolution_wh\[1\]"),
        (lambda d: d.update(resolution_wh=[True, 1]), r"resolution_wh\[0\]"),
        (lambda d: d.update(resolution_wh=128), r"resolution_wh must be \[width"),
        (lambda d: d.update(model="orthographic"), "model must be 'pinhole'"),
        (lambda d: d.update(resolution_wh=[-4, 4]), r"resolution_wh\[0\]"),
        (lambda d: d.update(resolution_wh=["64", 64]), r"resolution_wh\[0\]"),
        (lambda d: d.update(resolution_wh=[64, None]), r"resolution_wh\[1\]"),
        (lambda d: d.update(resolution_wh=[64, 64, 1]), r"resolution_wh must be"),
        (lambda d: d.update(fov_y_deg=float("nan")), r"fov_y_deg must lie in"),
        (lambda d: d.update(fov_y_deg=float("inf")), r"fov_y_deg must lie in"),
        (lambda d: d.update(fov_y_deg=-30), r"fov_y_deg must lie in"),
        (lambda d: d.update(fov_y_deg=None), "fov_y_deg must be a number"),
        (lambda d: d.update(origin=[0, 0, 1e13]), "origin must not exceed"),
        (lambda d: d.update(origin=[0, 0, float("inf")]), "origin must be finite"),
    ],
)
def test_from_json_errors_name_file_and_key(tmp_path, edit, message):
    doc = _doc()
    edit(doc)
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(SceneError, match=re.escape(str(path)) + ": .*" + message):
        Camera.from_json(path)


def test_from_json_file_errors(tmp_path):
    path = tmp_path / "missing.json"
    with pytest.raises(SceneError, match=re.escape(str(path)) + ": camera file not"):
        Camera.from_json(path)
    path = tmp_path / "broken.json"
    path.write_text('{"origin": [0, 0,')
    with pytest.raises(SceneError, match=re.escape(str(path)) + ": invalid JSON"):
        Camera.from_json(path)
    path.write_text("[" * 100_000 + "]" * 100_000)  # a RecursionError traceback before
    deep = re.escape(str(path)) + ": .*nested too deeply"
    with pytest.raises(SceneError, match=deep):
        Camera.from_json(path)


def test_from_json_reads_past_a_byte_order_mark(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text("\ufeff" + json.dumps(_doc()), encoding="utf-8")
    assert Camera.from_json(path) == Camera.from_json(CORNELL_JSON)


def test_constructor_validates():
    with pytest.raises(SceneError, match="width must be a positive integer"):
        _cornell(width=0)
    with pytest.raises(SceneError, match="height must be a positive integer"):
        _cornell().with_resolution(4, -1)


@pytest.mark.parametrize(
    "width, height",
    [(100_000, 100_000), (3840, 2160), (2**31, 1), (1, 10**12)],
)
def test_a_resolution_whose_render_would_not_fit_is_refused(tmp_path, width, height):
    """The estimate (RENDER_BYTES_PER_PIXEL) against MAX_RENDER_BYTES, with the
    figure in the message, from camera.json and from with_resolution alike."""
    need = width * height * cam_mod.RENDER_BYTES_PER_PIXEL / 2**30
    message = rf"{width}x{height} .* about {need:,.1f} GiB .* more than the 8 GiB"
    doc = _doc()
    doc["resolution_wh"] = [width, height]
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(doc))
    named = re.escape(str(path)) + ": resolution "
    with pytest.raises(SceneError, match=named + message):
        Camera.from_json(path)
    with pytest.raises(SceneError, match=message):
        _cornell().with_resolution(width, height)


def test_the_largest_allowed_resolution_is_accepted():
    side = math.isqrt(cam_mod.MAX_RENDER_BYTES // cam_mod.RENDER_BYTES_PER_PIXEL)
    assert _cornell().with_resolution(side, side).num_pixels == side * side
    with pytest.raises(SceneError, match="GiB"):
        _cornell().with_resolution(side + 1, side + 1)
