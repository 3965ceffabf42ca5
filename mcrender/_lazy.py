"""A module imported on first use.

``scipy.stats`` takes 0.6-1.2 s to import, more than a warm ``mcrender render`` of
a small image spends on anything but the render; what needs it (Kolmogorov-Smirnov
tests of calibrations and image comparisons, the calibration's power, the MCMC
study, the variance fit) pays for it when used, the rest never (the bias tests of
``mcrender run`` use :mod:`mcrender.stats.distributions`).

``matplotlib.pyplot`` (0.4-0.6 s, :data:`mcrender.io.plots.plt`) is needed only when
a study draws its figures: ``mcrender test`` (which draws none) no longer imports it.
(Importing it on a thread while a run computes did not pay: the import competes
with the run for the two cores and the GIL; ``benchmarks/README.md``.)
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from types import ModuleType


class LazyModule:
    """Stands for the module ``name``; imports it at the first attribute read
    (after calling ``setup``, if given, once)."""

    def __init__(self, name: str, setup: Callable[[], None] | None = None):
        self._name = name
        self._setup = setup
        self._module: ModuleType | None = None
        self._lock = threading.Lock()

    def _load(self) -> ModuleType:
        with self._lock:
            if self._module is None:
                if self._setup is not None:
                    self._setup()
                self._module = importlib.import_module(self._name)
            return self._module

    def __getattr__(self, attribute: str):
        if attribute.startswith("__"):
            raise AttributeError(attribute)
        module = self._module
        if module is None:
            module = self._load()
        return getattr(module, attribute)

    def __repr__(self) -> str:
        return f"<lazy module {self._name!r}>"


#: ``scipy.stats``, imported when first used.
scipy_stats = LazyModule("scipy.stats")
#: ``emcee``, imported when first used (it imports ``scipy.stats``).
emcee = LazyModule("emcee")
