"""Result files: ``config.toml``, ``results.json`` and a tidy ``results.csv``.

An output directory is written *atomically*: everything goes to a fresh sibling
directory which replaces ``DIR`` only once every file is complete, so a failed or
interrupted run never leaves a half-written ``DIR`` and never destroys the previous
results.  Files are plain data (TOML, JSON, CSV): nothing is pickled.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["CSV_COLUMNS", "atomic_directory", "write_csv", "write_json", "read_json"]

#: Columns of results.csv, in order (empty where not applicable).
CSV_COLUMNS = (
    "scene", "albedo", "area_fraction", "estimator", "direction_sampling", "nee",
    "mis", "scoring", "termination", "q", "depth", "max_survival", "n", "mean",
    "stderr", "ci_low", "ci_high", "variance", "variance_stderr", "reference", "bias",
    "expected_bias", "detectable_bias", "p_value", "reject", "p_value_expected",
    "verdict", "exact",
    "rays_per_sample", "path_length",
    "seconds_per_sample", "efficiency", "efficiency_rays", "kurtosis", "max_share",
    "tail_index", "tail_index_stderr", "tail_discrete", "tail_samples",
    "reliable", "diagnostics", "variance_theory", "rays_theory", "path_length_theory",
    "finite_variance_theory", "efficiency_rays_theory", "scene_label", "variant",
    "light_selection", "image", "label", "shadow_threshold", "shadow_floor",
)  # fmt: skip


@contextlib.contextmanager
def atomic_directory(target: str | Path) -> Iterator[Path]:
    """Yield a temporary directory that replaces ``target`` on success only."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
        old.rmdir()
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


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


def write_csv(path: str | Path, rows: list[dict], columns=CSV_COLUMNS) -> None:
    with open(path, "w", encoding="utf-8", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row.get(c)) for c in columns])
