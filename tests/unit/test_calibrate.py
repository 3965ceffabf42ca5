"""Unit tests of mcrender.stats.calibration and ``mcrender calibrate``."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as st

from mcrender import cli
from mcrender.io import results
from mcrender.stats import calibration as C
from mcrender.stats import moments as mo
from mcrender.studies import calibration as CS


def test_clopper_pearson_matches_scipy_and_edges() -> None:
    for k, n in [(3, 100), (50, 1000), (0, 20), (20, 20)]:
        lo, hi = C.clopper_pearson(k, n)
        ref = st.binomtest(k, n).proportion_ci(0.95, method="exact")
        assert (lo, hi) == pytest.approx((ref.low, ref.high), abs=1e-12)
    lo, hi = C.clopper_pearson(np.array([0, 5]), 10, level=0.99)
    assert lo[0] == 0.0 and hi[1] < 1.0
    with pytest.raises(ValueError):
        C.clopper_pearson(11, 10)
    s = C.rejection_summary(np.r_[np.ones(5, bool), np.zeros(95, bool)])
    assert (s.rejections, s.replications, s.rate) == (5, 100, 0.05)
    assert s.ci_low < 0.05 < s.ci_high


def test_t_test_power_against_simulation_and_limits() -> None:
    # Normal samples shifted by 0.3 sd at n = 50: power of the t-test at alpha 0.05,
    # simulated on 20000 datasets, within 4 binomial standard errors of the formula.
    rng = np.random.default_rng(51)
    x = rng.normal(0.3, 1.0, size=(20_000, 50))
    p = st.ttest_1samp(x, 0.0, axis=1).pvalue
    measured = np.mean(p <= 0.05)
    theory = C.t_test_power(0.3, 1.0, 50, 0.05)
    assert abs(measured - theory) < 4 * np.sqrt(theory * (1 - theory) / 20_000)
    # no shift: the power is the level; power grows with n; zero variance: power 1
    assert C.t_test_power(0.0, 1.0, 5, 0.05) == pytest.approx(0.05, abs=1e-9)
    assert np.all(np.diff(C.t_test_power(0.1, 1.0, [10, 100, 1000], 0.05)) > 0)
    assert C.t_test_power(0.1, 0.0, 10, 0.05) == 1.0


def test_power_from_blocks_pools_nested_prefixes() -> None:
    rng = np.random.default_rng(52)
    x = rng.normal(0.5, 1.0, size=(40, 8, 25))  # R = 40 replications, 8 blocks
    mean = x.mean(-1)
    d = x - mean[..., None]
    blocks = mo.Moments(
        np.full(mean.shape, 25.0), mean, (d**2).sum(-1), (d**3).sum(-1),
        (d**4).sum(-1), x.min(-1), x.max(-1),
    )  # fmt: skip
    points = C.power_from_blocks(blocks, 0.5, 0.05)
    assert [n for n, _ in points] == [25, 50, 100, 200]
    p = st.ttest_1samp(x[:, :4].reshape(40, -1), 0.5, axis=1).pvalue
    assert points[2][1].rejections == int(np.sum(p <= 0.05))
    with pytest.raises(ValueError, match="power of 2"):
        C.power_from_blocks(mo.Moments(*(f[:, :3] for f in blocks)), 0.5, 0.05)


def test_check_arguments() -> None:
    assert C.check_arguments(1000, 10_000, 0.05) == []
    assert any("replications" in w for w in C.check_arguments(300, 10_000, 0.05))
    for bad, name in [((1, 100, 0.05), "--replications"), ((10, 1, 0.05), "--samples"),
                      ((10, 100, 1.5), "--alpha")]:  # fmt: skip
        with pytest.raises(ValueError, match=name):
            C.check_arguments(*bad)


SMALL = """
name = "cal-small"
seed = 3
samples = 400
record_depth = 1
[scene]
type = "cap"
albedo = 0.6
area_fraction = 0.5
[[estimators]]
termination = "roulette"
q = 0.3
[[estimators]]
termination = "fixed"
depth = 2
"""


def test_calibrate_cli_writes_files(tmp_path, capsys) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "out"
    argv = ["calibrate", str(cfg), "-R", "64", "-o", str(out), "-q"]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    assert "rate [95% CI]" in captured.out and "power against" in captured.out
    assert "warning: 64 replications" in captured.err
    for name in ("results.json", "results.csv", "power.csv", "p_values.png",
                 "power.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0
    data = results.read_json(out / "results.json")
    rows = {r["kind"]: r for r in data["results"]}
    assert set(rows) == {"unbiased", "biased"}
    assert rows["unbiased"]["replications"] == 64 and rows["unbiased"]["n"] == 400
    assert len(data["p_values"][rows["unbiased"]["label"]]) == 64
    assert rows["biased"]["expected_bias"] < 0
    assert [p["n"] for p in data["power"]] == [6 * 2**j for j in range(7)]
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert header[: len(CS.CSV_COLUMNS)] == list(CS.CSV_COLUMNS)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--replications", "1"], "must be >= 2"),
        (["--samples", "1"], "must be >= 2"),
        (["--alpha", "0"], "--alpha must lie in (0, 1)"),
        (["--alpha", "2"], "--alpha must lie in (0, 1)"),
        # 10^11 replications: 6.4e12 queries, refused before numpy fails to allocate
        (["--replications", str(10**11)], "GiB of memory"),
    ],
)
def test_calibrate_bad_arguments_exit_2(tmp_path, capsys, argv, message) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "out"
    try:
        code = cli.main(["calibrate", str(cfg), "-o", str(out), "-q", *argv])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_calibrate_bad_config_exits_2(tmp_path, capsys) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL.replace("q = 0.3", "q = 1.3"))
    assert cli.main(["calibrate", str(cfg), "-q"]) == 2
    err = capsys.readouterr().err
    assert "q" in err and "Traceback" not in err
