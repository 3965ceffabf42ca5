"""Values the validators accept must run: 64-bit sample counts, configs that
round-trip through their written TOML, comparisons whose verdict matches its
evidence, and plain reprs."""

from __future__ import annotations

import random
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import cli, config, limits, runner, studies, termination
from mcrender.estimators import path, sample
from mcrender.io import results
from mcrender.sampling import streams
from mcrender.scenes import cap_sphere
from mcrender.stats import harness, image_tests, tests
from mcrender.types import Ray

SCENE = cap_sphere(albedo=0.5, area_fraction=0.3)
RAY = Ray(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
ESTIMATOR = path.build(path.PathOptions(direction_sampling="cosine", nee=True))
PARAMS = path.PathParams(termination.RussianRoulette(q=0.3, start_depth=2))


# --- 64-bit sample indices --------------------------------------------------------


def test_addresses_below_2_32_are_unchanged():
    for index in (0, 1, 2**31 - 1, 2**31, 2**32 - 1):
        wide = streams.make_key(7, 3, index)
        old = streams.SampleKey(jnp.uint32(7), jnp.uint32(3), jnp.uint32(index))
        pairs = zip(jax.tree.leaves(wide), jax.tree.leaves(old), strict=True)
        assert all(int(a) == int(b) for a, b in pairs)
        u = streams.uniforms(wide, 2)
        assert np.array_equal(u, streams.uniforms(old, 2))


def test_offset_key_carries_into_the_high_word():
    first = streams.split_index(2**32 - 2)
    for offset, index in ((1, 2**32 - 1), (2, 2**32), (5, 2**32 + 3)):
        a = streams.offset_key(9, 0, first, jnp.int32(offset))
        b = streams.make_key(9, 0, index)
        pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        assert all(int(x) == int(y) for x, y in pairs)


def test_high_indices_have_their_own_streams():
    low = streams.uniforms(streams.make_key(1, 0, 5), 0)
    for high in (1, 2, 2**31):
        u = streams.uniforms(streams.make_key(1, 0, high * 2**32 + 5), 0)
        assert not np.array_equal(u, low)
    with pytest.raises(ValueError, match="2\\*\\*64"):
        streams.make_key(1, 0, 2**64)


def test_samples_beyond_2_32_match_the_single_sample_form():
    first = 3 * 2**32 - 4  # the batch straddles a multiple of 2^32
    x, _ = harness.samples(ESTIMATOR, SCENE, RAY, PARAMS, 8, seed=2,
                           first_sample=first)  # fmt: skip
    for s in (0, 3, 4, 7):
        value, _ = sample(ESTIMATOR, streams.make_key(2, 0, first + s), SCENE, RAY,
                          PARAMS, 8)  # fmt: skip
        # the same address: the same path, to float32 rounding (XLA contracts a
        # product and a sum into one FMA in one program and not in another); a
        # wrong address (a carry lost at 2^32) differs by far more
        np.testing.assert_allclose(np.asarray(x[0, s]), np.asarray(value), rtol=1e-6)


def test_run_plans_3e9_samples_with_64_bit_offsets():
    n = 3_000_000_000
    qb, sc, _, _ = harness._plan(1, n, harness.DEFAULT_CHUNK, 4096)
    tasks = harness._tasks(1, n, qb, sc, SCENE, harness._as_rays(RAY), 0, PARAMS)
    assert sum(ns for _, _, ns, _ in tasks) == n
    high, low = tasks[-1][3][4]
    assert int(high) * 2**32 + int(low) == n - tasks[-1][2]


def test_samples_3e9_accepted_and_counted(tmp_path):
    args = cli._parser().parse_args(["run", "--samples", "3000000000"])
    assert args.samples == 3_000_000_000
    cfg = studies.load(None).with_overrides(args.samples)
    assert runner.total_samples(cfg) == 3_000_000_000 * len(cfg.estimators)
    assert "samples = 3000000000" in config.to_toml(cfg.raw)


@pytest.mark.parametrize("samples", [2**32, 2**32 + 3])
def test_runs_of_2_32_samples_or_more_start(tmp_path, capsys, samples):
    """--samples 4294967296 gave an OverflowError traceback: the run's points word
    (np.uint32(n)) could not hold it.  It runs now (to the time limit: exit 3)."""
    out = tmp_path / "out"
    code = cli.main(["run", "--samples", str(samples), "-q", "-o", str(out),
                     "--time-limit", "0"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 3, err
    assert "Traceback" not in err and "stopped at the time limit" in err
    assert harness._points_word(samples) == 0
    assert harness._points_word(2**32 - 1) == 2**32 - 1


# --- limits -----------------------------------------------------------------------


@pytest.mark.parametrize("value", [-1, limits.MAX_DEPTH + 1, 2**31, 1.5, True, "3"])
def test_check_depth_states_the_bound(value):
    with pytest.raises(ValueError, match=str(limits.MAX_DEPTH)) as info:
        limits.check_depth(value, "estimators[0].depth")
    assert "estimators[0].depth" in str(info.value)


def test_check_depth_accepts_the_range():
    assert limits.check_depth(0, "d") == 0
    assert limits.check_depth(limits.MAX_DEPTH, "d") == limits.MAX_DEPTH


def test_default_names_are_plain():
    for source, name in (("<config>", "config"), ("my study.toml", "my_study"),
                         ("../.x.toml", "x"), ("a/b/c.toml", "c")):  # fmt: skip
        assert config.default_name(source) == name
        assert limits.is_plain_name(name)


# --- the written config reruns the run ---------------------------------------------

_CHARS = [chr(i) for i in range(0x80)] + ["é", "\u2028", "\ufeff", "😀", "\U0010ffff"]


def _nasty(rng: random.Random) -> str:
    return "".join(rng.choice(_CHARS) for _ in range(rng.randint(0, 24)))


def test_to_toml_round_trips_nasty_strings():
    rng = random.Random(12)
    for _ in range(500):
        s = _nasty(rng)
        raw = {
            "name": "x", "description": s, "samples": 2**40, "seed": 0,
            "scene": {"type": "furnace", "albedo": [0.1, -0.0, 1e300, float("inf")],
                      s: {"nested": [s, 1, True]}},
            "estimators": [{"q": [0.1, 0.2], s: s}, {"depth": 3}],
        }  # fmt: skip
        assert tomllib.loads(config.to_toml(raw)) == raw, repr(s)


def test_written_config_reproduces_the_run(tmp_path):
    text = (
        'description = "tab\\there \\u0001 \\"quoted\\" \\\\ back"\nseed = 3\n'
        'samples = 300\nrecord_depth = 2\n[scene]\ntype = "furnace"\nalbedo = 0.5\n'
        '[[estimators]]\ntermination = "roulette"\nq = 0.5\n'
    )
    cfg_path = tmp_path / "odd name!.toml"
    cfg_path.write_text(text)
    out = tmp_path / "a"
    assert cli.main(["run", str(cfg_path), "-o", str(out), "-q"]) == 0
    again = tmp_path / "b"
    assert cli.main(["run", str(out / "config.toml"), "-o", str(again), "-q"]) == 0
    first, second = (config.load(p / "config.toml") for p in (out, again))
    assert first.raw == second.raw and first.name == second.name == "odd_name"
    rows = [results.read_json(p / "results.json")["results"] for p in [out, again]]
    assert rows[0][0]["mean"] == rows[1][0]["mean"]


# --- compare: exact blocks and one verdict -----------------------------------------


def test_exact_pixels_are_set_apart():
    rng = np.random.default_rng(4)
    h, w = 40, 40
    truth = np.zeros((h, w, 3))
    truth[:, 20:] = 0.5
    se = np.zeros((h, w, 3))
    se[:, 20:] = 0.05
    a = truth + rng.normal(size=truth.shape) * se
    b = truth + rng.normal(size=truth.shape) * se
    result = image_tests.compare_images(a, se, b, se, alpha=1e-3)
    assert result.exact.sum() == h * 20 and result.tested.size == h * 20
    assert result.verdict == "agree" and result.ks_p_value > 1e-3
    assert "800 exact blocks" in result.summary()
    b[3, 4] = 0.1  # an exact pixel that differs: a certain disagreement
    differ = image_tests.compare_images(a, se, b, se, alpha=1e-3)
    assert differ.verdict == "DIFFER" and differ.rejected[3, 4]


def test_spread_bias_is_never_called_agreement():
    rng = np.random.default_rng(5)
    truth = rng.uniform(0.2, 1.0, (64, 64, 3))
    se = np.full_like(truth, 0.01)
    a = truth + rng.normal(size=truth.shape) * se
    b = truth + 0.012 + rng.normal(size=truth.shape) * se  # no block alone rejects
    result = image_tests.compare_images(a, se, b, se, alpha=1e-3)
    assert result.verdict in ("DIFFER", "INCONCLUSIVE")
    assert result.verdict != "agree"


def test_test_result_repr_is_plain():
    y = tests.Moments(*(np.float64(v) for v in (100, 1.0, 2.0, 0.0, 4.0, 0.0, 2.0)))
    text = repr(tests.mean_test(y, 1.0))
    assert "np." not in text and "TestResult(" in text


# --- what is bit-identical (README, "Using the library") ---------------------------


def test_what_is_bit_identical():
    """Per-sample values are layout-free, a repeated run is bit-identical, and runs
    with other chunk/lane layouts agree to float32 rounding of the team sums."""
    n = 3000
    a = harness.run(ESTIMATOR, SCENE, RAY, PARAMS, n, seed=4)
    b = harness.run(ESTIMATOR, SCENE, RAY, PARAMS, n, seed=4)
    c = harness.run(ESTIMATOR, SCENE, RAY, PARAMS, n, seed=4, chunk=333, lanes=32)
    for f, g in zip(a.estimate, b.estimate, strict=True):
        np.testing.assert_array_equal(f, g)
    assert a.estimate.count[0, 3] == c.estimate.count[0, 3] == n
    np.testing.assert_allclose(c.estimate.mean, a.estimate.mean, rtol=1e-5)
    x, _ = harness.samples(ESTIMATOR, SCENE, RAY, PARAMS, n, seed=4)
    y = np.asarray(x[0], np.float64) @ np.asarray(harness.LUMINANCE)
    np.testing.assert_allclose(a.estimate.mean[0, 3], y.mean(), rtol=1e-5)
