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

Under the null the p-values are uniform.  A one-sided Kolmogorov–Smirnov test, at
the same α, of whether they pile up near 0 (are stochastically smaller than uniform)
is part of the verdict: such a pile shows a bias too spread out for any single block
to reveal, or error bars too small for the difference (non-normal block means at low
sample counts do the same).  A pile near 1 only shows overestimated errors (e.g. the
conservative luminance bound below): no evidence against agreement, so not tested.
The verdict is one of

* ``agree``: no block rejected and the p-values look uniform;
* ``DIFFER``: some block rejected (the images differ, at the stated error rate);
* ``INCONCLUSIVE``: no block rejected, but the p-values are not uniform, so the
  block tests' error bars cannot be trusted: never reported as agreement.

Two equal images are called anything but ``agree`` with probability at most 2α.

**Exact blocks** — zero standard error in both images — have no sampling noise: equal
means agree exactly and are set apart (counted, and kept out of the multiple-testing
family and of the KS test, where their p = 1 would pile up and make the p-values of
agreeing images look non-uniform); unequal means are a certain disagreement (p = 0).

Inputs are checked first: non-finite means, negative or non-finite standard errors
and mismatched shapes raise :class:`ValueError` (bad input, not a verdict).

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

from mcrender import types
from mcrender._lazy import scipy_stats as _st
from mcrender.stats.tests import holm

__all__ = [
    "ImageTestResult",
    "compare_images",
    "check_image",
    "benjamini_hochberg",
    "block_reduce",
]

LUMINANCE = np.asarray(types.LUMINANCE)


class ImageTestResult(NamedTuple):
    """Outcome of :func:`compare_images` (see the module docstring for the verdict)."""

    z: np.ndarray  # [H/b, W/b] (0 for exact agreeing blocks)
    p_values: np.ndarray  # [H/b, W/b] (1 for exact agreeing blocks)
    rejected: np.ndarray  # bool [H/b, W/b] blocks the procedure rejects
    reject: bool  # the images differ (some block rejected)
    ks_statistic: float  # NaN when no block was tested
    ks_p_value: float
    alpha: float
    correction: str
    block: int
    exact: np.ndarray  # bool [H/b, W/b] exact agreeing blocks, not tested

    @property
    def tested(self) -> np.ndarray:
        """The p-values of the tested blocks (the multiple-testing family)."""
        return self.p_values[~self.exact]

    @property
    def ks_reject(self) -> bool:
        """The tested p-values pile up near 0 (one-sided KS) at level alpha."""
        return bool(self.ks_p_value < self.alpha)

    @property
    def verdict(self) -> str:
        """``agree``, ``DIFFER`` or ``INCONCLUSIVE`` (module docstring)."""
        if self.reject:
            return "DIFFER"
        return "INCONCLUSIVE" if self.ks_reject else "agree"

    def summary(self) -> str:
        n = self.p_values.size
        exact = int(self.exact.sum())
        if np.isfinite(self.ks_p_value):
            ks = f"D = {self.ks_statistic:.3f}, p = {self.ks_p_value:.3g}"
        else:
            ks = "no block tested"
        why = ""
        if self.verdict == "INCONCLUSIVE":
            why = (
                " (no block rejected, but the p-values pile up near 0: a bias "
                "spread over many blocks, underestimated error bars, or too few "
                "samples for normal block means)"
            )
        return (
            f"images {self.verdict}{why}: {int(self.rejected.sum())} of "
            f"{n - exact} tested blocks ({self.block}x{self.block} px) rejected by "
            f"{self.correction} at alpha = {self.alpha:g}; {exact} exact blocks "
            f"(zero stderr in both, equal means) set apart; KS test of the tested "
            f"p-values against uniform (one-sided, a pile near 0): {ks}"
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
    shape_a, shape_b = np.shape(mean_a), np.shape(mean_b)
    if shape_a != shape_b:
        raise ValueError(f"the images differ in size: {shape_a} and {shape_b}")
    check_image(mean_a, stderr_a, "the first image")
    check_image(mean_b, stderr_b, "the second image")
    for name, se_y in (("first", stderr_y_a), ("second", stderr_y_b)):
        if se_y is not None:
            _check_stderr(se_y, shape_a[:2], f"the {name} image's luminance stderr")
    ya, sa = _luminance(mean_a, stderr_a, stderr_y_a)
    yb, sb = _luminance(mean_b, stderr_b, stderr_y_b)
    ma, sa = block_reduce(ya, sa, block)
    mb, sb = block_reduce(yb, sb, block)
    se = np.sqrt(sa * sa + sb * sb)
    diff = ma - mb
    exact = (se == 0) & (diff == 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(se > 0, diff / se, np.where(diff == 0, 0.0, np.inf))
    p = 2.0 * _st.norm.sf(np.abs(z))
    tested = p[~exact]
    rejected = np.zeros(p.shape, bool)
    if tested.size:
        procedure = holm if correction == "holm" else benjamini_hochberg
        rejected[~exact] = np.asarray(procedure(tested, alpha), bool)
        ks = _st.kstest(tested, "uniform", alternative="greater")
        ks_d, ks_p = float(ks.statistic), float(ks.pvalue)
    else:
        ks_d = ks_p = float("nan")
    return ImageTestResult(
        z=z,
        p_values=p,
        rejected=rejected,
        reject=bool(np.any(rejected)),
        ks_statistic=ks_d,
        ks_p_value=ks_p,
        alpha=float(alpha),
        correction=correction,
        block=int(block),
        exact=exact,
    )


def _first(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.argwhere(mask)[0])


def _check_stderr(stderr, shape, what: str) -> None:
    se = np.asarray(stderr, np.float64)
    if se.shape[: len(shape)] != tuple(shape):
        raise ValueError(f"{what} has shape {se.shape}, the image {tuple(shape)}")
    bad = ~np.isfinite(se) | (se < 0)
    if bad.any():
        raise ValueError(
            f"{what}: {int(bad.sum())} negative or non-finite standard error(s), "
            f"first at {_first(bad)} (a standard error is a finite number >= 0)"
        )


def check_image(mean, stderr, what: str) -> None:
    """Refuse an image that no test can compare: a mean that is not [H, W] or
    [H, W, 3], non-finite pixel values, standard errors of another shape, negative
    or non-finite.  ValueError names ``what`` and the first bad pixel."""
    m = np.asarray(mean)
    if m.ndim not in (2, 3) or (m.ndim == 3 and m.shape[2] != 3) or 0 in m.shape:
        raise ValueError(f"{what} must be [H, W] or [H, W, 3], got shape {m.shape}")
    if not np.issubdtype(m.dtype, np.number) or np.iscomplexobj(m):
        raise ValueError(f"{what} must hold real numbers, got {m.dtype}")
    bad = ~np.isfinite(m)
    if bad.any():
        raise ValueError(
            f"{what}: {int(bad.sum())} non-finite pixel value(s) (NaN or infinite), "
            f"first at {_first(bad)}"
        )
    if stderr is not None:
        if np.shape(stderr) != m.shape:
            raise ValueError(
                f"{what}: the standard errors have shape {np.shape(stderr)}, "
                f"the image {m.shape}"
            )
        _check_stderr(stderr, m.shape, what)
