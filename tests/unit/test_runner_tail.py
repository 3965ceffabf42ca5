"""The Hill tail index in the rows of ``mcrender run`` / ``mcrender test`` (issue 6).

On an analytic scene each row draws extra raw samples (``runner._tail_samples``:
addresses ``[n, n + m)`` of the row's stream, disjoint from the moments run) and
passes them to :func:`mcrender.stats.tests.diagnose`, whose Hill check (index
significantly below 4) makes the row unreliable and the verdict "not testable".

Fixed data: the configs carry their seeds, as the CLI tests do.  The heavy-tailed
row is the furnace (rho = 0.8) with *uniform* direction sampling and roulette q =
0.1: the closed form says its variance is finite (kappa rho^2 = 0.853 < 0.9), the
moment checks pass at n = 40000, but its fourth moment is infinite: by Kesten's
theorem the tail index of the walk's sum is the root alpha > 0 of
E[W^alpha] = 1 for the per-bounce weight W = 1[survive] / p * 2 rho cos(theta),
cos(theta) ~ U(0, 1), i.e. p^(1 - alpha) (2 rho)^alpha / (alpha + 1) = 1:
alpha = 2.2 (H. Kesten, Acta Math. 131, 1973; C. M. Goldie, Ann. Appl. Probab. 1(1),
1991).  Only the Hill check can see it.  Light-tailed controls: the same furnace
with cosine sampling (bounded estimate, index inf) and the cap sphere with cosine
sampling (index ~6).
"""

from __future__ import annotations

import csv
import math
from importlib import resources

import numpy as np
import pytest
from scipy import optimize

from mcrender import config, runner
from mcrender.io import results
from mcrender.rows import csv_columns
from mcrender.stats import harness

TAILS = """
seed = 1
samples = 40000
record_depth = 4
[[scene]]
type = "furnace"
albedo = 0.8
[[scene]]
type = "cap"
albedo = 0.7
area_fraction = 0.25
[[estimators]]
termination = "roulette"
direction_sampling = ["cosine", "uniform"]
q = 0.1
"""


def _rows(text: str, tail_samples: int | None = None):
    cfg = config.loads(text, "<test>")
    if tail_samples is None:
        return runner.run_experiment(cfg).rows
    saved = runner.TAIL_SAMPLES
    runner.TAIL_SAMPLES = tail_samples
    try:
        return runner.run_experiment(cfg).rows
    finally:
        runner.TAIL_SAMPLES = saved


@pytest.fixture(scope="module")
def rows():
    on = {r.label: r for r in _rows(TAILS)}
    off = {r.label: r for r in _rows(TAILS, tail_samples=0)}
    return on, off


HEAVY = "furnace(rho=0.8) path/uniform q=0.1"


def _kesten_index(rho: float, p: float) -> float:
    def f(a):
        return (1.0 - a) * math.log(p) + a * math.log(2.0 * rho) - math.log(a + 1.0)

    return optimize.brentq(f, 1.0, 10.0)


def test_a_heavy_tail_only_hill_sees_makes_the_row_not_testable(rows):
    on, off = rows
    heavy = on[HEAVY]
    assert heavy.finite_variance_theory is True  # the closed form cannot tell
    # control: the same row without raw samples passes the moment checks
    assert off[HEAVY].reliable and off[HEAVY].verdict == "no bias detected"
    assert off[HEAVY].tail_index is None and off[HEAVY].tail_samples == 0
    index, se = heavy.tail_index, heavy.tail_index_stderr
    assert heavy.tail_discrete is False
    assert heavy.tail_samples >= runner.TAIL_BATCH
    assert index + 1.96 * se < 4.0, (index, se)
    assert abs(index - _kesten_index(0.8, 0.9)) < 3.0 * se, (index, se)
    assert not heavy.reliable
    assert heavy.verdict == "NOT TESTABLE at this budget (!)"
    assert "Hill tail index" in heavy.diagnostics
    assert "Hill" not in off[HEAVY].diagnostics
    # the moments and the bias test are those of the same run: only the verdict moved
    for key in ("mean", "stderr", "p_value", "variance"):
        assert getattr(heavy, key) == getattr(off[HEAVY], key)


LIGHT = ["furnace(rho=0.8) path/cosine q=0.1", "cap(rho=0.7, a=0.25) path/cosine q=0.1"]


@pytest.mark.parametrize("label", LIGHT)
def test_a_light_tail_gets_a_large_index_and_stays_testable(rows, label):
    on, _ = rows
    row = on[label]
    assert row.tail_index > 4.0 and row.tail_samples >= runner.TAIL_BATCH
    if math.isfinite(row.tail_index):  # the cap: ~6, continuous values
        assert row.tail_index - 1.96 * row.tail_index_stderr > 4.0
        assert row.tail_discrete is False
    assert row.reliable and row.verdict == "no bias detected"


def test_the_csv_has_the_tail_columns(rows, tmp_path):
    on, _ = rows
    assert {"tail_index", "tail_index_stderr"} <= set(csv_columns())
    path = tmp_path / "results.csv"
    results.write_csv(path, [r.columns() for r in on.values()], csv_columns())
    table = {r["label"]: r for r in csv.DictReader(path.open())}
    assert float(table[HEAVY]["tail_index"]) == pytest.approx(on[HEAVY].tail_index)
    assert table["furnace(rho=0.8) path/cosine q=0.1"]["tail_index"] == "inf"


def _furnace_run(n: int, q: float = 0.3, seed: int = 3):
    cfg = config.loads(
        f"seed = {seed}\nsamples = {n}\n[scene]\ntype = 'furnace'\nalbedo = 0.8\n"
        f"[[estimators]]\ntermination = 'roulette'\nq = {q}\n",
        "<test>",
    )
    est, params = cfg.estimators[0].build()
    scene = cfg.scenes[0].build()
    ray = runner.query_ray(cfg)
    result = harness.run(est, scene, ray, params, n, seed=seed, record_depth=1)
    return est, scene, ray, params, result


def _luminance(x):
    return np.asarray(x, np.float64)[0] @ np.asarray(harness.LUMINANCE, np.float64)


def test_the_tail_samples_are_the_addresses_after_the_run(monkeypatch):
    n = 1000  # below TAIL_BATCH: batches of b = n
    est, scene, ray, params, result = _furnace_run(n)
    monkeypatch.setattr(runner, "TAIL_COST", 1e9)  # no cost limit: up to the cap
    monkeypatch.setattr(runner, "TAIL_SAMPLES", 3 * n)
    tail = runner._tail_samples(est, scene, ray, params, result, 3)
    assert tail.shape == (3 * n,)  # three batches of b = min(n, TAIL_BATCH) = n
    after, _ = harness.samples(est, scene, ray, params, n, seed=3, first_sample=n)
    own, _ = harness.samples(est, scene, ray, params, n, seed=3, first_sample=0)
    np.testing.assert_allclose(tail[:n], _luminance(after), rtol=1e-6)
    assert not np.allclose(tail[:n], _luminance(own))  # not the run's samples
    assert not np.allclose(tail[:n], tail[n : 2 * n])  # batches are distinct


def test_the_tail_samples_stay_within_the_cost_budget(monkeypatch):
    n = 1000
    est, scene, ray, params, result = _furnace_run(n)
    monkeypatch.setattr(runner, "TAIL_SAMPLES", 8 * n)
    monkeypatch.setattr(runner, "TAIL_COST", 0.0)  # at least one batch, never more
    assert runner._tail_samples(est, scene, ray, params, result, 3).shape == (n,)
    monkeypatch.setattr(runner, "TAIL_COST", 1.5)
    tail = runner._tail_samples(est, scene, ray, params, result, 3)
    batches = tail.size // n
    assert tail.size == batches * n and 1 <= batches <= 8
    _, info = harness.samples(
        est, scene, ray, params, tail.size, seed=3, first_sample=n
    )
    lengths = np.asarray(info.path_length)[0].reshape(batches, n)
    spent = n * (lengths.max(axis=1) + 1.0).sum()
    budget = 1.5 * n * (float(result.path_length.mean[0]) + 1.0)
    assert batches == 1 or spent <= budget
    monkeypatch.setattr(runner, "TAIL_SAMPLES", 0)
    assert runner._tail_samples(est, scene, ray, params, result, 3) is None


def test_a_zero_variance_row_draws_no_tail_samples():
    cfg = config.loads(
        "seed = 2\nsamples = 500\n[scene]\ntype = 'furnace'\nalbedo = 0.5\n"
        "[[estimators]]\ntermination = 'fixed'\ndepth = 2\n",
        "<test>",
    )
    (row,) = runner.run_experiment(cfg).rows
    assert row.exact and row.tail_index is None and row.tail_samples == 0


def test_one_extra_compiled_kernel_per_static_estimator_configuration(monkeypatch):
    # 999 samples: a batch size no other test uses, so nothing is cached yet
    cfg = config.loads(
        "seed = 4\nsamples = 999\nrecord_depth = 2\n[scene]\ntype = 'furnace'\n"
        "albedo = 0.7\n[[estimators]]\ntermination = 'roulette'\nnee = [false, true]\n"
        "q = [0.1, 0.2, 0.3, 0.5, 0.7]\n",
        "<test>",
    )
    monkeypatch.setattr(harness, "_COMPILED", {})  # the compiled programs: none yet
    chunks = harness.trace_count()
    rows = runner.run_experiment(cfg).rows
    assert len(rows) == 10 and all(r.tail_samples >= 999 for r in rows)
    assert harness.trace_count() - chunks == 2  # nee off / on
    tails = [key for key in harness._COMPILED if key[0] is harness._SAMPLES]
    assert len(tails) == 2  # one each for the tails


def test_the_quickstart_verdicts_are_unchanged():
    text = (resources.files("mcrender") / "data/configs/quickstart.toml").read_text()
    rows = runner.run_experiment(config.loads(text, "<embedded quickstart>")).rows
    verdicts = [r.verdict for r in rows]
    assert verdicts == ["biased as predicted (zero variance)"] * 4 + [
        "no bias detected",
        "NOT TESTABLE at this budget (!)",
        "NOT TESTABLE at this budget (!)",
    ]
    q01, q03, q05 = rows[4:]
    assert q01.tail_index == math.inf  # bounded: rho / (1 - q) < 1
    # rho / (1 - q) > 1: a lattice tail (one value per path length), index < 4 but
    # not used by diagnose; the moment checks already made these not testable
    for row in (q03, q05):
        assert row.tail_index < 4.0 and row.tail_discrete is True
        assert "Hill" not in row.diagnostics


# --- randomised QMC: the Hill check of independent raw samples ---------------------

RQMC = """
seed = 1
samples = 32768
record_depth = 2
[scene]
type = "furnace"
albedo = 0.8
[[estimators]]
termination = "roulette"
direction_sampling = ["cosine", "uniform"]
q = 0.1
sampler = "sobol"
replicates = 16
[[estimators]]
termination = "roulette"
q = 0.5
sampler = "zsobol"
replicates = 16
"""

RQMC_HEAVY = "furnace(rho=0.8) path/uniform q=0.1 sobol R=16"
RQMC_LIGHT = "furnace(rho=0.8) path/cosine q=0.1 sobol R=16"
#: 1 - q = 0.5 <= rho^2 = 0.64: infinite variance (configs/variance-vs-q.toml)
RQMC_INFINITE = "furnace(rho=0.8) path/cosine q=0.5 zsobol R=16"


@pytest.fixture(scope="module")
def rqmc_rows():
    on = {r.label: r for r in _rows(RQMC)}
    off = {r.label: r for r in _rows(RQMC, tail_samples=0)}
    return on, off


def test_an_rqmc_row_of_a_heavy_tail_is_not_testable(rqmc_rows):
    # one scrambled sample has the law of an independent one: the Hill index of
    # independent raw samples of the same estimator is the row's per-sample index
    on, off = rqmc_rows
    heavy = on[RQMC_HEAVY]
    assert heavy.finite_variance_theory is True and heavy.error_dof == 15
    assert heavy.tail_samples >= runner.TAIL_BATCH and heavy.tail_discrete is False
    assert heavy.tail_index + 1.96 * heavy.tail_index_stderr < 4.0
    assert not heavy.reliable and heavy.verdict == "NOT TESTABLE at this budget (!)"
    assert "Hill tail index" in heavy.diagnostics
    # without raw samples only the moments of the 16 replicate means are left:
    # the row would be tested
    assert off[RQMC_HEAVY].reliable and off[RQMC_HEAVY].verdict == "no bias detected"
    for key in ("mean", "stderr", "p_value", "variance"):
        assert getattr(heavy, key) == getattr(off[RQMC_HEAVY], key)


def test_an_rqmc_row_of_a_light_tail_stays_testable(rqmc_rows):
    on, _ = rqmc_rows
    light = on[RQMC_LIGHT]
    assert light.tail_index == math.inf and light.tail_samples >= runner.TAIL_BATCH
    assert light.reliable and light.verdict == "no bias detected"
    assert light.diagnostics == ""


def test_an_rqmc_row_of_an_infinite_variance_is_not_testable(rqmc_rows):
    on, _ = rqmc_rows
    row = on[RQMC_INFINITE]
    assert row.finite_variance_theory is False and row.tail_samples > 0
    assert not row.reliable and row.verdict == "NOT TESTABLE at this budget (!)"


def test_the_rqmc_tail_samples_are_independent_ones_after_the_run(monkeypatch):
    # the addresses [R N, R N + m) of the independent stream and the row's seed:
    # disjoint from the run's (the replicates' seed words, the Sobol stream)
    from mcrender.sampling import sequences

    est, scene, ray, params, _ = _furnace_run(8)
    result = harness.run(est, scene, ray, params, 64, seed=3, record_depth=1,
                         stream=sequences.Sobol(), replicates=16)  # fmt: skip
    monkeypatch.setattr(runner, "TAIL_COST", 1e9)
    monkeypatch.setattr(runner, "TAIL_SAMPLES", 1024)
    tail = runner._tail_samples(est, scene, ray, params, result, 3)
    after, _ = harness.samples(est, scene, ray, params, 1024, seed=3,
                               first_sample=16 * 64)  # fmt: skip
    np.testing.assert_allclose(tail, _luminance(after), rtol=1e-6)
