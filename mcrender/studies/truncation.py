"""Truncation against roulette: the bias of FixedDepth(N) against N beside the
unbiased roulette estimators, and the MSE against a ray budget
(``[plot] kind = "bias-vs-depth"``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrender.io import plots
from mcrender.io.plots import plt
from mcrender.rows import Row
from mcrender.studies.base import Study

__all__ = ["BiasVsDepth", "bias_vs_depth"]


class BiasVsDepth(Study):
    name = "bias-vs-depth"
    summary = "bias of FixedDepth(N) against N, roulette beside it, MSE against rays"

    def plots(self, result, folder: Path, title: str) -> list[Path]:
        return bias_vs_depth(result.rows, folder / "bias_vs_depth", title=title)


def bias_vs_depth(rows: list[Row], stem: str | Path, title: str = "") -> list[Path]:
    """Left: measured bias of FixedDepth(N) with its CI against -Σ_{k>N} L_k, and the
    roulette estimators beside it.  Right: MSE against a budget of rays,
    MSE(B) = bias² + variance · (rays per sample) / B, for every configuration (the
    exact bias for FixedDepth, zero for roulette)."""
    stem = Path(stem)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13.0, 4.8), layout="constrained")
    fixed = sorted(
        (r for r in rows if r.policy.truncation_depth is not None),
        key=lambda r: r.policy.truncation_depth,
    )
    others = [r for r in rows if r.policy.truncation_depth is None]
    if fixed:
        n = np.array([r.policy.truncation_depth for r in fixed])
        bias = np.array([r.bias for r in fixed])
        low = np.array([r.ci_low - r.reference for r in fixed])
        high = np.array([r.ci_high - r.reference for r in fixed])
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
            [r.expected_bias for r in fixed],
            "k_",
            ms=14,
            mew=1.5,
            label="exact bias −Σ_{k>N} L_k",
        )
    x0 = (max(r.policy.truncation_depth for r in fixed) + 2) if fixed else 0
    for i, r in enumerate(others):
        ax.errorbar(
            x0 + i,
            r.bias,
            yerr=[
                [r.bias - (r.ci_low - r.reference)],
                [(r.ci_high - r.reference) - r.bias],
            ],
            fmt="s",
            capsize=2,
            color="tab:green",
        )
        ax.annotate(
            plots.short_label(r).split("  ")[-1],
            (x0 + i, r.bias),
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
        bias = r.expected_bias if r.expected_bias else r.bias
        mse = bias**2 + r.variance * r.rays_per_sample / budget
        ax2.plot(
            budget,
            mse,
            color=cmap(i / max(1, len(fixed) - 1)),
            lw=1,
            label=f"N={r.policy.truncation_depth}"
            if i % 4 == 0 or i == len(fixed) - 1
            else None,
        )
    for r in others:
        mse = r.variance * r.rays_per_sample / budget
        ax2.plot(budget, mse, "--", lw=1.5, label=plots.short_label(r).split("  ")[-1])
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_xlabel("budget B (rays traced)")
    ax2.set_ylabel("mean squared error of the estimate (radiance²)")
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=7, ncol=2)
    fig.suptitle(title or "truncation bias against depth, and MSE against cost")
    return plots.save(fig, stem)
