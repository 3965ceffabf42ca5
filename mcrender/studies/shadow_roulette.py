"""Roulette on NEE shadow rays: rays saved against variance added, per threshold
(``[plot] kind = "shadow-roulette"``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrender.io import plots
from mcrender.io.plots import plt
from mcrender.rows import Row
from mcrender.studies.base import Study

__all__ = ["ShadowRouletteStudy", "shadow_roulette"]


class ShadowRouletteStudy(Study):
    name = "shadow-roulette"
    summary = "shadow-ray roulette: rays, variance and efficiency against T"

    def plots(self, result, folder: Path, title: str) -> list[Path]:
        return shadow_roulette(result.rows, folder / "shadow_roulette", title=title)


def shadow_roulette(rows: list[Row], stem: str | Path, title: str = "") -> list[Path]:
    """Shadow-ray roulette against its threshold T, one series per scene and floor:
    rays traced per sample, the image's mean pixel variance, and the efficiency
    1 / (variance × rays), the last two relative to the same scene's T = 0 row (every
    shadow ray traced).  Above 1 on the right panel: the rays saved outweigh the
    variance added."""
    stem = Path(stem)
    fig, axes = plt.subplots(1, 3, figsize=(15.0, 4.6), layout="constrained")
    series: dict[tuple, list[dict]] = {}
    for r in rows:
        if plots.shadow_threshold(r) is None:
            continue
        floor = r.estimator.columns().get("shadow_floor")
        series.setdefault((r.scene_label, floor), []).append(r)
    positive = [
        t for t in map(plots.shadow_threshold, rows) if (t or 0.0) > 0.0
    ]
    linthresh = min(positive) if positive else 1.0
    for (scene, floor), group in sorted(series.items()):
        base = [
            r
            for r in rows
            if r.scene_label == scene and plots.shadow_threshold(r) == 0.0
        ]
        group = sorted(group, key=lambda r: plots.shadow_threshold(r))
        t = np.array([plots.shadow_threshold(r) for r in group])
        rays = plots.numbers([r.rays_per_sample for r in group])
        var = plots.numbers([r.variance for r in group])
        label = f"{scene}, floor {floor:g}"
        axes[0].plot(t, rays, "o-", label=label)
        if base:
            v0, r0 = base[0].variance, base[0].rays_per_sample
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
    return plots.save(fig, stem)
