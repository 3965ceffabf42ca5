"""The default study: each configuration's mean and confidence interval against the
exact value (``[plot] kind = "mean-ci"``), and ``"none"`` (no plot)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrender.io import plots
from mcrender.io.plots import plt
from mcrender.rows import Row
from mcrender.studies.base import Study

__all__ = ["MeanCI", "NoPlot", "mean_ci"]


class MeanCI(Study):
    name = "mean-ci"
    summary = "mean ± confidence interval of each configuration against the exact L"

    def plots(self, result, folder: Path, title: str) -> list[Path]:
        if all(r.reference is None for r in result.rows):
            return []  # triangle scenes only: no exact value to plot against
        path = folder / "mean_ci.png"
        mean_ci(result.rows, path, title=title)
        return [path]


class NoPlot(Study):
    name = "none"
    summary = "the table and result files only"


def mean_ci(rows: list[Row], path: str | Path, title: str = "") -> None:
    """Mean ± confidence interval of each configuration against the exact value.

    One horizontal bar per row; the dashed line is the closed-form L, the hollow
    diamond the value a truncated estimator is expected to converge to (L + bias).
    """
    rows = [r for r in rows if r.reference is not None]
    n = len(rows)
    fig, ax = plt.subplots(figsize=(8.0, 1.2 + 0.42 * max(n, 1)), layout="constrained")
    y = np.arange(n)[::-1]
    for yi, row in zip(y, rows, strict=True):
        biased = row.policy.truncation_depth is not None
        colour = "tab:red" if row.reject else "tab:blue"
        low, high = row.ci_low, row.ci_high
        ax.errorbar(
            row.mean, yi,
            xerr=[[row.mean - low], [high - row.mean]],
            fmt="o", color=colour, capsize=3, ms=5,
            mfc=colour if row.reliable else "white",
        )  # fmt: skip
        if biased:
            expected = row.reference + row.expected_bias
            ax.plot(expected, yi, marker="D", mfc="none", color="0.3", ms=7)
    refs = sorted({round(r.reference, 12) for r in rows})
    for ref in refs:
        ax.axvline(ref, color="k", ls="--", lw=1)
    ax.set_yticks(y, [plots.short_label(r) for r in rows], fontsize=8)
    ax.set_xlabel("estimate of L (radiance, luminance)")
    alpha = rows[0].alpha_per_row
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
