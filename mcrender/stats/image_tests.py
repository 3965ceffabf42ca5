"""Statistical comparison of two images, per pixel or per block of pixels.

Two renderings of the same scene — two estimators, or an estimate and a reference EXR
(from mcrender or another renderer) — agree if every pixel (or block) has the same
expected value.  Each block gives a z statistic

    z = (a - b) / sqrt(se_a² + se_b²),

two-sided p = 2 Φ(-|z|) (normal approximation of the block means: each is an average
of spp × pixels samples), then one decision for the whole image with a stated error
rate:

* ``holm`` (default): Holm's step-down procedure, family-wise error rate <= α;
* ``bh``: Benjamini–Hochberg, false discovery rate <= α (more power, weaker claim).

Under the null the p-values are uniform: their Kolmogorov–Smirnov statistic is
reported as a diagnostic (a histogram that piles up near 0 shows a bias too spread
out for any single block to reveal; one near 1 shows overestimated errors).

A reference without standard errors (``stderr_b=None``) is taken as exact.  Where the
luminance's own standard error is not known, the conservative bound
se_Y <= Σ_c w_c se_c (perfectly correlated channels) is used.

References:
    S. Holm. A simple sequentially rejective multiple test procedure. Scand. J.
    Statist. 6, 1979.  Y. Benjamini, Y. Hochberg. Controlling the false discovery
    rate. J. R. Statist. Soc. B 57, 1995.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import stats as _st

from mcrender import types
from mcrender.stats.tests import holm

__all__ = ["ImageTestResult", "compare_images", "benjamini_hochberg", "block_reduce"]

LUMINANCE = np.asarray(types.LUMINANCE)


class ImageTestResult(NamedTuple):
    z: np.ndarray  # [H/b, W/b]
    p_values: np.ndarray  # [H/b, W/b]
    rejected: np.ndarray  # bool [H/b, W/b] blocks the procedure rejects
    reject: bool  # the images differ (some block rejected)
    ks_statistic: float
    ks_p_value: float
    alpha: float
    correction: str
    block: int

    def summary(self) -> str:
        n = self.p_values.size
        verdict = "DIFFER" if self.reject else "agree"
        return (
            f"images {verdict}: {int(self.rejected.sum())} of {n} blocks "
            f"({self.block}x{self.block} px) rejected by {self.correction} at "
            f"alpha = {self.alpha:g}; KS uniformity of the p-values: D = "
            f"{self.ks_statistic:.3f}, p = {self.ks_p_value:.3g}"
        )


def benjamini_hochberg(p_values, alpha: float) -> np.ndarray:
    """Benjamini–Hochberg step-up: reject mask with false discovery rate <= alpha."""
    p = np.asarray(p_values, np.float64)
    flat = p.ravel()
    order = np.argsort(flat)
    m = flat.size
    ranked = flat[order]
    below = ranked <= alpha * (np.arange(1, m + 1) / m)
    reject = np.zeros(m, bool)
    if below.any():
        last = np.flatnonzero(below).max()
        reject[order[: last + 1]] = True
    return reject.reshape(p.shape)


def block_reduce(mean, stderr, block: int):
    """Block means and their standard errors ([H, W] -> [H//b, W//b]); the image is
    cropped to a multiple of the block size."""
    h, w = mean.shape[0] // block * block, mean.shape[1] // block * block
    if h == 0 or w == 0:
        raise ValueError(f"block {block} is larger than the image {mean.shape}")
    m = mean[:h, :w].reshape(h // block, block, w // block, block)
    s = stderr[:h, :w].reshape(h // block, block, w // block, block)
    n = block * block
    return m.mean(axis=(1, 3)), np.sqrt((s * s).sum(axis=(1, 3))) / n


def _luminance(image, stderr, stderr_y):
    image = np.asarray(image, np.float64)
    if image.ndim == 3:
        y = image @ LUMINANCE
        if stderr_y is not None:
            se = np.asarray(stderr_y, np.float64)
        elif stderr is None:
            se = np.zeros(y.shape)
        else:
            se = np.asarray(stderr, np.float64) @ LUMINANCE
        return y, se
    se = np.zeros(image.shape) if stderr is None else np.asarray(stderr, np.float64)
    return image, se


def compare_images(
    mean_a,
    stderr_a,
    mean_b,
    stderr_b=None,
    *,
    block: int = 1,
    alpha: float = 1e-3,
    correction: str = "holm",
    stderr_y_a=None,
    stderr_y_b=None,
) -> ImageTestResult:
    """Test whether two images have the same expected value in every block.

    Args:
        mean_a, stderr_a: the first image ([H, W, 3] RGB or [H, W]) and its
            per-pixel standard errors.
        mean_b, stderr_b: the second (``stderr_b=None``: an exact reference).
        block: side of the square blocks of pixels tested together.
        alpha: the family-wise error rate (holm) or false discovery rate (bh).
        correction: "holm" or "bh".
        stderr_y_a, stderr_y_b: standard errors of the luminance where known.
    """
    if correction not in ("holm", "bh"):
        raise ValueError(f"correction must be 'holm' or 'bh', got {correction!r}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    if int(block) != block or block < 1:
        raise ValueError(f"block must be an integer >= 1, got {block!r}")
    ya, sa = _luminance(mean_a, stderr_a, stderr_y_a)
    yb, sb = _luminance(mean_b, stderr_b, stderr_y_b)
    if ya.shape != yb.shape:
        raise ValueError(f"the images differ in size: {ya.shape} and {yb.shape}")
    ma, sa = block_reduce(ya, sa, block)
    mb, sb = block_reduce(yb, sb, block)
    se = np.sqrt(sa * sa + sb * sb)
    diff = ma - mb
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(se > 0, diff / se, np.where(diff == 0, 0.0, np.inf))
    p = 2.0 * _st.norm.sf(np.abs(z))
    rejected = holm(p, alpha) if correction == "holm" else benjamini_hochberg(p, alpha)
    ks = _st.kstest(p.ravel(), "uniform")
    return ImageTestResult(
        z=z,
        p_values=p,
        rejected=np.asarray(rejected, bool),
        reject=bool(np.any(rejected)),
        ks_statistic=float(ks.statistic),
        ks_p_value=float(ks.pvalue),
        alpha=float(alpha),
        correction=correction,
        block=int(block),
    )
