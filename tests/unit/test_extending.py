"""README "Extending mcrender", run exactly as written: a user's own policy and
estimator in one file, from the library, from a config through entry points, and
from ``mcrender render``.

The entry points are installed the way pip installs them (a ``*.dist-info`` folder
with ``entry_points.txt`` on the path), generated from the README's pyproject block.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"


def _blocks() -> dict[str, str]:
    """The README's code blocks marked ``<!-- extending: NAME -->``."""
    text = README.read_text(encoding="utf-8")
    found = re.findall(
        r"<!-- extending: (\S+) -->\n```\w*\n(.*?)\n```", text, flags=re.DOTALL
    )
    return {name: body + "\n" for name, body in found}


@pytest.fixture(scope="module")
def user(tmp_path_factory) -> Path:
    """A folder with the user's files, and the plugin 'installed' in site/."""
    root = tmp_path_factory.mktemp("user")
    blocks = _blocks()
    assert set(blocks) == {"my_plugins.py", "lib_example.py", "pyproject.toml",
                           "my-study.toml"}  # fmt: skip
    for name, body in blocks.items():
        (root / name).write_text(body, encoding="utf-8")
    site = root / "site"
    info = site / "my_plugins-0.1.dist-info"
    info.mkdir(parents=True)
    (site / "my_plugins.py").write_text(blocks["my_plugins.py"], encoding="utf-8")
    project = tomllib.loads(blocks["pyproject.toml"])["project"]
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: "
        f"{project['version']}\n",
        encoding="utf-8",
    )
    lines = []
    for group, entries in project["entry-points"].items():
        lines.append(f"[{group}]")
        lines += [f"{k} = {v}" for k, v in entries.items()] + [""]
    (info / "entry_points.txt").write_text("\n".join(lines), encoding="utf-8")
    return root


def _run(user: Path, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(user / "site")}
    return subprocess.run(
        [sys.executable, *args], cwd=user, env=env, capture_output=True, text=True,
        timeout=timeout, check=False,
    )  # fmt: skip


def _cli_command(user: Path, command: str) -> list[str]:
    """``mcrender ARGS`` of a README command line, as ``python -m mcrender.cli``."""
    words = command.replace("\\\n", " ").split("#")[0].split()
    assert words[0] == "mcrender"
    return ["-m", "mcrender.cli", *words[1:]]


def _readme_commands() -> list[str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Extending mcrender", 1)[1].split("\n## ", 1)[0]
    bash = re.findall(r"```bash\n(.*?)\n```", section, flags=re.DOTALL)[0]
    return [c.strip() for c in bash.replace("\\\n", " ").splitlines() if c.strip()]


def test_library_example_runs_and_its_unbiasedness_test_passes(user) -> None:
    done = _run(user, "lib_example.py")
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 2 and "mixture-path" in lines[1] and "exact" in lines[0]


def test_config_names_the_entry_point_plugins(user) -> None:
    run = next(c for c in _readme_commands() if c.startswith("mcrender run"))
    done = _run(user, *_cli_command(user, run), "--out", "out", "--quiet")
    assert done.returncode == 0, done.stderr[-2000:]
    rows = list(csv.DictReader(open(user / "out" / "results.csv", encoding="utf-8")))
    mixture = [r for r in rows if r["estimator"].startswith("mixture-path")]
    assert len(mixture) == 4 and len(rows) == 5
    assert {r["termination"] for r in rows} == {"depth-roulette"}
    assert {r["growth"] for r in mixture} == {"0.05", "0.1"}
    assert {r["cosine_share"] for r in mixture} == {"0.5", "1.0"}
    assert all(r["q_max"] == "0.3" for r in rows)
    # unbiased: never rejected; a heavy tail is "not testable", never "passed"
    verdicts = [r["verdict"] for r in rows]
    assert all(
        v == "no bias detected" or v.startswith("NOT TESTABLE") for v in verdicts
    )
    assert verdicts.count("no bias detected") >= 3


def test_render_names_the_entry_point_plugins(user) -> None:
    render = next(c for c in _readme_commands() if c.startswith("mcrender render"))
    args = _cli_command(user, render) + ["--width", "8", "--height", "8", "--quiet"]
    args[args.index("--spp") + 1] = "4"
    done = _run(user, *args)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "mixture-path" in done.stdout and "depth-roulette" not in done.stderr
    assert (user / "mine.exr").stat().st_size > 0
    # a flag of another plugin is refused, naming it
    bad = _run(user, *args, "--q", "0.3")
    assert bad.returncode == 2 and "--q" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_registration_from_code(user, monkeypatch) -> None:
    """The README's no-install path: register, then load a config naming it."""
    monkeypatch.syspath_prepend(str(user))
    import my_plugins

    from mcrender import plugins, studies

    text = (user / "my-study.toml").read_text(encoding="utf-8")
    try:
        plugins.TERMINATION.register(my_plugins.DepthRouletteConfig)
        plugins.ESTIMATORS.register(my_plugins.MixturePathConfig)
        cfg = studies.loads(text, "my-study.toml")
    finally:
        plugins.TERMINATION.unregister("depth-roulette")
        plugins.ESTIMATORS.unregister("mixture-path")
    assert len(cfg.estimators) == 5
    assert cfg.estimators[0].policy == my_plugins.DepthRouletteConfig(0.05, 0.3)
    assert cfg.estimators[-1].estimator.nee is True
    # unregistered again: the config names an unknown plugin, and says which exist
    with pytest.raises(studies.ConfigError, match="estimators\\[0\\].estimator"):
        studies.loads(text, "my-study.toml")


def test_a_broken_entry_point_is_one_line_and_exit_2(user, tmp_path) -> None:
    site = tmp_path / "site"
    info = site / "broken-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: broken\nVersion: 0.1\n"
    )
    (info / "entry_points.txt").write_text(
        "[mcrender.termination]\nnope = no_such_module:Nope\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    done = subprocess.run(
        [sys.executable, "-m", "mcrender.cli", "run", "quickstart", "--out",
         str(tmp_path / "o")], env=env, capture_output=True, text=True, timeout=300,
        check=False,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "'nope'" in done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "o").exists()
