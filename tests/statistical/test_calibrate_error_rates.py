"""The bias test's error rates, measured on the toolkit's own estimators.

``mcrender.stats.calibration.calibrate`` at a small scale (R = 300 replications of
n = 2000 samples, alpha = 0.05, fixed seed) on the cap sphere (rho = 0.6, a = 0.5,
cosine sampling, collision scoring):

* roulette q = 0.3 is unbiased with a finite variance (survival 0.7 > rho^2 = 0.36):
  its rejection rate's exact interval at level 1 - 1e-4 must cover alpha, and the KS
  test of its 300 p-values against uniform must give p > 1e-4 (so a correct test
  fails each check with probability <= 1e-4);
* FixedDepth(6) misses a rho^7 / (1 - rho) = 0.035 (about 4 standard errors at
  n = 2000): negative control, it must be rejected at a rate above 0.9, and its power
  curve must follow the noncentral-t power at the exact variance (theory inside the
  measured rate's 1 - 1e-4 interval at every n >= 250);
* roulette q = 0.8 has an infinite variance (tail index ln 5 / ln 3 = 1.46): it must
  be classified heavy-tailed, most replications flagged by the tail diagnostics,
  and its rejection rate is above alpha (the miscalibration that makes it
  untestable).

And the paired test on estimators that share random numbers (same seed, same stream
addresses): FixedDepth(6) against FixedDepth(7) differ by L_7 = a rho^7 = 0.014 only;
at n = 4000 Welch's test has power ~0.05 at alpha = 1e-3, the paired test ~1.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as st

from mcrender import config
from mcrender.estimators import PathConfig
from mcrender.scenes import analytic
from mcrender.stats import calibration as C
from mcrender.stats import harness, tests
from mcrender.studies import calibration as CS
from mcrender.termination import FixedDepthConfig
from mcrender.types import Ray

ALPHA = 0.05
CHECK = 1e-4
R = 300
N = 2000

CONFIG = """
name = "calibrate-test"
seed = {seed}
samples = 2000
record_depth = 1
[scene]
type = "cap"
albedo = 0.6
area_fraction = 0.5
[[estimators]]
termination = "roulette"
q = [0.3, 0.8]
[[estimators]]
termination = "fixed"
depth = 6
"""


@pytest.fixture(scope="module")
def calibrated(seed_for):
    cfg = config.loads(CONFIG.format(seed=seed_for("calibrate")), "<test>")
    res = CS.calibrate(cfg, replications=R, alpha=ALPHA, tail_samples=50_000)
    return {r["estimator"].split()[-1]: r for r in res.rows}, res.power


@pytest.mark.statistical
def test_unbiased_row_is_calibrated(calibrated) -> None:
    row = calibrated[0]["q=0.3"]
    assert row["kind"] == "unbiased" and row["replications"] == R and row["n"] == N
    lo, hi = C.clopper_pearson(row["rejections"], R, level=1 - CHECK)
    assert lo <= ALPHA <= hi, row
    assert row["ks_p_value"] > CHECK, row
    assert row["flagged_share"] < 0.1 and row["verdict"] == "calibrated"


@pytest.mark.statistical
def test_biased_row_is_rejected_with_the_predicted_power(calibrated) -> None:
    rows, power = calibrated
    row = rows["N=6"]
    assert row["kind"] == "biased"
    assert row["expected_bias"] == pytest.approx(-0.5 * 0.6**7 / 0.4, rel=1e-6)
    assert row["rejection_rate"] > 0.9, row  # negative control
    assert row["ks_p_value"] < CHECK  # its p-values are far from uniform
    points = [p for p in power if p["label"] == row["label"]]
    assert [p["n"] for p in points] == [31 * 2**j for j in range(7)]
    assert points[0]["rejection_rate"] < 0.3 < points[-1]["rejection_rate"]
    for p in points:
        if p["n"] >= 250:
            lo, hi = C.clopper_pearson(p["rejections"], R, level=1 - CHECK)
            assert lo <= p["power_theory"] <= hi, p


@pytest.mark.statistical
def test_infinite_variance_row_is_not_testable(calibrated) -> None:
    row = calibrated[0]["q=0.8"]
    assert row["finite_variance_theory"] is False
    assert row["kind"] == "heavy-tailed" and row["verdict"].startswith("NOT TESTABLE")
    assert row["flagged_share"] > 0.5
    assert row["rejection_rate"] > ALPHA


@pytest.mark.statistical
def test_paired_test_sees_what_welch_cannot(seed) -> None:
    cfg = config.loads(CONFIG.format(seed=seed), "<test>")
    scene = cfg.scenes[0].build()
    ray = Ray(np.zeros(3, np.float32), np.array([0.0, 0.0, 1.0], np.float32))
    lum = np.asarray(harness.LUMINANCE)
    values = []
    for depth in (6, 7):
        entry = config.EstimatorEntry(PathConfig(), FixedDepthConfig(depth))
        estimator, params = entry.build()
        x, _ = harness.samples(estimator, scene, ray, params, 4000, seed=seed,
                               record_depth=1)  # fmt: skip
        values.append(np.asarray(x, np.float64)[0] @ lum)
    x6, x7 = values
    l7 = float(analytic.term(scene, 7, True) @ lum)
    assert l7 == pytest.approx(0.5 * 0.6**7, rel=1e-6)
    d = x7 - x6  # shared random numbers: only the 7th emission term differs
    assert np.all((np.abs(d) < 1e-5) | (np.abs(d - 2 * l7) < 1e-4))
    paired = tests.paired_test(x7, x6, alpha=1e-3)
    assert paired.reject and paired.p_value < 1e-10
    m6, m7 = (tests._sample_moments(v) for v in (x6, x7))
    welch = tests.welch_test(m7, m6, alpha=1e-3)
    assert not welch.reject  # the same data: Welch cannot see 0.014
    # calibrated under the null: shifted by the exact L_7 the pair is not rejected
    null = tests.paired_test(x7 - l7, x6, alpha=1e-3)
    assert not null.reject and null.ci_low < 0 < null.ci_high
    assert st.ttest_rel(x7, x6).pvalue == pytest.approx(paired.p_value, rel=1e-6)
