"""A module imported on first use.

``scipy.stats`` takes about 0.6 s to import, more than a warm ``mcrender render`` of
a small image spends on anything but the render; the commands that need it (tests,
calibration, plots of p-values) pay for it when they use it, the others never.
"""

from __future__ import annotations

import importlib
from types import ModuleType


class LazyModule:
    """Stands for the module ``name``; imports it at the first attribute read."""

    def __init__(self, name: str):
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attribute: str):
        if attribute.startswith("__"):
            raise AttributeError(attribute)
        module = self._module
        if module is None:
            module = self._module = importlib.import_module(self._name)
        return getattr(module, attribute)

    def __repr__(self) -> str:
        return f"<lazy module {self._name!r}>"


#: ``scipy.stats``, imported when first used.
scipy_stats = LazyModule("scipy.stats")
#: ``emcee``, imported when first used (it imports ``scipy.stats``).
emcee = LazyModule("emcee")
