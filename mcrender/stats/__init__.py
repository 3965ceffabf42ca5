"""Statistics of Monte Carlo samples: streaming moments, tests and diagnostics.

:mod:`~mcrender.stats.moments` reduces samples to mergeable :class:`Moments` (on the
device, per batch) and derives variances and error bars from them (on the host);
:mod:`~mcrender.stats.tests` turns moments into hypothesis tests against references
and into reliability diagnostics.
"""

from .moments import (
    Moments,
    empty,
    excess_kurtosis,
    from_samples,
    max_share,
    merge,
    merge_all,
    reduce,
    skewness,
    stderr,
    to_host,
    variance,
    variance_stderr,
)
from .tests import (
    Chi2Result,
    Diagnostics,
    TailIndex,
    TestResult,
    batch_means_test,
    bias,
    chi2_gof,
    diagnose,
    efficiency,
    holm,
    mean_test,
    mse,
    paired_test,
    sidak,
    tail_index,
    welch_test,
)

__all__ = [
    # moments
    "Moments",
    "from_samples",
    "to_host",
    "merge",
    "merge_all",
    "reduce",
    "empty",
    "variance",
    "stderr",
    "variance_stderr",
    "skewness",
    "excess_kurtosis",
    "max_share",
    # tests
    "TestResult",
    "mean_test",
    "welch_test",
    "sidak",
    "holm",
    "Diagnostics",
    "diagnose",
    "TailIndex",
    "tail_index",
    "batch_means_test",
    "paired_test",
    "Chi2Result",
    "chi2_gof",
    "bias",
    "mse",
    "efficiency",
]
