"""How fast the error falls with N, per sampler (``[plot] kind = "qmc-convergence"``).

Randomised QMC (:mod:`mcrender.sampling.samplers`) promises an error that falls
faster than independent sampling's N^-1/2 on smooth integrands.  This study measures
it.  For each point count N of ``[plot] points`` it runs the whole experiment with R
randomisations of N points per configuration (``samples = R × N``; R is the
entries' ``replicates``, the same for all), so that at each N:

* the *error* of one randomisation is the standard deviation of its mean, measured
  as the spread of the R replicate means (sqrt(variance / N) of the row's
  ``variance`` column): for independent samples (``replicates = R`` on the
  ``independent`` sampler: R batch means) it is σ N^-1/2;
* the same for each per-depth term L_k that ``[plot] terms`` names (on a pixel of a
  triangle scene, k = 2 is the direct lighting of the first vertex and the last
  recorded row, k >= record_depth - 1, the indirect light beyond it);
* the equal-time efficiency 1 / (variance × seconds per sample) at the largest N,
  the seconds per sample pooled over every N (one small run's time is noisy), and
  its ratio to the independent sampler's of the same configuration.

Each N runs with its own seed (``seed`` of the config hashed with N's index), so
the errors at different N are independent, and the fitted exponent of
``error ∝ N^a`` (least squares in log-log) has an honest interval: each log error is
the log of a sample standard deviation of R values, whose standard deviation is at
least sqrt(ψ'((R - 1) / 2)) / 2 (ψ' the trigamma function; exact for normal
replicate means).  When the scatter about the line is larger (curvature of the
error curve, skewed replicate means, the logarithmic factors of QMC), the residual
standard error with n - 2 degrees of freedom is used instead.  The 95 % interval is
the one of whichever is larger.

Every N reuses one compiled program per configuration: the runs take a fixed number
of lanes (the smallest N rounded down to a multiple of 8), so that the chunk shape
does not change with N.  The printed table is the rows of the largest N with their
bias tests (family-wise ``alpha`` over those rows); ``results.csv`` holds the rows
of every N (``n`` = R × N).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from mcrender import runner, schema
from mcrender.io import plots
from mcrender.io import results as results_io
from mcrender.io.plots import plt
from mcrender.limits import MAX_DEPTH
from mcrender.rows import csv_columns
from mcrender.sampling import streams
from mcrender.schema import ConfigError
from mcrender.stats import tests
from mcrender.studies.base import Study, text_table

__all__ = ["QMCConvergence", "Settings", "fit_rate", "point_seed", "LANE_TEAM"]

#: the lane count of the runs is a multiple of this (the harness's team of lanes)
LANE_TEAM = 8
#: most point counts of one study
MAX_POINTS = 32
#: the whole estimate (the other terms are depths k)
WHOLE = "L"


class _Term(schema.Domain):
    """``"L"`` (the whole estimate) or a depth k."""

    def validate(self, value):
        if value == WHOLE:
            return WHOLE
        try:
            return schema.Integer(0, MAX_DEPTH).validate(value)
        except ValueError:
            raise ValueError(
                f'must be "L" (the whole estimate) or a depth k >= 0, got {value!r}'
            ) from None

    def describe(self) -> str:
        return '"L" or a depth k'


@dataclasses.dataclass(frozen=True)
class Settings:
    points: tuple = schema.setting(
        schema.ListOf(schema.Integer(LANE_TEAM, 1 << 24), min_items=3,
                      max_items=MAX_POINTS, increasing=True),
        "points per randomisation N, at least 3 increasing counts >= 8",
        default=(32, 64, 128, 256, 512, 1024, 2048),
    )  # fmt: skip
    terms: tuple = schema.setting(
        schema.ListOf(_Term(), min_items=1, max_items=MAX_DEPTH + 2),
        'the quantities whose error is fitted: "L" (the estimate) and depths k',
        default=(WHOLE,),
    )


def point_seed(seed: int, index: int) -> int:
    """The seed of the runs at the ``index``-th point count: a hash of the config's
    seed and the index, disjoint from every run's replicate seeds (those hash
    replicate numbers below 2^16)."""
    return int(streams.replicate_seed(seed, (1 << 31) + index))


def fit_rate(points, errors, replicates: int, level: float = 0.95) -> dict:
    """Least-squares exponent a of ``error ∝ N^a`` with its interval (module doc).

    ``errors`` of zero or not finite are left out (an exact estimate has no rate);
    fewer than 3 points left give ``slope = None``."""
    from scipy import special, stats

    n = np.asarray(points, float)
    e = np.asarray(errors, float)
    keep = np.isfinite(e) & (e > 0)
    out = {"slope": None, "low": None, "high": None, "points_used": int(keep.sum()),
           "interval_from": None}  # fmt: skip
    if keep.sum() < 3:
        return out
    x, y = np.log(n[keep]), np.log(e[keep])
    sxx = float(np.sum((x - x.mean()) ** 2))
    slope = float(np.sum((x - x.mean()) * (y - y.mean())) / sxx)
    resid = y - y.mean() - slope * (x - x.mean())
    dof = len(x) - 2
    se_theory = 0.5 * math.sqrt(float(special.polygamma(1, (replicates - 1) / 2)))
    se_theory /= math.sqrt(sxx)
    z = float(stats.norm.isf((1 - level) / 2))
    half, source = z * se_theory, "replicates"
    if dof > 0:
        se_resid = math.sqrt(float(np.sum(resid**2)) / dof / sxx)
        t_half = float(stats.t.isf((1 - level) / 2, dof)) * se_resid
        if t_half > half:
            half, source = t_half, "residuals"
    out.update(slope=slope, low=slope - half, high=slope + half,
               interval_from=source)  # fmt: skip
    return out


class QMCConvergence(Study):
    name = "qmc-convergence"
    summary = "randomised QMC: error against N per sampler, fitted rates, efficiency"
    Settings = Settings

    @classmethod
    def with_settings(cls, cfg):
        cfg = super().with_settings(cfg)
        _no_samples(cfg)
        counts = {entry.sampler.replicates for entry in cfg.estimators}
        for entry in cfg.estimators:
            if not entry.sampler.replicates:
                raise ConfigError(
                    cfg.source, "estimators.replicates",
                    "the qmc-convergence study measures every sampler by the spread "
                    "of R replicate means: give every entry replicates = R >= 2 (the "
                    f"independent sampler too: R batch means); {entry.label!r} has "
                    "none",
                )  # fmt: skip
        if len(counts) > 1:
            raise ConfigError(
                cfg.source,
                "estimators.replicates",
                f"every entry needs the same replicates R, got {sorted(counts)}",
            )
        for scene in cfg.scenes:
            if scene.is_mesh and scene.pixel is None:
                raise ConfigError(
                    cfg.source, "scene.pixel",
                    "the qmc-convergence study measures single queries: give each "
                    "triangle scene a pixel = [row, column]",
                )  # fmt: skip
        for term in cfg.study.terms:
            if term != WHOLE and term >= cfg.record_depth:
                raise ConfigError(
                    cfg.source, "plot.terms",
                    f"depth {term} is not recorded (record_depth = "
                    f"{cfg.record_depth} keeps k = 0 … {cfg.record_depth - 1})",
                )  # fmt: skip
        return cfg

    @staticmethod
    def _replicates(cfg) -> int:
        return cfg.estimators[0].sampler.replicates

    def _configs(self, cfg):
        _no_samples(cfg)  # also --samples, given after the config was read
        r = self._replicates(cfg)
        return [
            cfg.with_overrides(samples=r * n, seed=point_seed(cfg.seed, i))
            for i, n in enumerate(self.settings.points)
        ]

    def total_samples(self, cfg) -> int:
        return sum(runner.total_samples(c) for c in self._configs(cfg))

    def run(self, cfg, on_samples=None):
        points = self.settings.points
        lanes = max(LANE_TEAM, points[0] // LANE_TEAM * LANE_TEAM)
        configs = self._configs(cfg)
        results = []
        for i, sub in enumerate(configs):
            last = i == len(points) - 1
            results.append(
                runner.run_experiment(sub, on_samples, lanes=lanes, tail_check=last)
            )
        final = results[-1]
        final.analysis["convergence"] = _analysis(
            results, points, self._replicates(cfg), self.settings.terms
        )
        final.analysis["convergence_settings"] = {
            "points": list(points), "replicates": self._replicates(cfg),
            "lanes": lanes, "terms": list(self.settings.terms),
            "seeds": [c.seed for c in configs],
        }  # fmt: skip
        final.metadata["wall_seconds"] = sum(
            r.metadata["wall_seconds"] for r in results
        )
        # every N's rows (the table and results.csv are the largest N's)
        final.analysis["results_by_points"] = [
            row.columns() for res in results for row in res.rows
        ]
        return final

    def write(self, result, folder: Path) -> list[str]:
        written = super().write(result, folder)
        results_io.write_csv(
            folder / "convergence.csv", result.analysis["results_by_points"],
            csv_columns(),
        )  # fmt: skip
        return written + ["convergence.csv"]

    def plots(self, result, folder: Path, title: str) -> list[Path]:
        return convergence_plot(result.analysis["convergence"], folder / "convergence",
                                title)  # fmt: skip

    def report(self, result) -> str:
        lines = [super().report(result), "", rate_table(result.analysis["convergence"])]
        s = result.analysis["convergence_settings"]
        lines.append(
            f"\nerror: the standard deviation of one randomisation's mean (spread of "
            f"R = {s['replicates']} replicate means) at N = "
            f"{', '.join(map(str, s['points']))}; exponent a of error ∝ N^a by least "
            "squares in log-log, 95 % interval (module doc of "
            "mcrender.studies.qmc_convergence); independent sampling: a = -0.5. "
            "efficiency x: 1/(variance × seconds per sample) at the largest N "
            "(seconds pooled over every N) against the independent sampler's."
        )
        return "\n".join(lines)


def _no_samples(cfg) -> None:
    if "samples" in cfg.raw:
        raise ConfigError(
            cfg.source, "samples",
            "set by the qmc-convergence study: each N of [plot] points runs "
            "samples = R × N (R: the entries' replicates); remove the key (or "
            "--samples)",
        )  # fmt: skip


def _series_key(row, term) -> tuple:
    entry = row.entry
    config = " ".join(filter(None, [entry.estimator.label, entry.policy.label]))
    return (row.scene_label, config, str(term))


def _term_error(row, terms, term, n: int) -> tuple[float, float]:
    """(error of one randomisation's mean, variance per sample) of ``term``."""
    if term == WHOLE:
        variance = row.variance
    else:
        variance = terms.variance[term]
    variance = float(variance)
    if not math.isfinite(variance) or variance < 0:
        return math.nan, variance
    return math.sqrt(variance / n), variance


def _analysis(results, points, replicates: int, terms_wanted) -> list[dict]:
    """One record per (scene, configuration, term, sampler): errors against N, the
    fitted exponent, the efficiency at the largest N and its ratio to independent."""
    series: dict[tuple, dict] = {}
    for n, res in zip(points, results, strict=True):
        for row, terms in zip(res.rows, res.per_bounce, strict=True):
            for term in terms_wanted:
                key = (*_series_key(row, term), row.entry.sampler.label)
                err, var = _term_error(row, terms, term, n)
                mean = row.mean if term == WHOLE else terms.mean[term]
                rec = series.setdefault(key, {
                    "scene": key[0], "configuration": key[1], "term": key[2],
                    "sampler": row.entry.sampler.name, "sampler_label": key[3],
                    "points": [], "error": [], "mean": [], "seconds_per_sample": [],
                    "exact": True,
                })  # fmt: skip
                rec["points"].append(n)
                rec["error"].append(err)
                rec["mean"].append(float(mean))
                rec["seconds_per_sample"].append(row.seconds_per_sample)
                if not bool(tests.negligible_variance(var / n, mean)):
                    rec["exact"] = False
    out = list(series.values())
    for rec in out:
        errors = [math.nan if rec["exact"] else e for e in rec["error"]]
        rec.update(fit_rate(rec["points"], errors, replicates))
        # time per sample pooled over every N (a single small run's time is noisy)
        weights = np.asarray(rec["points"], float)
        seconds = float(np.sum(np.asarray(rec["seconds_per_sample"]) * weights)
                        / np.sum(weights))  # fmt: skip
        rec["pooled_seconds_per_sample"] = seconds
        var = rec["error"][-1] ** 2 * rec["points"][-1]
        rec["efficiency"] = float(tests.efficiency(var, seconds))
    by_series = {(r["scene"], r["configuration"], r["term"]): r for r in out
                 if r["sampler"] == "independent"}  # fmt: skip
    for rec in out:
        base = by_series.get((rec["scene"], rec["configuration"], rec["term"]))
        ratio = None
        if base is not None and not rec["exact"] and not base["exact"]:
            if base["efficiency"] > 0 and math.isfinite(rec["efficiency"]):
                ratio = rec["efficiency"] / base["efficiency"]
        rec["efficiency_vs_independent"] = ratio
        rec["error"] = [None if not math.isfinite(e) else e for e in rec["error"]]
    return out


def _term_name(term: str) -> str:
    return "L" if term == WHOLE else f"L_{term}"


def rate_table(records: list[dict]) -> str:
    """One line per series: exponent [interval], error at the largest N, efficiency
    against independent sampling."""
    header = ("scene", "configuration", "term", "sampler", "exponent a [95 %]",
              "error at N max", "efficiency x")  # fmt: skip
    lines, exact = [], {}
    for r in records:
        if r["exact"]:
            exact.setdefault((r["scene"], r["configuration"], r["term"]), []).append(
                r["sampler_label"]
            )
            continue
        if r["slope"] is None:
            rate = "-"
        else:
            rate = f"{r['slope']:+.2f} [{r['low']:+.2f}, {r['high']:+.2f}]"
        err = r["error"][-1]
        ratio = r["efficiency_vs_independent"]
        lines.append((
            r["scene"], r["configuration"], _term_name(r["term"]), r["sampler_label"],
            rate, "-" if err is None else f"{err:.3g}",
            "-" if ratio is None else f"{ratio:.3g}",
        ))  # fmt: skip
    out = []
    if lines:
        out = text_table(header, lines).split("\n")
    if exact:
        out.append("\nexact (zero variance at every N, no rate):")
        for (scene, config, term), samplers in exact.items():
            out.append(f"  {scene} {config} {_term_name(term)}: {', '.join(samplers)}")
    return "\n".join(out)


def convergence_plot(records: list[dict], stem: Path, title: str) -> list[Path]:
    """One log-log panel per (scene, configuration, term) that is not exact: the
    error of each sampler against N, with N^-1/2 and N^-1 guides."""
    panels: dict[tuple, list[dict]] = {}
    for r in records:
        if not r["exact"]:
            panels.setdefault((r["scene"], r["configuration"], r["term"]), []).append(r)
    # a term whose errors are the whole estimate's (the other terms constant) would
    # repeat its panel
    for key in [k for k in panels if k[2] != WHOLE]:
        whole = panels.get((*key[:2], WHOLE))
        if whole is not None and [r["error"] for r in whole] == [
            r["error"] for r in panels[key]
        ]:
            del panels[key]
    count = max(1, len(panels))
    cols = min(4, count)
    rows = -(-count // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, plots.stacked(rows, 3.6)),
                             layout="constrained", squeeze=False)  # fmt: skip
    for ax, ((scene, config, term), group) in zip(
        axes.flat, panels.items(), strict=False
    ):
        for r in group:
            n = np.asarray(r["points"], float)
            e = plots.numbers(r["error"])
            e[e <= 0] = np.nan  # no spread at this N (all replicates equal)
            label = r["sampler_label"]
            if r["slope"] is not None:
                label += f" ({r['slope']:+.2f})"
            ax.loglog(n, e, "o-", ms=3, label=label)
        base = next((r for r in group if r["sampler"] == "independent"), group[0])
        e0 = plots.numbers(base["error"])
        if np.isfinite(e0[0]):
            n = np.asarray(base["points"], float)
            for power, style in ((-0.5, "k--"), (-1.0, "k:")):
                ax.loglog(n, e0[0] * (n / n[0]) ** power, style, lw=0.8,
                          label=f"N^{power:g}")  # fmt: skip
        ax.set_title(f"{scene}\n{config}, {_term_name(term)}", fontsize=8)
        ax.set_xlabel("points per randomisation N")
        ax.set_ylabel("error of one randomisation")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[count:]:
        ax.axis("off")
    fig.suptitle(title or "error against N per sampler")
    return plots.save(fig, stem)
