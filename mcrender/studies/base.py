"""The study interface: what a config's ``[plot] kind`` names.

A study owns its vertical slice above the runner: the settings of its ``[plot]``
table (a frozen dataclass declared with :func:`mcrender.schema.setting`), the
analysis it adds to the measured rows (closed-form curves, fits), the files it
writes and the report it prints.  The command line only calls these methods:

    study = STUDIES.get(cfg.plot)(cfg.study)      # (mcrender.studies.loads does it)
    result = study.run(cfg, on_samples)
    study.write(result, folder)                   # inside an atomic directory
    print(study.report(result))

The default implementation is an *experiment* study: it runs
:func:`mcrender.runner.run_experiment` and writes ``config.toml``, ``results.json``,
``results.csv``, the EXR images of triangle scenes, and whatever :meth:`plots`
draws.  A study with a schema of its own (``own_schema = True``, named by a
top-level ``kind = NAME`` in the config) parses its config with :meth:`parse`.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import ClassVar

from mcrender import config as config_lib
from mcrender import runner, schema
from mcrender.io import images, results
from mcrender.rows import Row, csv_columns

__all__ = ["Study", "NoSettings", "format_table", "text_table", "write_config"]


@dataclasses.dataclass(frozen=True)
class NoSettings:
    """A study whose ``[plot]`` table has no key but ``kind``."""


class Study:
    """An experiment study (subclass and override :meth:`analyse`/:meth:`plots`)."""

    #: registered name (``[plot] kind = NAME``)
    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    #: the settings of the ``[plot]`` table (besides ``kind``)
    Settings: ClassVar[type] = NoSettings
    #: True: configs of this study have a schema of their own (``kind = NAME``)
    own_schema: ClassVar[bool] = False

    def __init__(self, settings=None):
        self.settings = self.Settings() if settings is None else settings

    # --- configs ------------------------------------------------------------------

    @classmethod
    def parse_settings(cls, table: dict, source: str):
        """The study's settings from the ``[plot]`` table (without ``kind``)."""
        checker = schema.Checker(source)
        checker.keys(table, {"kind"} | schema.config_keys(cls.Settings), "plot")
        return schema.parse(cls.Settings, table, checker, "plot")

    @classmethod
    def parse(cls, raw: dict, source: str):
        """A config of this study from its TOML table: an experiment config
        (:func:`mcrender.config.from_raw`) with the ``[plot]`` settings validated; a
        study with a schema of its own (``own_schema``) overrides it."""
        return cls.with_settings(config_lib.from_raw(raw, source))

    @classmethod
    def with_settings(cls, cfg):
        """An experiment config with this study's ``[plot]`` settings attached."""
        settings = cls.parse_settings(cfg.plot_table, cfg.source)
        return dataclasses.replace(cfg, study=settings)

    # --- running ------------------------------------------------------------------

    @property
    def independent_streams(self) -> bool:
        """True: each configuration of a scene gets its own stream (see
        :func:`mcrender.runner.run_experiment`)."""
        return False

    def total_samples(self, cfg) -> int:
        return runner.total_samples(cfg)

    def run(self, cfg, on_samples=None):
        result = runner.run_experiment(
            cfg, on_samples, independent_streams=self.independent_streams
        )
        if not result.metadata.get("partial"):  # a time limit: the rows only
            self.analyse(cfg, result)
        return result

    def analyse(self, cfg, result) -> None:
        """Add the study's analysis (JSON-ready data) to ``result.analysis``."""

    # --- output -------------------------------------------------------------------

    def plots(self, result, stem: Path, title: str) -> list[Path]:
        """Draw the study's figures under ``stem``'s folder; return the files."""
        return []

    def write(self, result, folder: Path) -> list[str]:
        """Every output file into ``folder``; returns what was written (names)."""
        cfg = result.config
        write_config(folder, cfg)
        results.write_json(folder / "results.json", {
            "metadata": result.metadata,
            "results": [row.columns() for row in result.rows],
            "per_bounce": [terms.columns() for terms in result.per_bounce],
            **result.analysis,
        })  # fmt: skip
        results.write_csv(
            folder / "results.csv", [row.columns() for row in result.rows],
            csv_columns(),
        )  # fmt: skip
        for item in result.images:
            images.write_render(
                folder / f"{item['name']}.exr", item["image"], item["row"].label,
                cfg.seed,
            )  # fmt: skip
        title = schema.printable(cfg.description or cfg.name)
        partial = bool(result.metadata.get("partial"))
        plotted = [] if partial else self._figures(result, folder, title)
        written = ["config.toml", "results.json", "results.csv"]
        written += [p.name for p in plotted]
        if result.images:
            written.append(f"{len(result.images)} EXR images with PNG previews")
        return written

    def _figures(self, result, folder: Path, title: str) -> list[Path]:
        """:meth:`plots`, or none if a figure cannot be drawn: the data files are
        already written by then, and a figure is never worth losing them for (a
        warning names the study and the reason)."""
        try:
            return self.plots(result, folder, title)
        except Exception as err:  # noqa: BLE001 - any failure of a plotting library
            reason = schema.printable(f"{type(err).__name__}: {err}")[:300]
            print(f"mcrender: warning: the {self.name} figures could not be drawn "
                  f"({reason}); the results are written without them",
                  file=sys.stderr)  # fmt: skip
            return []

    def report(self, result) -> str:
        """What the command line prints: the table and the bias test's level."""
        cfg = result.config
        description = schema.printable(cfg.description)
        lines = [f"{cfg.name}: {description}" if cfg.description else cfg.name]
        lines.append(format_table(result.rows))
        if result.metadata.get("partial"):  # a time limit: the rows only
            lines.append(f"\nPARTIAL RESULTS: {result.metadata['partial_note']}")
            return "\n".join(lines)
        lines += self.notes(result)
        alpha = result.metadata["alpha"]
        lines.append(
            f"\nbias test: t-test of the mean against the exact L, family-wise alpha "
            f"= {alpha:g} over {len(result.rows)} rows (per row "
            f"{result.metadata['alpha_per_row']:.3g}); '(!)' marks a variance "
            "estimate flagged unreliable (heavy tail): its t-test cannot be trusted, "
            "the row is not testable at this sample count."
        )
        return "\n".join(lines)

    def notes(self, result) -> list[str]:
        """Lines the study adds after the table (a fit's posterior...)."""
        return []


def write_config(folder: Path, cfg) -> None:
    """``config.toml``: the config as resolved (its name and the command line's
    overrides included), so that rerunning it reproduces the run."""
    resolved = {"name": cfg.name, **cfg.raw}
    (folder / "config.toml").write_text(config_lib.to_toml(resolved), encoding="utf-8")


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def format_table(rows: list[Row]) -> str:
    """One line per row: mean ± stderr, exact L, bias, p, verdict, cost, variance,
    efficiency."""
    header = ("configuration", "mean ± stderr", "exact L", "bias", "p", "verdict",
              "rays/sample", "variance", "efficiency")  # fmt: skip
    lines = []
    for r in rows:
        lines.append((
            r.label,
            f"{r.mean:.5f} ± {r.stderr:.5f}",
            _fmt(r.reference, ".5f"),
            _fmt(r.bias, "+.5f"),
            _fmt(r.p_value, ".2g"),
            r.verdict,
            f"{r.rays_per_sample:.2f}",
            f"{r.variance:.4g}",
            f"{r.efficiency:.4g}",
        ))  # fmt: skip
    return text_table(header, lines)


def text_table(header, lines) -> str:
    """Columns of strings, left-aligned to their widest cell, under a ruled header."""
    widths = [
        max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)
    ]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    out = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    out += [fmt.format(*line) for line in lines]
    return "\n".join(out)
