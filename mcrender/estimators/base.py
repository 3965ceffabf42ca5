"""The host side of an estimator plugin: its settings, label, columns and hooks.

An estimator is a resumable walk (:class:`mcrender.types.Estimator`, an init/step
pair in the manner of blackjax) built from hashable options.  What configs, the
runner, the CLI and the plots need to know about it is declared by a subclass of
:class:`EstimatorConfig`, registered by name in :mod:`mcrender.plugins`:

* its settings, as fields declared with :func:`mcrender.schema.setting` (the config
  keys of an ``[[estimators]]`` entry and, for the path estimator, the flags of
  ``mcrender render``), parsed and validated from that one declaration;
* ``build(termination)``: the walk and its traced parameters for a termination
  policy (a :class:`mcrender.termination.Termination`);
* its label, result columns and optional hooks (per-term cost, closed-form moments
  on the sphere scenes).

Hosts never branch on an estimator's name: they call these.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

from mcrender import schema
from mcrender.termination import PolicyConfig, Termination
from mcrender.types import Estimator

__all__ = ["EstimatorConfig"]


@dataclasses.dataclass(frozen=True)
class EstimatorConfig(abc.ABC):
    """Settings of one estimator configuration (a frozen dataclass of settings)."""

    #: registered name (the config's ``estimator = ...``)
    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    #: the result columns this estimator may fill (the CSV is the union over plugins)
    COLUMNS: ClassVar[tuple[str, ...]] = ()

    @abc.abstractmethod
    def build(self, termination: Termination) -> tuple[Estimator, Any]:
        """(walk, traced params) for this configuration under ``termination``."""

    @property
    @abc.abstractmethod
    def label(self) -> str:
        """Short description (the policy's label follows it in a row's label)."""

    def columns(self) -> dict:
        """Result columns of a row run with these settings (declared in COLUMNS)."""
        return {}

    def term_cost(self, k: int) -> float:
        """Rays the estimator traces to obtain term L_k (per-k efficiency)."""
        return float(1 + k)

    def moments(self, scene, policy: PolicyConfig, in_cap: bool):
        """Closed-form moments of one sample on ``scene`` under ``policy``
        (:class:`mcrender.scenes.analytic.EstimatorMoments`), or None where no closed
        form applies."""
        return None

    @classmethod
    def documented_settings(cls) -> list[tuple[str, Any]]:
        """(config key, dataclass field) of every setting, for ``mcrender plugins``."""
        return [(f.name, f) for f in schema.settings_fields(cls)]

    @classmethod
    def keys(cls) -> set[str]:
        """The config keys of an ``[[estimators]]`` entry this estimator owns."""
        return schema.config_keys(cls)

    @classmethod
    def parse(cls, table: dict, checker: schema.Checker, key: str):
        """The settings from an entry's keys (those in :meth:`keys`)."""
        return schema.parse(cls, table, checker, key)

    def to_table(self) -> dict:
        """The config keys of these settings (what :meth:`parse` reads back)."""
        return schema.to_table(self)

    @property
    def variant(self) -> str:
        """The label without a swept setting (a plot series); default: the label."""
        return self.label

    # --- command line (mcrender render): one flag per setting ------------------

    @classmethod
    def add_arguments(cls, parser, seen: set[str], defaults=None) -> None:
        schema.add_arguments(parser, cls, defaults=defaults, seen=seen)

    @classmethod
    def from_arguments(cls, args, defaults=None):
        names = {f.name for f in schema.settings_fields(cls)}
        own = {k: v for k, v in (defaults or {}).items() if k in names}
        return schema.from_arguments(cls, args, defaults=own)

    @classmethod
    def argument_names(cls) -> set[str]:
        return schema.argument_names(cls)
