"""The shipped study configs sweep their swept numbers in one compiled program each.

q (variance-vs-q), N (truncation-bias) and the shadow threshold and floor
(shadow-roulette) are traced arguments: a study compiles once per *static*
configuration (estimator options × termination policy × scene structure), however
many values it sweeps.
Each study is run at a tiny sample count; the check counts the harness's traces.
"""

from __future__ import annotations

from pathlib import Path

import jax
import pytest

from mcrender import config, runner
from mcrender.stats import harness

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _static_configurations(cfg) -> int:
    """Distinct (estimator options, policy, scene structure) of a config."""
    shapes = set()
    for scene in cfg.scenes:
        structure = f"mesh:{scene.path}" if scene.is_mesh else "sphere"
        for entry in cfg.estimators:
            estimator, params = entry.build()
            shapes.add((structure, estimator, jax.tree.structure(params)))
    return len(shapes)


@pytest.mark.parametrize(
    "name, samples",
    [("variance-vs-q", 256), ("truncation-bias", 256), ("shadow-roulette", 1)],
)
def test_a_study_compiles_once_per_static_configuration(
    name, samples, monkeypatch
) -> None:
    cfg = config.load(CONFIGS / f"{name}.toml").with_overrides(samples=samples)
    swept = len(cfg.estimators) * len(cfg.scenes)
    static = _static_configurations(cfg)
    assert swept >= 3 * static, "the study should sweep several values per program"
    monkeypatch.setattr(harness, "_COMPILED", {})  # nothing compiled yet
    before = harness.trace_count()
    result = runner.run_experiment(cfg)
    assert len(result.rows) == swept
    assert 1 <= harness.trace_count() - before <= static
