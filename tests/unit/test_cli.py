"""The command line: outputs of a run, and clean failures on bad input."""

import json
from pathlib import Path

import numpy as np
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
        (["--shadow-threshold", "-1"], "--shadow-threshold: must be >= 0"),
        (["--shadow-threshold", "1", "--shadow-floor", "0"], "--shadow-floor: must"),
        (["--shadow-floor", "0.5"], "--shadow-floor needs --shadow-threshold"),
        (["--q", "0.5"], "--q does not apply to --estimator path --termination"),
        (["--termination", "fixed"], "--depth: missing"),
        (["--termination", "roulette", "--q", "1.5"], "--q: must lie in (0, 1)"),
        (["--start-depth", "2.5"], "--start-depth: must be an integer"),
        (["--mis", "power", "--no-nee"], "--mis: needs nee = true"),
        (["--shadow-threshold", "1", "--no-nee"], "needs --nee"),
    ],
)
def test_render_plugin_flag_errors_exit_2(tmp_path, capsys, extra, words):
    out = tmp_path / "image.exr"
    argv = ["render", "cornell-box", "--spp", "1", "-o", str(out), "-q", *extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1
    assert not out.exists()


# --- render: scene discovery, --camera and bad scene input ---------------------------

MTL = "newmtl white\nKd 0.5 0.5 0.5\nnewmtl lamp\nKd 0.5 0.5 0.5\nKe 4 4 4\n"
# A floor and, facing it, a lamp.
OBJ = """mtllib lights.mtl
usemtl white
v -1 0 -1
v 1 0 -1
v 1 0 1
v -1 0 1
f 1 4 3 2
usemtl lamp
v -0.5 1 -0.5
v 0.5 1 -0.5
v 0.5 1 0.5
v -0.5 1 0.5
f 5 6 7 8
"""
CAMERA = {
    "origin": [0, 0.5, 3],
    "target": [0, 0.5, 0],
    "up": [0, 1, 0],
    "fov_y_deg": 40,
    "resolution_wh": [4, 3],
}


def _scene_folder(tmp_path, camera=True):
    folder = tmp_path / "scene"
    folder.mkdir()
    (folder / "lights.mtl").write_text(MTL)
    (folder / "multi_light.obj").write_text(OBJ)
    if camera:
        (folder / "camera.json").write_text(json.dumps(CAMERA))
    return folder


def _render_fails(argv, out, capsys, *words):
    """exit 2, one line on stderr holding ``words``, no traceback, nothing written."""
    assert cli.main(["render", *argv, "--spp", "1", "-o", str(out), "-q"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mcrender: error: ")
    assert "Traceback" not in captured.err + captured.out
    for word in words:
        assert word in err
    assert not out.exists() and not out.with_suffix(".png").exists()


def test_render_finds_the_mesh_and_camera_of_a_folder_or_beside_a_file(
    tmp_path, capsys
):
    folder = _scene_folder(tmp_path)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**CAMERA, "resolution_wh": [2, 2]}))
    for i, (scene, extra, size) in enumerate(
        [
            (folder, [], "4x3"),
            (folder / "multi_light.obj", [], "4x3"),
            (folder, ["--camera", str(other)], "2x2"),
        ]
    ):
        out = tmp_path / f"image{i}.exr"
        argv = ["render", str(scene), "--spp", "2", "-o", str(out), "-q", *extra]
        assert cli.main(argv) == 0
        assert out.exists() and f"{size}, 2 spp" in capsys.readouterr().out


def test_render_gltf_with_a_buffer_outside_its_folder_exits_2(tmp_path, capsys):
    (tmp_path / "secret.bin").write_bytes(b"\0" * 36)
    folder = tmp_path / "scene"
    folder.mkdir()
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"uri": "../secret.bin", "byteLength": 36}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": [{"mesh": 0}],
    }
    scene = folder / "that.gltf"
    scene.write_text(json.dumps(doc))
    (folder / "camera.json").write_text(json.dumps(CAMERA))
    for uri in ("../secret.bin", "/etc/passwd"):
        doc["buffers"][0]["uri"] = uri
        scene.write_text(json.dumps(doc))
        _render_fails([str(scene)], tmp_path / "x.exr", capsys, str(scene), repr(uri))


@pytest.mark.parametrize(
    "case, words",
    [
        ("no camera", ["has no camera", "--camera FILE"]),
        ("missing --camera", ["nope.json: camera file not found"]),
        ("broken --camera", ["bad.json: invalid JSON"]),
        ("huge resolution", ["resolution 100000x100000", "GiB"]),
        ("zero resolution", ["resolution_wh[0] (width) must be a positive integer"]),
        ("NaN fov", ["fov_y_deg must lie in (0, 180)"]),
        ("--width too large", ["resolution 90000x90000", "GiB"]),
        ("several meshes", ["2 mesh files (a.obj, multi_light.obj)"]),
        ("empty mesh", ["multi_light.obj: no triangles"]),
        ("NaN vertex", ["multi_light.obj: line 4: NaN or infinite"]),
        ("no emitter", ["next-event estimation needs an emitter"]),
    ],
)
def test_render_bad_scene_input_exits_2(tmp_path, capsys, case, words):
    folder = _scene_folder(tmp_path, camera=case != "no camera")
    argv = [str(folder)]
    camera = folder / "camera.json"
    if case == "missing --camera":
        argv += ["--camera", str(tmp_path / "nope.json")]
    elif case == "broken --camera":
        (tmp_path / "bad.json").write_text("{")
        argv += ["--camera", str(tmp_path / "bad.json")]
    elif case == "huge resolution":
        camera.write_text(json.dumps({**CAMERA, "resolution_wh": [100000, 100000]}))
    elif case == "zero resolution":
        camera.write_text(json.dumps({**CAMERA, "resolution_wh": [0, 3]}))
    elif case == "NaN fov":
        camera.write_text(json.dumps({**CAMERA, "fov_y_deg": float("nan")}))
    elif case == "--width too large":
        argv += ["--width", "90000", "--height", "90000"]
    elif case == "several meshes":
        (folder / "a.obj").write_text(OBJ)
    elif case == "empty mesh":
        (folder / "multi_light.obj").write_text("")
    elif case == "NaN vertex":
        nan = OBJ.replace("v 1 0 -1", "v 1 nan -1")
        (folder / "multi_light.obj").write_text(nan)
    elif case == "no emitter":
        dark = OBJ.replace("usemtl lamp", "usemtl white")
        (folder / "multi_light.obj").write_text(dark)
    _render_fails(argv, tmp_path / "image.exr", capsys, *words)


def test_the_persistent_compilation_cache_serves_a_second_run(tmp_path) -> None:
    """A second render in a fresh process loads every program from the cache (no new
    entry) and writes the same pixels; MCRENDER_CACHE_DIR="" turns it off."""
    import os
    import subprocess
    import sys

    from mcrender.io import exr

    cache = tmp_path / "cache"
    env = {**os.environ, "MCRENDER_CACHE_DIR": str(cache)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)

    def render(name: str, environ) -> Path:
        out = tmp_path / f"{name}.exr"
        done = subprocess.run(
            [sys.executable, "-m", "mcrender.cli", "render", "cornell-box", "--spp",
             "2", "--width", "8", "--height", "8", "-o", str(out), "-q"],
            env=environ, capture_output=True, text=True, timeout=600, check=False,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-1000:]
        return out

    first = render("first", env)
    entries = sorted(p.name for p in cache.iterdir())
    traced = sorted(p.name for p in (cache / "programs").iterdir())
    assert entries and traced, "the first run stored its programs"
    second = render("second", env)
    assert sorted(p.name for p in cache.iterdir()) == entries  # all hits
    assert sorted(p.name for p in (cache / "programs").iterdir()) == traced
    a, b = exr.read_exr(first), exr.read_exr(second)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.variance, b.variance)
    # off: a new cache folder is never made, and the programs lowered directly
    # compute the same bits
    c = exr.read_exr(render("third", {**env, "MCRENDER_CACHE_DIR": ""}))
    assert sorted(p.name for p in cache.iterdir()) == entries
    assert np.array_equal(a.rgb, c.rgb) and np.array_equal(a.variance, c.variance)


def test_a_warning_of_the_program_is_one_line(tmp_path) -> None:
    """``mcrender`` prints a warning as ``mcrender: warning: ...`` on one line, not
    Python's file, line number and source line: a scene with a degenerate triangle
    (dropped, a warning) and no camera (refused, exit 2), before any compile."""
    import subprocess
    import sys

    (tmp_path / "scene.mtl").write_text("newmtl white\nKd 0.5 0.5 0.5\n")
    (tmp_path / "scene.obj").write_text(
        "mtllib scene.mtl\nusemtl white\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\n"
        "f 1 2 3\nf 1 2 4\n"
    )
    done = subprocess.run(
        [sys.executable, "-m", "mcrender.cli", "render", str(tmp_path / "scene.obj"),
         "--spp", "1", "-o", str(tmp_path / "image.exr")],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 2, done.stderr
    assert lines[0].startswith("mcrender: warning: ") and "degenerate" in lines[0]
    assert lines[1].startswith("mcrender: error: ") and "camera" in lines[1]
    assert not (tmp_path / "image.exr").exists()
