"""The qmc-convergence study: its rate fit, its config checks, and a tiny run.

The fit's interval is checked for coverage on synthetic replicate means whose true
exponent is known; the run checks that every N reuses one compiled program per
configuration and that Owen-scrambled Sobol beats independent sampling's N^-1/2 on a
smooth integrand (furnace, uniform directions, depth 1), as the study's headline
says.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mcrender import studies
from mcrender.schema import ConfigError
from mcrender.stats import harness
from mcrender.studies import qmc_convergence as qc

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

TINY = """
name = "tiny-convergence"
seed = 3
record_depth = 2

[scene]
type = "furnace"
albedo = 0.8

[[estimators]]
direction_sampling = "uniform"
termination = "fixed"
depth = 1
sampler = ["independent", "sobol"]
replicates = 8

[plot]
kind = "qmc-convergence"
points = [8, 16, 32, 64]
terms = ["L", 1]
"""


def _errors(rng, points, replicates, exponent, scale=1.0):
    """Sample standard deviations of R normal replicate means with sd c N^a."""
    out = []
    for n in points:
        sd = scale * n**exponent
        means = rng.normal(0.0, sd, size=replicates)
        out.append(float(np.std(means, ddof=1)))
    return out


def test_the_rate_interval_covers_the_true_exponent_at_its_level() -> None:
    rng = np.random.default_rng(20261217)
    points = [32, 64, 128, 256, 512, 1024]
    trials, covered, widths = 400, 0, []
    for _ in range(trials):
        fit = qc.fit_rate(points, _errors(rng, points, 16, -0.5), 16)
        covered += fit["low"] <= -0.5 <= fit["high"]
        widths.append(fit["high"] - fit["low"])
    # 95 % intervals: 380 of 400 expected; binomial sd 4.4
    assert 360 <= covered <= 396, covered
    assert np.median(widths) < 0.4


def test_the_rate_fit_finds_a_faster_exponent_and_rejects_the_slow_one() -> None:
    rng = np.random.default_rng(7)
    points = [32, 64, 128, 256, 512, 1024, 2048]
    fit = qc.fit_rate(points, _errors(rng, points, 16, -1.5), 16)
    assert fit["low"] <= -1.5 <= fit["high"]
    assert fit["high"] < -0.5


def test_curvature_widens_the_interval_to_the_residuals() -> None:
    points = np.array([32, 64, 128, 256, 512, 1024, 2048], float)
    # error that falls as N^-1.5 and then stalls: not a power law
    errors = np.maximum(points**-1.5, 1e-4 * np.ones_like(points))
    fit = qc.fit_rate(points, errors, 64)
    assert fit["interval_from"] == "residuals"


def test_exact_or_missing_errors_give_no_rate() -> None:
    fit = qc.fit_rate([8, 16, 32, 64], [0.0, 0.0, 0.0, 0.0], 8)
    assert fit["slope"] is None and fit["points_used"] == 0
    fit = qc.fit_rate([8, 16, 32, 64], [1.0, math.nan, 0.0, 0.5], 8)
    assert fit["slope"] is None and fit["points_used"] == 2


def _refused(text: str, key: str) -> str:
    with pytest.raises(ConfigError) as err:
        studies.loads(text, "bad.toml")
    assert err.value.key == key, err.value
    return err.value.message


@pytest.mark.parametrize(
    "old, new, key, words",
    [
        ('sampler = ["independent", "sobol"]\nreplicates = 8',
         'sampler = "independent"', "estimators.replicates", "batch means"),
        ("points = [8, 16, 32, 64]", "points = [8, 32, 16]", "plot.points",
         "increasing"),
        ("points = [8, 16, 32, 64]", "points = [8, 16]", "plot.points", "at least 3"),
        ('terms = ["L", 1]', 'terms = ["L", 2]', "plot.terms", "not recorded"),
        ('terms = ["L", 1]', 'terms = ["all"]', "plot.terms", '"L"'),
        ("seed = 3", "seed = 3\nsamples = 64", "samples", "set by the"),
    ],
)  # fmt: skip
def test_bad_study_settings_are_refused_by_key(old, new, key, words) -> None:
    assert old in TINY
    assert words in _refused(TINY.replace(old, new), key)


def test_replicates_must_agree_across_entries() -> None:
    text = TINY.replace(
        "[plot]",
        '[[estimators]]\ntermination = "fixed"\ndepth = 1\nsampler = "stratified"\n'
        "replicates = 4\n\n[plot]",
    )
    assert "same replicates" in _refused(text, "estimators.replicates")


def test_an_image_scene_needs_a_pixel() -> None:
    text = TINY.replace(
        'type = "furnace"\nalbedo = 0.8',
        'type = "mesh"\npath = "cornell-box"\nwidth = 8\nheight = 8',
    )
    assert "pixel" in _refused(text, "scene.pixel")


def test_the_shipped_config_is_valid() -> None:
    cfg = studies.load(CONFIGS / "qmc-convergence.toml")
    assert cfg.study.points == tuple(sorted(cfg.study.points))
    assert {e.sampler.name for e in cfg.estimators} >= {"independent", "sobol"}


def test_a_tiny_study_compiles_once_per_configuration_and_shows_the_rate(
    tmp_path, monkeypatch
) -> None:
    cfg = studies.loads(TINY, "tiny.toml")
    study = studies.build(cfg)
    monkeypatch.setattr(harness, "_COMPILED", {})
    before = harness.trace_count()
    result = study.run(cfg)
    # two configurations (independent, sobol) x one scene: one program each, for
    # every N
    assert harness.trace_count() - before == 2
    records = result.analysis["convergence"]
    assert len(records) == 2 * 2  # (L, L_1) x two samplers
    by = {(r["term"], r["sampler"]): r for r in records}
    for term in ("L", "1"):
        ind, sob = by[(term, "independent")], by[(term, "sobol")]
        assert ind["points"] == [8, 16, 32, 64]
        assert ind["low"] <= -0.5 <= ind["high"], ind
        assert sob["high"] < -0.5, sob  # faster than N^-1/2
        assert sob["error"][-1] < ind["error"][-1] / 10
        assert sob["efficiency_vs_independent"] > 1.0
    written = study.write(result, tmp_path)
    for name in ("results.json", "results.csv", "convergence.csv", "convergence.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "convergence.csv" in written
    # the rows of every N: 4 counts x 2 configurations
    lines = (tmp_path / "convergence.csv").read_text().splitlines()
    assert len(lines) == 1 + 4 * 2
    report = study.report(result)
    assert "exponent a" in report and "sobol R=8" in report
