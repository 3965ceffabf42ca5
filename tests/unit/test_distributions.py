"""``mcrender.stats.distributions`` gives the bits of ``scipy.stats``, in and out
of the domain (NaN and infinite arguments, df <= 0, chi-squares below 0)."""

from __future__ import annotations

import numpy as np
import scipy.stats as st

from mcrender.stats import distributions as dist

X = np.array([-np.inf, -40.0, -2.5, -1.0, -1e-3, 0.0, 1e-3, 0.5, 1.0, 2.5, 10.0, 40.0,
              1e6, np.inf, np.nan])  # fmt: skip
DF = np.array(
    [-1.0, 0.0, 1e-3, 0.5, 1.0, 2.0, 3.0, 7.5, 30.0, 1e3, 1e9, np.inf, np.nan]
)
Q = np.array([-0.1, 0.0, 1e-300, 1e-12, 1e-4, 0.025, 0.3, 0.5, 0.9, 1.0, 1.5, np.nan])


def _same(a, b):
    if np.ndim(b) == 0 and type(a) is not type(b):  # numpy scalars, as scipy's
        return False
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def test_student_t():
    x, df = np.meshgrid(X, DF)
    assert _same(dist.t_sf(x, df), st.t.sf(x, df))
    q, df = np.meshgrid(Q, DF)
    assert _same(dist.t_isf(q, df), st.t.isf(q, df))


def test_normal():
    assert _same(dist.norm_isf(Q), st.norm.isf(Q))
    assert _same(dist.norm_ppf(Q), st.norm.ppf(Q))


def test_chi_square():
    x, df = np.meshgrid(X, DF)
    assert _same(dist.chi2_sf(x, df), st.chi2.sf(x, df))
    for x, df in ((3.2, 4), (np.nan, 2), (-1.0, 3), (np.inf, 1)):  # scalars
        assert _same(dist.chi2_sf(x, df), st.chi2.sf(x, df))
        assert _same(dist.t_sf(x, df), st.t.sf(x, df))
    assert _same(dist.t_isf(0.025, 9), st.t.isf(0.025, 9))
    assert _same(dist.norm_isf(0.025), st.norm.isf(0.025))


def test_a_run_does_not_import_scipy_stats():
    """The quickstart's tests no longer import ``scipy.stats`` (1.2 s)."""
    import subprocess
    import sys

    code = ("import sys; from mcrender.stats import tests, moments; import numpy as np;"
            "m = moments.from_samples(np.arange(10.0));"
            "print(tests.mean_test(m, 4.5, alpha=0.01).p_value);"
            "print('scipy.stats' in sys.modules)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()  # fmt: skip
    assert float(out[0]) == 1.0 and out[1] == "False"
