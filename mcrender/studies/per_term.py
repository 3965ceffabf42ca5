"""The per-term sum (area formulation) against the direct estimate of L, per k
(``[plot] kind = "per-term"``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrender.io import plots
from mcrender.io.plots import plt
from mcrender.rows import Row, Terms
from mcrender.stats.tests import negligible_variance
from mcrender.studies.base import Study

__all__ = ["PerTerm", "per_term"]


class PerTerm(Study):
    name = "per-term"
    summary = "per-term sum against path tracing: variance, efficiency, mean per k"

    def plots(self, result, folder: Path, title: str) -> list[Path]:
        return per_term(result.rows, result.per_bounce, folder / "per_term", title)


def per_term(
    rows: list[Row], per_bounce: list[Terms], stem: str | Path, title: str = ""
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
    scenes = list(dict.fromkeys(b.scene_label for b in per_bounce))
    fig, grid = plt.subplots(
        len(scenes),
        3,
        figsize=(15.0, plots.stacked(len(scenes), 4.2)),
        layout="constrained",
        squeeze=False,
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    variants = list(dict.fromkeys(b.variant for b in per_bounce))
    for axes, scene in zip(grid, scenes, strict=True):
        entries = [b for b in per_bounce if b.scene_label == scene]
        measured = [
            v
            for b in entries
            for v, m in zip(
                plots.numbers(b.variance), plots.numbers(b.mean), strict=True
            )
            if v > 0 and not negligible_variance(v, m)
        ]
        floor = min(measured) if measured else 1e-6  # exact rows are drawn below it
        width = 0.8 / max(1, len(entries))
        for i, b in enumerate(entries):
            colour = colours[variants.index(b.variant) % len(colours)]
            k = np.asarray(b.k, float)
            var = plots.numbers(b.variance)
            cost = plots.numbers(b.cost)
            mean = plots.numbers(b.mean)
            exact = negligible_variance(var, mean)  # the t-tests' "exact" criterion
            shown = np.where(exact, np.nan, var)
            axes[0].plot(k, shown, "o-", color=colour, ms=4, label=b.variant)
            axes[0].plot(
                k[exact], np.full(exact.sum(), floor / 10), "v", color=colour, ms=8
            )
            axes[1].plot(k, 1.0 / (shown * cost), "o-", color=colour, ms=4)
            mean = plots.numbers(b.mean)
            se = np.nan_to_num(plots.numbers(b.stderr))
            x = k + (i - (len(entries) - 1) / 2) * width
            axes[2].errorbar(
                x, mean, yerr=3 * se, fmt="o", ms=3, color=colour, capsize=2
            )
            if b.reference is not None and i == 0:
                ref = plots.numbers(b.reference)
                axes[2].plot(k, ref, "k_", ms=18, mew=1.5, label="closed form L_k")
        total = [r for r in rows if r.scene_label == scene]
        txt = "\n".join(
            f"{r.variant.split(' fixed')[0]}: L = {r.mean:.4g} ± "
            f"{r.stderr:.2g}"
            for r in total
        )
        if total and total[0].reference is not None:
            exact = total[0].reference + (total[0].expected_bias or 0.0)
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
    return plots.save(fig, stem)
