"""The ``ears`` study: its shipped config, a tiny run, its ``[plot]`` settings.

* ``configs/ears.toml`` parses into the study with the three scenes and every
  policy, the classic baseline first;
* a tiny run (4×4 pixels, 4 spp, a training of one pass of 64 walks) writes its
  files, one result row and one report line per scene × policy, the learned
  policy's training time and factor image;
* bad ``[plot]`` keys and values, and a scene that is not an image, are refused
  with a ConfigError naming the key;
* relMSE and its reference floor on numbers worked by hand.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mcrender import studies
from mcrender.io import exr, results
from mcrender.schema import ConfigError
from mcrender.studies import ears

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

TINY = """
name = "ears-tiny"
seed = 3
samples = 4

[[scene]]
type = "mesh"
path = "cornell-box"
width = 4
height = 4

[[scene]]
type = "mesh"
path = "skylight-room"
width = 4
height = 4

[[estimators]]
nee = true
termination = "throughput"

[[estimators]]
nee = true
termination = "ears"
train_iterations = 1
train_samples = 64
resolution = 2

[plot]
kind = "ears"
{plot}
"""


def _tiny(plot: str = "reference_spp = 8") -> str:
    return TINY.replace("{plot}", plot)


def test_the_shipped_config_parses_into_the_study():
    cfg = studies.load(CONFIGS / "ears.toml")
    study = studies.build(cfg)
    assert isinstance(study, ears.EarsStudy)
    assert {s.path for s in cfg.scenes} == {"cornell-box", "many-lights",
                                            "skylight-room"}  # fmt: skip
    names = [e.policy.name for e in cfg.estimators]
    assert names[0] == "throughput"
    assert set(names) == {"throughput", "roulette", "split", "per-depth", "ears",
                          "adrrs"}  # fmt: skip
    assert study.settings.reference_spp > cfg.samples
    assert all(s.width <= 64 and s.height <= 64 for s in cfg.scenes)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    cfg = studies.loads(_tiny(), "<tiny>")
    study = studies.build(cfg)
    done = []
    result = study.run(cfg, on_samples=done.append)
    folder = tmp_path_factory.mktemp("ears")
    written = study.write(result, folder)
    return cfg, study, result, folder, written, sum(done)


def test_a_tiny_run_writes_a_row_per_scene_and_policy(tiny_run):
    cfg, study, result, folder, written, done = tiny_run
    rows = results.read_json(folder / "results.json")["results"]
    pairs = [(r["scene"], r["policy"]) for r in rows]
    assert pairs == [(s, p) for s in ("cornell-box", "skylight-room")
                     for p in ("throughput", "ears")]  # fmt: skip
    csv = (folder / "results.csv").read_text().splitlines()
    assert csv[0].split(",")[: len(ears.COLUMNS)] == list(ears.COLUMNS)
    assert len(csv) == 1 + 4
    report = study.report(result)
    table = [line for line in report.splitlines()
             if line.startswith(("cornell-box", "skylight-room"))]  # fmt: skip
    assert len(table) == 4
    assert sum("ears" in line for line in table) == 2
    for name in ("config.toml", "ears.png", "ears.svg"):
        assert (folder / name).is_file(), name
    for r in rows:
        assert (folder / r["image"]).is_file()
        assert r["equal_time_spp"] >= ears.MIN_EQUAL_TIME_SPP
        assert r["rel_mse"] > 0 and r["reference_floor"] > 0
    assert len(list(folder.glob("*-reference.exr"))) == 2
    assert done >= study.total_samples(cfg) // 2  # the progress bar was fed


def test_the_baseline_is_one_and_learned_rows_report_training(tiny_run):
    _, _, result, folder, _, _ = tiny_run
    for r in result.rows:
        if r["policy"] == "throughput":
            assert r["efficiency_vs_baseline"] == 1.0 and r["rel_mse_gain"] == 1.0
            assert r["train_seconds"] is None and r["factors_image"] is None
        else:
            assert r["train_seconds"] > 0
            image = exr.read_exr(folder / r["factors_image"])
            factors = np.asarray(image.rgb)[..., 0]
            assert factors.shape == (4, 4) and np.all(factors >= 0)
            assert r["factor_min"] <= r["factor_median"] <= r["factor_max"]
            assert (folder / r["factors_image"].replace(".exr", ".png")).is_file()


@pytest.mark.parametrize(
    "plot, key",
    [
        ("reference_sp = 8", "reference_sp"),  # unknown key
        ("reference_spp = 1", "reference_spp"),  # below 2
        ("reference_spp = 8.5", "reference_spp"),  # not an integer
        ("epsilon = 0", "epsilon"),  # relMSE needs epsilon > 0
        ("equal_time = 1", "equal_time"),  # not a boolean
    ],
)
def test_bad_plot_keys_are_refused(plot, key):
    with pytest.raises(ConfigError) as err:
        studies.loads(_tiny(plot), "<tiny>")
    assert "plot" in str(err.value) and key in str(err.value)


def test_a_scene_that_is_not_an_image_is_refused():
    text = _tiny().replace("width = 4\nheight = 4\n", "pixel = [1, 1]\n", 1)
    with pytest.raises(ConfigError, match="whole images"):
        studies.loads(text, "<tiny>")
    sphere = TINY.split("[[scene]]")[0] + (
        '[[scene]]\ntype = "cap"\n\n[[estimators]]\nnee = true\n'
        'termination = "throughput"\n\n[plot]\nkind = "ears"\n'
    )
    with pytest.raises(ConfigError, match="whole images"):
        studies.loads(sphere, "<tiny>")


def test_relative_mse_and_its_floor():
    y = np.array([1.0, 2.0, 0.0])
    ref = np.array([1.0, 1.0, 0.0])
    err, stderr, floor = ears.relative_mse(y, ref, 0.01, np.array([2.0, 2.0, 1.0]),
                                           n_ref=4)  # fmt: skip
    per = np.array([0.0, 1.0 / 1.01, 0.0])
    assert err == pytest.approx(per.mean())
    assert stderr == pytest.approx(per.std(ddof=1) / np.sqrt(3))
    assert floor == pytest.approx(np.mean([0.5 / 1.01, 0.5 / 1.01, 0.25 / 0.01]))
    assert ears.relative_mse(ref, ref, 0.01)[:2] == (0.0, 0.0)
