"""Typed results: one :class:`Row` per (scene, estimator configuration) of a run.

A row is a record: the scene's columns, the :class:`~mcrender.config.EstimatorEntry`
that produced it (whose estimator and policy declare their own columns), and the
measured figures as typed fields.  ``results.csv`` and ``results.json`` are written
from :meth:`Row.columns`; plots, the fit and the calibration read fields
(``row.mean``, ``row.entry.policy.sweep_value``), never string keys.

The CSV's columns are :func:`csv_columns`: the scene's, then the union of the columns
the registered estimators and policies declare, then the measured ones.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from mcrender.config import EstimatorEntry
from mcrender.plugins import ESTIMATORS, SAMPLERS, TERMINATION

__all__ = ["Row", "Terms", "csv_columns", "SCENE_COLUMNS", "MEASURED_COLUMNS"]

SCENE_COLUMNS = ("scene", "albedo", "area_fraction")


@dataclass
class Row:
    """Measured figures of one configuration (luminance units)."""

    # --- what was run ---------------------------------------------------------------
    scene: str  # "furnace", "cap" or "mesh"
    albedo: float | str | None  # a number, "r/g/b", or None on triangle scenes
    area_fraction: float | None
    scene_label: str
    entry: EstimatorEntry
    label: str  # scene label + entry label
    variant: str  # the entry without its swept number: a plot series
    # --- the estimate ---------------------------------------------------------------
    n: int  # samples (per pixel on an image)
    mean: float
    stderr: float
    variance: float
    rays_per_sample: float
    path_length: float
    seconds_per_sample: float
    efficiency: float  # 1 / (variance x seconds per sample)
    efficiency_rays: float  # 1 / (variance x rays per sample)
    verdict: str
    exact: bool = False  # zero variance (to float32 rounding)
    reject: bool = False
    reliable: bool = True
    ci_low: float | None = None
    ci_high: float | None = None
    variance_stderr: float | None = None
    rays_stderr: float | None = None
    #: degrees of freedom of the error bar and tests: n - 1, or R - 1 for R
    #: randomised-QMC replicates (whose variance is then N x a replicate mean's)
    error_dof: int | None = None
    # --- the bias test (rows with a closed form) ------------------------------------
    reference: float | None = None
    bias: float | None = None
    expected_bias: float | None = None
    detectable_bias: float | None = None
    p_value: float | None = None
    p_value_expected: float | None = None
    alpha_per_row: float | None = None
    # --- tail diagnostics -------------------------------------------------------------
    kurtosis: float | None = None
    max_share: float | None = None
    tail_index: float | None = None
    tail_index_stderr: float | None = None
    tail_discrete: bool | None = None
    tail_samples: int = 0
    diagnostics: str = ""
    # --- closed forms (sphere scenes, where the theory applies) ---------------------
    variance_theory: float | None = None
    rays_theory: float | None = None
    path_length_theory: float | None = None
    finite_variance_theory: bool | None = None
    efficiency_rays_theory: float | None = None
    # --- images -----------------------------------------------------------------------
    image: str | None = None  # the EXR file of an image row
    #: further columns a study adds (declared by the study)
    extra: dict = field(default_factory=dict)

    @property
    def policy(self):
        return self.entry.policy

    @property
    def estimator(self):
        return self.entry.estimator

    @property
    def has_reference(self) -> bool:
        return self.reference is not None

    def columns(self) -> dict:
        """Every column of the row, flat (the CSV's and the JSON's)."""
        out = {k: getattr(self, k) for k in SCENE_COLUMNS}
        out.update(self.entry.columns())
        for f in dataclasses.fields(self):
            if f.name not in SCENE_COLUMNS and f.name not in ("entry", "extra"):
                out[f.name] = getattr(self, f.name)
        out.update(self.extra)
        return out


MEASURED_COLUMNS = tuple(
    f.name
    for f in dataclasses.fields(Row)
    if f.name not in SCENE_COLUMNS and f.name not in ("entry", "extra")
)


def csv_columns() -> tuple[str, ...]:
    """Columns of results.csv, in order: the scene, what the registered plugins
    declare (estimators, policies, then samplers), then the measured figures."""
    declared = (
        ("termination",)
        + ESTIMATORS.columns()
        + TERMINATION.columns()
        + SAMPLERS.columns()
    )
    out = dict.fromkeys(SCENE_COLUMNS + declared + MEASURED_COLUMNS)
    return tuple(out)


@dataclass
class Terms:
    """Per-term statistics of one configuration: the part of the estimate that
    belongs to each L_k (the last row gathers every deeper term)."""

    label: str
    k: list[int]
    mean: list[float]
    stderr: list[float]
    variance: list[float]
    reference: list[float] | None  # closed forms of each row, where known
    cost: list[float]  # rays the estimator traces to obtain term k
    variant: str
    scene_label: str
    last_row_is_tail: bool = True

    def columns(self) -> dict:
        return dataclasses.asdict(self)
