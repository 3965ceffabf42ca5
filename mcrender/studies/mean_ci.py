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


#: Height of one row of the figure (inches) while the figure is at most
#: :data:`MAX_HEIGHT` tall; beyond, the rows share that height.
ROW_HEIGHT = 0.42
#: Tallest figure (inches; 4,800 pixels at the 120 dpi it is written at): matplotlib
#: refuses images of 2^16 pixels or more, which a sweep of 1,300 rows would ask for.
MAX_HEIGHT = 40.0
#: Most rows named on the y axis; with more, every k-th row is named.
MAX_LABELS = 120


def mean_ci(rows: list[Row], path: str | Path, title: str = "") -> None:
    """Mean ± confidence interval of each configuration against the exact value.

    One horizontal bar per row; the dashed line is the closed-form L, the hollow
    diamond the value a truncated estimator is expected to converge to (L + bias).
    Any number of rows is drawn: the artists are one per kind of row, not one per
    row, and past :data:`MAX_HEIGHT` the rows get thinner and only every k-th is
    labelled (a sweep of thousands of q values takes seconds, not minutes).
    """
    rows = [r for r in rows if r.reference is not None]
    n = len(rows)
    rows_height = plots.stacked(n, ROW_HEIGHT, limit=MAX_HEIGHT - 1.2)
    height = 1.2 + rows_height
    dense = n * ROW_HEIGHT > rows_height  # thinner rows than the default
    fig, ax = plt.subplots(figsize=(8.0, height), layout="constrained")
    y = np.arange(n, dtype=np.float64)[::-1]
    mean = plots.numbers([r.mean for r in rows])
    low = plots.numbers([r.ci_low for r in rows])  # None (no interval): NaN
    high = plots.numbers([r.ci_high for r in rows])
    reject = np.array([bool(r.reject) for r in rows], bool)
    reliable = np.array([bool(r.reliable) for r in rows], bool)
    ms = 5.0 if not dense else max(1.0, 5.0 * rows_height / (ROW_HEIGHT * n))
    for colour, is_reject in (("tab:blue", False), ("tab:red", True)):
        for filled in (True, False):
            pick = (reject == is_reject) & (reliable == filled)
            if not pick.any():
                continue
            ax.errorbar(
                mean[pick], y[pick],
                xerr=[mean[pick] - low[pick], high[pick] - mean[pick]],
                fmt="o", color=colour, capsize=0 if dense else 3, ms=ms,
                mfc=colour if filled else "white", lw=0.8 if dense else 1.5,
            )  # fmt: skip
    biased = [i for i, r in enumerate(rows) if r.policy.truncation_depth is not None]
    if biased:
        expected = [rows[i].reference + rows[i].expected_bias for i in biased]
        ax.plot(expected, y[biased], ls="", marker="D", mfc="none", color="0.3",
                ms=ms + 2)  # fmt: skip
    refs = sorted({round(r.reference, 12) for r in rows})
    for ref in refs:
        ax.axvline(ref, color="k", ls="--", lw=1)
    step = max(1, -(-n // MAX_LABELS))
    ax.set_yticks(y[::step], [plots.short_label(r) for r in rows[::step]],
                  fontsize=8 if step == 1 and not dense else 6)  # fmt: skip
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_xlabel("estimate of L (radiance, luminance)")
    alpha = rows[0].alpha_per_row if rows else None
    label = title or "mean ± CI per configuration"
    if step > 1:
        label += f" ({n} rows, one in {step} named)"
    ax.set_title(label)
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
        # "best" tries every place against every artist: slow with many rows
        loc="best" if n <= 60 else "upper right",
        title=f"intervals{note}",
        title_fontsize=8,
    )
    ax.grid(axis="x", alpha=0.3)
    fig.savefig(path, dpi=120)
    plt.close(fig)
