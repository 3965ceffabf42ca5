"""OpenEXR images: estimates with their per-pixel variance, standard error and metadata.

Layout of a file written by :func:`write_exr` (one scanline part, lossless ZIP
compression, every float channel 32-bit so values round-trip bit for bit):

=======================  ==========================================================
channel                  content
=======================  ==========================================================
``R``, ``G``, ``B``      the estimate (linear radiance, float32)
``variance.R/G/B``       per-pixel sample variance, when given (float32)
``stderr.R/G/B``         per-pixel standard error of the mean, when given (float32)
any other name           an ``extra`` channel: float32, or uint32 for integer input
=======================  ==========================================================

**Attributes.**  Native EXR header attributes do not round-trip Python values:
integers are 32-bit (``2**40`` silently becomes 0), floats are 32-bit (0.1 becomes
0.10000000149), booleans become integers, and ``None``, dicts and most lists are
rejected.  The attributes are therefore stored as **one JSON string attribute
named** ``mcrender``, ``{"schema": 1, "attributes": {...}}``, which round-trips
``str``, ``int`` (any size), ``float`` (all 64 bits), ``bool``, ``None``, lists and
nested dicts with string keys exactly (tuples and numpy arrays come back as lists,
numpy scalars as Python scalars).  Non-finite floats are rejected, so the JSON stays
strict and any JSON parser can read it.  That string is the canonical copy, and
:func:`read_exr` reads only it.

For people inspecting files with other tools (``exrheader``, tev, Nuke), each
scalar leaf is also *mirrored* as a native attribute ``mcrender.<dotted.key>``
(``mcrender.spp``, ``mcrender.estimator.rr_threshold``): strings as strings,
booleans and integers that fit in 32 bits as ints, finite floats as (32-bit)
floats.  Mirrors are for display only: lossy for floats, and ignored on reading.

:func:`read_exr` also reads images from other renderers (Mitsuba, pbrt, Blender…):
RGB or RGBA channels in half or float precision, at the root (``R``) or inside a
layer (``default.R``, ``ViewLayer.Combined.R``), in single- or multi-part files.

Writes are atomic: the file is written to a temporary file in the destination
folder and moved into place with :func:`os.replace`, so a failure never leaves a
half-written image, nor destroys the previous one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import OpenEXR

from mcrender.io.atomic import atomic_file

__all__ = [
    "ATTRIBUTE_SCHEMA",
    "ExrImage",
    "ImageError",
    "atomic_file",
    "read_exr",
    "write_exr",
]

#: Version of the layout of the JSON ``mcrender`` attribute.
ATTRIBUTE_SCHEMA = 1

_ATTRIBUTE = "mcrender"
_MIRROR_PREFIX = "mcrender."
_RGB = ("R", "G", "B")
_STATISTICS = ("variance", "stderr")
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_INT32 = (-(2**31), 2**31 - 1)
_UINT32_MAX = 2**32 - 1
# Layer names (last component, lower case) taken as the beauty image when a file
# has several RGB layers and none at the root.
_BEAUTY_LAYERS = frozenset({"default", "combined", "beauty", "rgb", "rgba", "color"})
# Header entries that describe the file's structure, not user metadata.
_STRUCTURAL = frozenset({
    "channels", "chunkCount", "compression", "dataWindow", "displayWindow",
    "lineOrder", "name", "pixelAspectRatio", "screenWindowCenter",
    "screenWindowWidth", "tiles", "type", "version",
})  # fmt: skip


class ImageError(ValueError):
    """An image file is missing, unreadable or lacks the channels asked for."""


class ExrImage(NamedTuple):
    """An image read by :func:`read_exr`.

    Attributes:
        rgb: ``[H, W, 3]`` float32 estimate (half-float files are widened exactly).
        variance: ``[H, W, 3]`` float32 per-pixel variance, or ``None`` if the file
            has no complete ``variance.R/G/B`` set.
        stderr: ``[H, W, 3]`` float32 per-pixel standard error, or ``None``.
        channels: every other channel of the part read, by full name (``"A"``,
            ``"albedo.R"``, extra channels): half and float as float32, uint as
            uint32.
        attributes: for a file written by :func:`write_exr`, the ``attributes``
            it was given (decoded from the JSON ``mcrender`` attribute); for other
            files, the header's non-structural attributes as plain Python values
            where possible (arrays and tuples as lists, enums by name).
    """

    rgb: np.ndarray
    variance: np.ndarray | None
    stderr: np.ndarray | None
    channels: dict[str, np.ndarray]
    attributes: dict[str, Any]


# --- Validation -------------------------------------------------------------------


def _check_dtype(name: str, array: np.ndarray) -> None:
    if array.dtype.kind not in "biuf":
        raise ValueError(
            f"{name} must be a real numeric array, got dtype {array.dtype}"
        )


def _float_image(
    name: str,
    value: Any,
    shape: tuple[int, ...],
    *,
    nonnegative: bool = False,
) -> np.ndarray:
    """``value`` as a C-contiguous float32 array of ``shape``, finite (and >= 0)."""
    array = np.asarray(value)
    _check_dtype(name, array)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    # OpenEXR reads the buffer as C-ordered: a strided view would be scrambled.
    with np.errstate(over="ignore"):  # overflow becomes inf, reported below
        array = np.ascontiguousarray(array, dtype=np.float32)
    bad = ~np.isfinite(array)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite value(s) in float32 "
            f"(NaN, infinite or beyond float32 range), first at index {first}"
        )
    if nonnegative and (array < 0).any():
        first = tuple(int(i) for i in np.argwhere(array < 0)[0])
        raise ValueError(f"{name} must be >= 0, first negative value at index {first}")
    return array


def _extra_channel(name: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    """An extra channel: float32 (finite) or, for integer input, uint32."""
    array = np.asarray(value)
    _check_dtype(f"extra[{name!r}]", array)
    if array.dtype.kind == "f":
        return _float_image(f"extra[{name!r}]", array, shape)
    if array.shape != shape:
        raise ValueError(f"extra[{name!r}] must have shape {shape}, got {array.shape}")
    if array.size and (array.min() < 0 or array.max() > _UINT32_MAX):
        raise ValueError(
            f"integer extra[{name!r}] is stored as uint32: values must lie in "
            f"[0, {_UINT32_MAX}], got [{array.min()}, {array.max()}]"
        )
    return np.ascontiguousarray(array, dtype=np.uint32)


def _is_reserved(name: str) -> bool:
    return name in _RGB or any(name.startswith(f"{s}.") for s in _STATISTICS)


# --- Attributes ---------------------------------------------------------------------


def _json_value(value: Any, where: str) -> Any:
    """``value`` as a JSON-ready Python value that decodes back to itself."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, np.ndarray):
        return [_json_value(v, f"{where}[{i}]") for i, v in enumerate(value.tolist())]
    if isinstance(value, np.generic):
        value = value.item()
        if isinstance(value, bool):
            return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(
                f"attribute {where} is {value}: non-finite floats are not stored "
                "(strict JSON); store None or a string instead"
            )
        return float(value)
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise ValueError(
                    f"attribute {where}: keys must be strings, got {key!r}"
                )
            out[key] = _json_value(item, f"{where}.{key}")
        return out
    if isinstance(value, list | tuple):
        return [_json_value(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise ValueError(
        f"attribute {where} has unsupported type {type(value).__name__}; use str, "
        "int, float, bool, None, lists or dicts with string keys"
    )


def _mirrors(attributes: dict[str, Any], prefix: str = _MIRROR_PREFIX) -> dict:
    """Native header attributes mirroring the scalar leaves, for other tools."""
    out: dict[str, Any] = {}
    for key, value in attributes.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            for sub, item in _mirrors(value, f"{name}.").items():
                out.setdefault(sub, item)
        elif isinstance(value, str):
            out.setdefault(name, value)
        elif isinstance(value, bool):
            out.setdefault(name, int(value))
        elif isinstance(value, int) and _INT32[0] <= value <= _INT32[1]:
            out.setdefault(name, value)
        elif isinstance(value, float):
            out.setdefault(name, value)
    return out


def _plain(value: Any) -> Any:
    """A header value from another writer, as plain Python where possible."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    name = getattr(value, "name", None)  # pybind11 enums
    if isinstance(name, str) and not callable(name):
        return name
    return value


# --- Writing ------------------------------------------------------------------------


def write_exr(
    path: str | os.PathLike,
    rgb: Any,
    *,
    variance: Any | None = None,
    stderr: Any | None = None,
    extra: Mapping[str, Any] | None = None,
    attributes: Mapping[str, Any] | None = None,
) -> None:
    """Write an estimate, its uncertainty and metadata to an OpenEXR file, atomically.

    Float inputs are stored as float32 (float32 input round-trips bit for bit;
    float64 input is rounded once), with lossless ZIP compression.  Everything is
    validated before anything touches the disk; see the module docstring for the
    channel layout and the attribute encoding.

    Args:
        path: destination ``.exr`` file; its folder must exist.  An existing file
            is replaced only once the new one is complete.
        rgb: ``[H, W, 3]`` linear estimate, finite (may be negative).
        variance: ``[H, W, 3]`` per-pixel variance, finite and >= 0, stored as
            ``variance.R/G/B``.
        stderr: ``[H, W, 3]`` per-pixel standard error, finite and >= 0, stored
            as ``stderr.R/G/B``.
        extra: further single channels by name, each ``[H, W]``: float arrays as
            float32 (finite), integer or boolean arrays as uint32 (values in
            ``[0, 2**32 - 1]``).  Names may use layers (``"albedo.R"``) but not
            ``R``, ``G``, ``B`` nor the ``variance.`` and ``stderr.`` prefixes.
        attributes: metadata (``spp``, ``seed``, estimator settings, version…):
            ``str``, ``int``, finite ``float``, ``bool``, ``None``, lists and
            nested dicts with string keys, stored as the JSON ``mcrender``
            attribute and returned unchanged by :func:`read_exr`.

    Raises:
        ValueError: a shape, dtype, non-finite or negative value, reserved or
            invalid channel name, or an attribute that cannot be stored.
        FileNotFoundError: the destination folder does not exist.
    """
    array = np.asarray(rgb)
    if array.ndim != 3 or array.shape[-1] != 3 or 0 in array.shape:
        raise ValueError(
            f"rgb must have shape [H, W, 3] with H, W >= 1, got {array.shape}"
        )
    shape = array.shape
    planes = {"": _float_image("rgb", array, shape)}
    for stat, value in (("variance", variance), ("stderr", stderr)):
        if value is not None:
            planes[f"{stat}."] = _float_image(stat, value, shape, nonnegative=True)
    channels: dict[str, np.ndarray] = {
        f"{prefix}{channel}": np.ascontiguousarray(image[..., c])
        for prefix, image in planes.items()
        for c, channel in enumerate(_RGB)
    }
    for name, value in (extra or {}).items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"extra channel names must be non-empty strings: {name!r}")
        if _is_reserved(name):
            raise ValueError(
                f"extra channel name {name!r} is reserved (R, G, B, variance.*, "
                "stderr.*); pass variance/stderr through their own arguments"
            )
        channels[name] = _extra_channel(name, value, shape[:2])
    # --- header ---
    encoded = _json_value(dict(attributes or {}), "attributes")
    header: dict[str, Any] = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        **_mirrors(encoded),
        _ATTRIBUTE: json.dumps(
            {"schema": ATTRIBUTE_SCHEMA, "attributes": encoded},
            allow_nan=False,
            separators=(",", ":"),
        ),
    }
    exr = OpenEXR.File(header, channels)
    with atomic_file(path) as stream:
        exr.write(stream)


# --- Reading ------------------------------------------------------------------------


def _rgb_prefixes(names: set[str]) -> list[str]:
    """Prefixes ``p`` (``""`` or ``"layer."``) with channels ``pR``, ``pG``, ``pB``."""
    prefixes = {n[:-1] for n in names if n == "R" or n.endswith(".R")}
    return sorted(p for p in prefixes if all(f"{p}{c}" in names for c in _RGB))


def _last_component(prefix: str) -> str:
    """``"ViewLayer.Combined."`` -> ``"Combined"``; ``""`` -> ``""``."""
    return prefix[:-1].rsplit(".", 1)[-1]


def _choose_prefix(names: set[str], layer: str | None, where: str) -> str | None:
    """The RGB prefix to read in one part, ``None`` if it has none that fits."""
    candidates = _rgb_prefixes(names)
    if layer is not None:
        prefix = f"{layer}." if layer else ""
        return prefix if prefix in candidates else None
    # Statistics layers (``variance.R``...) are not images to read as the estimate.
    candidates = [p for p in candidates if _last_component(p) not in _STATISTICS]
    if "" in candidates:
        return ""
    if len(candidates) == 1:
        return candidates[0]
    beauty = [p for p in candidates if _last_component(p).lower() in _BEAUTY_LAYERS]
    if len(beauty) == 1:
        return beauty[0]
    if candidates:
        layers = ", ".join(repr(p[:-1]) for p in candidates)
        raise ImageError(
            f"{where}: several RGB layers ({layers}) and none at the root; "
            "choose one with read_exr(..., layer=NAME)"
        )
    return None


def _find_rgb(
    parts: list[tuple[dict[str, Any], dict[str, Any]]], layer: str | None, path: Path
) -> tuple[dict[str, Any], dict[str, Any], str]:
    """``(header, channels, prefix)`` of the first part with RGB channels."""
    for index, (header, part) in enumerate(parts):
        where = f"{path} (part {index})" if len(parts) > 1 else str(path)
        prefix = _choose_prefix(set(part), layer, where)
        if prefix is not None:
            return header, part, prefix
    found = sorted({name for _, part in parts for name in part})
    wanted = f"{layer}.R/G/B" if layer else "R, G, B"
    raise ImageError(f"{path}: no RGB channels ({wanted}); channels: {found}")


def _pixels(channel: Any, path: Path) -> np.ndarray:
    """A channel's pixels as a fresh float32 (half, float) or uint32 array."""
    pixels = getattr(channel, "pixels", None)
    if not isinstance(pixels, np.ndarray) or pixels.dtype.kind not in "fu":
        raise ImageError(
            f"{path}: channel {getattr(channel, 'name', '?')!r} has no flat pixel "
            "array (deep image?)"
        )
    dtype = np.uint32 if pixels.dtype.kind == "u" else np.float32
    return np.array(pixels, dtype=dtype, copy=True)


def _stack(part: dict[str, Any], prefix: str, path: Path) -> np.ndarray:
    planes = [_pixels(part[f"{prefix}{c}"], path) for c in _RGB]
    shapes = {p.shape for p in planes}
    if len(shapes) != 1 or len(planes[0].shape) != 2:
        raise ImageError(
            f"{path}: channels {prefix}R/G/B have mismatched or subsampled shapes "
            f"{sorted(shapes)}"
        )
    return np.stack(planes, axis=-1).astype(np.float32, copy=False)


@contextlib.contextmanager
def _library_messages():
    """Capture what the OpenEXR C library writes to file descriptor 2 (a corrupt
    chunk is reported there, beside the exception or the empty channels it gives):
    yields a list that holds the captured lines once the block ends, so that they
    go into the one error line instead of onto the terminal."""
    lines: list[str] = []
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no file descriptor 2 (embedded): nothing to hide
        yield lines
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read(1 << 16).decode("utf-8", "replace")
            lines += [line.strip() for line in text.splitlines() if line.strip()]


def _corrupt(path: Path, messages: list[str]) -> ImageError:
    # the library's line names the file too: once is enough
    detail = f" ({messages[0].removeprefix(f'{path}: ')})" if messages else ""
    return ImageError(f"{path}: corrupt or truncated pixel data{detail}")


def _check_exr_file(path: Path) -> None:
    try:
        found, regular = path.exists(), path.is_file()
    except OSError as err:  # a name too long for the file system, ...
        raise ImageError(f"{path}: cannot be read ({err.strerror})") from None
    if not found:
        raise ImageError(f"{path}: no such file")
    if not regular:
        raise ImageError(f"{path}: not a regular file")
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise ImageError(f"{path}: cannot be read ({e})") from e
    if magic != _EXR_MAGIC:
        raise ImageError(f"{path}: not an OpenEXR file (bad magic number)")


def _check_pixel_memory(path: Path) -> None:
    """Refuse, from the header alone, a file whose pixels cannot fit in memory (a
    hostile or corrupt header can claim 10^9 x 10^9 pixels: reading would try to
    allocate them)."""
    from mcrender import limits

    try:
        with _library_messages() as messages:
            exr = OpenEXR.File(str(path), header_only=True)
        if not exr.parts:  # the header read, but no part of it (a truncated file)
            raise _corrupt(path, messages)
        need = 0
        for i in range(len(exr.parts)):
            header = exr.header(i)
            low, high = (np.asarray(v, np.int64) for v in header["dataWindow"])
            width, height = (int(x) + 1 for x in high - low)
            if width < 1 or height < 1:
                raise ImageError(f"{path}: empty or negative data window")
            need += width * height * max(1, len(header.get("channels", ()))) * 8
    except ImageError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError; be robust to others
        raise ImageError(f"{path}: cannot be read as OpenEXR ({e})") from e
    try:
        limits.check_memory(need, f"{path}: its pixels need")
    except ValueError as err:
        raise ImageError(str(err)) from None


def read_exr(path: str | os.PathLike, *, layer: str | None = None) -> ExrImage:
    """Read an OpenEXR image written by :func:`write_exr` or by another renderer.

    The RGB image is found, part by part, as the channels ``R``, ``G``, ``B`` at the
    root or else as a layer's ``<layer>.R/G/B``: the only RGB layer, or the only one
    named like a beauty pass (``default``, ``Combined``, ``beauty``, ``rgb``,
    ``rgba``, ``color``).  ``A`` and any other channel go to ``channels``.  Variance
    and standard error are read from ``[<layer>.]variance.R/G/B`` and
    ``[<layer>.]stderr.R/G/B`` when all three exist.

    Args:
        path: the ``.exr`` file.
        layer: read this layer's ``<layer>.R/G/B`` (``""`` for the root) instead
            of choosing automatically.

    Returns:
        The :class:`ExrImage`.

    Raises:
        ImageError: the file is missing, not an OpenEXR file, corrupt or
            truncated, has no (or an ambiguous) RGB set of channels, or carries a
            malformed ``mcrender`` attribute.  The message names the file.
    """
    path = Path(path)
    _check_exr_file(path)
    _check_pixel_memory(path)
    try:
        with _library_messages() as messages:
            exr = OpenEXR.File(str(path), separate_channels=True)
            parts = [(exr.header(i), exr.channels(i)) for i in range(len(exr.parts))]
    except Exception as e:  # OpenEXR raises RuntimeError; be robust to others
        raise ImageError(f"{path}: cannot be read as OpenEXR ({e})") from e
    if not parts or any(not channels for _, channels in parts):
        # the library reports a corrupt chunk on fd 2 and returns no channels
        raise _corrupt(path, messages)

    header, part, prefix = _find_rgb(parts, layer, path)
    used = {f"{prefix}{c}" for c in _RGB}
    rgb = _stack(part, prefix, path)
    statistics: dict[str, np.ndarray | None] = {}
    for stat in _STATISTICS:
        stat_prefix = f"{prefix}{stat}."
        if all(f"{stat_prefix}{c}" in part for c in _RGB):
            statistics[stat] = _stack(part, stat_prefix, path)
            used |= {f"{stat_prefix}{c}" for c in _RGB}
        else:
            statistics[stat] = None
    channels = {
        name: _pixels(channel, path)
        for name, channel in sorted(part.items())
        if name not in used
    }
    return ExrImage(
        rgb=rgb,
        variance=statistics["variance"],
        stderr=statistics["stderr"],
        channels=channels,
        attributes=_read_attributes(header, path),
    )


def _read_attributes(header: dict[str, Any], path: Path) -> dict[str, Any]:
    if _ATTRIBUTE not in header:
        return {
            key: _plain(value)
            for key, value in sorted(header.items())
            if key not in _STRUCTURAL
        }
    try:
        payload = json.loads(header[_ATTRIBUTE])
        schema = payload["schema"]
        attributes = payload["attributes"]
    except (TypeError, ValueError, KeyError) as e:
        raise ImageError(f"{path}: malformed {_ATTRIBUTE!r} attribute ({e})") from e
    except RecursionError:  # '[' * 100000: a traceback before
        raise ImageError(
            f"{path}: malformed {_ATTRIBUTE!r} attribute (nested too deeply)"
        ) from None
    if not isinstance(schema, int) or schema > ATTRIBUTE_SCHEMA:
        raise ImageError(
            f"{path}: {_ATTRIBUTE!r} attribute has schema {schema!r}; this mcrender "
            f"reads schema <= {ATTRIBUTE_SCHEMA} (written by a newer version?)"
        )
    if not isinstance(attributes, dict):
        raise ImageError(f"{path}: {_ATTRIBUTE!r} attributes are not a JSON object")
    return attributes
