"""Checkpoints: the merged statistics of a run in progress, as data, for ``--resume``.

One file, ``<output>.checkpoint.npz``: numpy arrays (the harness's merged moments,
:class:`mcrender.stats.harness.Session`) and a JSON manifest stored as bytes in the
array ``manifest``.  It is read with ``allow_pickle=False``: nothing is unpickled or
evaluated.  Each write goes to a temporary file that replaces the previous one with
:func:`os.replace` (:func:`mcrender.io.atomic.atomic_file`), so a run killed at any
moment, SIGKILL included, leaves the last complete checkpoint.

The manifest names what the checkpoint belongs to (command, a hash of the resolved
config and of the flags that change results, seed, mcrender version); a resume
whose identity differs, or a file that is not a readable checkpoint, is refused
with :class:`CheckpointError` and the file is left as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import zipfile
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from mcrender.io.atomic import atomic_file

__all__ = ["FORMAT", "CheckpointError", "Store", "checkpoint_path", "identity",
           "to_bytes", "from_bytes"]  # fmt: skip

FORMAT = "mcrender-checkpoint-1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed; ``str()`` is one line."""


def checkpoint_path(output: str | os.PathLike) -> Path:
    """Where the checkpoint of an output (a folder or a file) lives: beside it."""
    out = Path(os.path.abspath(os.fspath(output)))
    return out.with_name(out.name + ".checkpoint.npz")


def identity(command: str, config_text: str, seed, settings: dict) -> dict:
    """What a checkpoint must match to be resumed: the command, a SHA-256 of the
    resolved config and the settings that change results, the seed and the
    mcrender version."""
    from mcrender import __version__

    text = json.dumps([command, config_text, settings], sort_keys=True, default=str)
    return {
        "command": command,
        "config_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "seed": None if seed is None else int(seed),
        "mcrender_version": __version__,
    }


def to_bytes(arrays: dict, manifest: dict | None = None) -> bytes:
    """An ``.npz`` image of ``arrays`` (and a JSON ``manifest``), no pickle."""
    data = {k: np.asarray(v) for k, v in arrays.items()}
    if manifest is not None:
        data["manifest"] = np.frombuffer(json.dumps(manifest).encode(), np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **data)
    return buffer.getvalue()


def from_bytes(blob: bytes) -> tuple[dict, dict | None]:
    """The arrays and the manifest of :func:`to_bytes`."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    raw = arrays.pop("manifest", None)
    manifest = None if raw is None else json.loads(bytes(raw).decode())
    return arrays, manifest


class Store:
    """The checkpoint file of one run (the harness session's ``store``).

    Args:
        path: the checkpoint file.
        ident: :func:`identity` of this run.
        resume: load the file (it must exist and match) instead of starting anew.
    """

    def __init__(self, path: str | os.PathLike, ident: dict, resume: bool):
        self.path, self.ident, self.resume = Path(path), dict(ident), resume

    def check_fresh(self) -> None:
        """Refuse, before any work, to start anew over an existing checkpoint."""
        if not self.resume and self.path.exists():
            raise CheckpointError(
                f"{self.path}: a checkpoint of an interrupted run is there; continue "
                "it with --resume, or remove the file to start again"
            )

    def load(self) -> tuple[dict, dict] | None:
        """The stored (meta, arrays), None when not resuming."""
        if not self.resume:
            return None
        if not self.path.is_file():
            raise CheckpointError(f"--resume: no checkpoint at {self.path}")
        try:
            arrays, manifest = from_bytes(self.path.read_bytes())
            if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
                raise ValueError("no mcrender checkpoint manifest")
            meta = manifest["state"]
            stored = manifest["identity"]
            if not isinstance(meta, dict) or not isinstance(stored, dict):
                raise ValueError("a malformed manifest")
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile,
                EOFError, RecursionError) as err:  # fmt: skip
            raise CheckpointError(
                f"{self.path}: corrupt or not an mcrender checkpoint ({err}); it was "
                "left as it is"
            ) from None
        for key, value in self.ident.items():
            if stored.get(key) != value:
                raise CheckpointError(
                    f"{self.path}: the checkpoint is of another run ({key} "
                    f"{stored.get(key)!r}, this run {value!r}); it was left as it is"
                )
        return meta, arrays

    def save(self, meta: dict, arrays: dict) -> None:
        """Replace the checkpoint with this state, atomically."""
        current = meta.get("current") or {}
        manifest = {
            "format": FORMAT,
            "identity": self.ident,
            "state": meta,
            "calls_done": len(meta.get("calls", [])),
            "samples_in_current_call": current.get("samples"),
            "written": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        blob = to_bytes(arrays, manifest)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(self.path) as stream:
            stream.write(blob)

    def remove(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
