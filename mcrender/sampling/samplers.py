"""Host side of the streams: the ``sampler = "..."`` settings of configs and the CLI.

A :class:`SamplerConfig` is a frozen dataclass of settings declared with
:func:`mcrender.schema.setting` (like termination policies and estimators), which
builds the traced :class:`~mcrender.sampling.streams.Stream` and says how many
randomisations a run takes:

* ``replicates = 0`` (only the independent stream): the statistics of the samples
  themselves, as always;
* ``replicates = R >= 2``: randomised QMC, R independent randomisations of N =
  samples / R points each; means, error bars and tests are those of the R replicate
  means (R - 1 degrees of freedom).  The samples of one randomisation of a
  low-discrepancy stream are dependent by design, so such a stream requires R >= 2.

``samples`` (and ``spp``) stay the *total* samples of a configuration, R × N, so a
row's cost is comparable across samplers.  Registered by name in
:mod:`mcrender.plugins` (``SAMPLERS``, entry-point group ``mcrender.samplers``).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

from mcrender import schema
from mcrender.sampling import sequences, streams

__all__ = [
    "SamplerConfig",
    "IndependentConfig",
    "StratifiedConfig",
    "SobolConfig",
    "ZSobolConfig",
    "BUILTIN",
    "MAX_REPLICATES",
    "DEFAULT_REPLICATES",
]

#: Most randomisations of one configuration (each is one harness run).
MAX_REPLICATES = 1 << 16
#: Randomisations of a low-discrepancy stream unless a config says otherwise: 16
#: gives a t interval only 1.08x wider than the normal one (t_{0.975, 15} = 2.13).
DEFAULT_REPLICATES = 16


def _randomised_replicates():
    """The ``replicates`` setting of a low-discrepancy sampler (R >= 2)."""
    return schema.setting(
        schema.Integer(2, MAX_REPLICATES),
        "independent randomisations (R; N = samples / R each)",
        default=DEFAULT_REPLICATES,
    )


@dataclasses.dataclass(frozen=True)
class SamplerConfig(schema.PluginSettings, abc.ABC):
    """Host side of a stream: its settings, label and result columns."""

    #: registered name (the config's ``sampler = ...``)
    name: ClassVar[str] = ""
    #: one line for ``--help`` and ``mcrender plugins``
    summary: ClassVar[str] = ""
    #: the samples of one randomisation are dependent: replicates >= 2 required
    dependent: ClassVar[bool] = True
    #: the result columns a sampler may fill (the union over samplers is the CSV's)
    COLUMNS: ClassVar[tuple[str, ...]] = ("sampler", "replicates", "scramble")

    #: every sampler declares ``replicates`` (see the module doc)
    replicates: int = 0

    @abc.abstractmethod
    def build(self) -> streams.Stream:
        """The traced stream (static: a stream kind compiles its own program)."""

    @property
    def label(self) -> str:
        """Short description, appended to an entry's label ("" for the default)."""
        return f"{self.name} R={self.replicates}"

    def columns(self) -> dict:
        return {"sampler": self.name, "replicates": self.replicates}

    def points(self, samples: int) -> int:
        """N, the samples of one randomisation, of a run of ``samples`` in all."""
        return samples // self.replicates if self.replicates else samples

    def check_samples(self, samples: int) -> str | None:
        """Why ``samples`` (in all) do not fit these settings, or None."""
        if self.replicates and samples % self.replicates:
            return (
                f"{samples} samples are not a multiple of replicates = "
                f"{self.replicates} (each randomisation takes samples / replicates)"
            )
        return None


@dataclasses.dataclass(frozen=True)
class IndependentConfig(SamplerConfig):
    name = "independent"
    summary = "independent uniforms (the counter hash); replicates: batch means"
    dependent = False

    replicates: int = schema.setting(
        schema.Integer(0, MAX_REPLICATES),
        "0: statistics of the samples; R >= 2: of R batch means (as randomised QMC)",
        default=0,
    )

    def __post_init__(self):
        if self.replicates == 1:
            raise schema.SettingError(
                "replicates", "must be 0 or >= 2 (one replicate has no spread)"
            )

    def build(self) -> streams.Stream:
        return streams.INDEPENDENT

    @property
    def label(self) -> str:
        return "" if not self.replicates else super().label


@dataclasses.dataclass(frozen=True)
class StratifiedConfig(SamplerConfig):
    name = "stratified"
    summary = "correlated multi-jittered strata of each randomisation's N points"

    replicates: int = _randomised_replicates()

    def build(self) -> streams.Stream:
        return sequences.Stratified()


@dataclasses.dataclass(frozen=True)
class SobolConfig(SamplerConfig):
    name = "sobol"
    summary = "padded Sobol points, Owen-scrambled (or xor-shifted; none: a control)"

    replicates: int = _randomised_replicates()
    scramble: str = schema.setting(
        schema.Choice(sequences.SCRAMBLES),
        "owen (nested uniform), xor (digital shift), none (biased negative control)",
        default="owen",
    )

    def build(self) -> streams.Stream:
        return sequences.Sobol(self.scramble)

    @property
    def label(self) -> str:
        scramble = "" if self.scramble == "owen" else f"-{self.scramble}"
        return f"sobol{scramble} R={self.replicates}"

    def columns(self) -> dict:
        return {**super().columns(), "scramble": self.scramble}


@dataclasses.dataclass(frozen=True)
class ZSobolConfig(SamplerConfig):
    name = "zsobol"
    summary = "Owen-scrambled Sobol with pixels in Morton order: blue-noise error"

    replicates: int = _randomised_replicates()

    def build(self) -> streams.Stream:
        return sequences.ZSobol()


#: The package's own samplers, by registered name.
BUILTIN = {
    c.name: c for c in (IndependentConfig, StratifiedConfig, SobolConfig, ZSobolConfig)
}
