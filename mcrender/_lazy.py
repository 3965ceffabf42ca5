"""A module imported on first use.

``scipy.stats`` takes 0.6-1.2 s to import, more than a warm ``mcrender render`` of
a small image spends on anything but the render; what needs it (Kolmogorov-Smirnov
tests of calibrations and image comparisons, the calibration's power, the MCMC
study, the variance fit) pays for it when used, the rest never (the bias tests of
``mcrender run`` use :mod:`mcrender.stats.distributions`).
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
