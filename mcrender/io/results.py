"""Result files: ``config.toml``, ``results.json`` and a tidy ``results.csv``.

An output directory is written *atomically* (:mod:`mcrender.io.atomic`): everything
goes to a fresh sibling directory which replaces ``DIR`` only once every file is
complete, so a failed or interrupted run never leaves a half-written ``DIR`` and never
destroys the previous results; and ``DIR`` is replaced only if it holds a previous
mcrender output (its ``.mcrender-output`` marker).  Files are plain data (TOML, JSON,
CSV): nothing is pickled.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from mcrender.io.atomic import (
    MARKER,
    OutputError,
    atomic_directory,
    check_output_dir,
    check_output_file,
)

__all__ = [
    "MARKER",
    "OutputError",
    "atomic_directory",
    "check_output_dir",
    "check_output_file",
    "write_csv",
    "write_json",
    "read_json",
]

def _clean(value):
    """JSON-safe value: NaN and infinities become null, numpy scalars Python ones."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | Path, data: dict) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(_clean(data), f, indent=2, allow_nan=False)
        f.write("\n")


def read_json(path: str | Path) -> dict:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _cell(value) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    value = _clean(value)
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_csv(path: str | Path, rows: list[dict], columns) -> None:
    """A tidy CSV: a header of ``columns``, one line per row (a mapping), empty
    cells where a row has no value (an experiment's columns:
    :func:`mcrender.rows.csv_columns`)."""
    with open(path, "w", encoding="utf-8", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row.get(c)) for c in columns])
