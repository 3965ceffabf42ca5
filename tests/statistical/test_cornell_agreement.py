"""The light-selection strategies and MIS agree on the Cornell box, region by region.

Every configuration renders the Cornell box (24x24, 48 spp, roulette after 3 bounces)
with its own seed; each is compared with the reference configuration (NEE, lights by
power, no MIS) on 4x4-pixel regions: z-test of the region means with both standard
errors, Holm's correction over the 36 regions.  The family-wise level of the whole
test is α = 1e-4, Sidak-split over the compared configurations.  Negative control:
an image of FixedDepth(1) (direct light only, biased by the missing indirect light)
must be rejected by the same comparison.
"""

import pytest

from mcrender import termination
from mcrender.estimators import path
from mcrender.render import render
from mcrender.scenes import mesh
from mcrender.stats import image_tests, tests

pytestmark = pytest.mark.statistical

ALPHA = 1e-4
SIZE, SPP, BLOCK = 24, 48, 4
CONFIGS = [
    dict(nee=True, light_selection="uniform"),
    dict(nee=True, light_selection="area"),
    dict(nee=True, mis="balance"),
    dict(nee=True, mis="power", light_selection="uniform"),
    dict(nee=False),
]


def _render(seed, policy=None, **options):
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(SIZE, SIZE)
    est = path.build(path.PathOptions(**options))
    policy = policy or termination.ThroughputRoulette(3)
    return render(est, loaded.scene, cam, path.PathParams(policy), SPP, seed=seed)


@pytest.fixture(scope="module")
def reference(seed_for):
    return _render(seed_for("reference"), nee=True)


def _compare(a, b, alpha):
    return image_tests.compare_images(
        a.rgb, a.stderr, b.rgb, b.stderr, block=BLOCK, alpha=alpha,
        stderr_y_a=a.stderr_y, stderr_y_b=b.stderr_y,
    )  # fmt: skip


@pytest.mark.parametrize(
    "options", CONFIGS, ids=lambda o: "-".join(map(str, o.values()))
)
def test_strategies_agree_with_the_reference(options, reference, seed_for):
    alpha = tests.sidak(ALPHA, len(CONFIGS))
    image = _render(seed_for(str(options)), **options)
    result = _compare(image, reference, alpha)
    assert not result.reject, result.summary()


def test_negative_control_direct_light_only_is_rejected(reference, seed_for):
    biased = _render(seed_for("fixed1"), termination.FixedDepth(1), nee=True)
    result = _compare(biased, reference, tests.sidak(ALPHA, len(CONFIGS)))
    assert result.reject and result.rejected.mean() > 0.5, result.summary()
