"""The operations every scene type provides to the estimators.

Estimators never look inside a scene: they call :func:`ops` on it (a Python-level
dispatch on the scene's type, resolved at trace time) and use the returned functions.
A new scene type registers its :class:`SceneOps` once with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

__all__ = ["SceneOps", "register", "ops", "SceneError"]


class SceneError(ValueError):
    """A scene or one of its parameters is invalid (the message names the culprit)."""


class SceneOps(NamedTuple):
    """Pure, jit/vmap-safe functions of (scene, ...) for one scene type.

    Attributes:
        intersect: ``(scene, ray) -> Hit``, the first point seen along ``ray``.
        visible: ``(scene, p, q) -> bool``, true when segment p–q is unoccluded.
        sample_emitter: ``(scene, u[4], ref_point, selection) -> EmitterSample``: one
            point on all the emitters together (the light chosen by ``selection``:
            "power", "uniform" or "area"), pdf in the area measure, light choice
            included.
        emitter_pdf_area: ``(scene, hit, ref_point, selection) -> pdf`` of
            ``sample_emitter`` having produced the emitting point ``hit`` (for MIS).
        spawn: ``(scene, point, normal, direction) -> origin`` of a ray leaving a
            surface point, offset against self-intersection as the scene requires.
        total_area: ``(scene) -> A`` of all surfaces.
        sample_surface: ``(scene, u[4]) -> (point, normal, albedo, emission, prim,
            pdf_area)`` uniform by area over all surfaces (area-formulation
            estimators).
    """

    intersect: Callable[..., Any]
    visible: Callable[..., Any]
    sample_emitter: Callable[..., Any]
    emitter_pdf_area: Callable[..., Any]
    spawn: Callable[..., Any]
    total_area: Callable[..., Any]
    sample_surface: Callable[..., Any]


_REGISTRY: dict[type, SceneOps] = {}


def register(scene_type: type, scene_ops: SceneOps) -> None:
    """Register the operations of a scene type."""
    _REGISTRY[scene_type] = scene_ops


def ops(scene: Any) -> SceneOps:
    """The :class:`SceneOps` of ``scene`` (dispatch on its type)."""
    try:
        return _REGISTRY[type(scene)]
    except KeyError:
        raise TypeError(
            f"no scene operations registered for {type(scene).__name__}"
        ) from None
