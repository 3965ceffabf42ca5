"""Calibration of the bias test: its measured rejection rates under the null and
its power against a known bias (``mcrender calibrate CONFIG``, or a config's
``[plot] kind = "calibration"``).

Every analytic row of an experiment config is tested R times on independent streams
with the t-test ``mcrender test`` runs (:mod:`mcrender.stats.calibration` holds the
statistics: Clopper-Pearson intervals, the noncentral-t power, the replication
harness).  Unbiased rows report their rejection rate, which must cover alpha, and a
KS test of the p-values; rows whose policy truncates (an exact bias) report the power
curve against n; heavy-tailed rows are reported as not testable.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mcrender import runner, schema
from mcrender._lazy import scipy_stats as _st
from mcrender.io import plots, results
from mcrender.io.plots import plt
from mcrender.scenes import analytic
from mcrender.schema import ConfigError
from mcrender.stats import harness, tests
from mcrender.stats import moments as mom
from mcrender.stats.calibration import (
    DEFAULT_ALPHA,
    DEFAULT_REPLICATIONS,
    KS_LEVEL,
    POWER_POINTS,
    TAIL_SAMPLES,
    check_arguments,
    power_from_blocks,
    rejection_summary,
    replicate,
    t_test_power,
)
from mcrender.studies.base import Study

__all__ = ["Calibration", "CalibrationSettings", "calibrate", "require_experiment",
           "total_samples", "format_report", "CalibrationResult"]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class CalibrationSettings:
    replications: int = schema.setting(
        schema.Integer(2), "independent replications of each test",
        default=DEFAULT_REPLICATIONS,
    )  # fmt: skip
    alpha: float = schema.setting(
        schema.Number(0.0, 1.0, open_low=True, open_high=True),
        "level of the replicated test", default=DEFAULT_ALPHA,
    )  # fmt: skip


class Calibration(Study):
    """The calibration as a study: ``run`` replicates, ``write`` its files."""

    name = "calibration"
    summary = "rejection rates and power of the bias test, replicated R times"
    Settings = CalibrationSettings

    def __init__(self, settings=None, samples: int | None = None,
                 seed: int | None = None):  # fmt: skip
        super().__init__(settings)
        self.samples, self.seed = samples, seed

    def _samples(self, cfg) -> int:
        return cfg.samples if self.samples is None else self.samples

    def total_samples(self, cfg) -> int:
        return total_samples(cfg, self.settings.replications, self._samples(cfg))

    def run(self, cfg, on_samples=None):
        return calibrate(
            cfg, self.settings.replications, self._samples(cfg), self.settings.alpha,
            self.seed, on_samples=on_samples,
        )  # fmt: skip

    def write(self, result, folder: Path) -> list[str]:
        results.write_json(folder / "results.json", {
            "metadata": result.metadata, "results": result.rows,
            "power": result.power, "p_values": result.p_values,
        })  # fmt: skip
        results.write_csv(folder / "results.csv", result.rows, CSV_COLUMNS)
        results.write_csv(folder / "power.csv", result.power, POWER_COLUMNS)
        plotted = calibration_p_values(result.rows, result.p_values,
                                       folder / "p_values")  # fmt: skip
        if result.power:
            plotted += power_curves(result.power, folder / "power")
        return ["results.json", "results.csv", "power.csv"] + [p.name for p in plotted]

    def report(self, result) -> str:
        return format_report(result)


class CalibrationResult(NamedTuple):
    rows: list[dict]  # one per estimator row
    power: list[dict]  # one per (biased row, grid point)
    p_values: dict  # label -> list of R p-values
    metadata: dict


def _luminance(rgb) -> float:
    return float(np.dot(harness.LUMINANCE, np.asarray(rgb, np.float64)))


def require_experiment(cfg, command: str = "calibrate") -> None:
    """Refuse a config of another kind (``kind = "mcmc-study"``) before any work.

    ``calibrate`` and ``test`` need an experiment config with analytic scenes (a
    closed form per row); a study config has neither.

    Raises:
        mcrender.config.ConfigError: naming the file, its kind and the command.
    """
    if hasattr(cfg, "scenes") and hasattr(cfg, "estimators"):
        return  # an experiment config (mcrender.config.ExperimentConfig)
    kind = getattr(cfg, "kind", type(cfg).__name__)

    raise ConfigError(
        cfg.source, "kind",
        f"{kind!r}: `mcrender {command}` applies to experiment configs with "
        f"analytic scenes (closed forms), not to a {kind!r} config; run it with "
        f"`mcrender run {cfg.source}`",
    )  # fmt: skip


def total_samples(cfg, replications: int, samples: int) -> int:
    """Samples :func:`calibrate` takes (the progress bar's total)."""
    require_experiment(cfg)
    rows = sum(1 for s in cfg.scenes if not s.is_mesh) * len(cfg.estimators)
    return rows * replications * samples


def calibrate(
    cfg,
    replications: int = DEFAULT_REPLICATIONS,
    samples: int | None = None,
    alpha: float = DEFAULT_ALPHA,
    seed: int | None = None,
    on_samples: Callable[[int], None] | None = None,
    tail_samples: int = TAIL_SAMPLES,
) -> CalibrationResult:
    """Measures rejection rates of the bias test on every analytic row of ``cfg``.

    Rows are classified: ``unbiased`` (roulette or throughput termination with a
    finite variance), ``heavy-tailed`` (the closed form says the variance is
    infinite, the pooled samples' Hill tail index is significantly below 4, or
    :func:`~mcrender.stats.tests.diagnose` flags most replications) and ``biased``
    (FixedDepth(N), exact bias).  Each gets ``replications`` runs of ``samples``
    samples (default: the config's), tested at level ``alpha`` against the exact
    value (``biased``: also the power grid).  Mesh scenes have no closed form and are
    skipped.

    Returns:
        :class:`CalibrationResult` (rows and power points are JSON-ready dicts).
    """
    require_experiment(cfg)
    n = int(cfg.samples if samples is None else samples)
    seed = int(cfg.seed if seed is None else seed)
    check_arguments(replications, n, alpha)
    started = time.perf_counter()
    ray = runner.query_ray(cfg)
    rows: list[dict] = []
    power: list[dict] = []
    p_values: dict = {}
    skipped = sum(1 for s in cfg.scenes if s.is_mesh) * len(cfg.estimators)
    try:
        _calibrate_rows(cfg, replications, n, alpha, seed, on_samples,
                                  tail_samples, ray, rows, power, p_values)  # fmt: skip
        stop = None
    except harness.Stopped as err:  # a time limit: the complete rows (see below)
        if not rows:
            raise
        stop = err
    metadata = {
        "config_source": cfg.source,
        "config_name": cfg.name,
        "replications": replications,
        "samples": n,
        "alpha": alpha,
        "seed": seed,
        "power_points": POWER_POINTS,
        "tail_samples": tail_samples,
        "ks_level": KS_LEVEL,
        "skipped_mesh_rows": skipped,
        "wall_seconds": time.perf_counter() - started,
        **{k: v for k, v in runner.run_metadata(cfg, 0.0, alpha).items()
           if k in ("mcrender_version", "jax_version", "numpy_version", "python",
                    "platform", "devices", "date", "git_commit")},
    }  # fmt: skip
    if stop is not None:
        total = sum(1 for s in cfg.scenes if not s.is_mesh) * len(cfg.estimators)
        metadata.update({
            "partial": True,
            "rows_total": total,
            "partial_note": (
                f"stopped at the time limit: {len(rows)} of {total} rows are complete "
                f"and written; the next row ({stop.samples} of {stop.total} samples "
                "done) and the rows after it are left out; continue with the same "
                "command and --resume"
            ),
        })  # fmt: skip
    return CalibrationResult(rows, power, p_values, metadata)


def _calibrate_rows(cfg, replications, n, alpha, seed, on_samples, tail_samples,
                    ray, rows, power, p_values) -> None:  # fmt: skip
    """The rows of :func:`calibrate` (mesh scenes skipped), appended to ``rows``,
    ``power`` and ``p_values`` as each completes.  A time limit
    raises :class:`harness.Stopped` between or inside rows (an unfinished row is not
    appended: its replications hold fewer samples than the others')."""
    for scene_cfg in cfg.scenes:
        if scene_cfg.is_mesh:
            continue
        scene = scene_cfg.build()
        in_cap = analytic.first_point_in_cap(scene, ray)
        exact_l = _luminance(analytic.radiance(scene, in_cap))
        for entry in cfg.estimators:
            estimator, params = entry.build()
            theory = runner.theory_columns(scene, entry, in_cap)
            label = f"{scene_cfg.label} {entry.label}"
            truncation = entry.policy.truncation_depth
            fixed = truncation is not None
            bias = (
                _luminance(analytic.truncation_bias(scene, truncation, in_cap))
                if fixed
                else 0.0
            )
            columns = entry.columns()
            if fixed:
                blocks_n = max(2, n // 2 ** (POWER_POINTS - 1))
                width = 2 ** (POWER_POINTS - 1)
                m_blocks = replicate(
                    estimator, scene, ray, params, blocks_n, replications * width,
                    seed, on_chunk=_scaled(on_samples, n, blocks_n * width),
                )  # fmt: skip
                m_blocks = mom.Moments(
                    *(f.reshape(replications, width) for f in m_blocks)
                )
                m = mom.reduce(m_blocks, axis=1)
                n_row = blocks_n * width  # n rounded down to the grid
            else:
                n_row = n
                m = replicate(
                    estimator, scene, ray, params, n, replications, seed,
                    on_chunk=on_samples,
                )  # fmt: skip
            test = tests.mean_test(m, exact_l, alpha)
            per_rep = tests.diagnose(m)
            flagged = ~np.asarray(per_rep.reliable) & ~np.asarray(test.exact)
            pooled = mom.reduce(m)
            pooled_sd = float(np.sqrt(mom.variance(pooled)))
            tail = _tail(
                estimator, scene, ray, params, min(tail_samples, replications * n),
                seed,
            )  # fmt: skip
            finite = theory["finite_variance_theory"]
            variance_theory = theory["variance_theory"]
            sd = (
                math.sqrt(variance_theory)
                if variance_theory is not None and math.isfinite(variance_theory)
                else pooled_sd
            )
            heavy_tail = bool(tests.heavier_than(tail))
            exact = bool(np.all(test.exact))
            if fixed:
                kind = "biased"
            elif finite is False or heavy_tail or np.mean(flagged) > 0.5:
                kind = "heavy-tailed"
            else:
                kind = "unbiased"
            rate = rejection_summary(test.reject)
            p = np.asarray(test.p_value, np.float64)
            ks = _st.kstest(p, "uniform") if not exact else None
            z = _st.norm.isf(alpha / 2.0) + _st.norm.ppf(0.8)
            row = {
                "label": label,
                "scene_label": scene_cfg.label,
                "estimator": entry.label,
                "kind": kind,
                "termination": columns["termination"],
                "q": columns.get("q"),
                "depth": truncation,
                "n": n_row,
                "replications": replications,
                "alpha": alpha,
                "reference": exact_l,
                "expected_bias": bias,
                "rejections": rate.rejections,
                "rejection_rate": rate.rate,
                "rate_ci_low": rate.ci_low,
                "rate_ci_high": rate.ci_high,
                "alpha_in_ci": rate.ci_low <= alpha <= rate.ci_high,
                "ks_statistic": None if ks is None else float(ks.statistic),
                "ks_p_value": None if ks is None else float(ks.pvalue),
                "exact": exact,
                "flagged_share": float(np.mean(flagged)),
                "finite_variance_theory": finite,
                "variance_theory": variance_theory,
                "variance_pooled": pooled_sd**2,
                "tail_index": _finite(tail.index),
                "tail_index_stderr": _finite(tail.stderr),
                "tail_discrete": bool(tail.discrete),
                "detectable_bias": z * sd / math.sqrt(n_row),
                "theoretical_power": float(t_test_power(bias, sd, n_row, alpha))
                if fixed
                else None,
            }
            row["verdict"] = _verdict(row)
            rows.append(row)
            p_values[label] = p.tolist()
            if fixed and not exact:  # zero variance: the exact comparison, power 1
                for n_j, r_j in power_from_blocks(m_blocks, exact_l, alpha):
                    power.append({
                        "label": label,
                        "n": int(n_j),
                        "rejections": r_j.rejections,
                        "replications": r_j.replications,
                        "rejection_rate": r_j.rate,
                        "rate_ci_low": r_j.ci_low,
                        "rate_ci_high": r_j.ci_high,
                        "power_theory": float(t_test_power(bias, sd, n_j, alpha)),
                        "expected_bias": bias,
                        "sd": sd,
                        "alpha": alpha,
                    })  # fmt: skip


def _scaled(on_samples, n: int, taken: int):
    """Progress in units of the row's nominal R x n (the power run takes R x taken)."""
    if on_samples is None:
        return None
    return lambda done: on_samples(done * n // taken)


def _tail(estimator, scene, ray, params, count: int, seed: int) -> tests.TailIndex:
    """Hill tail index of ``count`` pooled samples (an independent stream: seed+1)."""
    if count < 2 * tests.MIN_TAIL_K:
        nan = float("nan")
        return tests.TailIndex(nan, nan, 0, False)
    x, _ = harness.samples(
        estimator, scene, ray, params, count, seed=(seed + 1) % 2**32, record_depth=1
    )
    y = np.asarray(x, np.float64)[0] @ np.asarray(harness.LUMINANCE)
    return tests.tail_index(y)


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _verdict(row: dict) -> str:
    rate = (
        f"{row['rejection_rate']:.3f} [{row['rate_ci_low']:.3f}, "
        f"{row['rate_ci_high']:.3f}]"
    )
    if row["exact"]:
        return "zero variance: exact comparison"
    if row["kind"] == "biased":
        th = row["theoretical_power"]
        agree = row["rate_ci_low"] - 0.02 <= th <= row["rate_ci_high"] + 0.02
        return f"power {rate}, theory {th:.3f}" + ("" if agree else " (!)")
    ks_ok = row["ks_p_value"] is not None and row["ks_p_value"] > KS_LEVEL
    if row["kind"] == "heavy-tailed":
        return (
            f"NOT TESTABLE (heavy tail): rate {rate} vs alpha, "
            f"{'p-values uniform' if ks_ok else 'p-values not uniform'}, "
            f"{row['flagged_share']:.0%} of replications flagged"
        )
    if row["alpha_in_ci"] and ks_ok:
        return "calibrated"
    return "MISCALIBRATED"


#: Columns of the calibration results.csv (one row per estimator row).
CSV_COLUMNS = (
    "label", "kind", "n", "replications", "alpha", "reference", "expected_bias",
    "rejections", "rejection_rate", "rate_ci_low", "rate_ci_high", "alpha_in_ci",
    "ks_statistic", "ks_p_value", "exact", "flagged_share", "finite_variance_theory",
    "variance_theory", "variance_pooled", "tail_index", "tail_index_stderr",
    "tail_discrete", "detectable_bias", "theoretical_power", "verdict",
    "scene_label", "estimator", "termination", "q", "depth",
)  # fmt: skip
#: Columns of power.csv (one row per biased row and grid point).
POWER_COLUMNS = (
    "label", "n", "rejections", "replications", "rejection_rate", "rate_ci_low",
    "rate_ci_high", "power_theory", "expected_bias", "sd", "alpha",
)  # fmt: skip


def _table(header: tuple[str, ...], lines: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(h), *(len(x[i]) for x in lines)) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return [fmt.format(*header), fmt.format(*("-" * w for w in widths))] + [
        fmt.format(*x) for x in lines
    ]


def format_report(res: CalibrationResult) -> str:
    """The tables ``mcrender calibrate`` prints: one line per row, then the power
    curves, then what the figures mean."""
    md = res.metadata
    out = [
        f"calibration of the bias test (t-test of the mean against the exact L) on "
        f"{md['config_name']}: R = {md['replications']} replications of n = "
        f"{md['samples']} samples each, alpha = {md['alpha']:g}, seed {md['seed']}",
        "",
    ]
    lines = []
    for r in res.rows:
        ks = "-" if r["ks_p_value"] is None else f"{r['ks_p_value']:.3g}"
        tail = "-" if r["tail_index"] is None else f"{r['tail_index']:.3g}"
        if r["tail_index"] is not None and r["tail_discrete"]:
            tail += " (lattice)"
        lines.append((
            r["label"], r["kind"], f"{r['rejections']}/{r['replications']}",
            f"{r['rejection_rate']:.3f} [{r['rate_ci_low']:.3f}, "
            f"{r['rate_ci_high']:.3f}]",
            ks, f"{r['flagged_share']:.0%}", tail, r["verdict"],
        ))  # fmt: skip
    out += _table(
        ("configuration", "kind", "rejected", "rate [95% CI]", "KS p", "flagged",
         "tail index", "verdict"),
        lines,
    )  # fmt: skip
    if res.power:
        out += ["", "power against the sample count (FixedDepth(N): exact bias)"]
        lines = [
            (
                p["label"], f"{p['expected_bias']:+.4g}", str(p["n"]),
                f"{p['rejection_rate']:.3f} [{p['rate_ci_low']:.3f}, "
                f"{p['rate_ci_high']:.3f}]",
                f"{p['power_theory']:.3f}",
            )
            for p in res.power
        ]  # fmt: skip
        out += _table(("configuration", "bias", "n", "rate [95% CI]", "theory"), lines)
    out += [
        "",
        "rate: share of replications the test rejected at alpha, with its exact "
        "Clopper-Pearson 95% interval; a calibrated test has alpha inside it and "
        f"uniform p-values (KS p above {md['ks_level']:g}).  flagged: replications "
        "the tail diagnostics mark not testable.  theory: power of the t-test at the "
        "exact variance (noncentral t).",
    ]
    if md.get("partial"):  # a time limit: the complete rows only
        out += ["", f"PARTIAL RESULTS: {md['partial_note']}"]
    return "\n".join(out)


def calibration_p_values(
    rows: list[dict], p_values: dict, stem: str | Path, title: str = ""
) -> list[Path]:
    """One p-value histogram per calibrated row (``mcrender calibrate``): flat for a
    calibrated test, piled near 0 for a biased row or a heavy tail's false
    positives.  Each panel names the row's rejection rate and KS p-value."""
    stem = Path(stem)
    shown = [r for r in rows if not r["exact"]]
    if not shown:
        return []
    cols = min(3, len(shown))
    nrows = -(-len(shown) // cols)
    fig, axes = plt.subplots(
        nrows, cols, figsize=(4.2 * cols, plots.stacked(nrows, 2.9)),
        layout="constrained",
        squeeze=False,
    )  # fmt: skip
    bins = np.linspace(0.0, 1.0, 21)
    colours = {
        "unbiased": "tab:blue", "biased": "tab:red", "heavy-tailed": "tab:orange"
    }  # fmt: skip
    for ax, r in zip(axes.ravel(), shown, strict=False):
        p = np.asarray(p_values[r["label"]], np.float64)
        ax.hist(p, bins=bins, color=colours.get(r["kind"], "tab:grey"), alpha=0.85)
        ax.axhline(p.size / 20, color="k", ls="--", lw=1)
        ks = "-" if r["ks_p_value"] is None else f"{r['ks_p_value']:.2g}"
        ax.set_title(
            f"{r['label']}\n{r['kind']}: rate {r['rejection_rate']:.3f} "
            f"(alpha {r['alpha']:g}), KS p {ks}",
            fontsize=7,
        )
        ax.set_xlabel("p-value", fontsize=7)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(shown) :]:
        ax.set_visible(False)
    fig.suptitle(
        title or "p-values of the replicated bias test (dashed: uniform)", fontsize=9
    )
    return plots.save(fig, stem)


def power_curves(power: list[dict], stem: str | Path, title: str = "") -> list[Path]:
    """Measured rejection rate (Clopper-Pearson 95% interval) of the bias test
    against the sample count for each FixedDepth(N) row, over the noncentral-t power
    at the exact variance (lines)."""
    stem = Path(stem)
    fig, ax = plt.subplots(figsize=(7.0, 4.4), layout="constrained")
    labels = list(dict.fromkeys(p["label"] for p in power))
    for i, label in enumerate(labels):
        pts = [p for p in power if p["label"] == label]
        n = np.array([p["n"] for p in pts], np.float64)
        rate = np.array([p["rejection_rate"] for p in pts])
        low = np.array([p["rate_ci_low"] for p in pts])
        high = np.array([p["rate_ci_high"] for p in pts])
        colour = f"C{i % 10}"
        ax.errorbar(n, rate, yerr=[rate - low, high - rate], fmt="o", capsize=2,
                    color=colour,
                    label=f"{label} (bias {pts[0]['expected_bias']:+.3g})")  # fmt: skip
        grid = np.geomspace(max(2.0, n.min() / 1.5), n.max() * 1.5, 100)
        theory = t_test_power(pts[0]["expected_bias"], pts[0]["sd"], grid,
                              pts[0]["alpha"])  # fmt: skip
        ax.plot(grid, theory, color=colour, lw=1)
    if power:
        ax.axhline(power[0]["alpha"], color="k", ls=":", lw=1, label="alpha")
    ax.set_xscale("log")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("samples per test n")
    ax.set_ylabel("rejection rate (power)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.suptitle(title or "power of the bias test against a known bias", fontsize=9)
    return plots.save(fig, stem)
