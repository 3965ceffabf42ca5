"""Scrambled streams are unbiased on Cornell-box pixels; the unpadded control is not.

Each stream renders the Cornell box (8x8 pixels, NEE, FixedDepth(3), record depth 1)
with R = 16 randomisations of N = 64 points, and a few pixels are compared with a
high-count independent-stream render of the same estimator (16384 samples per pixel,
its own seed): Welch's t-test of the pixel's mean of R replicate means against the
reference mean, with the Welch-Satterthwaite degrees of freedom (about R - 1 = 15:
the reference's error is ~40x smaller than a replicate mean's spread).  The pixels:
one on the floor, lit directly, one on the ceiling, which the light (facing down)
reaches only by interreflection, and one in the middle of the image.  Family-wise
level alpha = 1e-4 (Sidak over the streams x pixels of a test), fixed seeds.

Negative control: ``Sobol("none")`` reads the same shifted Sobol point in every
block, so the sub-pixel position, the light samples and the bounce directions of a
path are functions of one 2D point.  It must be rejected at pixel (3, 3) of the
middle of the image (measured: bias -0.019, p = 3e-12).  It is not detectably
biased at every pixel: at the floor and ceiling pixels of the positive test the
measured p-values were 5e-3 and 0.23 (both above the level), so those are no
control.

Cost: one compile per stream kind (about 10-20 s each on two shared cores).
"""

from __future__ import annotations

import numpy as np
import pytest

from mcrender import termination
from mcrender.estimators import path
from mcrender.render import render
from mcrender.sampling import sequences
from mcrender.scenes import mesh
from mcrender.stats import moments, tests

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
SIZE, R, N, REFERENCE_SPP = 8, 16, 64, 16384
#: (row, col) of the 8x8 image: the floor in front of the boxes (direct light), the
#: ceiling beside the light (interreflection only), the middle of the image
FLOOR, CEILING, MIDDLE = (7, 2), (0, 3), (3, 3)
PIXELS = [FLOOR, CEILING, MIDDLE]
STREAMS = [sequences.Sobol("owen"), sequences.Sobol("xor"), sequences.Stratified(),
           sequences.ZSobol()]  # fmt: skip
#: lanes below harness._COMPACT_FROM: one loop program per stream (compile time)
LANES = 512


def _render(seed, stream=None, spp=R * N, replicates=R):
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(SIZE, SIZE)
    image = render(
        path.build(path.PathOptions(nee=True)), loaded.scene, cam,
        path.PathParams(termination.FixedDepth(3)), spp, seed=seed, record_depth=1,
        lanes=LANES, stream=stream, replicates=replicates,
    )  # fmt: skip
    return moments.Moments(*(np.asarray(f)[:, 3] for f in image.result.estimate))


@pytest.fixture(scope="module")
def reference(seed_for):
    return _render(seed_for("cornell-reference"), spp=REFERENCE_SPP, replicates=0)


def _pixel(m: moments.Moments, pixel) -> moments.Moments:
    row, col = pixel
    return moments.Moments(*(np.asarray(f)[row * SIZE + col] for f in m))


def test_every_scrambled_stream_is_unbiased_on_cornell_pixels(reference, seed_for):
    level = float(tests.sidak(ALPHA, len(STREAMS) * len(PIXELS)))
    for stream in STREAMS:
        image = _render(seed_for(f"cornell-{stream!r}"), stream)
        for pixel in PIXELS:
            est = _pixel(image, pixel)
            assert est.count == R
            result = tests.welch_test(est, _pixel(reference, pixel), alpha=level)
            assert not result.reject, (stream, pixel, float(result.p_value))


def test_the_unpadded_control_is_rejected(reference, seed_for):
    image = _render(seed_for("cornell-control"), sequences.Sobol("none"))
    result = tests.welch_test(
        _pixel(image, MIDDLE), _pixel(reference, MIDDLE), alpha=ALPHA
    )
    assert result.reject, (float(result.estimate), float(result.p_value))
