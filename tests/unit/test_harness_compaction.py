"""Tail compaction of image chunks (``stats.harness._Chunk``): same statistics, busier
lanes.

A chunk with one lane per query (an image at low spp) runs until its slowest lane is
done; its lanes are cut into slices, and those still active once each slice is
mostly done are gathered into one.  Checked on a 32x32 Cornell box image at 1024
lanes, and at 1025 (the last slice padded): every statistic agrees with the
uncompacted run and with the single-sample path (``harness.samples``), and the lanes
are busier.
"""

from __future__ import annotations

import numpy as np
import pytest
from _cornell import cornell_case

from mcrender.stats import harness

SIZE, SPP, LANES = 32, 8, 1024


@pytest.fixture(scope="module")
def setup():
    return cornell_case(SIZE)


def _run(setup, compact: bool, monkeypatch, lanes=LANES):
    est, scene, rays, params = setup
    monkeypatch.setattr(harness, "_COMPACT_FROM", 1024 if compact else 10**9)
    return harness.run(est, scene, rays, params, SPP, seed=9, record_depth=3,
                       lanes=lanes)  # fmt: skip


def test_the_layout_of_a_chunk():
    slices = harness._SLICES
    assert slices > 1
    assert harness._layout(LANES, 1) == (LANES // slices, slices)
    assert harness._layout(LANES + 1, 1) == (LANES // slices + 1, slices)  # padded
    assert harness._layout(LANES, 8) == (LANES, 1)  # teams share samples: never
    assert harness._layout(LANES - 1, 1) == (LANES - 1, 1)  # too few lanes


@pytest.mark.parametrize("lanes", [LANES, LANES + 1])
def test_compaction_keeps_every_statistic(setup, monkeypatch, lanes):
    if lanes > LANES:  # 33x33: a chunk of 1025 lanes (its last slice padded), one of 64
        setup = cornell_case(SIZE + 1)
    on = _run(setup, True, monkeypatch, lanes)
    off = _run(setup, False, monkeypatch, lanes)
    assert on.lane_occupancy > off.lane_occupancy + 0.05
    for name in ("estimate", "per_bounce", "rays", "path_length"):
        a, b = getattr(on, name), getattr(off, name)
        np.testing.assert_array_equal(a.count, SPP)
        np.testing.assert_array_equal(b.count, SPP)
        for field in ("mean", "m2", "min", "max"):
            np.testing.assert_allclose(
                getattr(a, field), getattr(b, field), rtol=1e-5, atol=1e-7,
                err_msg=f"{name}.{field}",
            )  # fmt: skip
    np.testing.assert_array_equal(on.terminated_by_rr, off.terminated_by_rr)


def test_compacted_run_matches_single_samples(setup, monkeypatch):
    est, scene, rays, params = setup
    on = _run(setup, True, monkeypatch)
    values, info = harness.samples(est, scene, rays, params, SPP, seed=9,
                                   record_depth=3)  # fmt: skip
    v = np.asarray(values, np.float64)
    # The two are different programs, which XLA may round differently (an FMA in one,
    # a product and a sum in the other); where a walk amplifies that (a grazing
    # direction) one sample can move by 1e-4 of its value.  A misplaced lane moves
    # whole pixels: nearly all must agree to float32 rounding, every one closely.
    got, want = on.estimate.mean[:, :3], v.mean(1)
    close = np.isclose(got, want, rtol=2e-5, atol=1e-6)
    assert close.mean() > 0.995, f"{(~close).sum()} of {close.size} differ"
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(
        on.rays.mean, np.asarray(info.rays, np.float64).mean(1), rtol=1e-6
    )
