"""Scenes: pytrees of arrays plus the operations estimators call on them."""

from mcrender.scenes import analytic
from mcrender.scenes.analytic import SphereScene, cap_sphere, furnace_sphere
from mcrender.scenes.base import SceneError, SceneOps, ops, register

__all__ = [
    "analytic",
    "SphereScene",
    "cap_sphere",
    "furnace_sphere",
    "SceneError",
    "SceneOps",
    "ops",
    "register",
]
