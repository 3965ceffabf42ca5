"""Plots of experiment results (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mcrender.stats.tests import negligible_variance  # noqa: E402

__all__ = ["mean_ci"]


def mean_ci(rows: list[dict], path: str | Path, title: str = "") -> None:
    """Mean ± confidence interval of each configuration against the exact value.

    One horizontal bar per row; the dashed line is the closed-form L, the hollow
    diamond the value a truncated estimator is expected to converge to (L + bias).
    """
    rows = [r for r in rows if r.get("reference") is not None]
    n = len(rows)
    fig, ax = plt.subplots(figsize=(8.0, 1.2 + 0.42 * max(n, 1)), layout="constrained")
    y = np.arange(n)[::-1]
    for yi, row in zip(y, rows, strict=True):
        biased = row["termination"] == "fixed"
        colour = "tab:red" if row["reject"] else "tab:blue"
        low, high = row["ci_low"], row["ci_high"]
        ax.errorbar(
            row["mean"], yi,
            xerr=[[row["mean"] - low], [high - row["mean"]]],
            fmt="o", color=colour, capsize=3, ms=5,
            mfc=colour if row.get("reliable", True) else "white",
        )  # fmt: skip
        if biased:
            expected = row["reference"] + row["expected_bias"]
            ax.plot(expected, yi, marker="D", mfc="none", color="0.3", ms=7)
    refs = sorted({round(r["reference"], 12) for r in rows})
    for ref in refs:
        ax.axvline(ref, color="k", ls="--", lw=1)
    ax.set_yticks(y, [_short(r) for r in rows], fontsize=8)
    ax.set_xlabel("estimate of L (radiance, luminance)")
    alpha = rows[0].get("alpha_per_row")
    ax.set_title(title or "mean ± CI per configuration")
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color="k", ls="--", label="exact L (closed form)"),
        Line2D([], [], color="tab:blue", marker="o", ls="", label="no bias detected"),
        Line2D([], [], color="tab:red", marker="o", ls="", label="bias detected"),
        Line2D([], [], color="tab:blue", marker="o", mfc="white", ls="",
               label="variance unreliable (heavy tail)"),
        Line2D([], [], color="0.3", marker="D", mfc="none", ls="",
               label="L − Σ_{k>N} L_k (truncation)"),
    ]  # fmt: skip
    note = "" if alpha is None else f" (CI level 1 − {alpha:.2g})"
    ax.legend(
        handles=handles,
        fontsize=8,
        loc="best",
        title=f"intervals{note}",
        title_fontsize=8,
    )
    ax.grid(axis="x", alpha=0.3)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _short(row: dict) -> str:
    if row["termination"] == "fixed":
        policy = f"FixedDepth N={row['depth']}"
    elif row["termination"] == "roulette":
        start = f", N0={row['depth']}" if row["depth"] else ""
        policy = f"roulette q={row['q']:g}{start}"
    else:
        policy = f"throughput rr, N0={row['depth']}"
    return f"{row['estimator']}  {policy}"


def _numbers(values) -> np.ndarray:
    """Floats for plotting; None (JSON's null for NaN or inf) and inf become NaN."""
    out = np.array([np.nan if v is None else float(v) for v in values])
    return np.where(np.isfinite(out), out, np.nan)


def _save(fig, stem: Path) -> list[Path]:
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    fig.savefig(paths[0], dpi=110)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def variance_vs_q(
    rows: list[dict],
    curves: list[dict],
    stem: str | Path,
    title: str = "",
    fits: list[dict] | None = None,
) -> list[Path]:
    """Variance, cost and efficiency against the roulette termination probability q.

    With ``fits`` (:func:`mcrender.mcmc.fit.fit_rows`): the posterior median of the
    fitted model (dashed) with its 68% and 95% bands, and the posterior q* (vertical
    line, its 95% credible interval shaded, on the efficiency panel).

    One row of three panels per scene.  Points: measured (error bars: ±2 standard
    errors of the variance; hollow where the tail diagnostics flag the variance
    estimate as unreliable).  Lines: closed forms.  Grey band: q where the closed form
    says the variance is infinite — there a sample variance estimates nothing.
    Stars: maximum efficiency (filled: closed form, with its q*; hollow: measured).
    """
    stem = Path(stem)
    roulette = [r for r in rows if r["termination"] == "roulette"]
    scenes = list(dict.fromkeys(r["scene_label"] for r in roulette))
    fig, grid = plt.subplots(
        len(scenes),
        3,
        figsize=(15.0, 4.3 * len(scenes)),
        layout="constrained",
        squeeze=False,
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    variants = list(dict.fromkeys(r["variant"] for r in roulette))
    for axes, scene in zip(grid, scenes, strict=True):
        infinite_from = None
        floor = np.inf
        for i, variant in enumerate(variants):
            colour = colours[i % len(colours)]
            series = sorted(
                (
                    r
                    for r in roulette
                    if r["scene_label"] == scene and r["variant"] == variant
                ),
                key=lambda r: r["q"],
            )
            if not series:
                continue
            q = np.array([r["q"] for r in series])
            var = _numbers(r["variance"] for r in series)
            var_se = np.nan_to_num(_numbers(r["variance_stderr"] for r in series))
            rays = _numbers(r["rays_per_sample"] for r in series)
            eff = _numbers(r["efficiency_rays"] for r in series)
            ok = np.array([bool(r["reliable"]) for r in series])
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
    return _save(fig, stem)


def _fit_bands(axes, fitted: dict, colour, index: int = 0) -> None:
    """Posterior bands of V(q), C(q), 1/(V C) and the posterior q* of one fit."""
    bands = fitted["bands"]
    q = np.asarray(bands["q"])
    for ax, key in zip(axes, ("variance", "rays", "efficiency"), strict=True):
        lo95, lo68, med, hi68, hi95 = (_numbers(b) for b in bands[key])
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


def bias_vs_depth(rows: list[dict], stem: str | Path, title: str = "") -> list[Path]:
    """Left: measured bias of FixedDepth(N) with its CI against -Σ_{k>N} L_k, and the
    roulette estimators beside it.  Right: MSE against a budget of rays,
    MSE(B) = bias² + variance · (rays per sample) / B, for every configuration (the
    exact bias for FixedDepth, zero for roulette)."""
    stem = Path(stem)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13.0, 4.8), layout="constrained")
    fixed = sorted(
        (r for r in rows if r["termination"] == "fixed"), key=lambda r: r["depth"]
    )
    others = [r for r in rows if r["termination"] != "fixed"]
    if fixed:
        n = np.array([r["depth"] for r in fixed])
        bias = np.array([r["bias"] for r in fixed])
        low = np.array([r["ci_low"] - r["reference"] for r in fixed])
        high = np.array([r["ci_high"] - r["reference"] for r in fixed])
        ax.errorbar(
            n,
            bias,
            yerr=[bias - low, high - bias],
            fmt="o",
            capsize=2,
            label="FixedDepth(N), measured bias ± CI",
        )
        ax.plot(
            n,
            [r["expected_bias"] for r in fixed],
            "k_",
            ms=14,
            mew=1.5,
            label="exact bias −Σ_{k>N} L_k",
        )
    x0 = (max(r["depth"] for r in fixed) + 2) if fixed else 0
    for i, r in enumerate(others):
        ax.errorbar(
            x0 + i,
            r["bias"],
            yerr=[
                [r["bias"] - (r["ci_low"] - r["reference"])],
                [(r["ci_high"] - r["reference"]) - r["bias"]],
            ],
            fmt="s",
            capsize=2,
            color="tab:green",
        )
        ax.annotate(
            _short(r).split("  ")[-1],
            (x0 + i, r["bias"]),
            rotation=90,
            fontsize=7,
            textcoords="offset points",
            xytext=(4, 8),
        )
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("truncation depth N (green: roulette, unbiased)")
    ax.set_ylabel("bias of the estimate of L (radiance)")
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    budget = np.geomspace(1e2, 1e9, 200)
    cmap = plt.get_cmap("viridis")
    for i, r in enumerate(fixed):
        # the exact truncation bias where it is known (the measured one is noisy)
        bias = r["expected_bias"] if r.get("expected_bias") else r["bias"]
        mse = bias**2 + r["variance"] * r["rays_per_sample"] / budget
        ax2.plot(
            budget,
            mse,
            color=cmap(i / max(1, len(fixed) - 1)),
            lw=1,
            label=f"N={r['depth']}" if i % 4 == 0 or i == len(fixed) - 1 else None,
        )
    for r in others:
        mse = r["variance"] * r["rays_per_sample"] / budget
        ax2.plot(budget, mse, "--", lw=1.5, label=_short(r).split("  ")[-1])
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_xlabel("budget B (rays traced)")
    ax2.set_ylabel("mean squared error of the estimate (radiance²)")
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=7, ncol=2)
    fig.suptitle(title or "truncation bias against depth, and MSE against cost")
    return _save(fig, stem)


def per_term(
    rows: list[dict], per_bounce: list[dict], stem: str | Path, title: str = ""
) -> list[Path]:
    """Per-term sum against the direct estimate of L, one row of panels per scene.

    Left: variance of each L̂_k (log; a triangle at the bottom marks an exact,
    zero-variance estimator).  Middle: efficiency 1/(variance × rays) of each term
    (cost of term k: 1 + k rays for the area estimator, the rays the walk needs to
    reach term k for the path estimator).  Right: the mean of each L̂_k with its
    ±3 standard errors against the closed form (black bars) where there is one, and
    the total L of every configuration.
    """
    stem = Path(stem)
    scenes = list(dict.fromkeys(b["scene_label"] for b in per_bounce))
    fig, grid = plt.subplots(
        len(scenes),
        3,
        figsize=(15.0, 4.2 * len(scenes)),
        layout="constrained",
        squeeze=False,
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    variants = list(dict.fromkeys(b["variant"] for b in per_bounce))
    for axes, scene in zip(grid, scenes, strict=True):
        entries = [b for b in per_bounce if b["scene_label"] == scene]
        measured = [
            v
            for b in entries
            for v, m in zip(_numbers(b["variance"]), _numbers(b["mean"]), strict=True)
            if v > 0 and not negligible_variance(v, m)
        ]
        floor = min(measured) if measured else 1e-6  # exact rows are drawn below it
        width = 0.8 / max(1, len(entries))
        for i, b in enumerate(entries):
            colour = colours[variants.index(b["variant"]) % len(colours)]
            k = np.asarray(b["k"], float)
            var = _numbers(b["variance"])
            cost = _numbers(b["cost"])
            mean = _numbers(b["mean"])
            exact = negligible_variance(var, mean)  # the t-tests' "exact" criterion
            shown = np.where(exact, np.nan, var)
            axes[0].plot(k, shown, "o-", color=colour, ms=4, label=b["variant"])
            axes[0].plot(
                k[exact], np.full(exact.sum(), floor / 10), "v", color=colour, ms=8
            )
            axes[1].plot(k, 1.0 / (shown * cost), "o-", color=colour, ms=4)
            mean = _numbers(b["mean"])
            se = np.nan_to_num(_numbers(b["stderr"]))
            x = k + (i - (len(entries) - 1) / 2) * width
            axes[2].errorbar(
                x, mean, yerr=3 * se, fmt="o", ms=3, color=colour, capsize=2
            )
            if b.get("reference") is not None and i == 0:
                ref = _numbers(b["reference"])
                axes[2].plot(k, ref, "k_", ms=18, mew=1.5, label="closed form L_k")
        total = [r for r in rows if r.get("scene_label") == scene]
        txt = "\n".join(
            f"{r['variant'].split(' fixed')[0]}: L = {r['mean']:.4g} ± "
            f"{r['stderr']:.2g}"
            for r in total
        )
        if total and total[0].get("reference") is not None:
            exact = total[0]["reference"] + (total[0]["expected_bias"] or 0.0)
            txt += f"\nexact: {exact:.4g}"
        axes[2].text(
            0.98,
            0.98,
            txt,
            transform=axes[2].transAxes,
            ha="right",
            va="top",
            fontsize=7,
            family="monospace",
        )
        axes[0].set_yscale("log")
        axes[1].set_yscale("log")
        axes[2].set_yscale("symlog", linthresh=1e-3)
        axes[0].set_ylabel("variance of L̂_k (radiance²)")
        axes[1].set_ylabel("efficiency 1 / (variance × rays)")
        axes[2].set_ylabel("L̂_k ± 3 SE (radiance)")
        for ax in axes:
            ax.set_xlabel("term k (path length, bounces)")
            ax.grid(alpha=0.3, which="both")
        axes[0].set_title(scene, fontsize=10, loc="left")
    grid[0][0].legend(fontsize=7, loc="best")
    handles, labels = grid[0][2].get_legend_handles_labels()
    if handles:
        grid[0][2].legend(handles, labels, fontsize=7, loc="lower left")
    fig.suptitle(title or "per-term sum against the direct estimate of L")
    return _save(fig, stem)


def heat_map(values, path: str | Path, title: str, log: bool = False) -> None:
    """A per-pixel quantity as a colour map with its colour bar (row 0 at the top)."""
    from matplotlib.colors import LogNorm

    values = np.asarray(values, np.float64)
    fig, ax = plt.subplots(figsize=(5.2, 4.4), layout="constrained")
    norm = None
    if log:
        positive = values[values > 0]
        if positive.size:
            norm = LogNorm(
                vmin=max(positive.min(), positive.max() * 1e-6), vmax=positive.max()
            )
        values = np.where(values > 0, values, np.nan)
    im = ax.imshow(values, cmap="magma", norm=norm, interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.9)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.savefig(path, dpi=100)
    plt.close(fig)


def p_value_histogram(p_values, path: str | Path, title: str) -> None:
    """Histogram of p-values: flat under the null, a pile near 0 where biased."""
    p = np.asarray(p_values, np.float64).ravel()
    fig, ax = plt.subplots(figsize=(6.0, 3.8), layout="constrained")
    bins = np.linspace(0.0, 1.0, 21)
    ax.hist(p, bins=bins, color="tab:blue", alpha=0.8)
    ax.axhline(p.size / 20, color="k", ls="--", lw=1, label="uniform (null)")
    ax.set_xlabel("p-value")
    ax.set_ylabel("blocks")
    ax.set_title(title, fontsize=7, wrap=True)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def shadow_roulette(rows: list[dict], stem: str | Path, title: str = "") -> list[Path]:
    """Shadow-ray roulette against its threshold T, one series per scene and floor:
    rays traced per sample, the image's mean pixel variance, and the efficiency
    1 / (variance × rays), the last two relative to the same scene's T = 0 row (every
    shadow ray traced).  Above 1 on the right panel: the rays saved outweigh the
    variance added."""
    stem = Path(stem)
    fig, axes = plt.subplots(1, 3, figsize=(15.0, 4.6), layout="constrained")
    series: dict[tuple, list[dict]] = {}
    for r in rows:
        if r.get("shadow_threshold") is None:
            continue
        series.setdefault((r["scene_label"], r["shadow_floor"]), []).append(r)
    positive = [
        r["shadow_threshold"] for r in rows if (r.get("shadow_threshold") or 0.0) > 0.0
    ]
    linthresh = min(positive) if positive else 1.0
    for (scene, floor), group in sorted(series.items()):
        base = [
            r
            for r in rows
            if r["scene_label"] == scene and r.get("shadow_threshold") == 0.0
        ]
        group = sorted(group, key=lambda r: r["shadow_threshold"])
        t = np.array([r["shadow_threshold"] for r in group])
        rays = _numbers([r["rays_per_sample"] for r in group])
        var = _numbers([r["variance"] for r in group])
        label = f"{scene}, floor {floor:g}"
        axes[0].plot(t, rays, "o-", label=label)
        if base:
            v0, r0 = base[0]["variance"], base[0]["rays_per_sample"]
            axes[1].plot(t, var / v0, "o-", label=label)
            axes[2].plot(t, (v0 * r0) / (var * rays), "o-", label=label)
    for ax in axes:
        ax.set_xscale("symlog", linthresh=linthresh)
        ax.set_xlabel("threshold T (luminance of the unoccluded NEE contribution)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("rays traced per sample (camera + extension + shadow)")
    axes[1].set_ylabel("mean pixel variance / (T = 0)")
    axes[2].set_ylabel("efficiency 1/(variance × rays) / (T = 0)")
    for ax in axes[1:]:
        ax.axhline(1.0, color="k", lw=0.8)
    fig.suptitle(title or "roulette on shadow rays")
    return _save(fig, stem)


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
        nrows, cols, figsize=(4.2 * cols, 2.9 * nrows), layout="constrained",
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
    return _save(fig, stem)


def power_curves(power: list[dict], stem: str | Path, title: str = "") -> list[Path]:
    """Measured rejection rate (Clopper-Pearson 95% interval) of the bias test
    against the sample count for each FixedDepth(N) row, over the noncentral-t power
    at the exact variance (lines)."""
    from mcrender.stats.calibration import t_test_power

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
    return _save(fig, stem)


def mcmc_efficiency(rows: list[dict], stem: str | Path, title: str = "") -> list[Path]:
    """Per k: independent area sampling, path tracing and Metropolis (mcmc.study).

    Left: variance per sample of the bounce-k image (image-averaged; for a chain,
    per effective sample, every evaluation charged).  Middle: efficiency
    1/(variance × rays).  Right: efficiency 1/(variance × seconds).  Hollow points:
    the tail diagnostics distrust the variance (heavy tail).  A method whose chains
    were too short for their autocorrelation time has no point (a hollow marker on
    the axis: refused).
    """
    stem = Path(stem)
    fig, axes = plt.subplots(1, 3, figsize=(15.0, 4.2), layout="constrained")
    methods = list(dict.fromkeys(r["method"] for r in rows))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, method in enumerate(methods):
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["k"])
        k = np.asarray([r["k"] for r in mine], float) + 0.04 * (i - len(methods) / 2)
        label = mine[0]["label"].rsplit(" k=", 1)[0]
        for ax, key in zip(axes, ("variance", "efficiency_rays", "efficiency"),
                           strict=True):  # fmt: skip
            y = np.asarray([np.nan if r.get(key) is None else r[key] for r in mine])
            ax.plot(k, y, "-", color=colours[i % len(colours)], label=label)
            trusted = np.asarray([bool(r.get("reliable", True)) for r in mine])
            for keep, face in ((trusted, None), (~trusted, "none")):
                ax.plot(k[keep], y[keep], "o", color=colours[i % len(colours)],
                        mfc=face)  # fmt: skip
            refused = np.isnan(y)
            if refused.any():
                ax.plot(k[refused], np.zeros(refused.sum()), "o", mfc="none",
                        color=colours[i % len(colours)], clip_on=False,
                        transform=ax.get_xaxis_transform())  # fmt: skip
    names = ("variance per (effective) sample", "efficiency 1/(variance × rays)",
             "efficiency 1/(variance × seconds)")  # fmt: skip
    for ax, name in zip(axes, names, strict=True):
        ax.set_yscale("log")
        ax.set_xlabel("path length k")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3, which="both")
        ax.set_xticks(sorted({r["k"] for r in rows}))
    axes[0].legend(fontsize=8)
    fig.suptitle(title or "Markov chain against independent estimators, per k")
    return _save(fig, stem)
