"""Estimators by name, for configs and the CLI."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mcrender.estimators import area, path
from mcrender.types import Estimator

_BUILDERS: dict[str, tuple[type, Callable[[Any], Estimator]]] = {
    "path": (path.PathOptions, path.build),
    "area": (area.AreaOptions, area.build),
}


def register(
    name: str, options_type: type, builder: Callable[[Any], Estimator]
) -> None:
    """Make an estimator available to configs under ``name``."""
    _BUILDERS[name] = (options_type, builder)


def names() -> list[str]:
    return sorted(_BUILDERS)


def options_type(name: str) -> type:
    if name not in _BUILDERS:
        raise KeyError(f"unknown estimator {name!r}; known: {', '.join(names())}")
    return _BUILDERS[name][0]


def build(name: str, **options) -> Estimator:
    """Build estimator ``name`` with keyword options (validated by its options type)."""
    opts_type, builder = _BUILDERS[name] if name in _BUILDERS else (None, None)
    if builder is None:
        raise KeyError(f"unknown estimator {name!r}; known: {', '.join(names())}")
    return builder(opts_type(**options))
