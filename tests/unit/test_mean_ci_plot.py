"""The mean-CI figure of ``mcrender run`` at any number of rows.

A sweep is one traced argument, so a config may list thousands of q values and run
them all in minutes; the figure must then be drawn with a few artists, not one a row
(3,000 rows took minutes), and within the 2^16-pixel limit of matplotlib's images
(one row a row, it asked for 252,000 pixels at 5,000 rows and failed after the run).
Rows are made from a parsed config: no estimator runs here.
"""

from __future__ import annotations

import _jobs
import numpy as np
import pytest

from mcrender import config
from mcrender.rows import Row
from mcrender.studies import mean_ci

#: the furnace job of the subprocess tests, its q swept, and a fixed-depth row
CONFIG = _jobs.CONFIG.replace("q = [0.3]", "q = [{qs}]").replace(
    "[plot]", '[[estimators]]\ntermination = "fixed"\ndepth = [3]\n\n[plot]'
)


def _rows(n: int) -> list[Row]:
    qs = ", ".join(f"{0.01 + 0.98 * i / max(n - 1, 1):.6f}" for i in range(n))
    cfg = config.loads(CONFIG.replace("{qs}", qs), "sweep.toml")
    rng = np.random.default_rng(1)
    rows = []
    for i, entry in enumerate(cfg.estimators):
        mean = 5.0 + rng.normal(0.0, 0.1)
        half = 0.2 + 0.1 * rng.random()
        biased = entry.policy.truncation_depth is not None
        rows.append(Row(
            scene="furnace", albedo=0.8, area_fraction=None, scene_label="furnace",
            entry=entry, label=f"row {i}", variant="v", n=1000, mean=mean,
            stderr=half / 3, variance=1.0, rays_per_sample=1.0, path_length=1.0,
            seconds_per_sample=1e-6, efficiency=1.0, efficiency_rays=1.0,
            verdict="ok", reject=bool(i % 7 == 0), reliable=bool(i % 5 != 0),
            ci_low=None if i == 3 else mean - half,
            ci_high=None if i == 3 else mean + half,
            reference=5.0, expected_bias=-3.0 if biased else None,
            alpha_per_row=1e-4 / n,
        ))  # fmt: skip
    return rows


def _png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.mark.parametrize("n", [1, 40, 3000])
def test_any_number_of_rows_is_drawn_within_the_image_limits(tmp_path, n):
    rows = _rows(n)
    assert len(rows) == n + 1  # the q sweep and one fixed-depth row
    path = tmp_path / "mean_ci.png"
    fig = _drawn(lambda: mean_ci.mean_ci(rows, path, title="sweep"))
    width, height = _png_size(path)
    assert width == 960
    expected = min(1.2 + mean_ci.ROW_HEIGHT * (n + 1), mean_ci.MAX_HEIGHT) * 120
    assert abs(height - expected) <= 2
    assert height < 2**16
    # a few artists per kind of row (rejected or not, reliable or not), not one a
    # row: 3,000 rows drew in minutes one by one
    artists = sum(len(ax.get_children()) for ax in fig.axes)
    assert artists < 60, artists


def _drawn(draw):
    """The figure that ``draw()`` saved."""
    import matplotlib.pyplot as plt

    captured = []
    real = plt.Figure.savefig

    def keep(fig, *args, **kwargs):
        captured.append(fig)
        return real(fig, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plt.Figure, "savefig", keep)
        draw()
    assert len(captured) == 1
    return captured[0]


def test_many_rows_name_every_kth_row(tmp_path):
    rows = _rows(3000)
    fig = _drawn(lambda: mean_ci.mean_ci(rows, tmp_path / "mean_ci.png", title="s"))
    labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    step = -(-len(rows) // mean_ci.MAX_LABELS)
    assert len(labels) == len(rows[::step]) <= mean_ci.MAX_LABELS
    assert f"one in {step} named" in fig.axes[0].get_title()


def test_a_figure_that_fails_costs_the_figure_only(tmp_path, capsys, monkeypatch):
    """A plotting library's failure after a run: the data files are written, the
    command succeeds, and a one-line warning names the study and the reason."""
    from mcrender import cli
    from mcrender.io import results

    def broken(*args, **kwargs):
        raise ValueError("Image size of 960x252144 pixels is too large")

    monkeypatch.setattr(mean_ci, "mean_ci", broken)
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(CONFIG.replace("{qs}", "0.2, 0.5").replace("300000", "2000"))
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "mcrender: warning: the mean-ci figures could not be drawn" in err
    assert "Image size of 960x252144" in err and "Traceback" not in err
    assert len(results.read_json(out / "results.json")["results"]) == 3
    assert (out / "results.csv").is_file() and not (out / "mean_ci.png").exists()
