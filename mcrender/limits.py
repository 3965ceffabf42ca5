"""Documented bounds on user input, and the checks that enforce them.

One low-level place for the limits that the config parser, the command line and the
scene loaders all enforce, so each states the same bound in the same words.  The
module imports nothing from mcrender (any layer may use it) and every check raises
:class:`ValueError` with a one-line message naming the offending key or flag; the
caller turns it into its own error type (``ConfigError``, an exit status 2).

Why bounds at all: a value the validators accept but the code cannot run fails *after*
the work (an int32 overflow), hangs (a walk of 10^9 bounces in a furnace, which no
path ever escapes), or asks for more memory than the machine has.  Each bound here is
far beyond what an experiment needs and well inside what the code can do.
"""

from __future__ import annotations

import os
import re

__all__ = [
    "MAX_DEPTH",
    "MAX_SAMPLES",
    "MAX_PIXELS",
    "MAX_NAME_LENGTH",
    "check_depth",
    "check_samples",
    "check_name",
    "is_plain_name",
    "image_bytes",
    "available_memory",
    "check_image",
    "check_memory",
]

#: Largest path depth (fixed-depth N, roulette start depth N0).  A furnace path of
#: this many bounces costs ~10^4 steps, so even 10^5 such samples finish in minutes;
#: truncation bias at N = 10^4 is rho^(10^4+1)/(1 - rho), zero in float64 for any
#: albedo a config can give (< 1 - 1e-3), so a deeper N measures nothing new.
MAX_DEPTH = 10_000

#: Most samples per configuration (per pixel for images): sample counts are kept
#: exactly in float64 statistics, which count integers exactly up to 2^53.  Sample
#: indices are 64-bit (a (high, low) pair of uint32 words), so counts beyond 2^31
#: (a reference run takes 10^10 and more) are fine.
MAX_SAMPLES = 2**53

#: Most pixels of an image: pixel ids are uint32 stream addresses.
MAX_PIXELS = 2**32 - 1

#: Longest output name (one path component on every common file system).
MAX_NAME_LENGTH = 100

_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_depth(value, name: str) -> int:
    """``value`` as a path depth in [0, MAX_DEPTH]; ValueError names ``name``.

    Args:
        value: the depth as given (an int; bools and floats are refused).
        name: the key or flag to name in the message, e.g. ``"--depth"`` or
            ``"estimators[0].depth"``.
    """
    if not _is_int(value) or not 0 <= value <= MAX_DEPTH:
        raise ValueError(
            f"{name} must be an integer in [0, {MAX_DEPTH}] (the documented maximum "
            f"depth, mcrender.limits.MAX_DEPTH), got {value!r}"
        )
    return value


def check_samples(value, name: str, minimum: int = 1) -> int:
    """``value`` as a sample count in [minimum, MAX_SAMPLES]; ValueError names it."""
    if not _is_int(value) or not minimum <= value <= MAX_SAMPLES:
        raise ValueError(
            f"{name} must be an integer in [{minimum}, 2**53] (counts stay exact in "
            f"float64), got {value!r}"
        )
    return value


def is_plain_name(value) -> bool:
    """True for a plain file name: letters, digits and ``-_.``, starting with a letter
    or digit (so never ``.``, ``..``, a hidden name or a path), at most
    MAX_NAME_LENGTH characters."""
    return (
        isinstance(value, str)
        and len(value) <= MAX_NAME_LENGTH
        and _PLAIN_NAME.fullmatch(value) is not None
    )


def check_name(value, name: str = "name") -> str:
    """``value`` as a plain output name (:func:`is_plain_name`); ValueError otherwise.

    An experiment's name becomes its output folder ``runs/<name>``: a path, ``..``
    or an empty name would put (and replace) the output somewhere else.
    """
    if not is_plain_name(value):
        raise ValueError(
            f"{name} must be a plain name (letters, digits, '-', '_', '.', starting "
            f"with a letter or digit, at most {MAX_NAME_LENGTH} characters; not a "
            f"path), got {value!r}"
        )
    return value


def image_bytes(width: int, height: int, record_depth: int = 1) -> int:
    """Estimated peak host memory in bytes of rendering a ``width`` x ``height`` image.

    Per pixel: the query rays (2 x 3 float32), the harness's float64 statistics
    (Moments: 7 fields of the RGBY estimate, of 4 x ``record_depth`` per-depth rows
    when ``record_depth`` > 1, of the rays and path lengths), held twice while the
    blocks are merged, the image's float64 mean, variance and standard error, and
    the float32 EXR channels and 8-bit preview.  A lower bound of the real peak
    (JAX's own buffers come on top), so a refusal is never a false alarm.
    """
    pixels = int(width) * int(height)
    channels = 4 + (4 * record_depth if record_depth > 1 else 0) + 2
    per_pixel = 24 + 2 * 7 * 8 * channels + 8 + 3 * 3 * 8 + 2 * 8 + 11 * 4 + 4
    return pixels * per_pixel


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``, else the
    physical memory), or None where neither is known."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def check_image(width, height, name: str, record_depth: int = 1) -> None:
    """Refuse an image size whose render cannot fit in memory (or in uint32 pixel ids).

    Args:
        width, height: the resolution, integers >= 1.
        name: what to name in the message, e.g. ``"--width/--height"``.
        record_depth: per-depth statistics rows kept per pixel.

    Raises:
        ValueError: one line with the estimated and the available memory.
    """
    for value in (width, height):
        if not _is_int(value) or value < 1:
            raise ValueError(f"{name}: the resolution must be integers >= 1")
    check_memory(image_bytes(width, height, record_depth),
                 f"{name}: a {width}x{height} image needs")  # fmt: skip
    if width * height > MAX_PIXELS:
        raise ValueError(
            f"{name}: {width}x{height} has {width * height} pixels, more than the "
            f"{MAX_PIXELS} an image can address"
        )


def check_memory(need: int, what_needs: str) -> None:
    """Refuse work that needs more than :func:`available_memory` bytes.

    Raises:
        ValueError: ``"{what_needs} about N GiB of memory, more than the M GiB
            available"``, e.g. ``what_needs = "its pixels need"``.
    """
    have = available_memory()
    if have is not None and need > have:
        raise ValueError(
            f"{what_needs} about {_gib(need)} of memory, more than the {_gib(have)} "
            "available"
        )


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB"
