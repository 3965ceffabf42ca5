"""What every loader shares: reading a scene file, and the files it refers to, with
errors that name them.

Scene files come from anywhere (downloads, other people's folders), so a loader
trusts none of their numbers or names: a file larger than :data:`MAX_FILE_BYTES`, or
not a regular file (a FIFO or ``/dev/zero`` would never end), is refused before it
is read, counts are checked against :data:`MAX_VERTICES` and
:data:`~mcrender.scenes.tables.MAX_TRIANGLES` before arrays are allocated for them,
and a file a scene refers to (an MTL library, a glTF buffer or image) must lie in the
scene file's folder (:func:`local_file`).
"""

from __future__ import annotations

import re
import urllib.parse
from pathlib import Path

from mcrender.scenes.base import SceneError
from mcrender.scenes.tables import MAX_TRIANGLES

__all__ = ["MAX_FILE_BYTES", "MAX_VERTICES", "read_bytes", "read_text", "local_file",
           "number", "integer", "check_numbers"]  # fmt: skip

#: The largest scene file read (bytes).  A scene at :data:`MAX_TRIANGLES` takes a
#: few tens of MiB in any supported format.
MAX_FILE_BYTES = 256 * 2**20

#: The most vertices (and normals, and accessor elements) a file may declare: three
#: for each of :data:`MAX_TRIANGLES` triangles.
MAX_VERTICES = 3 * MAX_TRIANGLES


#: A number as text formats write it: ASCII digits, an optional exponent, or nan/inf
#: (refused later, as not finite).  Python's own ``float`` and ``int`` also take
#: ``1_0`` (as 10) and digits of any script, which no mesh format allows.
_NUMBER = re.compile(
    r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf(?:inity)?)",
    re.ASCII | re.IGNORECASE,
)
_INTEGER = re.compile(r"[+-]?\d+", re.ASCII)
_NUMBERS = re.compile(
    rb"(?:" + _NUMBER.pattern.encode() + rb")(?: (?:" + _NUMBER.pattern.encode()
    + rb"))*",
    re.IGNORECASE,
)  # fmt: skip


def number(token: str) -> float:
    """A text file's number (ValueError if ``token`` is none, see ``_NUMBER``)."""
    if not _NUMBER.fullmatch(token):
        raise ValueError(f"not a number: {token!r}")
    return float(token)


def integer(token: str) -> int:
    """A text file's integer: ASCII digits with an optional sign (else ValueError)."""
    if not _INTEGER.fullmatch(token):
        raise ValueError(f"not an integer: {token!r}")
    return int(token)


def check_numbers(tokens: list[bytes]) -> None:
    """ValueError unless every one of ``tokens`` (a binary file's ascii words) is a
    number as :func:`number` reads them: one match over the joined words, so a
    block of a million is checked at C speed before numpy converts it."""
    if tokens and not _NUMBERS.fullmatch(b" ".join(tokens)):
        raise ValueError("not numbers")


def is_file(path: Path) -> bool:
    """Whether ``path`` is a regular file; False for a name the file system cannot
    even look up (too long, ...), where :meth:`Path.is_file` raises."""
    try:
        return path.is_file()
    except OSError:
        return False


def read_bytes(path: Path) -> bytes:
    """The bytes of a regular file of at most :data:`MAX_FILE_BYTES`.

    Raises:
        SceneError: missing, unreadable, a directory or other non-regular file, or
            too large.
    """
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SceneError(f"{path}: no such file") from None
    except OSError as err:
        raise SceneError(f"{path}: cannot read ({err.strerror or err})") from None
    if path.is_dir():
        raise SceneError(f"{path}: is a directory, not a file")
    if not path.is_file():
        raise SceneError(f"{path}: not a regular file")
    if info.st_size > MAX_FILE_BYTES:
        raise SceneError(
            f"{path}: {info.st_size:,} bytes, more than the "
            f"{MAX_FILE_BYTES // 2**20} MiB a scene file may have"
        )
    try:
        return path.read_bytes()
    except OSError as err:
        raise SceneError(f"{path}: cannot read ({err.strerror or err})") from None


def read_text(path: Path) -> str:
    """The file as text: UTF-8 (a leading byte-order mark dropped: it made the
    first line's keyword unknown, so that a BOM before ``mtllib`` or ``v`` lost that
    line), else Latin-1 (which decodes any bytes)."""
    data = read_bytes(path)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def local_file(scene_file: Path, reference: str, what: str, *, uri: bool) -> Path:
    """The file that ``scene_file`` refers to by ``reference``, inside its folder.

    A scene may only read files in its own folder or below: a reference that is
    absolute (``/etc/passwd``, ``file:``, ``http:``, ``C:/x``), or that leads
    elsewhere once ``..`` and symbolic links are resolved (``../../secret.bin``), is
    refused, so that opening a scene never reads, or waits on, files the scene's
    author chose elsewhere on the reader's machine.

    Args:
        scene_file: the file holding the reference.
        reference: the path or URI as the file gives it.
        what: names the reference in messages (``"buffer 0 uri"``).
        uri: ``reference`` is a URI (glTF): percent-escapes are decoded, and a
            scheme or authority makes it absolute.

    Returns:
        ``scene_file``'s folder joined with the reference (as messages should show
        it; it need not exist).

    Raises:
        SceneError: naming ``scene_file`` and ``reference``.
    """

    def refuse(why: str) -> SceneError:
        return SceneError(f"{scene_file}: {what} {reference!r} {why}; refused")

    relative = reference
    if uri:
        parts = urllib.parse.urlsplit(reference)
        if parts.scheme or parts.netloc:
            raise refuse("is an absolute URI (only relative ones are read)")
        relative = urllib.parse.unquote(reference)
    if "\0" in relative:
        raise refuse("holds a NUL character")
    if Path(relative).is_absolute() or relative.startswith("\\"):
        raise refuse("is an absolute path (only relative ones are read)")
    folder = scene_file.parent.resolve()
    try:
        target = (folder / relative).resolve()
    except (OSError, RuntimeError, ValueError):
        raise refuse("cannot be resolved") from None
    if not target.is_relative_to(folder):
        raise refuse(f"leads outside the scene's folder {folder}")
    return scene_file.parent / relative
