"""The command line: outputs of a run, and clean failures on bad input."""

import json

import pytest

from mcrender import cli
from mcrender.io import results

SMALL = """
name = "small"
seed = 5
samples = 3000
record_depth = 4
[scene]
type = "furnace"
albedo = 0.5
[[estimators]]
termination = "fixed"
depth = [0, 2]
[[estimators]]
termination = "roulette"
q = 0.4
"""


def test_run_writes_every_file(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "mean ± stderr" in printed and "biased as predicted" in printed
    for name in ("config.toml", "results.json", "results.csv", "mean_ci.png"):
        assert (out / name).stat().st_size > 0
    data = results.read_json(out / "results.json")
    assert data["metadata"]["seed"] == 5 and len(data["results"]) == 3
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    for column in (
        "estimator",
        "termination",
        "q",
        "depth",
        "n",
        "mean",
        "stderr",
        "variance",
        "variance_stderr",
        "reference",
        "bias",
        "p_value",
        "rays_per_sample",
        "seconds_per_sample",
        "efficiency",
    ):
        assert column in header
    fixed0 = data["results"][0]
    # FixedDepth(0) in the furnace scores L_0 = 1 only; the exact L is 1/(1-0.5) = 2.
    assert fixed0["mean"] == pytest.approx(1.0, abs=1e-6)
    assert fixed0["expected_bias"] == pytest.approx(-1.0, abs=1e-6)


def test_overrides_are_recorded(tmp_path):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "out"
    assert (
        cli.main(
            ["run", str(cfg), "-o", str(out), "-q", "--samples", "500", "--seed", "9"]
        )
        == 0
    )
    data = json.loads((out / "results.json").read_text())
    assert data["metadata"]["seed"] == 9 and data["results"][0]["n"] == 500
    assert "samples = 500" in (out / "config.toml").read_text()


@pytest.mark.parametrize(
    "text, words",
    [
        (SMALL.replace("q = 0.4", "q = 1.4"), "estimators[1].q"),
        (SMALL + "\nsurprise = true\n", "surprise"),
        (SMALL.replace("albedo = 0.5", "albedo = -0.5"), "scene.albedo"),
    ],
)
def test_bad_config_exits_2_with_one_line_and_writes_nothing(
    tmp_path, capsys, text, words
):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(cfg) in err and words in err
    assert "Traceback" not in err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [cfg]


def test_missing_config_file(tmp_path, capsys):
    assert cli.main(["run", str(tmp_path / "none.toml"), "-q"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_bad_command_line_values_exit_2(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "--samples", "0"])
    assert info.value.code == 2
    assert "--samples" in capsys.readouterr().err


def test_failed_run_keeps_previous_results(tmp_path):
    out = tmp_path / "out"
    with results.atomic_directory(out) as tmp:  # a previous output (with its marker)
        (tmp / "results.csv").write_text("old")
    with pytest.raises(RuntimeError):
        with results.atomic_directory(out) as tmp:
            (tmp / "results.csv").write_text("half")
            raise RuntimeError("boom")
    assert (out / "results.csv").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_embedded_quickstart_is_listed():
    assert "quickstart" in cli.embedded_configs()


def test_test_command_reports_alpha_n_and_detectable_bias(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    assert cli.main(["test", str(cfg), "-q"]) == 0
    out = capsys.readouterr().out
    lines = [x for x in out.splitlines() if x.startswith(("PASS", "FAIL"))]
    assert len(lines) == 3 and all("n = 3000" in x for x in lines)
    assert all("detectable |bias| >=" in x for x in lines)
    # one Sidak split over the config's 3 rows: 1 - (1 - 1e-4)^(1/3)
    assert "alpha = 0.0001 (Sidak split, 3.33e-05 per test)" in out


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--shadow-threshold", "-1"], "--shadow-threshold must be a number >= 0"),
        (["--shadow-threshold", "1", "--shadow-floor", "0"], "--shadow-floor must"),
        (["--shadow-threshold", "1", "--no-nee"], "needs --nee"),
    ],
)
def test_render_shadow_roulette_errors_exit_2(tmp_path, capsys, extra, words):
    out = tmp_path / "image.exr"
    argv = ["render", "cornell-box", "--spp", "1", "-o", str(out), "-q", *extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1
    assert not out.exists()
