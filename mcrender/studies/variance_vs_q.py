"""Roulette's variance, cost and efficiency against q, with the closed forms and,
optionally, a Bayesian fit of V(q) and C(q) (``[plot] kind = "variance-vs-q"``).

Settings (``[plot]`` keys)::

    fit = true                 # fit the roulette model to each sweep (emcee)
    fit_cost_tolerance = 0.01  # relative model error of the cost model

The theory curves are the estimator's closed forms (its ``moments`` hook) on a fine
grid of the swept setting of every policy whose ``swept`` is ``"q"``; the fit
(:mod:`mcrender.stats.fit`) describes the path estimator without MIS or shadow
roulette under constant-q roulette.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from mcrender import runner, schema
from mcrender.estimators.path import PathConfig
from mcrender.io import plots
from mcrender.io.plots import plt
from mcrender.rows import Row, Terms
from mcrender.scenes import analytic
from mcrender.stats import fit as fit_lib
from mcrender.stats.fit import FitError, RouletteModel
from mcrender.studies.base import Study
from mcrender.termination import RouletteConfig

__all__ = ["VarianceVsQ", "VarianceVsQSettings", "variance_vs_q", "theory_curves",
           "fit_rows", "model_for_rows"]  # fmt: skip

#: q grid of the theory curves: fine near both ends, where the behaviour changes.
THEORY_Q = np.unique(np.concatenate([
    np.geomspace(1e-3, 0.1, 60),
    np.linspace(0.1, 0.9, 161),
    1.0 - np.geomspace(1e-3, 0.1, 60),
]))  # fmt: skip


@dataclasses.dataclass(frozen=True)
class VarianceVsQSettings:
    fit: bool = schema.setting(
        schema.Boolean(), "Bayesian fit of V(q), C(q) and the optimal q*", default=False
    )
    fit_cost_tolerance: float = schema.setting(
        schema.Number(0.0, 1.0, open_high=True),
        "relative model error of the cost model (needs fit = true)", default=0.0,
    )  # fmt: skip

    def __post_init__(self):
        if self.fit_cost_tolerance and not self.fit:
            raise schema.SettingError("fit_cost_tolerance", "needs fit = true")


class VarianceVsQ(Study):
    name = "variance-vs-q"
    summary = "roulette: variance, cost and efficiency against q, with closed forms"
    Settings = VarianceVsQSettings

    @property
    def independent_streams(self) -> bool:
        # the fit's likelihood takes the points as independent
        return self.settings.fit

    def analyse(self, cfg, result) -> None:
        curves = theory_curves(cfg)
        result.analysis["theory_curves"] = curves
        result.analysis["fits"] = (
            fit_rows(result.rows, result.per_bounce, curves, cfg.seed,
                     self.settings.fit_cost_tolerance)
            if self.settings.fit else []
        )  # fmt: skip

    def plots(self, result, folder: Path, title: str) -> list[Path]:
        return variance_vs_q(
            result.rows, result.analysis["theory_curves"], folder / "variance_vs_q",
            title=title, fits=result.analysis["fits"],
        )  # fmt: skip

    def notes(self, result) -> list[str]:
        lines = []
        for entry in result.analysis.get("fits", []):
            fit = entry.get("fit")
            where = f"{entry['scene_label']} {entry['variant']}"
            qs = (fit or {}).get("q_star", {})
            if fit is None or qs["median"] is None:
                lines.append(f"fit {where}: " + (
                    f"refused: {entry['refused']}" if fit is None
                    else "the variance is infinite at every q of the sweep"))
                continue
            exact = fit.get("exact_q_star")
            lines.append(
                f"fit {where}: posterior q* = {qs['median']:.3g}, 68% "
                f"[{qs['ci68'][0]:.3g}, {qs['ci68'][1]:.3g}], 95% "
                f"[{qs['ci95'][0]:.3g}, {qs['ci95'][1]:.3g}]"
                + ("" if exact is None else f" (closed form {exact:.3g})")
                + f"; goodness of fit p = {fit['p_value']:.2g}"
                + (" (at the edge of the sweep: q* is at or beyond it)"
                   if max(qs["at_lower_edge"], qs["at_upper_edge"]) > 0.5 else "")
            )  # fmt: skip
        return lines


def theory_curves(cfg) -> list[dict]:
    """Variance, cost and efficiency against q from the closed forms, on a fine grid,
    per analytic scene and variant whose policy sweeps q."""
    ray = runner.query_ray(cfg)
    curves = []
    for scene_cfg in cfg.scenes:
        if scene_cfg.is_mesh:
            continue  # no closed form
        scene = scene_cfg.build()
        in_cap = analytic.first_point_in_cap(scene, ray)
        seen = set()
        for entry in cfg.estimators:
            policy = entry.policy
            if policy.swept != "q" or entry.variant in seen:
                continue
            seen.add(entry.variant)
            points = [
                runner.theory_columns(
                    scene,
                    dataclasses.replace(
                        entry, policy=dataclasses.replace(policy, q=float(q))
                    ),
                    in_cap,
                )
                for q in THEORY_Q
            ]
            if points[0]["variance_theory"] is None:
                continue
            curves.append({
                "scene": scene_cfg.label,
                "variant": entry.variant,
                "q": THEORY_Q.tolist(),
                "variance": [p["variance_theory"] for p in points],
                "rays": [p["rays_theory"] for p in points],
                "efficiency_rays": [p["efficiency_rays_theory"] for p in points],
                "finite": [p["finite_variance_theory"] for p in points],
            })  # fmt: skip
    return curves


# --- results rows -> fits -------------------------------------------------------------


def model_for_rows(rows: list[Row], emitted0: float, cost_tolerance: float = 0.0):
    """The model to fit to one roulette sweep of results rows.

    Spheres ("furnace", "cap"): the sphere structure, kappa from the direction
    sampler (1 cosine, 4/3 uniform) and hit = 1 fixed; free rho and emission, and the
    emitter fraction without NEE.  Triangle scenes ("mesh", a pixel query): kappa fixed
    likewise (the fitted rho is then the effective albedo of the second moment,
    sqrt(E[m²]/kappa)); free rho, emission, hit, first_hit and hit_memory, plus first
    and first_fraction with collision scoring and NEE (the direct lighting of the
    pixel's point) or the emitter fraction otherwise.

    Raises:
        FitError: rows of an estimator the model does not describe (area estimator,
            MIS, shadow-ray roulette) or of another policy than constant roulette.
    """
    r = rows[0]
    est = r.estimator
    if not isinstance(est, PathConfig) or est.mis != "none":
        raise FitError(f"{r.label}: the roulette model describes the path "
                       "estimator without MIS only")  # fmt: skip
    if est.shadow_roulette:
        raise FitError(f"{r.label}: shadow-ray roulette changes the cost "
                       "model; not fitted")  # fmt: skip
    if not isinstance(r.policy, RouletteConfig):
        raise FitError(f"{r.label}: the fit applies to constant-q roulette rows only")
    nee, scoring = est.nee, est.scoring
    kappa = 1.0 if est.direction_sampling == "cosine" else 4.0 / 3.0
    values = {"rho": 0.5, "emission": 1.0, "fraction": 1.0, "kappa": kappa,
              "first": None, "first_fraction": None, "hit": 1.0,
              "first_hit": None, "hit_memory": 0.0}  # fmt: skip
    if r.scene == "mesh":
        if nee and scoring == "collision":
            free = ("rho", "emission", "first", "first_fraction")
        else:
            free = ("rho", "emission", "fraction")
        free += ("hit", "first_hit", "hit_memory")
    else:
        free = ("rho", "emission") if nee else ("rho", "emission", "fraction")
    return RouletteModel(
        nee=nee, scoring=scoring, start_depth=int(r.policy.start_depth), free=free,
        values=values, emitted0=float(emitted0), cost_tolerance=cost_tolerance,
    )  # fmt: skip


def fit_rows(
    rows: list[Row],
    per_bounce: list[Terms],
    curves: list[dict],
    seed: int,
    cost_tolerance: float = 0.0,
) -> list[dict]:
    """Fit every (scene, roulette variant) sweep of results rows; JSON-ready dicts.

    Each entry has "scene_label", "variant" and either "fit" (the
    :meth:`FitResult.summary`, plus "exact_q_star" where a closed-form curve of the
    same sweep exists) or "refused" (why no posterior is reported: too few points, a
    chain too short for its autocorrelation time, an estimator outside the model).
    The emission seen directly, L_0, is the measured mean of the k = 0 row of the
    per-depth statistics (deterministic for a pixel's centre ray and the spheres).
    """
    groups: dict[tuple, list[Row]] = {}
    for r in rows:
        if r.policy.swept == "q":
            groups.setdefault((r.scene_label, r.variant), []).append(r)
    bounce = {b.label: b for b in per_bounce}
    out = []
    for i, ((scene, variant), group) in enumerate(groups.items()):
        entry: dict = {"scene_label": scene, "variant": variant}
        b = bounce.get(group[0].label)
        emitted0 = float(b.mean[0]) if b is not None else 0.0
        try:
            model = model_for_rows(group, emitted0, cost_tolerance)
            points = fit_lib.points_from_rows([_point(r) for r in group])
            result = fit_lib.fit_variance_vs_q(
                points, model, np.random.default_rng([int(seed), i])
            )
        except FitError as err:
            entry["refused"] = str(err)
            out.append(entry)
            continue
        summary = result.summary()
        curve = next(
            (c for c in curves if c["scene"] == scene and c["variant"] == variant),
            None,
        )
        if curve is not None:
            cq = np.asarray(curve["q"], np.float64)
            eff = np.array([np.nan if v is None else v for v in
                            curve["efficiency_rays"]], np.float64)  # fmt: skip
            lo, hi = summary["q_star"]["searched"]
            ok = np.isfinite(eff) & (cq >= lo) & (cq <= hi)
            if ok.any():
                summary["exact_q_star"] = float(cq[ok][np.argmax(eff[ok])])
        entry["fit"] = summary
        out.append(entry)
    return out


def _point(row: Row) -> dict:
    """The measured columns of a row that :func:`fit_lib.points_from_rows` reads."""
    return {
        "q": row.policy.sweep_value, "variance": row.variance,
        "variance_stderr": row.variance_stderr, "reliable": row.reliable,
        "finite_variance_theory": row.finite_variance_theory,
        "rays_per_sample": row.rays_per_sample, "rays_stderr": row.rays_stderr,
        "mean": row.mean, "stderr": row.stderr, "variant": row.variant,
        "scene_label": row.scene_label,
    }  # fmt: skip


def variance_vs_q(
    rows: list[Row],
    curves: list[dict],
    stem: str | Path,
    title: str = "",
    fits: list[dict] | None = None,
) -> list[Path]:
    """Variance, cost and efficiency against the roulette termination probability q.

    With ``fits`` (:func:`fit_rows`): the posterior median of the
    fitted model (dashed) with its 68% and 95% bands, and the posterior q* (vertical
    line, its 95% credible interval shaded, on the efficiency panel).

    One row of three panels per scene.  Points: measured (error bars: ±2 standard
    errors of the variance; hollow where the tail diagnostics flag the variance
    estimate as unreliable).  Lines: closed forms.  Grey band: q where the closed form
    says the variance is infinite — there a sample variance estimates nothing.
    Stars: maximum efficiency (filled: closed form, with its q*; hollow: measured).
    """
    stem = Path(stem)
    roulette = [r for r in rows if r.policy.swept == "q"]
    scenes = list(dict.fromkeys(r.scene_label for r in roulette))
    fig, grid = plt.subplots(
        len(scenes),
        3,
        figsize=(15.0, plots.stacked(len(scenes), 4.3)),
        layout="constrained",
        squeeze=False,
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    variants = list(dict.fromkeys(r.variant for r in roulette))
    for axes, scene in zip(grid, scenes, strict=True):
        infinite_from = None
        floor = np.inf
        for i, variant in enumerate(variants):
            colour = colours[i % len(colours)]
            series = sorted(
                (
                    r
                    for r in roulette
                    if r.scene_label == scene and r.variant == variant
                ),
                key=lambda r: r.policy.sweep_value,
            )
            if not series:
                continue
            q = np.array([r.policy.sweep_value for r in series])
            var = plots.numbers(r.variance for r in series)
            var_se = np.nan_to_num(plots.numbers(r.variance_stderr for r in series))
            rays = plots.numbers(r.rays_per_sample for r in series)
            eff = plots.numbers(r.efficiency_rays for r in series)
            ok = np.array([bool(r.reliable) for r in series])
            if np.any(var > 0):
                floor = min(floor, var[var > 0].min())
            for mask, face in ((ok, colour), (~ok, "white")):
                axes[0].errorbar(
                    q[mask],
                    var[mask],
                    yerr=2 * var_se[mask],
                    fmt="o",
                    ms=4,
                    color=colour,
                    mfc=face,
                    capsize=2,
                    ls="none",
                )
                axes[1].plot(q[mask], rays[mask], "o", ms=4, color=colour, mfc=face)
                axes[2].plot(q[mask], eff[mask], "o", ms=4, color=colour, mfc=face)
            finite_eff = np.where(ok & np.isfinite(eff), eff, -np.inf)  # NaN: exact
            if np.isfinite(finite_eff).any():
                best = int(np.argmax(finite_eff))
                axes[2].plot(
                    q[best],
                    eff[best],
                    marker="*",
                    ms=15,
                    mfc="white",
                    color=colour,
                    ls="none",
                )
            axes[0].plot([], [], "o-", color=colour, label=variant)
            fitted = next(
                (f.get("fit") for f in fits or ()
                 if f["scene_label"] == scene and f["variant"] == variant),
                None,
            )  # fmt: skip
            if fitted is not None:
                _fit_bands(axes, fitted, colour, i)
            curve = next(
                (c for c in curves if c["scene"] == scene and c["variant"] == variant),
                None,
            )
            if curve is None:
                continue
            cq = np.array(curve["q"])
            finite = np.array(curve["finite"], bool)
            cv = np.array([np.nan if v is None else v for v in curve["variance"]])
            ce = np.array(
                [np.nan if v is None else v for v in curve["efficiency_rays"]]
            )
            axes[0].plot(cq[finite], cv[finite], "-", color=colour, lw=1.2)
            axes[1].plot(cq, curve["rays"], "-", color=colour, lw=1.2)
            good = finite & np.isfinite(ce)
            axes[2].plot(cq[good], ce[good], "-", color=colour, lw=1.2)
            if good.any():
                best = int(np.nanargmax(np.where(good, ce, np.nan)))
                axes[2].plot(
                    cq[best], ce[best], marker="*", ms=13, color=colour, ls="none"
                )
                axes[2].annotate(
                    f"q*={cq[best]:.2g}",
                    (cq[best], ce[best]),
                    textcoords="offset points",
                    xytext=(5, 5),
                    fontsize=7,
                    color=colour,
                )
            if (~finite).any():
                lo = float(cq[~finite].min())
                infinite_from = lo if infinite_from is None else min(infinite_from, lo)
        if infinite_from is not None:
            for ax in axes:
                ax.axvspan(infinite_from, 1.0, color="0.5", alpha=0.12, lw=0)
            axes[0].annotate(
                f"infinite variance\n(q ≥ {infinite_from:.2f})",
                (infinite_from, 0.98),
                xycoords=("data", "axes fraction"),
                va="top",
                fontsize=8,
                xytext=(4, 0),
                textcoords="offset points",
            )
        for ax in axes:
            ax.set_yscale("log")
            ax.set_xlabel("roulette termination probability q")
            ax.set_xlim(0.0, 1.0)
            ax.grid(alpha=0.3, which="both")
        if np.isfinite(floor):
            axes[0].set_ylim(bottom=floor / 10)
        axes[0].set_ylabel("variance of one sample (radiance²)")
        axes[1].set_ylabel("rays per sample")
        axes[2].set_ylabel("efficiency 1 / (variance × rays per sample)")
        axes[0].set_title(scene, fontsize=10, loc="left")
    from matplotlib.lines import Line2D

    extra = [
        Line2D([], [], color="0.3", ls="-", label="closed form"),
        Line2D([], [], color="0.3", marker="o", ls="", label="measured"),
        Line2D([], [], color="0.3", marker="o", mfc="white", ls="",
               label="measured, flagged unreliable"),
        Line2D([], [], color="0.3", marker="*", ms=12, ls="",
               label="best efficiency (hollow: measured)"),
    ]  # fmt: skip
    if any(f.get("fit") for f in fits or ()):
        from matplotlib.patches import Patch

        extra += [
            Line2D([], [], color="0.3", ls="--",
                   label="Bayesian fit: posterior median"),
            Patch(color="0.3", alpha=0.3, label="fit: 68% / 95% bands"),
            Line2D([], [], color="0.3", ls=":", label="posterior q* (95% shaded)"),
        ]  # fmt: skip
    handles, _ = grid[0][0].get_legend_handles_labels()
    grid[0][1].legend(handles=handles + extra, fontsize=7, loc="upper right")
    fig.suptitle(title or "variance, cost and efficiency against q")
    return plots.save(fig, stem)


def _fit_bands(axes, fitted: dict, colour, index: int = 0) -> None:
    """Posterior bands of V(q), C(q), 1/(V C) and the posterior q* of one fit."""
    bands = fitted["bands"]
    q = np.asarray(bands["q"])
    for ax, key in zip(axes, ("variance", "rays", "efficiency"), strict=True):
        lo95, lo68, med, hi68, hi95 = (plots.numbers(b) for b in bands[key])
        ax.fill_between(q, lo95, hi95, color=colour, alpha=0.10, lw=0)
        ax.fill_between(q, lo68, hi68, color=colour, alpha=0.22, lw=0)
        ax.plot(q, med, "--", color=colour, lw=1.0)
    qs = fitted["q_star"]
    if qs["median"] is None:
        return
    axes[2].axvline(qs["median"], color=colour, ls=":", lw=1.2)
    axes[2].axvspan(*qs["ci95"], color=colour, alpha=0.08, lw=0)
    axes[2].annotate(
        f"posterior q* = {qs['median']:.2f}\n95% [{qs['ci95'][0]:.2f}, "
        f"{qs['ci95'][1]:.2f}]",
        (qs["median"], 0.03 + 0.1 * index), xycoords=("data", "axes fraction"),
        fontsize=7,
        color=colour, xytext=(4, 0), textcoords="offset points",
    )  # fmt: skip
