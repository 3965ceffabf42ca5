"""Display-referred previews of linear renders: exposure, clamp, sRGB, 8-bit PNG.

Previews are for looking at, never for analysis (use :mod:`mcrender.io.exr`).  The
tone mapping is deliberately the simplest one that hides nothing: scale by
``2**exposure``, **clamp** to [0, 1] (no Reinhard or filmic curve, so a value that
reads as white is >= 1 after exposure and mid-grey means what it says), apply the
exact piecewise sRGB transfer function (IEC 61966-2-1), round to 8 bits.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from typing import Any

import numpy as np

from mcrender.io.exr import atomic_file

__all__ = [
    "encode_png",
    "preview_srgb8",
    "srgb_encode",
    "write_png_preview",
    "write_exr_and_preview",
    "write_render",
    "UNDEFINED_VARIANCE",
]

# IEC 61966-2-1 sRGB opto-electronic transfer function.
_SRGB_THRESHOLD = 0.0031308
_SRGB_SLOPE = 12.92
_SRGB_SCALE = 1.055
_SRGB_OFFSET = 0.055
_SRGB_GAMMA = 2.4


def srgb_encode(linear: Any) -> np.ndarray:
    """Encode linear values with the sRGB transfer function (IEC 61966-2-1).

    ``12.92 * v`` for ``v <= 0.0031308``, else ``1.055 * v**(1/2.4) - 0.055``.
    No clamping: values above 1 follow the power segment and negative values the
    linear one, so the function is defined (and monotonic) on all reals.

    Args:
        linear: array-like of linear values, nominally in [0, 1].

    Returns:
        The encoded values, same shape; float32 input stays float32, any other
        input gives float64.
    """
    values = np.asarray(linear)
    if values.dtype != np.float32:
        values = values.astype(np.float64)
    # Clip inside the power so the unused branch never sees negatives (no warnings).
    power = _SRGB_SCALE * np.maximum(values, _SRGB_THRESHOLD) ** (1 / _SRGB_GAMMA)
    encoded = np.where(
        values <= _SRGB_THRESHOLD, _SRGB_SLOPE * values, power - _SRGB_OFFSET
    )
    return encoded.astype(values.dtype, copy=False)


def preview_srgb8(rgb: Any, exposure: float = 0.0) -> np.ndarray:
    """Tone-map a linear image to 8-bit sRGB: ``2**exposure`` scale, clamp, OETF.

    Args:
        rgb: ``[H, W, 3]`` finite linear image.
        exposure: exposure adjustment in stops (EV): values are multiplied by
            ``2**exposure`` before clamping.

    Returns:
        ``[H, W, 3]`` uint8 sRGB-encoded image.

    Raises:
        ValueError: wrong shape, non-numeric dtype, non-finite pixels or exposure.
    """
    image = np.asarray(rgb)
    if image.ndim != 3 or image.shape[-1] != 3 or 0 in image.shape:
        raise ValueError(
            f"rgb must have shape [H, W, 3] with H, W >= 1, got {image.shape}"
        )
    if image.dtype.kind not in "biuf":
        raise ValueError(f"rgb must be a real numeric array, got dtype {image.dtype}")
    if not math.isfinite(exposure):
        raise ValueError(f"exposure must be finite, got {exposure}")
    image = image.astype(np.float64)
    bad = ~np.isfinite(image)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"rgb has {int(bad.sum())} non-finite value(s), first at index {first}"
        )
    display = np.clip(image * 2.0**exposure, 0.0, 1.0)
    return np.rint(srgb_encode(display) * 255.0).astype(np.uint8)


def write_png_preview(path: str | os.PathLike, rgb: Any, exposure: float = 0.0) -> None:
    """Write an 8-bit sRGB PNG preview of a linear image, atomically.

    The image is tone-mapped by :func:`preview_srgb8` (``2**exposure`` scale,
    clamp to [0, 1], sRGB OETF, 8 bits) and stored as an 8-bit RGB PNG (no alpha)
    with an ``sRGB`` chunk and a ``Description`` text (:func:`encode_png`).
    The file appears only once complete (temporary file plus :func:`os.replace`).

    Args:
        path: destination ``.png`` file; its folder must exist.
        rgb: ``[H, W, 3]`` finite linear image.
        exposure: exposure adjustment in stops (EV).

    Raises:
        ValueError: as :func:`preview_srgb8`.
        FileNotFoundError: the destination folder does not exist.
    """
    pixels = preview_srgb8(rgb, exposure)
    metadata = {
        "Description": (
            f"mcrender preview: exposure {exposure:+g} EV, clamp to [0, 1], "
            "sRGB OETF, 8-bit"
        )
    }
    with atomic_file(path) as stream:
        stream.write(encode_png(pixels, metadata))


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(data, zlib.crc32(kind))
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def encode_png(pixels: np.ndarray, text: dict[str, str] | None = None) -> bytes:
    """The bytes of an 8-bit RGB PNG of ``pixels`` (``[H, W, 3]`` uint8, sRGB).

    Written here rather than through an image library: the PNG format (ISO/IEC
    15948) needs only zlib, and importing matplotlib to write one took 0.27 s of a
    warm ``mcrender render`` (``benchmarks/README.md``, "Start-up").  Rows use
    filter type 0 (none); an ``sRGB`` chunk (perceptual intent) says how to show
    the values; ``text`` becomes Latin-1 ``tEXt`` chunks.
    """
    pixels = np.ascontiguousarray(pixels)
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[-1] != 3:
        raise ValueError(f"pixels must be uint8 [H, W, 3], got {pixels.dtype} "
                         f"{pixels.shape}")  # fmt: skip
    height, width, _ = pixels.shape
    rows = np.zeros((height, 1 + 3 * width), np.uint8)  # filter byte 0, then RGB
    rows[:, 1:] = pixels.reshape(height, 3 * width)
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunks = [_png_chunk(b"IHDR", header), _png_chunk(b"sRGB", b"\x00")]
    for key, value in (text or {}).items():
        entry = key.encode("latin-1") + b"\x00" + value.encode("latin-1", "replace")
        chunks.append(_png_chunk(b"tEXt", entry))
    chunks.append(_png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)))
    chunks.append(_png_chunk(b"IEND", b""))
    return b"\x89PNG\r\n\x1a\n" + b"".join(chunks)


#: The EXR attribute of an image rendered with one sample per pixel.
UNDEFINED_VARIANCE = "undefined: 1 sample per pixel (no variance or stderr channels)"


def write_exr_and_preview(path, image, attributes: dict, exposure=0.0) -> None:
    """An image's EXR (RGB, per-pixel variance and standard errors, rays per sample;
    settings as attributes) and its sRGB PNG preview beside it.

    With one sample per pixel the per-pixel variance is undefined (0/0): the mean is
    written, the variance and stderr channels are left out and the attribute
    ``variance`` says why, so a reader sees "no error bars", never a NaN or a
    made-up 0.

    A partial image (stopped at a time limit) also has a ``samples`` channel, the
    samples each pixel holds (uint32), and the attributes ``partial`` (true),
    ``spp`` (the fewest any pixel holds), ``spp_asked`` and ``samples_held``.
    """
    from pathlib import Path

    from mcrender.io import exr

    path = Path(path)
    extra = {"rays_per_sample": image.rays_map.astype(np.float32)}
    if image.partial:  # a time limit: what each pixel holds
        extra["samples"] = np.minimum(image.samples, 2**32 - 1).astype(np.uint32)
        attributes = {**attributes, "spp": int(image.spp), "partial": True,
                      "spp_asked": int(image.asked),
                      "samples_held": int(np.sum(image.samples))}  # fmt: skip
    statistics = {}
    if image.spp >= 2:
        statistics = {"variance": image.variance, "stderr": image.stderr}
        extra["luminance.stderr"] = image.stderr_y.astype(np.float32)
    else:
        attributes = {**attributes, "variance": UNDEFINED_VARIANCE}
    exr.write_exr(path, image.rgb, **statistics, extra=extra, attributes=attributes)
    write_png_preview(path.with_suffix(".png"), image.rgb, exposure=exposure)


def write_render(path, image, label: str, seed: int) -> None:
    """A rendered image of a study: its EXR and PNG preview
    (:func:`write_exr_and_preview`), and heat maps of the per-pixel variance (where
    defined: 2 samples per pixel or more) and of the rays spent per pixel."""
    from pathlib import Path

    from mcrender import __version__
    from mcrender.io import plots
    from mcrender.types import LUMINANCE

    path = Path(path)
    attributes = {
        "mcrender_version": __version__,
        "spp": int(image.spp),
        "seed": int(seed),
        "estimator": label,
        "seconds": float(image.seconds),
        "rays_per_sample": float(image.rays_per_sample),
    }
    write_exr_and_preview(path, image, attributes)
    if image.spp >= 2:
        plots.heat_map(
            image.variance @ np.asarray(LUMINANCE),
            path.with_suffix(".variance.png"),
            "per-sample variance of the pixel luminance (log scale)",
            log=True,
        )
    plots.heat_map(
        image.rays_map,
        path.with_suffix(".rays.png"),
        "rays per sample in each pixel (where the policy spends rays)",
    )
