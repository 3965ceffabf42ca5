"""The few distribution functions the bias tests need, from ``scipy.special``.

``scipy.stats`` takes about 1.2 s to import on this machine (its docstring parser
and every distribution), ``scipy.special`` about 0.3 s; every ``mcrender run`` runs
t-tests, so each paid the difference.  These are the very functions
``scipy.stats`` evaluates (``t.sf(x, df) = stdtr(df, -x)``, ``t.isf(q, df) =
-stdtrit(df, q)``, ``norm.isf(q) = -ndtri(q)``, ``chi2.sf(x, df) = chdtrc(df, x)``),
with its answers outside the domain (NaN for df <= 0, 1 for a chi-square below 0):
``tests/unit/test_distributions.py`` checks them against ``scipy.stats`` to the bit.
``scipy.special`` is imported on first use, so ``mcrender render`` never pays it.
"""

from __future__ import annotations

import numpy as np

from mcrender._lazy import LazyModule

__all__ = ["t_sf", "t_isf", "norm_isf", "norm_ppf", "chi2_sf"]

_special = LazyModule("scipy.special")


def _scalar(x):
    """0-d results as numpy scalars, as ``scipy.stats`` returns them."""
    return np.asarray(x, np.float64)[()]


def _dof(df):
    df = np.asarray(df, np.float64)
    return np.where(df > 0, df, np.nan)


def t_sf(x, df):
    """P(T > x) for Student's t with ``df`` degrees of freedom (``scipy.stats.t``)."""
    return _scalar(_special.stdtr(_dof(df), -np.asarray(x, np.float64)))


def t_isf(q, df):
    """The x with P(T > x) = q (``scipy.stats.t.isf``; +inf at q = 0, -inf at 1)."""
    q = np.asarray(q, np.float64)
    df = _dof(df)
    x = -_special.stdtrit(df, q)
    ends = np.where(q == 0.0, np.inf, -np.inf)
    return _scalar(np.where(((q == 0.0) | (q == 1.0)) & (df > 0), ends, x))


def norm_isf(q):
    """The z with P(Z > z) = q for a standard normal (``scipy.stats.norm.isf``)."""
    return _scalar(-_special.ndtri(np.asarray(q, np.float64)))


def norm_ppf(p):
    """The z with P(Z <= z) = p (``scipy.stats.norm.ppf``)."""
    return _scalar(_special.ndtri(np.asarray(p, np.float64)))


def chi2_sf(x, df):
    """P(X > x) for a chi-square of ``df`` degrees of freedom (``scipy.stats.chi2``)."""
    x = np.asarray(x, np.float64)
    df = _dof(df)
    p = _special.chdtrc(df, np.where(x < 0, 0.0, x))  # below 0: 1; NaN stays NaN
    return _scalar(np.where((x == np.inf) & (df > 0), 0.0, p))
