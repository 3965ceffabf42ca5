"""Image comparison: calibrated per-block tests, Holm / Benjamini–Hochberg decisions."""

import numpy as np
import pytest

from mcrender import cli
from mcrender.io import exr
from mcrender.stats import image_tests


def _noisy(rng, truth, se):
    return truth + rng.normal(size=truth.shape) * se


def test_same_expectation_agrees_and_bias_is_caught():
    rng = np.random.default_rng(1)
    truth = rng.uniform(0.1, 1.0, (48, 48, 3))
    se = np.full_like(truth, 0.01)
    a = _noisy(rng, truth, se)
    b = _noisy(rng, truth, se)
    se_y = np.sqrt((se * se) @ image_tests.LUMINANCE**2)  # independent channels
    same = image_tests.compare_images(
        a, se, b, se, alpha=1e-3, stderr_y_a=se_y, stderr_y_b=se_y
    )
    assert not same.reject and same.ks_p_value > 1e-4
    biased = b.copy()
    biased[10:20, 10:20] += 0.07  # a 6.6-sigma bias on a 10x10 patch
    diff = image_tests.compare_images(a, se, biased, se, alpha=1e-3, stderr_y_a=se_y,
                                      stderr_y_b=se_y)
    assert diff.reject and diff.rejected[10:20, 10:20].mean() > 0.5
    assert not diff.rejected[30:, 30:].any()
    # a small bias everywhere: no single pixel, but 8x8 blocks see it
    faint = b + 0.008  # ~1 sigma per pixel, ~6 sigma per 8x8 block
    kw = dict(alpha=1e-3, stderr_y_a=se_y, stderr_y_b=se_y)
    assert not image_tests.compare_images(a, se, faint, se, **kw).reject
    assert image_tests.compare_images(a, se, faint, se, block=8, **kw).reject


def test_holm_false_positive_rate_is_about_alpha():
    """1000 null comparisons of 16x16 images: Holm's FWER must stay near alpha."""
    rng = np.random.default_rng(2)
    truth = np.ones((16, 16))
    se = np.full((16, 16), 0.1)
    alpha = 0.05
    rejects = sum(
        image_tests.compare_images(_noisy(rng, truth, se), se, truth, None,
                                   alpha=alpha).reject
        for _ in range(1000)
    )  # fmt: skip
    # binomial(1000, <= 0.05): above 80 would be a > 4-sigma excess
    assert rejects <= 80


def test_benjamini_hochberg_known_values():
    p = np.array([0.001, 0.008, 0.039, 0.041, 0.042, 0.06, 0.074, 0.205, 0.212, 0.216])
    np.testing.assert_array_equal(
        image_tests.benjamini_hochberg(p, 0.05), [True, True] + [False] * 8
    )


def test_bad_arguments():
    img = np.ones((4, 4, 3))
    with pytest.raises(ValueError, match="differ in size"):
        image_tests.compare_images(img, img, np.ones((5, 4, 3)))
    with pytest.raises(ValueError, match="block"):
        image_tests.compare_images(img, img, img, block=8)
    with pytest.raises(ValueError, match="correction"):
        image_tests.compare_images(img, img, img, correction="bonferroni")


def test_compare_command(tmp_path, capsys):
    rng = np.random.default_rng(3)
    truth = rng.uniform(0.2, 1.0, (32, 32, 3)).astype(np.float32)
    se = np.full_like(truth, 0.01)
    exr.write_exr(
        tmp_path / "a.exr", _noisy(rng, truth, se).astype(np.float32), stderr=se
    )
    exr.write_exr(tmp_path / "ref.exr", truth)
    exr.write_exr(tmp_path / "off.exr", truth * 1.1)
    out = tmp_path / "cmp"
    assert (
        cli.main(
            [
                "compare",
                str(tmp_path / "a.exr"),
                str(tmp_path / "ref.exr"),
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert (out / "p_value_map.png").exists() and (out / "results.json").exists()
    assert (
        cli.main(
            [
                "compare",
                str(tmp_path / "a.exr"),
                str(tmp_path / "off.exr"),
                "-o",
                str(out),
            ]
        )
        == 1
    )
    assert "DIFFER" in capsys.readouterr().out
    assert (
        cli.main(["compare", str(tmp_path / "missing.exr"), str(tmp_path / "ref.exr")])
        == 2
    )
