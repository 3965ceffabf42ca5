"""Registries of plugins: estimators, termination policies and studies, by name.

Each kind has one :class:`Registry`, fed by the package's own modules and by Python
entry points, so that an installed package of a user's adds a plugin that configs
and the command line name, without any change to mcrender:

==========================  ===========================  ==========================
entry-point group           a plugin is                  named in a config by
==========================  ===========================  ==========================
``mcrender.estimators``     an ``EstimatorConfig``       ``estimator = "NAME"``
                            subclass
``mcrender.termination``    a ``PolicyConfig`` subclass  ``termination = "NAME"``
``mcrender.samplers``       a ``SamplerConfig`` subclass ``sampler = "NAME"``
``mcrender.studies``        a ``Study`` subclass         ``[plot] kind = "NAME"``
==========================  ===========================  ==========================

A user's ``pyproject.toml``::

    [project.entry-points."mcrender.termination"]
    depth-roulette = "my_policies:DepthRouletteConfig"

Configs stay data: they name a registered plugin, never a module path, and loading
a config never imports anything a config names.  Entry points are loaded once, the
first time a registry is read; a broken one is reported with its name and group.
A plugin can also be registered from code with :meth:`Registry.register` (a test, a
notebook).

Floor 5: imports the plugin kinds' base classes from the floors below; the studies'
registry, ``mcrender.studies.STUDIES``, is one floor up, with the studies.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import metadata
from typing import Any

from mcrender.estimators import BUILTIN as ESTIMATOR_BUILTINS
from mcrender.estimators.base import EstimatorConfig
from mcrender.sampling.samplers import BUILTIN as SAMPLER_BUILTINS
from mcrender.sampling.samplers import SamplerConfig
from mcrender.termination import BUILTIN as POLICY_BUILTINS
from mcrender.termination import PolicyConfig

__all__ = ["PluginError", "Registry", "ESTIMATORS", "TERMINATION", "SAMPLERS"]


class PluginError(ValueError):
    """A plugin that cannot be registered or loaded (one line, naming it)."""


class Registry:
    """Plugins of one kind by name: the package's own, then its entry points'."""

    def __init__(
        self,
        kind: str,
        group: str,
        base: Callable[[], type],
        builtins: Callable[[], dict[str, Any]],
    ):
        self.kind, self.group = kind, group
        self._base, self._builtins = base, builtins
        self._plugins: dict[str, Any] | None = None

    def _load(self) -> dict[str, Any]:
        if self._plugins is None:
            plugins = dict(self._builtins())
            for ep in metadata.entry_points(group=self.group):
                try:
                    plugin = ep.load()
                except Exception as err:  # a broken third-party package
                    raise PluginError(
                        f"{self.kind} plugin {ep.name!r} (entry point {ep.value!r} "
                        f"in group {self.group!r}) cannot be loaded: "
                        f"{type(err).__name__}: {err}"
                    ) from None
                self._check(ep.name, plugin, plugins)
                plugins[ep.name] = plugin
            self._plugins = plugins
        return self._plugins

    def _check(self, name: str, plugin, plugins: dict) -> None:
        base = self._base()
        if not (isinstance(plugin, type) and issubclass(plugin, base)):
            raise PluginError(
                f"{self.kind} plugin {name!r} must be a subclass of "
                f"{base.__module__}.{base.__qualname__}, got {plugin!r}"
            )
        if getattr(plugin, "name", name) != name:
            raise PluginError(
                f"{self.kind} plugin {name!r}: its class says name = "
                f"{plugin.name!r}; register it under that name"
            )
        if name in plugins and plugins[name] is not plugin:
            raise PluginError(f"{self.kind} {name!r} is registered twice")

    def register(self, plugin, name: str | None = None):
        """Register ``plugin`` (its ``name`` attribute unless ``name`` is given);
        returns it, so it can decorate a class."""
        name = plugin.name if name is None else name
        plugins = self._load()
        self._check(name, plugin, plugins)
        plugins[name] = plugin
        return plugin

    def unregister(self, name: str) -> None:
        """Remove a plugin registered from code (tests)."""
        self._load().pop(name, None)

    def names(self) -> list[str]:
        return list(self._load())

    def get(self, name: str):
        plugins = self._load()
        if name not in plugins:
            raise KeyError(f"unknown {self.kind} {name!r}; known: {', '.join(plugins)}")
        return plugins[name]

    def __contains__(self, name: str) -> bool:
        return name in self._load()

    def items(self):
        return list(self._load().items())

    def columns(self) -> tuple[str, ...]:
        """Union of the result columns the plugins declare (first-seen order)."""
        out: dict[str, None] = {}
        for plugin in self._load().values():
            out.update(dict.fromkeys(getattr(plugin, "COLUMNS", ())))
        return tuple(out)


ESTIMATORS = Registry(
    "estimator",
    "mcrender.estimators",
    lambda: EstimatorConfig,
    lambda: ESTIMATOR_BUILTINS,
)
TERMINATION = Registry(
    "termination policy", "mcrender.termination", lambda: PolicyConfig,
    lambda: POLICY_BUILTINS,
)  # fmt: skip
SAMPLERS = Registry(
    "sampler", "mcrender.samplers", lambda: SamplerConfig, lambda: SAMPLER_BUILTINS
)
