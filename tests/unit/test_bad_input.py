"""The bad-input corpus: hostile configs, flags, output paths and images.

Every case must give exit status 2, exactly one line on stderr naming the culprit, no
traceback, and leave the file tree exactly as it was: nothing written, nothing
deleted, nothing moved (checked on a snapshot of every path, its kind and its bytes).
Cases are data (``CASES`` below): add one as a (name, argv builder, culprit) entry.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from mcrender import cli, limits
from mcrender.io import atomic, exr, images, results

FURNACE = """
name = "{name}"
seed = 1
samples = 200
record_depth = 2
[scene]
type = "furnace"
albedo = 0.5
[[estimators]]
termination = "roulette"
q = 0.5
"""


def _snapshot(root: Path) -> dict:
    """Every path below ``root``: its kind and, for files, its bytes."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_dir():
                out[rel] = ("dir", None)
            else:
                out[rel] = ("file", p.read_bytes())
    return out


def _main(argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except SystemExit as exit_:  # argparse
        return exit_.code


def assert_refused(argv, culprit: str, root: Path, capsys) -> str:
    """Run the CLI; check exit 2, one stderr line naming ``culprit``, no change."""
    capsys.readouterr()
    before = _snapshot(root)
    code = _main([str(a) for a in argv])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2, (code, captured.err, captured.out[-2000:])
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    assert culprit in lines[0], (culprit, lines[0])
    # the message names its file and key once ("X: name: X: name: ..." before)
    head = lines[0].removeprefix("mcrender: error: ").split(": ")[0]
    assert lines[0].count(head + ": ") <= 1, lines[0]
    assert _snapshot(root) == before, "the file tree changed"
    return lines[0]


def _config(root: Path, text: str, name: str = "bad.toml") -> Path:
    path = root / name
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    return path


def _furnace(name="x", extra=""):
    return FURNACE.format(name=name) + extra


# --- mcrender run: names, outputs, values ----------------------------------------

#: config texts whose top-level keys are refused, and the key to name
RUN_CONFIGS = {
    "name absolute path": (_furnace().replace('"x"', '"/tmp"'), "name"),
    "name parent path": (_furnace("../../x"), "name"),
    "name empty": (_furnace(""), "name"),
    "name dot": (_furnace("."), "name"),
    "name dotdot": (_furnace(".."), "name"),
    "name with slash": (_furnace("a/b"), "name"),
    "name with backslash": (_furnace().replace('"x"', '"a\\\\b"'), "name"),
    "name hidden": (_furnace(".hidden"), "name"),
    "name option-like": (_furnace("-rf"), "name"),
    "name too long": (_furnace("a" * 101), "name"),
    "name control": (_furnace().replace('"x"', '"a\\u0007b"'), "name"),
    "name newline": (_furnace().replace('"x"', '"a\\nb"'), "name"),
    "name space": (_furnace("a b"), "name"),
    "name unicode": (_furnace("résultats"), "name"),
    "name not a string": (_furnace().replace('"x"', "5"), "name"),
    "samples too many": (_furnace().replace("200", str(2**53 + 1)), "samples"),
    "samples zero": (_furnace().replace("200", "0"), "samples"),
    "samples float": (_furnace().replace("200", "1e10"), "samples"),
    "samples string": (_furnace().replace("200", '"200"'), "samples"),
    "samples bool": (_furnace().replace("200", "true"), "samples"),
    "seed negative": (_furnace().replace("seed = 1", "seed = -1"), "seed"),
    "seed too large": (_furnace().replace("seed = 1", f"seed = {2**32}"), "seed"),
    "seed float": (_furnace().replace("seed = 1", "seed = nan"), "seed"),
    "alpha nan": (_furnace() + "alpha = nan\n", "alpha"),
    "invalid toml": ("name = ", "invalid TOML"),
    "nested too deeply": ("a = " + "[" * 50_000 + "]" * 50_000, "nested too deeply"),
    "NUL byte": ("name = 'x'\x00", "invalid TOML"),
    "unknown key": (_furnace() + "rm = true\n", "rm"),
    "albedo inf": (_furnace().replace("albedo = 0.5", "albedo = inf"), "albedo"),
    "name of another type": (_furnace().replace('name = "x"', "name = 3"), "name"),
    "setting beyond float32": (
        'seed = 1\nsamples = 4\n[scene]\ntype = "cap"\n[[estimators]]\nnee = true\n'
        'shadow_roulette = true\nshadow_threshold = 1e308\n',
        "estimators[0].shadow_threshold",
    ),
    "radius whose square overflows": (
        _furnace().replace("albedo = 0.5", "albedo = 0.5\nradius = 1e308"), "radius"
    ),
    "mesh height with too many pixels": (
        'seed = 1\nsamples = 4\n[scene]\ntype = "mesh"\npath = "cornell-box"\n'
        "width = 24\nheight = 9223372036854775807\n[[estimators]]\nnee = true\n"
        'termination = "fixed"\ndepth = 2\n',
        "scene.width/scene.height: ",
    ),
    "mesh path too long for the file system": (
        'seed = 1\nsamples = 4\n[scene]\ntype = "mesh"\npath = "' + "x" * 300
        + '.obj"\n[[estimators]]\nnee = true\n',
        "scene.path",
    ),
}


_MCMC = (Path(__file__).parents[2] / "configs" / "mcmc-vs-independent.toml").read_text(
    encoding="utf-8"
)
#: the MCMC study's counts: 32-bit step indices, and chains kept in memory
MCMC_CONFIGS = {
    "ensemble steps beyond 32 bits": (
        "steps = 20000", "steps = 9223372036854775807", "ensemble.steps: must be at"
    ),
    "chain steps beyond 32 bits": (
        "steps = 40000", "steps = 9223372036854775807", "mcmc.steps: must be at"
    ),
    "chain traces beyond memory": (
        "steps = 40000", "steps = 2000000000", "mcmc.steps: 64 chains of"
    ),
    "ensemble chain beyond memory": (
        "walkers = 32", "walkers = 2000000000", "ensemble.steps: 2000000000 walkers"
    ),
}


@pytest.mark.parametrize("case", list(MCMC_CONFIGS))
def test_mcmc_study_refuses_counts_it_cannot_hold(tmp_path, capsys, case, monkeypatch):
    old, new, culprit = MCMC_CONFIGS[case]
    assert old in _MCMC
    monkeypatch.chdir(tmp_path)
    cfg = _config(tmp_path, _MCMC.replace(old, new, 1))
    assert_refused(["run", cfg, "-q"], culprit, tmp_path, capsys)


@pytest.mark.parametrize("case", list(RUN_CONFIGS))
def test_run_refuses_bad_config(tmp_path, capsys, case, monkeypatch):
    text, culprit = RUN_CONFIGS[case]
    monkeypatch.chdir(tmp_path)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "data.txt").write_text("precious")
    cfg = _config(tmp_path, text)
    assert_refused(["run", cfg, "-q"], culprit, tmp_path, capsys)


@pytest.mark.parametrize("command", [
    ["run", "--samples", str(limits.MAX_SAMPLES)],
    ["render", "cornell-box", "--spp", str(limits.MAX_SAMPLES), "--width", "4",
     "--height", "4"],
])  # fmt: skip
def test_sample_count_whose_plan_cannot_fit_is_refused(tmp_path, capsys, monkeypatch,
                                                       command):
    """--samples 2**53 (a valid count) planned 2**33 chunks: memory grew for ever (a
    hang), after an OverflowError for any count >= 2**32 had been fixed."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(limits, "available_memory", lambda: 8 * 2**30)
    out = ["-o", tmp_path / "out"] if command[0] == "run" else ["--output",
                                                                tmp_path / "x.exr"]
    assert_refused([*command, *out, "-q"], "samples", tmp_path, capsys)


def test_name_that_is_a_folder_is_never_deleted(tmp_path, capsys, monkeypatch):
    """The reported data loss: name = "/some/dir" replaced that folder, exit 0."""
    victim = tmp_path / "some" / "dir"
    victim.mkdir(parents=True)
    (victim / "thesis.tex").write_text("precious")
    work = tmp_path / "work" / "deep"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    for name in (str(victim), "../../some", "", "."):
        cfg = _config(tmp_path, _furnace(name))
        assert_refused(["run", cfg, "-q"], "name", tmp_path, capsys)
    assert (victim / "thesis.tex").read_text() == "precious"


def _out_cases(root: Path) -> dict:
    """--out values that must be refused, each set up below ``root``."""
    cases = {}
    a_file = root / "notes.txt"
    a_file.write_text("precious")
    cases["existing file"] = (a_file, "not a folder")
    user = root / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("precious")
    cases["folder of someone else's files"] = (user, "no previous mcrender output")
    forged = root / "forged"
    forged.mkdir()
    (forged / atomic.MARKER).write_text("{not json")
    (forged / "keep.txt").write_text("precious")
    cases["folder with a corrupt marker"] = (forged, "no previous mcrender output")
    fake = root / "fake"
    fake.mkdir()
    (fake / atomic.MARKER).mkdir()
    (fake / "keep.txt").write_text("precious")
    cases["marker is a folder"] = (fake, "no previous mcrender output")
    link = root / "link"
    link.symlink_to(user)
    cases["symbolic link"] = (link, "symbolic link")
    cases["below a file"] = (a_file / "sub", "is not a folder")
    cases["root"] = (Path("/"), "root")
    cases["name too long"] = (root / ("x" * 300), "cannot be used")
    return cases


OUT_CASES = [
    "existing file",
    "folder of someone else's files",
    "folder with a corrupt marker",
    "marker is a folder",
    "symbolic link",
    "below a file",
    "root",
    "name too long",
]


@pytest.mark.parametrize("case", OUT_CASES)
@pytest.mark.parametrize("command", ["run", "calibrate", "compare"])
def test_output_folder_refused_before_any_work(tmp_path, capsys, case, command):
    out, culprit = _out_cases(tmp_path)[case]
    cfg = _config(tmp_path, _furnace())
    if command == "compare":
        img = tmp_path / "a.exr"
        exr.write_exr(img, np.ones((4, 4, 3)), stderr=np.full((4, 4, 3), 0.1))
        argv = ["compare", img, img, "--out", out]
    elif command == "calibrate":
        argv = ["calibrate", cfg, "-R", "2", "--samples", "10", "--out", out, "-q"]
    else:
        argv = ["run", cfg, "--out", out, "-q"]
    assert_refused(argv, culprit, tmp_path, capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_unwritable_output_refused(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        cfg = _config(tmp_path, _furnace())
        assert_refused(["run", cfg, "--out", locked / "x", "-q"], "permission",
                       tmp_path, capsys)  # fmt: skip
    finally:
        locked.chmod(0o700)


FLAG_CASES = {
    "samples zero": (["--samples", "0"], "--samples"),
    "samples text": (["--samples", "many"], "--samples"),
    "samples beyond 2**53": (["--samples", str(2**53 + 1)], "--samples"),
    "seed negative": (["--seed", "-1"], "--seed"),
    "seed too large": (["--seed", str(2**32)], "--seed"),
    # each worker is a Python process with JAX: 100000 of them would swamp the host
    "processes beyond the bound": (
        ["--processes", str(cli.MAX_LOCAL_PROCESSES + 1)],
        "--processes",
    ),
    "processes zero": (["--processes", "0"], "--processes"),
    "coordinator without a port": (
        ["--coordinator", "bogus", "--num-processes", "2", "--process-id", "0"],
        "--coordinator",
    ),
    "coordinator port out of range": (
        ["--coordinator", "h:99999", "--num-processes", "2", "--process-id", "0"],
        "--coordinator",
    ),
    "coordinator port not a number": (
        ["--coordinator", "h:\u00b2", "--num-processes", "2", "--process-id", "0"],
        "--coordinator",
    ),
}


@pytest.mark.parametrize("case", list(FLAG_CASES))
def test_run_refuses_bad_flags(tmp_path, capsys, case):
    flags, culprit = FLAG_CASES[case]
    cfg = _config(tmp_path, _furnace())
    assert_refused(["run", cfg, "-q", *flags], culprit, tmp_path, capsys)


def test_config_that_is_not_a_file(tmp_path, capsys):
    (tmp_path / "dir.toml").mkdir()
    assert_refused(["run", tmp_path / "dir.toml", "-q"], "not a regular file",
                   tmp_path, capsys)  # fmt: skip
    _config(tmp_path, "\udcff", "latin.toml")
    assert_refused(["run", tmp_path / "latin.toml", "-q"], "latin.toml", tmp_path,
                   capsys)  # fmt: skip


def test_image_too_large_for_memory_refused_before_work(tmp_path, capsys):
    text = """
samples = 4
[scene]
type = "mesh"
path = "cornell-box"
width = 100000
height = 100000
[[estimators]]
nee = true
termination = "throughput"
"""
    cfg = _config(tmp_path, text)
    line = assert_refused(["run", cfg, "-q"], "GiB", tmp_path, capsys)
    assert "scene" in line


DEPTH_CONFIGS = {
    "fixed depth 2**30": ("fixed", "depth = 1073741824"),
    "fixed depth 10^9": ("fixed", "depth = 1000000000"),
    "roulette start depth 2**31": ("roulette", "q = 0.5\nstart_depth = 2147483648"),
}


@pytest.mark.parametrize("case", list(DEPTH_CONFIGS))
def test_config_depth_beyond_the_documented_maximum(tmp_path, capsys, case,
                                                  monkeypatch):  # fmt: skip
    from mcrender import runner

    def no_work(*args, **kwargs):  # a depth of 10^9 in the furnace never ends
        raise RuntimeError("the run started: the depth was not refused up front")

    monkeypatch.setattr(runner, "run_experiment", no_work)
    termination, keys = DEPTH_CONFIGS[case]
    text = FURNACE.format(name="x").replace(
        'termination = "roulette"\nq = 0.5', f'termination = "{termination}"\n{keys}'
    )
    cfg = _config(tmp_path, text)
    assert_refused(["run", cfg, "-q"], "depth", tmp_path, capsys)


# --- mcrender render --------------------------------------------------------------

RENDER_CASES = {
    "depth 2**31": (["--termination", "fixed", "--depth", "2147483648"], "--depth"),
    "depth beyond MAX_DEPTH": (
        ["--termination", "fixed", "--depth", str(limits.MAX_DEPTH + 1)],
        str(limits.MAX_DEPTH),
    ),
    "start depth 2**31": (["--start-depth", "2147483648"], "--start-depth"),
    "depth negative": (["--termination", "fixed", "--depth", "-1"], "--depth"),
    "exposure nan": (["--exposure", "nan"], "--exposure"),
    "exposure inf": (["--exposure", "inf"], "--exposure"),
    "exposure -inf": (["--exposure", "-inf"], "--exposure"),
    "exposure huge": (["--exposure", "1e6"], "--exposure"),
    "spp zero": (["--spp", "0"], "--spp"),
    "spp beyond 2**53": (["--spp", str(2**53 + 1)], "--spp"),
    "resolution too large": (["--width", "100000", "--height", "100000"], "GiB"),
    "width zero": (["--width", "0"], "--width"),
    "seed negative": (["--seed", "-1"], "--seed"),
    "mis without nee": (["--mis", "power", "--no-nee"], "--mis"),
    "output not exr": (["-o", "{root}/image.png"], "--output"),
    "output is a folder": (["-o", "{root}/folder.exr"], "not a regular file"),
    "output below a file": (["-o", "{root}/notes.txt/image.exr"], "is not a folder"),
    "preview is a folder": (["-o", "{root}/pv.exr"], "preview"),
    "missing scene": (["--scene-placeholder", "{root}/nothing.obj"], "nothing.obj"),
    # a name past the file system's 255 bytes: stat() itself fails (ENAMETOOLONG)
    "output name too long": (["-o", "{root}/" + "x" * 300 + ".exr"], "cannot be used"),
    "output folder name too long": (
        ["-o", "{root}/" + "x" * 300 + "/image.exr"],
        "cannot be used",
    ),
    "scene name too long": (
        ["--scene-placeholder", "{root}/" + "x" * 300 + ".obj"],
        "cannot be read",
    ),
}


@pytest.mark.parametrize("case", list(RENDER_CASES))
def test_render_refuses_bad_input_before_any_work(tmp_path, capsys, case, monkeypatch):
    flags, culprit = RENDER_CASES[case]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder.exr").mkdir()
    (tmp_path / "pv.png").mkdir()
    (tmp_path / "notes.txt").write_text("precious")
    flags = [f.format(root=tmp_path) for f in flags]
    scene = "cornell-box"
    if flags[0] == "--scene-placeholder":
        scene, flags = flags[1], []
    argv = ["render", scene, "-q", *flags]
    if "--spp" not in flags:
        argv += ["--spp", "4"]
    assert_refused(argv, culprit, tmp_path, capsys)


# --- mcrender compare -------------------------------------------------------------

H, W = 6, 5


def _image(rgb=None, stderr=0.1):
    rgb = np.full((H, W, 3), 0.5) if rgb is None else rgb
    return rgb, (None if stderr is None else np.full((H, W, 3), stderr))


def _raw_exr(path: Path, rgb, stderr) -> None:
    """An EXR holding any float32 values (NaN, negative stderr) by the raw API."""
    import OpenEXR

    channels = {c: np.ascontiguousarray(rgb[..., i], np.float32)
                for i, c in enumerate("RGB")}  # fmt: skip
    if stderr is not None:
        for i, c in enumerate("RGB"):
            channels[f"stderr.{c}"] = np.ascontiguousarray(stderr[..., i], np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, channels).write(str(path))


def _with(value, where=(2, 3, 1)):
    rgb, se = _image()
    rgb[where] = value
    return rgb, se


def _se(value, where=(1, 1, 0)):
    rgb, se = _image()
    se[where] = value
    return rgb, se


COMPARE_IMAGES = {
    "nan pixel": (_with(np.nan), "non-finite"),
    "inf pixel": (_with(np.inf), "non-finite"),
    "negative stderr": (_se(-0.1), "negative or non-finite"),
    "nan stderr": (_se(np.nan), "negative or non-finite"),
    "inf stderr": (_se(np.inf), "negative or non-finite"),
    "no stderr channels": (_image(stderr=None), "no stderr"),
}


@pytest.mark.parametrize("case", list(COMPARE_IMAGES))
@pytest.mark.parametrize("side", ["image", "reference"])
def test_compare_refuses_bad_images(tmp_path, capsys, case, side):
    (rgb, se), culprit = COMPARE_IMAGES[case]
    if side == "reference" and culprit == "no stderr":
        pytest.skip("a reference without error bars is an exact reference")
    bad, good = tmp_path / "bad.exr", tmp_path / "good.exr"
    _raw_exr(bad, rgb, se)
    _raw_exr(good, *_image())
    pair = [bad, good] if side == "image" else [good, bad]
    line = assert_refused(["compare", *pair, "-o", tmp_path / "cmp"], culprit,
                          tmp_path, capsys)  # fmt: skip
    assert "bad.exr" in line


def _compare_files(root: Path) -> dict:
    good = root / "good.exr"
    _raw_exr(good, *_image())
    small = root / "small.exr"
    _raw_exr(small, np.ones((H - 1, W, 3)), np.ones((H - 1, W, 3)))
    text = root / "text.exr"
    text.write_text("not an image")
    empty = root / "empty.exr"
    empty.write_bytes(b"")
    truncated = root / "truncated.exr"
    truncated.write_bytes(good.read_bytes()[:40])
    (root / "folder.exr").mkdir()
    data = good.read_bytes()
    (root / "cut.exr").write_bytes(data[: len(data) * 9 // 10])  # in the pixels
    flipped = bytearray(data)
    flipped[len(data) * 9 // 10] ^= 0xFF
    (root / "flipped.exr").write_bytes(bytes(flipped))
    deep = root / "deep.exr"
    exr.write_exr(deep, np.ones((4, 4, 3)), stderr=np.full((4, 4, 3), 0.1))
    header = OpenEXR.File(str(deep)).header()
    nested = "[" * 100_000 + "]" * 100_000
    header["mcrender"] = '{"schema": 1, "attributes": ' + nested + "}"
    deep_rgb = {c: np.ones((4, 4), np.float32) for c in
                ("R", "G", "B", "stderr.R", "stderr.G", "stderr.B")}  # fmt: skip
    OpenEXR.File(header, deep_rgb).write(str(deep))
    return {
        "truncated in the pixel data": ([root / "cut.exr", good],
                                        "cut.exr: corrupt or"),  # fmt: skip
        "corrupt pixel data": ([root / "flipped.exr", good], "flipped.exr: corrupt or"),
        "attribute nested too deeply": ([deep, good], "deep.exr: malformed"),
        "mismatched sizes": ([good, small], "small.exr"),
        "not an EXR": ([good, text], "text.exr"),
        "empty file": ([empty, good], "empty.exr"),
        "truncated": ([truncated, good], "truncated.exr"),
        "missing file": ([good, root / "none.exr"], "none.exr"),
        "a folder": ([root / "folder.exr", good], "folder.exr"),
        "alpha nan": ([good, good, "--alpha", "nan"], "--alpha"),
        "alpha zero": ([good, good, "--alpha", "0"], "--alpha"),
        "block zero": ([good, good, "--block", "0"], "--block"),
        "block larger than the image": ([good, good, "--block", "99"], "block"),
        "name too long": ([good, root / ("x" * 300 + ".exr")], "cannot be read"),
    }


COMPARE_FILES = ["truncated in the pixel data", "corrupt pixel data",
                 "attribute nested too deeply",
                 "mismatched sizes", "not an EXR", "empty file", "truncated",
                 "missing file", "a folder", "alpha nan", "alpha zero", "block zero",
                 "block larger than the image", "name too long"]  # fmt: skip


@pytest.mark.parametrize("case", COMPARE_FILES)
def test_compare_refuses_bad_files(tmp_path, capsys, case):
    args, culprit = _compare_files(tmp_path)[case]
    assert_refused(["compare", *args, "-o", tmp_path / "cmp"], culprit, tmp_path,
                   capsys)  # fmt: skip


def test_a_corrupt_chunk_is_one_line_on_the_terminal(tmp_path, capfd):
    """The OpenEXR library printed its own line for a corrupt chunk on file
    descriptor 2, before mcrender's "no RGB channels (R, G, B); channels: []"."""
    _compare_files(tmp_path)
    capfd.readouterr()
    code = _main(["compare", str(tmp_path / "cut.exr"), str(tmp_path / "good.exr"),
                  "-o", str(tmp_path / "cmp")])  # fmt: skip
    err = capfd.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("mcrender: error: "), err
    assert "corrupt or truncated pixel data" in err


def test_an_error_of_the_file_system_is_one_line(tmp_path, capsys, monkeypatch):
    # what no check foresees (a disk that fails a read, ...): exit 1, one line
    # naming the file, no traceback, nothing written
    img = tmp_path / "a.exr"
    exr.write_exr(img, np.ones((4, 4, 3)), stderr=np.full((4, 4, 3), 0.1))

    def failing(path, *args, **kwargs):
        raise OSError(errno.EIO, "Input/output error", str(path))

    monkeypatch.setattr(exr, "read_exr", failing)
    before = _snapshot(tmp_path)
    code = _main(["compare", str(img), str(img), "-o", str(tmp_path / "cmp")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(lines) == 1, lines
    assert "a.exr: Input/output error" in lines[0] and "Traceback" not in lines[0]
    assert _snapshot(tmp_path) == before


# --- replacing outputs, stale temporaries, signals ---------------------------------


def test_previous_output_is_replaced_and_marked(tmp_path, capsys):
    cfg = _config(tmp_path, _furnace())
    out = tmp_path / "out"
    for _ in range(2):
        assert cli.main(["run", str(cfg), "--out", str(out), "-q"]) == 0
        assert atomic.is_output_dir(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml", "out"]


def test_empty_folder_may_be_replaced(tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    with results.atomic_directory(out) as tmp:
        (tmp / "a.txt").write_text("a")
    assert (out / "a.txt").read_text() == "a" and atomic.is_output_dir(out)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_temporaries_of_dead_processes_are_cleaned(tmp_path):
    out = tmp_path / "out"
    dead = _dead_pid()
    stale = tmp_path / atomic._temp_name(out, atomic._TMP, dead)
    stale.mkdir()
    atomic._write_marker(stale, "run")
    (stale / "half.csv").write_text("half")
    stale_file = tmp_path / (atomic._temp_name(out, atomic._TMP, dead) + ".tmp")
    stale_file.write_text("half")
    alive = tmp_path / atomic._temp_name(out, atomic._TMP, os.getppid())
    alive.mkdir()  # a live process's: kept
    foreign = tmp_path / f".out.{dead}.abcdefgh"  # not mcrender's form: kept
    foreign.mkdir()
    unmarked = tmp_path / atomic._temp_name(out, atomic._TMP, dead)
    unmarked.mkdir()
    (unmarked / "not ours").write_text("x")  # no marker: not provably ours, kept
    with results.atomic_directory(out) as tmp:
        (tmp / "a").write_text("a")
    assert not stale.exists() and not stale_file.exists()
    assert alive.exists() and foreign.exists() and unmarked.exists()


def test_previous_output_hidden_by_a_kill_mid_swap_is_restored(tmp_path):
    out = tmp_path / "out"
    with results.atomic_directory(out) as tmp:
        (tmp / "results.csv").write_text("previous")
    hidden = tmp_path / atomic._temp_name(out, atomic._OLD, _dead_pid())
    os.replace(out, hidden)  # as if killed between the two renames of the swap
    atomic.clean_stale(tmp_path)
    assert (out / "results.csv").read_text() == "previous" and not hidden.exists()


SLOW_RUN = """
import sys, time
from mcrender import cli
from mcrender.io import results
def slow(*a, **k):
    sys.stdout.write("writing\\n"); sys.stdout.flush(); time.sleep(60)
results.write_csv = slow
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGKILL"])
def test_signal_during_the_write_phase(tmp_path, signum):
    """SIGTERM: handled like Ctrl-C, the temporary folder is removed (exit 143).
    SIGKILL: the temporary stays, and the next run removes it."""
    import signal

    cfg = _config(tmp_path, _furnace())
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": str(Path(cli.__file__).parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_RUN, "run", str(cfg), "--out", str(out), "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True,
    )  # fmt: skip
    assert proc.stdout.readline() == "writing\n"
    proc.send_signal(getattr(signal, signum))
    _, err = proc.communicate(timeout=120)
    left = sorted(p.name for p in tmp_path.iterdir())
    if signum == "SIGTERM":
        assert proc.returncode == 143 and "Traceback" not in err
        assert left == ["bad.toml"]
    else:
        assert len(left) == 2  # the config and a stale temporary folder
        assert cli.main(["run", str(cfg), "--out", str(out), "-q"]) == 0
        assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml", "out"]


def test_render_one_sample_per_pixel_writes_the_mean(tmp_path, capsys):
    """--spp 1: the variance is undefined; the mean is written, without variance and
    stderr channels, and the attribute says why.  Missing folders of -o are made."""
    out = tmp_path / "new" / "folder" / "one.exr"
    argv = ["render", "cornell-box", "--spp", "1", "--width", "8", "--height", "6",
            "-o", str(out), "-q"]  # fmt: skip
    assert cli.main(argv) == 0
    image = exr.read_exr(out)
    assert image.rgb.shape == (6, 8, 3) and np.isfinite(image.rgb).all()
    assert image.variance is None and image.stderr is None
    assert image.attributes["variance"] == images.UNDEFINED_VARIANCE
    assert out.with_suffix(".png").is_file()
    assert "undefined" in capsys.readouterr().out
    # as the first image of compare it has no error bars: refused, nothing written
    assert_refused(["compare", out, out, "-o", tmp_path / "cmp"], "no stderr",
                   tmp_path, capsys)  # fmt: skip
