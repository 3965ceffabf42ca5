"""Shared helpers of the χ² uniformity tests: histograms and two-sided p-values."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy import stats as st


def two_sided_chi2(counts: np.ndarray) -> tuple[float, int, float]:
    """(χ², dof, two-sided p) of counts against equal expected counts."""
    counts = np.asarray(counts, np.float64).ravel()
    expected = counts.sum() / counts.size
    stat = float(np.sum((counts - expected) ** 2) / expected)
    dof = counts.size - 1
    p = 2.0 * min(st.chi2.sf(stat, dof), st.chi2.cdf(stat, dof))
    return stat, dof, min(p, 1.0)


def hist_1d(u: np.ndarray, bins: int) -> np.ndarray:
    """Counts of u in ``bins`` equal cells of [0, 1)."""
    idx = np.minimum((np.asarray(u, np.float64) * bins).astype(int), bins - 1)
    return np.bincount(idx, minlength=bins)


def hist_2d(u: np.ndarray, v: np.ndarray, bins: int) -> np.ndarray:
    """Counts of (u, v) in ``bins`` x ``bins`` equal cells of [0, 1)^2."""
    i = np.minimum((np.asarray(u, np.float64) * bins).astype(int), bins - 1)
    j = np.minimum((np.asarray(v, np.float64) * bins).astype(int), bins - 1)
    return np.bincount(i * bins + j, minlength=bins * bins)


def failures(cases: Iterable[tuple[str, np.ndarray]], alpha: float) -> list[str]:
    """The cases whose two-sided χ² p-value is at most ``alpha``, described."""
    out = []
    for name, counts in cases:
        stat, dof, p = two_sided_chi2(counts)
        if p <= alpha:
            out.append(f"{name}: χ² = {stat:.1f} with {dof} dof, two-sided p = {p:.3g}")
    return out
