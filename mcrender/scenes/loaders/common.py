"""What every loader shares: reading a scene file with errors that name it."""

from __future__ import annotations

from pathlib import Path

from mcrender.scenes.base import SceneError

__all__ = ["read_bytes", "read_text"]


def read_bytes(path: Path) -> bytes:
    """The file's bytes; a missing, unreadable or directory path is a SceneError."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a directory, not a file") from None
    except OSError as err:
        raise SceneError(f"{path}: cannot read ({err.strerror or err})") from None


def read_text(path: Path) -> str:
    """The file as text: UTF-8, else Latin-1 (which decodes any bytes)."""
    data = read_bytes(path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")
