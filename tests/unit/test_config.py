"""Config parsing and validation: every bad input is one clear error naming the key."""

from pathlib import Path

import pytest

from mcrender import config, studies
from mcrender.config import ConfigError

GOOD = """
seed = 3
samples = 1000
[scene]
type = "cap"
albedo = [0.3, 0.6]
area_fraction = 0.25
[[estimators]]
termination = "roulette"
q = [0.1, 0.5]
start_depth = [0, 2]
[[estimators]]
termination = "fixed"
depth = 3
nee = true
mis = ["none", "power"]
"""


def test_good_config_expands_grids():
    cfg = config.loads(GOOD, "good.toml")
    assert cfg.name == "good"
    assert len(cfg.scenes) == 2 and cfg.scenes[1].albedo == (0.6,)
    assert len(cfg.estimators) == 4 + 2
    roulette = [e.policy for e in cfg.estimators if e.policy.name == "roulette"]
    assert sorted((p.q, p.start_depth) for p in roulette) == [
        (0.1, 0), (0.1, 2), (0.5, 0), (0.5, 2)
    ]  # fmt: skip
    fixed = [e for e in cfg.estimators if e.policy.name == "fixed"]
    assert {e.estimator.mis for e in fixed} == {"none", "power"}
    assert all(e.policy.depth == 3 and e.estimator.nee for e in fixed)


def test_entries_build_and_round_trip_as_tables():
    """Every entry builds its walk and traced params, and its own table parses back
    to an equal entry (the settings are the whole configuration)."""
    cfg = config.loads(GOOD, "good.toml")
    for e in cfg.estimators:
        estimator, params = e.build()
        assert estimator.step is not None and params.termination.policy.name
        text = "[scene]\ntype = 'cap'\n[[estimators]]\n" + "".join(
            f"{k} = {config._toml_value(v)}\n" for k, v in e.to_table().items()
        )
        (again,) = config.loads(text, "t.toml").estimators
        assert again == e


def _replace(old, new):
    assert old in GOOD
    return GOOD.replace(old, new, 1)


@pytest.mark.parametrize(
    "text, key, words",
    [
        (GOOD + "\nbogus = 1\n", "bogus", "unknown key"),
        (_replace('type = "cap"', 'type = "cube"'), "scene.type", "must be one of"),
        (_replace("q = [0.1, 0.5]", "q = [0.1, 1.5]"), "estimators[0].q", "(0, 1)"),
        (_replace("q = [0.1, 0.5]", 'q = "half"'), "estimators[0].q", "number"),
        (_replace("q = [0.1, 0.5]", ""), "estimators[0].q", "missing"),
        (_replace("depth = 3", ""), "estimators[1].depth", "missing"),
        (_replace("depth = 3", "depth = -1"), "estimators[1].depth", ">= 0"),
        (_replace("depth = 3", "depth = 2.5"), "estimators[1].depth", "integer"),
        (_replace("albedo = [0.3, 0.6]", "albedo = [0.3, 1.0]"), "scene.albedo",
         "[0, 1)"),
        (_replace("area_fraction = 0.25", "area_fraction = 0"), "scene.area_fraction",
         "(0, 1]"),
        (_replace("samples = 1000", "samples = 0"), "samples", ">= 1"),
        (_replace("seed = 3", "seed = -3"), "seed", ">= 0"),
        (_replace("nee = true", 'nee = "yes"'), "estimators[1].nee", "true or false"),
        (_replace('nee = true\nmis = ["none", "power"]', 'nee = false\nmis = "power"'),
         "estimators[1].mis", "needs nee"),
        (_replace("start_depth = [0, 2]", "start_depth = 1\nmax_survival = 0.5"),
         "estimators[0].max_survival", "does not apply"),
        ("[scene]\ntype='furnace'\n", "estimators", "missing"),
        ("[[estimators]]\nq=0.1\n", "scene", "missing"),
        ("this is = = not toml", "", "invalid TOML"),
    ],
)  # fmt: skip
def test_bad_configs_name_the_key(text, key, words):
    with pytest.raises(ConfigError) as info:
        config.loads(text, "bad.toml")
    message = str(info.value)
    assert message.startswith("bad.toml: ")
    assert key in message and words in message
    assert "\n" not in message


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        config.load(tmp_path / "nope.toml")


def test_a_byte_order_mark_before_the_toml_is_skipped(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + GOOD.encode())
    assert config.load(path).estimators == config.loads(GOOD, "good.toml").estimators


def test_query_must_be_inside_the_sphere():
    text = GOOD + "\n[query]\norigin = [2.0, 0.0, 0.0]\n"
    with pytest.raises(ConfigError, match="query.origin"):
        config.loads(text, "q.toml")


def test_round_trip_through_toml():
    cfg = config.loads(GOOD, "good.toml")
    again = config.loads(config.to_toml(cfg.raw), "good.toml")
    assert again.estimators == cfg.estimators and again.scenes == cfg.scenes


def test_shipped_configs_are_valid_and_quickstart_is_embedded():
    root = Path(__file__).resolve().parents[2]
    for path in sorted((root / "configs").glob("*.toml")):
        studies.load(path)
    embedded = root / "mcrender" / "data" / "configs" / "quickstart.toml"
    shipped = root / "configs" / "quickstart.toml"
    assert embedded.read_text() == shipped.read_text()
