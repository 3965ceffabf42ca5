"""Pinhole camera: a static description (host) and its pixel -> ray map (pure jnp).

The camera follows the convention of the Cornell box's ``camera.json``
(``mcrender/data/scenes/cornell-box/camera.json``)::

    forward = normalize(target - origin)
    right   = normalize(cross(forward, up))
    cam_up  = cross(right, forward)

    pixel (row i, col j) of a W x H image, row 0 at the top, offset (u, v) in [0, 1)^2:
    sx = 2 (j + u) / W - 1,   sy = 1 - 2 (i + v) / H,   t = tan(fov_y / 2)
    d  = normalize(forward + sx t (W/H) right + sy t cam_up),  the ray starts at origin.

``fov_y_deg`` is the full vertical angle, edge to edge of the film.  With (u, v)
uniform, the mean radiance over the pixel is the box-filtered pixel value.

:class:`Camera` is a frozen dataclass (hashable, never traced): pass it to jitted code
as a static argument or close over it.  :func:`ray` is pure and vmap-safe in
``pixel_index`` and ``u2``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from mcrender.scenes.base import SceneError
from mcrender.scenes.tables import MAX_COORDINATE
from mcrender.types import Ray

__all__ = ["Camera", "ray", "RENDER_BYTES_PER_PIXEL", "MAX_RENDER_BYTES"]

#: Host memory a render holds per pixel at its peak, in bytes (an estimate from
#: ``render.render`` and ``stats.harness.run``): the harness's float64 statistics of
#: a pixel -- 7 moment fields of the 4 channels of the estimate, of rays and of path
#: length, and the roulette fraction, 344 bytes -- live up to three times while
#: chunks are merged and blocks concatenated, beside their float32 device sums (at
#: few samples per pixel a chunk spans most pixels); the query rays, the image's
#: mean, variance and standard error and the EXR and PNG channels add the rest.
#: Measured: about 1.7 KB a pixel at 2 samples per pixel (the peak resident memory
#: of a 768 x 768 render of the Cornell box, less that of a 128 x 128 one).
RENDER_BYTES_PER_PIXEL = 2048

#: The largest render a camera may ask for, in bytes of host memory: at
#: :data:`RENDER_BYTES_PER_PIXEL`, 4.2 million pixels (2048 x 2048).  A larger
#: resolution is refused when the camera is made, before anything is allocated.
MAX_RENDER_BYTES = 8 * 2**30


def _vec3(name: str, value) -> tuple[float, float, float]:
    """3 finite numbers of magnitude at most ``MAX_COORDINATE`` (the scenes' bound:
    the float32 intersection test overflows beyond), as floats."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{name} must be 3 numbers, got {value!r}") from None
    if arr.shape != (3,) or isinstance(value, str):
        raise SceneError(f"{name} must be 3 numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise SceneError(f"{name} must be finite, got {value!r}")
    if np.abs(arr).max() > MAX_COORDINATE:
        raise SceneError(
            f"{name} must not exceed {MAX_COORDINATE:g} in magnitude, got {value!r}"
        )
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _positive_int(name: str, value) -> int:
    """``value`` if it is an integer >= 1 (not a bool, not a float)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise SceneError(f"{name} must be a positive integer, got {value!r}")
    if value <= 0:
        raise SceneError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera (host-side, static).

    Attributes:
        origin: centre of projection (world space).
        target: a point the camera looks at; ``forward = normalize(target - origin)``.
        up: world up hint; ``right = normalize(cross(forward, up))``.
        fov_y_deg: full vertical field of view in degrees, in (0, 180).
        width: image width in pixels.
        height: image height in pixels.

    Raises:
        SceneError: a non-finite, mis-shaped or too large vector, fov outside
            (0, 180), a resolution that is not a positive integer or whose render
            would need more than :data:`MAX_RENDER_BYTES`, ``target == origin`` or
            ``up`` parallel to the viewing direction.
    """

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_y_deg: float
    width: int
    height: int

    def __post_init__(self):
        origin = _vec3("origin", self.origin)
        target = _vec3("target", self.target)
        up = _vec3("up", self.up)
        fov = self.fov_y_deg
        if isinstance(fov, bool) or not isinstance(fov, (int, float, np.number)):
            raise SceneError(f"fov_y_deg must be a number, got {fov!r}")
        fov = float(fov)
        if not (math.isfinite(fov) and 0.0 < fov < 180.0):
            raise SceneError(f"fov_y_deg must lie in (0, 180) degrees, got {fov!r}")
        width = _positive_int("width", self.width)
        height = _positive_int("height", self.height)
        need = width * height * RENDER_BYTES_PER_PIXEL
        if need > MAX_RENDER_BYTES:
            raise SceneError(
                f"resolution {width}x{height} ({width * height:,} pixels) would need "
                f"about {need / 2**30:,.1f} GiB of memory for the render's per-pixel "
                f"statistics ({RENDER_BYTES_PER_PIXEL} bytes a pixel), more than the "
                f"{MAX_RENDER_BYTES / 2**30:g} GiB allowed"
            )
        forward = np.subtract(target, origin)
        if np.linalg.norm(forward) <= 1e-12 * max(1.0, np.abs(origin).max()):
            raise SceneError(f"target must differ from origin, both are {origin}")
        forward = forward / np.linalg.norm(forward)
        up_arr = np.asarray(up)
        if np.linalg.norm(np.cross(forward, up_arr)) <= 1e-6 * np.linalg.norm(up_arr):
            raise SceneError(
                f"up {up} must not be parallel to the viewing direction "
                f"{tuple(forward.tolist())}"
            )
        for name, value in (
            ("origin", origin),
            ("target", target),
            ("up", up),
            ("fov_y_deg", fov),
            ("width", width),
            ("height", height),
        ):
            object.__setattr__(self, name, value)

    # --- construction -----------------------------------------------------------

    @classmethod
    def from_json(cls, path) -> Camera:
        """Read a ``camera.json`` (the Cornell box's format).

        Required keys: ``origin``, ``target``, ``up`` (3 numbers each), ``fov_y_deg``
        (full vertical angle, degrees) and ``resolution_wh`` ([W, H], positive
        integers).  ``model``, where present, must be ``"pinhole"``.  Other keys (notes,
        clip distances, the Mitsuba matrix) are ignored.

        Raises:
            SceneError: missing or unreadable file, invalid JSON, a missing key or a
                bad value; the message names the file and the key.
        """
        path = Path(path)
        try:
            # a byte-order mark (some editors write one) is not part of the JSON
            text = path.read_text(encoding="utf-8-sig")
        except FileNotFoundError:
            raise SceneError(f"{path}: camera file not found") from None
        except (OSError, UnicodeDecodeError) as err:
            raise SceneError(f"{path}: cannot read camera file ({err})") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise SceneError(
                f"{path}: invalid JSON at line {err.lineno} column {err.colno}: "
                f"{err.msg}"
            ) from None
        except RecursionError:  # '[' * 100000: a traceback before
            raise SceneError(f"{path}: invalid JSON (nested too deeply)") from None
        if not isinstance(doc, dict):
            raise SceneError(f"{path}: a camera must be a JSON object")
        model = doc.get("model", "pinhole")
        if model != "pinhole":
            raise SceneError(f"{path}: model must be 'pinhole', got {model!r}")
        for key in ("origin", "target", "up", "fov_y_deg", "resolution_wh"):
            if key not in doc:
                raise SceneError(f"{path}: missing key {key!r}")
        res = doc["resolution_wh"]
        if not (isinstance(res, list) and len(res) == 2):
            raise SceneError(
                f"{path}: resolution_wh must be [width, height], got {res!r}"
            )
        try:
            width = _positive_int("resolution_wh[0] (width)", res[0])
            height = _positive_int("resolution_wh[1] (height)", res[1])
            return cls(
                origin=doc["origin"],
                target=doc["target"],
                up=doc["up"],
                fov_y_deg=doc["fov_y_deg"],
                width=width,
                height=height,
            )
        except SceneError as err:
            raise SceneError(f"{path}: {err}") from None

    def with_resolution(self, width: int, height: int) -> Camera:
        """The same camera with another image size (the fov stays vertical)."""
        return dataclasses.replace(self, width=width, height=height)

    # --- derived quantities (host) ------------------------------------------------

    @property
    def num_pixels(self) -> int:
        """W * H."""
        return self.width * self.height

    @property
    def aspect(self) -> float:
        """W / H."""
        return self.width / self.height

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward, right, cam_up): the orthonormal camera frame (float64)."""
        forward = np.subtract(self.target, self.origin)
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right = right / np.linalg.norm(right)
        cam_up = np.cross(right, forward)
        return forward, right, cam_up


def ray(cam: Camera, pixel_index, u2) -> Ray:
    """The primary ray through pixel ``pixel_index`` at sub-pixel offset ``u2``.

    Row ``i = pixel_index // W`` counts from the top, column ``j = pixel_index % W``
    from the left; ``u2 = (u, v)`` in [0, 1)^2 moves right and down within the pixel
    (see the module docstring for the formula).  Pure jnp; ``cam`` is static.

    Args:
        cam: the camera.
        pixel_index: int [...] pixel index in row-major order.
        u2: float [..., 2] uniform offset within the pixel (same batch shape as
            ``pixel_index``; usually both are single samples under ``vmap``).

    Returns:
        ``Ray`` with origin [..., 3] (the camera origin) and unit direction [..., 3].
    """
    forward, right, cam_up = cam.basis()
    tan_half = math.tan(math.radians(cam.fov_y_deg) / 2.0)
    width, height = cam.width, cam.height
    forward = jnp.asarray(forward, jnp.float32)
    right_scaled = jnp.asarray(right * (tan_half * width / height), jnp.float32)
    up_scaled = jnp.asarray(cam_up * tan_half, jnp.float32)

    index = jnp.asarray(pixel_index, jnp.int32)
    row = (index // width).astype(jnp.float32)
    col = (index % width).astype(jnp.float32)
    u2 = jnp.asarray(u2, jnp.float32)
    sx = 2.0 * (col + u2[..., 0]) / width - 1.0
    sy = 1.0 - 2.0 * (row + u2[..., 1]) / height
    # Explicit shapes: the tests run with jax_numpy_rank_promotion="raise".
    lead = (1,) * sx.ndim
    d = (
        forward.reshape(lead + (3,))
        + sx[..., None] * right_scaled.reshape(lead + (3,))
        + sy[..., None] * up_scaled.reshape(lead + (3,))
    )
    d = d / jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True))
    origin = jnp.broadcast_to(jnp.asarray(cam.origin, jnp.float32), d.shape)
    return Ray(origin=origin, direction=d)
