"""Atomic, non-destructive outputs: files and folders that appear only when complete.

Every output is written beside its destination under a temporary name and moved into
place with :func:`os.replace` once complete, so a failed or interrupted run never
leaves a half-written output and never destroys the previous one.  On top of that:

* **Only mcrender's own outputs are replaced.**  Every output folder holds a marker
  file ``.mcrender-output`` (JSON: format, mcrender version, command, date).  An
  existing folder is replaced only if it holds a valid marker (or is empty); a file,
  a symbolic link or a folder of someone else's files is refused with an
  :class:`OutputError`, before any work (:func:`check_output_dir`) and again just
  before the swap.
* **Temporary names carry their owner.**  ``.NAME.mcrender-tmp.HOST.PID.RANDOM``
  (and ``.NAME.mcrender-old.HOST.PID.RANDOM`` for the previous output during the
  swap), HOST a hash of the host name.  A process killed with SIGKILL cannot clean
  up, so the next output written into the same folder removes the temporary
  entries whose process is gone (:func:`clean_stale`); a previous output left
  hidden by a kill in the middle of a swap is put back.
* The swap itself runs with SIGINT and SIGTERM blocked, so a signal cannot split it.

Nothing here is evaluated or unpickled: the marker is JSON read as data.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import threading
import uuid
import zlib
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

__all__ = [
    "MARKER",
    "OutputError",
    "atomic_directory",
    "atomic_file",
    "check_output_dir",
    "check_output_file",
    "clean_stale",
    "is_output_dir",
]

#: Marker file of every output folder mcrender writes.
MARKER = ".mcrender-output"
_FORMAT = "mcrender-output"
_TMP, _OLD = "mcrender-tmp", "mcrender-old"
_STALE = re.compile(
    rf"^\.(?P<name>.+)\.(?P<tag>{_TMP}|{_OLD})\.(?P<host>[0-9a-f]{{8}})\."
    rf"(?P<pid>[0-9]+)\.[0-9a-f]{{12}}(?:\.tmp)?$"
)
_MARKER_MAX_BYTES = 1 << 16


class OutputError(ValueError):
    """An output path mcrender refuses to write or replace; ``str()`` is one line."""


def _host() -> str:
    return f"{zlib.crc32(socket.gethostname().encode()):08x}"


def _temp_name(target: Path, tag: str, pid: int | None = None) -> str:
    """A hidden sibling name of ``target`` that records this host and process."""
    pid = os.getpid() if pid is None else pid
    return f".{target.name}.{tag}.{_host()}.{pid}.{uuid.uuid4().hex[:12]}"


def _absolute(target: str | os.PathLike) -> Path:
    """``target`` made absolute and normalised (``a/../b`` is ``b``), so its name is
    never ``.``, ``..`` or empty except for the root."""
    return Path(os.path.abspath(os.fspath(target)))


# --- Checks before any work ---------------------------------------------------------


def _read_marker(folder: Path) -> dict | None:
    """The marker of ``folder`` as a dict, or None if absent or not mcrender's."""
    marker = folder / MARKER
    try:
        if marker.is_symlink() or not marker.is_file():
            return None
        if marker.stat().st_size > _MARKER_MAX_BYTES:
            return None
        data = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        return None
    return data


def is_output_dir(folder: str | os.PathLike) -> bool:
    """True if ``folder`` is a real folder holding a valid mcrender output marker."""
    folder = Path(folder)
    if not folder.is_dir() or folder.is_symlink():
        return False
    return _read_marker(folder) is not None


def _check_parent(target: Path, what: str) -> None:
    """The nearest existing ancestor of ``target`` must be a folder we can write in
    (missing folders below it are created when the output is written)."""
    parent = target.parent
    while not parent.exists() and not parent.is_symlink() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{what} {target}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(
            f"{what} {target}: cannot write in {parent} (permission denied)"
        )


@contextlib.contextmanager
def _file_system_errors(what: str, target) -> Iterator[None]:
    """An error of the file system itself while checking ``target`` (a name too long
    for it, a folder that cannot be searched) as an :class:`OutputError`."""
    try:
        yield
    except OSError as err:
        reason = err.strerror or str(err)
        raise OutputError(f"{what} {target}: cannot be used ({reason})") from None


def check_output_dir(target: str | os.PathLike, what: str = "output folder") -> Path:
    """Refuse, before any work, an output folder that cannot be written or must not be
    replaced; return it made absolute.

    Accepted: a path that does not exist yet (under a writable folder), an empty
    folder, or a folder holding a previous mcrender output (its marker).

    Raises:
        OutputError: one line naming the path and the reason.
    """
    with _file_system_errors(what, target):
        return _check_output_dir(target, what)


def _check_output_dir(target, what: str) -> Path:
    path = _absolute(target)
    if path == path.parent:
        raise OutputError(f"{what} {target}: cannot replace the root folder")
    if path.is_symlink():
        raise OutputError(
            f"{what} {target}: is a symbolic link; give the folder it points to"
        )
    if path.exists():
        if not path.is_dir():
            raise OutputError(
                f"{what} {target}: exists and is not a folder (mcrender never "
                "replaces a file with its output folder)"
            )
        try:
            empty = not any(path.iterdir())
        except OSError as err:
            raise OutputError(
                f"{what} {target}: cannot be read ({err.strerror})"
            ) from None
        if not empty and _read_marker(path) is None:
            raise OutputError(
                f"{what} {target}: the folder exists and holds no previous mcrender "
                f"output (no {MARKER} marker); mcrender replaces only its own "
                "outputs: remove it or choose another output folder"
            )
    _check_parent(path, what)
    return path


def check_output_file(target: str | os.PathLike, what: str = "output file") -> Path:
    """Refuse, before any work, an output file path that cannot be written: a folder
    or a symbolic link in its place, a file where a folder of its path should be, no
    permission.  Missing folders are fine (the caller creates them when writing)."""
    with _file_system_errors(what, target):
        return _check_output_file(target, what)


def _check_output_file(target, what: str) -> Path:
    path = _absolute(target)
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise OutputError(f"{what} {target}: exists and is not a regular file")
    _check_parent(path, what)
    return path


# --- Stale temporary entries --------------------------------------------------------


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists (on this host); unknown counts as alive."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError, OSError):
        return True
    return True


def clean_stale(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary entries that mcrender processes killed on this host left
    in ``folder``; return what was removed or restored.

    An entry is touched only if its name has mcrender's temporary form (tag, this
    host's hash, a pid), its process is gone, and, for a folder, it holds a valid
    marker (or nothing).  A previous output hidden by a kill in mid-swap
    (``mcrender-old``) is put back where its output no longer exists; otherwise
    removed.
    """
    folder = Path(folder)
    touched: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return touched
    host = _host()
    for entry in entries:
        match = _STALE.match(entry.name)
        if match is None or match["host"] != host or _alive(int(match["pid"])):
            continue
        with contextlib.suppress(OSError):
            if entry.is_symlink():
                continue
            if entry.is_file() and match["tag"] == _TMP:
                entry.unlink()
                touched.append(entry)
                continue
            if not entry.is_dir():
                continue
            if _read_marker(entry) is None and any(entry.iterdir()):
                continue  # not provably ours
            original = folder / match["name"]
            lost = not original.exists() and not original.is_symlink()
            if match["tag"] == _OLD and lost:
                os.replace(entry, original)
            else:
                shutil.rmtree(entry)
            touched.append(entry)
    return touched


# --- Writing ------------------------------------------------------------------------


@contextlib.contextmanager
def _signals_blocked() -> Iterator[None]:
    """SIGINT and SIGTERM held back (delivered afterwards) in the main thread."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(
        signal, "pthread_sigmask"
    ):
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _write_marker(folder: Path, command: str) -> None:
    from mcrender import __version__

    data = {
        "format": _FORMAT,
        "mcrender": __version__,
        "command": command,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    (folder / MARKER).write_text(json.dumps(data) + "\n", encoding="utf-8")


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike, command: str = "run") -> Iterator[Path]:
    """Yield a temporary folder that replaces ``target`` on success only.

    ``target`` must pass :func:`check_output_dir` (checked on entry and again just
    before the swap); missing parent folders are created.  The folder gets the
    marker that lets a later run replace it.

    Args:
        target: the output folder.
        command: recorded in the marker (``run``, ``calibrate``, ``compare``).

    Raises:
        OutputError: ``target`` must not be replaced or cannot be written.
    """
    path = check_output_dir(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path.parent)
    tmp = path.parent / _temp_name(path, _TMP)
    tmp.mkdir(mode=0o777)
    try:
        _write_marker(tmp, command)
        yield tmp
        check_output_dir(target)  # nothing of someone else's appeared meanwhile
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    with _signals_blocked():
        if path.exists():
            old = path.parent / _temp_name(path, _OLD)
            os.replace(path, old)
        os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """Yield a binary stream whose content replaces ``path`` only on success.

    The stream writes to a hidden temporary file in the destination folder (so
    :func:`os.replace` is an atomic rename on the same file system), created with
    the permissions a plain ``open`` would give.  On success it is flushed, synced
    and renamed onto ``path``; if the body raises, it is deleted and ``path`` is
    left untouched.  Its name records the process, so a run killed with SIGKILL
    leaves nothing the next write there does not remove (:func:`clean_stale`).

    Args:
        path: destination file; its folder must exist.

    Yields:
        The open binary stream.

    Raises:
        FileNotFoundError: the destination folder does not exist.
        IsADirectoryError: ``path`` is a directory.
    """
    target = Path(path)
    folder = target.parent
    if not folder.is_dir():
        raise FileNotFoundError(
            f"cannot write {target}: folder {folder} does not exist"
        )
    if target.is_dir():
        raise IsADirectoryError(f"cannot write {target}: it is a directory")
    clean_stale(folder)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = folder / (_temp_name(target, _TMP) + ".tmp")
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, "wb") as stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
