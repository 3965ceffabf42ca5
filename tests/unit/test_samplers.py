"""Samplers (streams) as plugins: configs, the CLI, the harness's randomised QMC.

The statistical properties (unbiasedness of each stream, the negative control) are
in tests/statistical/test_qmc_unbiased.py; the point sets themselves in
tests/unit/test_qmc.py.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import cli, config, termination
from mcrender.estimators import path
from mcrender.io import results
from mcrender.sampling import samplers, sequences, streams
from mcrender.scenes import analytic
from mcrender.stats import harness
from mcrender.types import Ray

SCENE = analytic.cap_sphere(1.0, 0.5, 1.0, 0.25)
RAY = Ray(np.zeros(3, np.float32), np.array([0.0, 0.0, 1.0], np.float32))
ESTIMATOR = path.build(path.PathOptions(nee=True))
STREAMS = [
    streams.INDEPENDENT,
    sequences.Stratified(),
    sequences.Sobol("owen"),
    sequences.Sobol("xor"),
    sequences.Sobol("none"),
]


def _params(q=0.4):
    return path.PathParams(termination.RussianRoulette(q))


BASE = """
seed = 3
samples = 64
record_depth = 2
[scene]
type = "cap"
albedo = 0.5
"""


def _config(entry: str, base: str = BASE):
    return config.loads(base + "[[estimators]]\n" + entry, "<t>")


# --- configs -----------------------------------------------------------------------


def test_config_takes_a_sampler_and_its_keys():
    cfg = _config('q = 0.4\nsampler = ["independent", "sobol", "stratified"]\n'
                  'replicates = 16')  # fmt: skip
    kinds = [type(e.sampler) for e in cfg.estimators]
    assert kinds == [samplers.IndependentConfig, samplers.SobolConfig,
                     samplers.StratifiedConfig]  # fmt: skip
    assert all(e.sampler.replicates == 16 for e in cfg.estimators)
    assert cfg.estimators[1].sampler.scramble == "owen"
    # the default entry is unchanged: independent, plain statistics, same label
    plain = _config("q = 0.4").estimators[0]
    assert plain.sampler == samplers.IndependentConfig()
    assert plain.label == "path/cosine q=0.4"
    assert "sobol R=16" in cfg.estimators[1].label
    table = cfg.estimators[1].to_table()
    assert table["sampler"] == "sobol" and table["scramble"] == "owen"


@pytest.mark.parametrize(
    "entry, key, words",
    [
        ('q = 0.4\nsampler = "halton"', "estimators[0].sampler", "must be one of"),
        ('q = 0.4\nsampler = "stratified"\nscramble = "owen"',
         "estimators[0].scramble", "does not apply to sampler = 'stratified'"),
        ('q = 0.4\nscramble = "xor"', "estimators[0].scramble",
         "does not apply to sampler = 'independent'"),
        ('q = 0.4\nsampler = "sobol"\nscramble = "random"',
         "estimators[0].scramble", "must be one of"),
        ('q = 0.4\nsampler = "sobol"\nreplicates = 1', "estimators[0].replicates",
         "must be >= 2"),
        ('q = 0.4\nreplicates = 1', "estimators[0].replicates", "must be 0 or >= 2"),
        ('q = 0.4\nsampler = "sobol"\nreplicates = 10', "samples",
         "64 samples are not a multiple of replicates = 10"),
        ('q = 0.4\nsampler = "sobol"\nreplicates = true', "estimators[0].replicates",
         "must be an integer"),
    ],
)  # fmt: skip
def test_bad_sampler_settings_name_the_key(entry, key, words):
    with pytest.raises(config.ConfigError) as info:
        _config(entry)
    assert f": {key}: " in str(info.value) and words in str(info.value)


def test_a_samples_override_is_checked_against_the_replicates():
    cfg = _config('q = 0.4\nsampler = "sobol"\nreplicates = 8')
    assert cfg.with_overrides(samples=800).samples == 800
    with pytest.raises(config.ConfigError, match="not a multiple of replicates = 8"):
        cfg.with_overrides(samples=801)


# --- the stream rides in the key -----------------------------------------------------


def test_the_default_stream_keeps_every_bit():
    key = streams.make_key(7, 3, 11)
    assert key.stream is streams.INDEPENDENT
    u = np.asarray(streams.uniforms(key, 2, 1))
    assert np.array_equal(u, streams.uniforms_numpy(7, 3, 11, 2, 1))


@pytest.mark.parametrize("stream", STREAMS[1:], ids=lambda s: repr(s))
def test_each_stream_gives_its_own_uniforms_in_the_unit_interval(stream):
    n = 256
    key = streams.make_key(5, 2, np.arange(n, dtype=np.uint32), points=n, stream=stream)
    import jax

    u = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 1, 2))(key))
    assert u.shape == (n, 4) and np.all((u >= 0.0) & (u < 1.0))
    plain = np.asarray(
        jax.vmap(lambda k: streams.uniforms(k, 1, 2))(
            streams.make_key(5, 2, np.arange(n, dtype=np.uint32))
        )
    )
    assert not np.array_equal(u, plain)
    if not isinstance(stream, sequences.Sobol) or stream.scramble != "none":
        # stratified: every 1D projection has one point in each of the n strata
        for d in range(4):
            strata = np.floor(u[:, d] * n).astype(int)
            assert len(np.unique(strata)) == n, d


def test_the_negative_control_repeats_its_point_in_every_block():
    import jax

    stream = sequences.Sobol("none")
    key = streams.make_key(5, 2, np.arange(64, dtype=np.uint32), points=64,
                           stream=stream)  # fmt: skip
    a = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 1, 0))(key))
    b = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 3, 2))(key))
    assert np.array_equal(a, b)
    owen = streams.make_key(5, 2, np.arange(64, dtype=np.uint32), points=64,
                            stream=sequences.Sobol("owen"))  # fmt: skip
    a = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 1, 0))(owen))
    b = np.asarray(jax.vmap(lambda k: streams.uniforms(k, 3, 2))(owen))
    assert not np.array_equal(a, b)


# --- randomised QMC in the harness ---------------------------------------------------


def test_replicated_run_reports_the_replicate_means():
    res = harness.run(ESTIMATOR, SCENE, RAY, _params(), 64, seed=2, replicates=8,
                      stream=sequences.Sobol(), record_depth=3)  # fmt: skip
    assert res.replicates == 8 and res.points == 64 and res.n == 512
    assert res.estimate.count[0, 3] == 8 and res.per_bounce.count[0, 0, 3] == 8
    assert res.rays.count[0] == 512
    # each replicate mean is a plain run of the replicate's seed word
    means = []
    for r in range(8):
        one = harness.run(ESTIMATOR, SCENE, RAY, _params(), 64,
                          seed=int(streams.replicate_seed(2, r)),
                          stream=sequences.Sobol(), record_depth=3)  # fmt: skip
        means.append(one.estimate.mean[0, 3])
    assert np.isclose(res.estimate.mean[0, 3], np.mean(means), rtol=1e-12)
    var = np.var(means, ddof=1)
    assert np.isclose(res.per_sample_variance[0, 3], 64 * var, rtol=1e-9)


def test_replicated_results_do_not_depend_on_the_batch_layout():
    runs = [
        harness.run(ESTIMATOR, SCENE, RAY, _params(), 200, seed=4, replicates=4,
                    stream=stream, chunk=chunk, lanes=lanes, record_depth=1)
        for stream in (sequences.Sobol(), sequences.Stratified())
        for chunk, lanes in ((1 << 20, 1 << 12), (64, 32))
    ]  # fmt: skip
    for a, b in (runs[:2], runs[2:]):
        assert np.allclose(a.estimate.mean, b.estimate.mean, rtol=1e-6, atol=0)
        assert np.allclose(a.estimate.m2, b.estimate.m2, rtol=1e-4, atol=1e-12)


def test_per_sample_values_do_not_depend_on_the_batch_size():
    # fixed depth: the control "none" repeats the roulette uniform at every bounce,
    # so a roulette walk that survives once survives (up to MAX_DEPTH) for ever
    params = path.PathParams(termination.FixedDepth(3))
    for stream in STREAMS[1:]:
        big, _ = harness.samples(
            ESTIMATOR,
            SCENE,
            RAY,
            params,
            64,
            seed=9,
            record_depth=1,
            stream=stream,
            points=64,
        )
        part, _ = harness.samples(ESTIMATOR, SCENE, RAY, params, 16, seed=9,
                                  record_depth=1, stream=stream, points=64,
                                  first_sample=32)  # fmt: skip
        assert np.array_equal(np.asarray(big)[:, 32:48], np.asarray(part))


def test_a_sweep_compiles_once_per_sampler_kind():
    def run(stream, q, seed):
        harness.run(ESTIMATOR, SCENE, RAY, _params(q), 48, seed=seed, replicates=2,
                    stream=stream, record_depth=1, lanes=48)  # fmt: skip

    before = harness.trace_count()
    for q, seed in ((0.2, 1), (0.5, 1), (0.5, 7)):
        run(sequences.Stratified(), q, seed)
    stratified = harness.trace_count() - before
    for q in (0.2, 0.5):
        run(sequences.Sobol(), q, 1)
    run(sequences.Sobol("xor"), 0.3, 1)
    assert (stratified, harness.trace_count() - before) == (1, 3)


def test_a_walk_that_never_stops_ends_at_max_depth():
    from mcrender import limits

    never = path.PathParams(
        termination.bind(
            termination.TerminationPolicy("never", lambda p, v: jnp.float32(1.0)), ()
        )
    )
    scene = analytic.cap_sphere(1.0, 0.0, 1.0, 1.0)  # albedo 0: each term after L_0 = 0
    x, info = harness.samples(ESTIMATOR, scene, RAY, never, 2, record_depth=1)
    assert np.all(np.asarray(info.path_length) == limits.MAX_DEPTH)
    res = harness.run(ESTIMATOR, scene, RAY, never, 2, record_depth=1, lanes=8)
    assert res.path_length.mean[0] == limits.MAX_DEPTH
    assert np.allclose(res.estimate.mean[0, :3], 1.0)


def test_replicates_need_at_least_two():
    with pytest.raises(ValueError, match="at least 2 replicates"):
        harness.run(ESTIMATOR, SCENE, RAY, _params(), 8, replicates=1)


# --- runs and renders ----------------------------------------------------------------


def test_run_rows_state_the_degrees_of_freedom(tmp_path):
    cfg = tmp_path / "qmc.toml"
    cfg.write_text(BASE + '[[estimators]]\nq = 0.4\nsampler = ["independent", "sobol"]'
                   "\nreplicates = [0, 8]\n")  # fmt: skip
    out = tmp_path / "out"
    # sobol with replicates = 0 is refused (exit 2) before any work
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 2
    assert not out.exists()
    cfg.write_text(BASE + '[[estimators]]\nq = 0.4\nsampler = "sobol"\nreplicates = 8'
                   '\n[[estimators]]\nq = 0.4\n')  # fmt: skip
    assert cli.main(["run", str(cfg), "--out", str(out), "--quiet"]) == 0
    rows = results.read_json(out / "results.json")["results"]
    assert [r["error_dof"] for r in rows] == [7, 63]
    assert rows[0]["sampler"] == "sobol" and rows[0]["replicates"] == 8
    # the Hill check's raw samples: independent ones for the RQMC row as well (one
    # batch of b = n = 64 here, as for the independent row)
    assert rows[0]["n"] == 64 and rows[0]["tail_samples"] == 64
    assert rows[1]["tail_samples"] == 64
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert {"sampler", "replicates", "scramble", "error_dof"} <= set(header)


def test_render_with_a_sampler(tmp_path, capsys):
    out = tmp_path / "image.exr"
    argv = [
        "render",
        "cornell-box",
        "--width",
        "8",
        "--height",
        "8",
        "--spp",
        "8",
        "--sampler",
        "sobol",
        "--replicates",
        "4",
        "-o",
        str(out),
        "-q",
    ]
    assert cli.main(argv) == 0
    assert "sobol R=4" in capsys.readouterr().out and out.stat().st_size > 0


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--sampler", "sobol", "--replicates", "3"], "--spp: 8 samples are not a"),
        (["--sampler", "stratified", "--scramble", "xor"],
         "--scramble does not apply to"),
        (["--sampler", "sobol", "--scramble", "owens"], "--scramble: must be one of"),
        (["--replicates", "1"], "--replicates: must be 0 or >= 2"),
    ],
)  # fmt: skip
def test_render_sampler_flag_errors_exit_2(tmp_path, capsys, extra, words):
    out = tmp_path / "image.exr"
    argv = ["render", "cornell-box", "--spp", "8", "-o", str(out), "-q", *extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1
    assert not out.exists()
