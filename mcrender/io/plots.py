"""Figures shared by the studies (matplotlib, Agg backend: no display needed;
imported on first use, :data:`plt`).

Each study draws its own plots (:mod:`mcrender.studies`); this module holds what
several of them, and the image commands, use.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcrender._lazy import LazyModule
from mcrender.rows import Row

__all__ = ["plt", "short_label", "shadow_threshold", "numbers", "save", "heat_map",
           "p_value_histogram", "stacked", "MAX_HEIGHT"]  # fmt: skip


def _agg() -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only: no display is needed, none is looked for


#: ``matplotlib.pyplot`` with the Agg backend, imported when first used (0.4-0.6 s,
#: which commands that draw nothing no longer pay).
plt = LazyModule("matplotlib.pyplot", setup=_agg)

#: Tallest figure a study draws (inches): matplotlib refuses images of 2^16 pixels
#: or more, 546 inches at the 120 dpi of the tallest figures.
MAX_HEIGHT = 400.0


def stacked(count: int, each: float, limit: float = MAX_HEIGHT) -> float:
    """Height of ``count`` rows (of panels, of bars) ``each`` inches tall, at most
    ``limit`` (a config may have hundreds of scenes or thousands of rows: thinner
    rows, not a figure matplotlib cannot write)."""
    return min(each * max(count, 1), limit)


def short_label(row: Row) -> str:
    return f"{row.estimator.label}  {row.policy.name} {row.policy.label}"


def shadow_threshold(row: Row) -> float | None:
    """The shadow-roulette threshold of a row's estimator (None: every ray traced)."""
    return row.estimator.columns().get("shadow_threshold")


def numbers(values) -> np.ndarray:
    """Floats for plotting; None (JSON's null for NaN or inf) and inf become NaN."""
    out = np.array([np.nan if v is None else float(v) for v in values])
    return np.where(np.isfinite(out), out, np.nan)


def save(fig, stem: Path) -> list[Path]:
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    fig.savefig(paths[0], dpi=110)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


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


