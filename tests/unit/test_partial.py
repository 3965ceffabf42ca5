"""``--time-limit`` writes what a run has (issue 14): a partial image with a per-pixel
sample count, the rows of ``run`` that stopped inside an image or a randomised-QMC
row, the complete rows of ``calibrate``; ``--resume`` then gives the outputs of a
run never stopped, to the bit.

In-process, with the session's clock replaced: ``Session._late`` answers True from
its k-th look (the harness looks at the start of a call and after each chunk but
its last), so each test stops at a chosen chunk boundary whatever the machine's
speed.
"""

from __future__ import annotations

import _jobs
import numpy as np
import pytest

from mcrender import cli
from mcrender.io import checkpoint, exr, results
from mcrender.stats import harness


def _stop_from(monkeypatch, k: int) -> None:
    looks = iter(range(10**6))
    monkeypatch.setattr(harness.Session, "_late", lambda self: next(looks) >= k)


def _main(monkeypatch, k: int | None, argv) -> int:
    """``mcrender ARGV`` in this process, stopped from the clock's k-th look."""
    with monkeypatch.context() as m:
        if k is not None:
            _stop_from(m, k)
            argv = [*argv, "--time-limit", "1000"]
        return cli.main([str(a) for a in argv])


# 8x8 pixels at 2048 spp: the grid splits the samples in two chunks of 1024
# (test_the_images_here_run_as_two_chunks)
RENDER = ["render", "cornell-box", "--spp", 2048, "--width", 8, "--height", 8, "-q"]


def test_the_images_here_run_as_two_chunks():
    """What the counts of the tests below assume: 64 pixels at 2048 spp are two
    chunks of 1024 samples of every pixel (the default lanes decide it)."""
    qb, sc, _, _ = harness.grid(64, 2048)
    assert (qb, sc) == (64, 1024)


def test_a_render_stopped_at_its_time_limit_writes_a_partial_image(
    tmp_path, monkeypatch, capsys
):
    whole = tmp_path / "whole.exr"
    assert _main(monkeypatch, None, [*RENDER, "-o", whole]) == 0
    out = tmp_path / "part.exr"
    assert _main(monkeypatch, 1, [*RENDER, "-o", out]) == cli.EXIT_INCOMPLETE
    captured = capsys.readouterr()
    assert "partial image" in captured.err and "--resume" in captured.err
    assert "PARTIAL: 65536 of 131072 samples" in captured.out
    part, full = exr.read_exr(out), exr.read_exr(whole)
    assert "samples" not in full.channels and "partial" not in full.attributes
    np.testing.assert_array_equal(part.channels["samples"], 1024)
    assert part.channels["samples"].dtype == np.uint32
    attrs = part.attributes
    assert attrs["partial"] is True and attrs["spp"] == 1024
    assert (attrs["spp_asked"], attrs["samples_held"]) == (2048, 65536)
    # the first half of every pixel's samples: near the whole image, not equal.
    # A fixed-seed check, not a hypothesis test: the half is a subset of the whole,
    # so z is at most ~0.7 of a z between independent images; |z| < 6 for all 192
    # values would fail by chance with probability < 192 x 2e-9 (normal tails).
    # It catches gross errors (statistics divided by the counts asked instead of
    # those held: a mean off by 2x, z in the tens), not a subtle bias
    assert not np.array_equal(part.rgb, full.rgb)
    z = (part.rgb - full.rgb) / np.sqrt(part.stderr**2 + full.stderr**2 + 1e-30)
    assert np.all(np.abs(z[full.stderr > 0]) < 6)
    assert (tmp_path / "part.png").exists()
    saved = checkpoint.checkpoint_path(out)
    assert saved.exists()
    assert _main(monkeypatch, None, [*RENDER, "-o", out, "--resume"]) == 0
    done = exr.read_exr(out)
    assert "samples" not in done.channels and "partial" not in done.attributes
    np.testing.assert_array_equal(done.rgb, full.rgb)
    np.testing.assert_array_equal(done.stderr, full.stderr)
    assert not saved.exists()


IMAGES = """
name = "images"
seed = 3
samples = 2048
record_depth = 2

[scene]
type = "mesh"
path = "cornell-box"
width = 8
height = 8

[[estimators]]
termination = "roulette"
q = [0.2, 0.5]
"""


def test_run_writes_the_image_row_it_stopped_in(tmp_path, monkeypatch, capsys):
    conf = tmp_path / "images.toml"
    conf.write_text(IMAGES)
    argv = ["run", conf, "-q", "--out"]
    assert _main(monkeypatch, None, [*argv, tmp_path / "whole"]) == 0
    out = tmp_path / "out"
    # row 0: 2 chunks (looks 0, 1); row 1 stops after its first chunk (looks 2, 3)
    assert _main(monkeypatch, 3, [*argv, out]) == cli.EXIT_INCOMPLETE
    assert "PARTIAL" in capsys.readouterr().out
    whole = _jobs.rows(tmp_path / "whole" / "results.csv")
    rows = _jobs.rows(out / "results.csv")
    assert rows[0] == whole[0] and len(rows) == 2
    assert rows[1]["n"] == "1024"
    assert rows[1]["verdict"].startswith("PARTIAL (65536 of 131072 samples")
    image = exr.read_exr(out / rows[1]["image"])
    np.testing.assert_array_equal(image.channels["samples"], 1024)
    assert "samples" not in exr.read_exr(out / rows[0]["image"]).channels
    meta = results.read_json(out / "results.json")["metadata"]
    assert meta["partial"] is True
    assert [r["samples"] for r in meta["rows_held"]] == [2048, 1024]
    assert _main(monkeypatch, None, [*argv, out, "--resume"]) == 0
    assert _jobs.rows(out / "results.csv") == whole
    for row in whole:
        a = exr.read_exr(out / row["image"])
        b = exr.read_exr(tmp_path / "whole" / row["image"])
        np.testing.assert_array_equal(a.rgb, b.rgb)


def test_a_qmc_row_stopped_after_two_replicates_keeps_them(
    tmp_path, monkeypatch, capsys
):
    """R = 4 replicates of one chunk each (one look per call): stopped at the
    start of the fourth, the row holds 3 whole replicates (2 degrees of freedom);
    stopped in the second, it has no error bar and is not written."""
    text = _jobs.CONFIG.replace(
        "q = [0.3]", 'q = [0.3]\nsampler = "sobol"\nreplicates = 4'
    )
    conf = tmp_path / "qmc.toml"
    conf.write_text(text)
    argv = ["run", conf, "-q", "--out"]
    assert _main(monkeypatch, None, [*argv, tmp_path / "whole"]) == 0
    whole = _jobs.rows(tmp_path / "whole" / "results.csv")
    assert whole[0]["error_dof"] == "3"
    early = tmp_path / "early"
    assert _main(monkeypatch, 1, [*argv, early]) == cli.EXIT_INCOMPLETE
    assert not early.exists()
    assert "partial" not in capsys.readouterr().err
    out = tmp_path / "out"
    assert _main(monkeypatch, 3, [*argv, out]) == cli.EXIT_INCOMPLETE
    (row,) = _jobs.rows(out / "results.csv")
    assert (row["n"], row["error_dof"]) == ("225000", "2")
    assert row["verdict"].startswith("PARTIAL (225000 of 300000 samples")
    assert _main(monkeypatch, None, [*argv, out, "--resume"]) == 0
    assert _jobs.rows(out / "results.csv") == whole


def test_calibrate_stopped_at_its_time_limit_writes_the_complete_rows(
    tmp_path, monkeypatch, capsys
):
    text = _jobs.CONFIG.replace("q = [0.3]", "q = [0.3, 0.5, 0.6]").replace(
        "samples = 300000", "samples = 200"
    )
    conf = tmp_path / "cal.toml"
    conf.write_text(text)
    argv = ["calibrate", conf, "--replications", 40, "-q", "--out"]
    assert _main(monkeypatch, None, [*argv, tmp_path / "whole"]) == 0
    whole = _jobs.rows(tmp_path / "whole" / "results.csv")
    capsys.readouterr()
    out = tmp_path / "out"
    # one chunk per row: rows 0 and 1 complete, row 2 stopped at its start
    assert _main(monkeypatch, 2, [*argv, out]) == cli.EXIT_INCOMPLETE
    captured = capsys.readouterr()
    assert "PARTIAL RESULTS" in captured.out and "complete rows" in captured.err
    assert _jobs.rows(out / "results.csv") == whole[:2]
    meta = results.read_json(out / "results.json")["metadata"]
    assert meta["partial"] is True and meta["rows_total"] == 3
    early = tmp_path / "early"
    assert _main(monkeypatch, 0, [*argv, early]) == cli.EXIT_INCOMPLETE
    assert not early.exists()
    assert _main(monkeypatch, None, [*argv, out, "--resume"]) == 0
    assert _jobs.rows(out / "results.csv") == whole
    assert "partial" not in results.read_json(out / "results.json")["metadata"]


class _Looks(harness.Session):
    """A partial session whose deadline passes at its ``looks``-th look."""

    def __init__(self, looks: int):
        super().__init__(deadline=0.0, partial=True)
        self.looks = looks

    def _late(self) -> bool:
        self.looks -= 1
        return self.looks < 0


@pytest.mark.parametrize("stop", [1, 3, 6])
def test_a_partial_harness_run_holds_a_prefix_of_the_grid(stop):
    """Stopped after ``stop`` chunks, each query holds the samples of its block's
    chunks in that prefix of the grid, and ``n`` is the fewest."""
    from test_distributed import ESTIMATOR, PARAMS, RAYS, SCENE

    n = 3000
    qb, sc, _, _ = harness.grid(2, n, lanes=16)
    tasks = harness._tasks(2, n, qb, sc, SCENE, RAYS, 0, PARAMS)
    held = np.zeros(2, np.int64)
    for b, nq, ns, _ in tasks[:stop]:
        held[b * qb : b * qb + nq] += ns
    with harness.session(_Looks(stop)) as sess:
        part = harness.run(ESTIMATOR, SCENE, RAYS, PARAMS, n, seed=7, record_depth=2,
                           lanes=16)  # fmt: skip
    assert len(tasks) == 8 and sess.stopped is not None
    assert part.partial and part.asked == n and part.n == held.min() < n
    np.testing.assert_array_equal(part.estimate.count[:, 0], held)
    np.testing.assert_array_equal(part.rays.count, held)


def test_a_replicated_run_stopped_keeps_its_whole_replicates():
    from test_distributed import ESTIMATOR, PARAMS, RAYS, SCENE

    args = (ESTIMATOR, SCENE, RAYS, PARAMS, 512)
    kwargs = dict(seed=7, record_depth=2, lanes=16, replicates=4)
    per_call = len(harness._tasks(2, 512, *harness.grid(2, 512, lanes=16)[:2],
                                  SCENE, RAYS, 0, PARAMS))  # fmt: skip
    whole = harness.run(*args, **kwargs)
    # looks: one at the start of a call and after each chunk but its last
    with harness.session(_Looks(3 * per_call + 1)):
        part = harness.run(*args, **kwargs)
    assert (part.replicates, part.n, part.asked) == (3, 3 * 512, 4 * 512)
    np.testing.assert_array_equal(part.estimate.count, 3)
    assert whole.replicates == 4 and not whole.partial
    with harness.session(_Looks(per_call + 1)), pytest.raises(harness.Stopped):
        harness.run(*args, **kwargs)  # one whole replicate: no error bar
