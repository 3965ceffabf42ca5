"""Unit tests of the Markov-chain package (mcrender/mcmc): deterministic and small.

* pss: f(u) at the uniforms the area estimator consumes *is* the area estimator's
  L̂_k (cap sphere with a hybrid vertex sampler, Cornell box pixel), the layout's
  dimension, validation;
* metropolis: the torus mutation, reproducibility by (seed, chain), independence of
  the chain batching, acceptance rates, compile-once sweeps of the traced parameters;
* ensemble: emcee's walker-count rule, the log-probability's support, a short run;
* diagnostics: the refusal of an effective sample size from a chain shorter than
  50 tau, and tau ≈ 1 for white noise;
* the study config's validation (one clear error naming the key);
* the ensemble's error model: the walker-averaged series sees a correlation shared
  by the walkers (AR(1) factor, exact variance) that walkers-as-chains misses;
* ``mcrender calibrate`` / ``mcrender test`` refuse a study config at once (exit 2).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import config, studies
from mcrender import termination as T
from mcrender.estimators import area, core
from mcrender.estimators import camera as camera_est
from mcrender.estimators.chains import metropolis, pss
from mcrender.sampling import streams
from mcrender.scenes import analytic, mesh
from mcrender.scenes.camera import Camera
from mcrender.stats.chains import diagnostics, ensemble, estimate
from mcrender.studies import mcmc as study
from mcrender.types import Ray

N = 1024
RAY = Ray(
    np.float32([0.3, -0.2, -0.4]),
    np.float32(np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0])),
)


def _keys(seed, query, n=N):
    return streams.make_key(
        jnp.full(n, seed, jnp.uint32), jnp.full(n, query, jnp.uint32), jnp.arange(n)
    )


def _area_terms(est, scene, params, keys, k, ray=RAY):
    def one(key):
        return core.sample(est, key, scene, ray, params, max_depth=k + 2)[1].per_bounce[
            k
        ]

    return np.asarray(jax.jit(jax.vmap(one))(keys))


# --- primary sample space -------------------------------------------------------


def test_f_at_the_area_estimators_uniforms_is_its_estimate_cap_sphere(seed):
    scene = analytic.cap_sphere(albedo=[0.6, 0.5, 0.4], area_fraction=0.3)
    k, w, w_last = 2, 0.3, 0.6  # a hybrid sampler: surface, light and choice dims
    space = pss.build(scene, k, query=RAY, emitter_weight=w, last_emitter_weight=w_last)
    assert space.dim == 2 * (2 + 2 + 1)
    keys = _keys(seed, 0)
    u = jax.vmap(lambda key: pss.from_stream(space, key))(keys)
    assert u.shape == (N, space.dim) and bool(jnp.all((u >= 0) & (u < 1)))
    f = np.asarray(pss.contributions(space, scene, u).rgb)
    params = area.AreaParams.make(T.FixedDepth(k), w, w_last)
    ref = _area_terms(area.build(area.AreaOptions()), scene, params, keys, k)
    # the same arithmetic in two XLA programs: equal up to float32 rounding (G's
    # 1/r² amplifies a last-bit difference of nearby vertices)
    np.testing.assert_allclose(f, ref, rtol=1e-3, atol=1e-7)
    assert np.mean(f == ref) > 0.3  # most are the same bits
    np.testing.assert_allclose(f.mean(0), ref.mean(0), rtol=1e-5)


def test_f_at_the_area_estimators_uniforms_is_its_estimate_cornell_pixel(seed):
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(8, 8)
    k, pixel = 2, 27
    space = pss.build(loaded.scene, k, camera=cam, pixel=pixel)
    assert space.dim == 2 + 3 * k  # sub-pixel offset; point + triangle per vertex
    keys = _keys(seed, pixel, 512)
    u = jax.vmap(lambda key: pss.from_stream(space, key))(keys)
    f = np.asarray(pss.contributions(space, loaded.scene, u).rgb)
    est = camera_est.through_camera(area.build(area.AreaOptions()), cam)
    params = area.AreaParams.make(T.FixedDepth(k), 0.0, 1.0)
    ref = _area_terms(est, loaded.scene, params, keys, k)
    np.testing.assert_allclose(f, ref, rtol=1e-3, atol=1e-7)
    assert np.any(f > 0)


def test_image_space_maps_the_image_plane_to_pixels():
    scene = analytic.cap_sphere(albedo=0.5, area_fraction=0.3)
    cam = Camera((0.0, 0.0, -0.3), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 60.0, 4, 2)
    space = pss.build(scene, 1, camera=cam)
    assert space.n_pixels == 8 and space.dim == 2 + 2
    u = jnp.array([[0.1, 0.2, 0.5, 0.5], [0.9, 0.9, 0.5, 0.5], [0.3, 0.6, 0.5, 0.5]])
    pixel = np.asarray(pss.contributions(space, scene, u).pixel)
    # column floor(u0 * 4), row floor(u1 * 2), row-major
    np.testing.assert_array_equal(pixel, [0, 7, 5])


def test_build_validates_its_arguments():
    scene = analytic.cap_sphere()
    cam = Camera((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 60.0, 2, 2)
    with pytest.raises(ValueError, match="k must"):
        pss.build(scene, 0, query=RAY)
    with pytest.raises(ValueError, match="exactly one"):
        pss.build(scene, 1, query=RAY, camera=cam)
    with pytest.raises(ValueError, match="pixel must"):
        pss.build(scene, 1, camera=cam, pixel=4)
    with pytest.raises(ValueError, match="last_emitter_weight"):
        pss.build(scene, 1, query=RAY, last_emitter_weight=1.5)
    assert pss.build(scene, 3, query=RAY).dim == 6  # last vertex on the light


# --- Metropolis -----------------------------------------------------------------


def _cosine_target(u):
    return 1.0 + 0.9 * jnp.cos(2.0 * jnp.pi * u[0]), u[0]


def _half_target(u):
    # f = 0 on half the torus: some proposals must be rejected
    return jnp.where(u[0] < 0.5, 1.0, 0.0), u[0]


def test_kelemen_mutation_is_a_symmetric_torus_perturbation():
    params = metropolis.MetropolisParams.make(0.0, 1 / 64, 1 / 1024)
    u = jnp.array([0.001, 0.999, 0.5, 0.5])
    v = jnp.array([0.25, 0.75, 0.0, 0.5])
    out = np.asarray(metropolis.mutate("kelemen", params, u, v))
    mid = np.sqrt(1 / 64 / 1024)  # w = 1/2: s2 (s1/s2)^(1/2)
    np.testing.assert_allclose(out, [0.001 + mid, 0.999 - mid, 0.5 + 1 / 64,
                                     0.5 - 1 / 64], rtol=1e-5)  # fmt: skip
    # across the seam of the torus: 0 - δ and 0.9999 + 1/64 wrap around
    seam_u, seam_v = jnp.array([0.0, 0.9999]), jnp.array([0.75, 0.0])
    wrap = np.asarray(metropolis.mutate("kelemen", params, seam_u, seam_v))
    np.testing.assert_allclose(wrap, [1.0 - mid, 0.9999 + 1 / 64 - 1.0], rtol=1e-4)
    vs = (jnp.arange(4096) + 0.5) / 4096  # a grid symmetric about 1/2
    for kind in metropolis.MUTATIONS:
        d = np.asarray(metropolis.mutate(kind, params, jnp.full(4096, 0.5), vs)) - 0.5
        np.testing.assert_allclose(np.sort(d), -np.sort(d)[::-1], atol=1e-6)


def test_chains_are_reproducible_and_independent_of_batching(seed):
    params = metropolis.MetropolisParams.make(0.2, 0.05, 0.001)
    run = dict(seed=seed, steps=300, params=params, burn_in=10)
    whole = metropolis.run(_cosine_target, 1, chains=6, **run)
    again = metropolis.run(_cosine_target, 1, chains=6, **run)
    part = metropolis.run(_cosine_target, 1, chains=3, first_chain=3, **run)
    np.testing.assert_array_equal(whole.aux, again.aux)
    np.testing.assert_array_equal(whole.aux[3:], part.aux)
    np.testing.assert_array_equal(whole.accepted[3:], part.accepted)
    other = metropolis.run(_cosine_target, 1, chains=6, **{**run, "seed": seed + 1})
    assert not np.array_equal(whole.aux, other.aux)
    assert not np.array_equal(whole.aux[0], whole.aux[1])  # chains differ


def test_acceptance_rates_are_recorded(seed):
    always = metropolis.run(lambda u: (jnp.ones(()), u[0]), 2, seed=seed, chains=4,
                            steps=200)  # fmt: skip
    assert always.acceptance_rate == 1.0
    half = metropolis.run(_half_target, 1, seed=seed, chains=4, steps=2000,
                          params=metropolis.MetropolisParams.make(0.5))  # fmt: skip
    # large steps land in the support half of the time; small ones nearly always
    assert 0.35 < half.large_acceptance_rate < 0.65
    assert half.small_acceptance_rate > 0.9
    assert np.all(half.aux < 0.5) and np.all(half.start_value == 1.0)


def test_a_sweep_over_the_traced_parameters_compiles_once(seed):
    run = dict(seed=seed, chains=2, steps=50)
    metropolis.run(
        _cosine_target, 1, params=metropolis.MetropolisParams.make(0.1), **run
    )
    before = len(metropolis._COMPILED)
    for p, s in [(0.0, 0.01), (0.5, 0.1), (1.0, 0.3)]:
        params = metropolis.MetropolisParams.make(p, s, 0.001)
        metropolis.run(_cosine_target, 1, params=params, seed=seed + 1, chains=2,
                       steps=50)  # fmt: skip
    assert len(metropolis._COMPILED) == before


def test_metropolis_validates_its_arguments():
    with pytest.raises(ValueError, match="p_large"):
        metropolis.MetropolisParams.make(1.5)
    with pytest.raises(ValueError, match="scale_min"):
        metropolis.MetropolisParams.make(0.3, 0.01, 0.1)
    with pytest.raises(ValueError, match="mutation"):
        metropolis.MetropolisOptions(mutation="cauchy")
    with pytest.raises(ValueError, match="steps"):
        metropolis.run(_cosine_target, 1, seed=0, chains=1, steps=0)


# --- emcee ensemble -------------------------------------------------------------


def test_ensemble_walker_count_is_validated():
    with pytest.raises(ValueError, match="nwalkers must be even"):
        ensemble.check_walkers(13, 4)
    with pytest.raises(ValueError, match=r"nwalkers must be >= 2 \* dim = 8"):
        ensemble.check_walkers(6, 4)
    assert ensemble.check_walkers(8, 4) == 8
    scene = analytic.cap_sphere(albedo=0.5, area_fraction=0.3)
    space = pss.build(scene, 2, query=RAY)  # d = 4
    with pytest.raises(ValueError, match="nwalkers"):
        ensemble.run(space, scene, nwalkers=6, steps=10, seed=0)


def test_ensemble_log_prob_and_a_short_run(seed):
    scene = analytic.cap_sphere(albedo=0.5, area_fraction=0.3)
    space = pss.build(scene, 1, query=RAY, last_emitter_weight=0.0)  # f = 0 off cap
    log_prob = ensemble.log_prob_function(space, scene)
    u = np.array([[0.9, 0.5], [0.1, 0.5], [1.0, 0.5], [-1e-9, 0.5]])
    lp = log_prob(u)
    assert lp.dtype == np.float64 and lp.shape == (4,)
    # sample_uniform_sphere: z = 1 - 2 u[0]; the cap (a = 0.3) is z >= 0.4, u[0] <= 0.3
    assert np.isfinite(lp[1]) and np.isneginf(lp[0]) and np.all(np.isneginf(lp[2:]))
    res = ensemble.run(space, scene, nwalkers=8, steps=60, seed=seed)
    assert res.chain.shape == (60, 8, 2)
    assert np.all(np.isfinite(res.log_prob))  # walkers never leave the support
    assert 0.0 < res.acceptance_fraction.mean() <= 1.0
    assert res.tau is None and res.message.startswith(diagnostics.TOO_SHORT)


# --- diagnostics ----------------------------------------------------------------


def test_ess_is_refused_for_a_chain_shorter_than_50_tau(seed):
    rng = np.random.default_rng(seed)
    phi, n = 0.99, 2000  # AR(1): tau = (1 + phi) / (1 - phi) = 199
    x = np.zeros((4, n))
    for t in range(1, n):
        x[:, t] = phi * x[:, t - 1] + rng.normal(size=4)
    cm = diagnostics.chain_mean(x)
    assert cm.message.startswith(diagnostics.TOO_SHORT)
    assert cm.stderr is None and cm.ess is None and cm.tau is None
    assert cm.tau_estimate > 20  # emcee's estimate is still reported
    white = rng.normal(size=(4, 5000))
    ok = diagnostics.chain_mean(white)
    assert ok.ok and 0.8 < ok.tau < 1.25
    np.testing.assert_allclose(ok.stderr, white.std() / np.sqrt(white.size), rtol=0.15)
    assert abs(ok.ess - white.size / ok.tau) < 1e-6
    const = diagnostics.chain_mean(np.ones((2, 100)))
    assert const.stderr == 0.0 and const.tau == 1.0


def test_combine_is_b_times_the_histogram_with_the_delta_method_error(seed):
    scene = analytic.cap_sphere(albedo=0.5, area_fraction=0.3)
    cam = Camera((0.0, 0.0, -0.3), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 60.0, 3, 1)
    space = pss.build(scene, 1, camera=cam)  # P = 3
    rng = np.random.default_rng(seed)
    pixel = rng.choice([0, 1], size=(4, 4000), p=[0.25, 0.75])  # pixel 2: never
    ratio = np.ones((4, 4000, 3))
    b = estimate.Normalization(0.2, 0.002, 0.0, np.zeros(3), 10_000, 0.0)
    pix = estimate.combine(space, b, ratio, pixel)
    fractions = np.array([np.mean(pixel == j) for j in range(3)])
    np.testing.assert_allclose(pix.luminance, 3 * 0.2 * fractions)
    assert pix.unvisited == (2,) and not pix.messages and np.isnan(pix.stderr[2])
    se_m = np.sqrt(fractions[0] * (1 - fractions[0]) * pix.tau[0] / pixel.size)
    rel = np.sqrt(0.01**2 + (se_m / fractions[0]) ** 2)  # (s_b/b)² + (s_m/m)²
    np.testing.assert_allclose(pix.stderr[0], pix.luminance[0] * rel, rtol=1e-3)
    assert 0.8 < pix.tau[0] < 1.25  # iid pixels: tau ≈ 1


# --- study config ---------------------------------------------------------------

STUDY = """
kind = "mcmc-study"
seed = 1
[scene]
type = "mesh"
path = "cornell-box"
width = 4
height = 4
[study]
k = [1, 2]
[mcmc]
chains = 8
"""


def test_study_config_is_strict():
    cfg = studies.loads(STUDY, "s.toml")
    assert isinstance(cfg, study.StudyConfig) and cfg.k == (1, 2) and cfg.chains == 8
    assert cfg.with_overrides(samples=64, seed=5).spp == 64
    cases = {
        "mcmc.walkers": STUDY + "walkers = 3\n",
        "mcmc.p_large": STUDY + "p_large = 1.5\n",
        "ensemble.walkers": STUDY + "[ensemble]\nwalkers = 9\n",
        "study.k": STUDY.replace("k = [1, 2]", "k = [0]"),
        "scene.type": STUDY.replace('type = "mesh"', 'type = "cap"'),
    }
    for key, text in cases.items():
        with pytest.raises(config.ConfigError, match=f"s.toml: {key}:"):
            studies.loads(text, "s.toml")


# --- the ensemble's error model -------------------------------------------------


def test_ensemble_mean_counts_the_cross_walker_correlation(seed):
    # W walkers sharing one AR(1) factor plus their own white noise: the walkers
    # are correlated with each other, and only the walker-averaged series sees it
    rng = np.random.default_rng(seed)
    walkers, steps, phi = 8, 20_000, 0.9
    common = np.zeros(steps)
    shocks = rng.normal(size=steps)
    for t in range(1, steps):
        common[t] = phi * common[t - 1] + shocks[t]
    x = common[None, :] + 2.0 * rng.normal(size=(walkers, steps))
    # exact Var(mean): the common part's σ_c² τ_c / T plus the noise's 4 / (W T)
    var_c = 1.0 / (1.0 - phi**2)
    tau_c = (1.0 + phi) / (1.0 - phi)
    exact = np.sqrt(var_c * tau_c / steps + 4.0 / (walkers * steps))
    coupled = diagnostics.ensemble_mean(x)
    independent = diagnostics.chain_mean(x)
    assert coupled.ok and independent.ok
    assert coupled.mean == independent.mean
    np.testing.assert_allclose(coupled.stderr, exact, rtol=0.25)
    assert independent.stderr < 0.5 * exact  # walkers-as-chains: optimistic
    # tau is the effective time per walker-step: stderr² = σ² τ / n
    np.testing.assert_allclose(coupled.stderr**2,
                               coupled.variance * coupled.tau / x.size)  # fmt: skip
    np.testing.assert_allclose(coupled.ess, x.size / coupled.tau)
    # independent walkers: both models agree (τ_eff ≈ τ ≈ 1 for white noise)
    white = rng.normal(size=(8, 5000))
    a, b = diagnostics.ensemble_mean(white), diagnostics.chain_mean(white)
    np.testing.assert_allclose(a.stderr, b.stderr, rtol=0.2)
    assert 0.7 < a.tau < 1.4
    const = diagnostics.ensemble_mean(np.ones((4, 100)))
    assert const.stderr == 0.0 and const.tau == 1.0
    short = diagnostics.ensemble_mean(np.tile(common[:400], (4, 1)))
    assert short.message.startswith(diagnostics.TOO_SHORT) and short.stderr is None


def test_combine_coupled_uses_the_walker_averaged_series(seed):
    scene = analytic.cap_sphere(albedo=0.5, area_fraction=0.3)
    cam = Camera((0.0, 0.0, -0.3), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 60.0, 2, 1)
    space = pss.build(scene, 1, camera=cam)  # P = 2
    rng = np.random.default_rng(seed)
    # every walker sits in the same pixel at a step (perfectly coupled walkers)
    column = rng.choice([0, 1], size=4000)
    pixel = np.tile(column, (8, 1))
    ratio = np.ones((8, 4000, 3))
    b = estimate.Normalization(0.2, 0.0, 0.0, np.zeros(3), 10_000, 0.0)
    old = estimate.combine(space, b, ratio, pixel)
    new = estimate.combine(space, b, ratio, pixel, coupled=True)
    np.testing.assert_allclose(new.luminance, old.luminance)
    # 8 copies of one chain are worth one chain: the error is √8 times larger
    np.testing.assert_allclose(new.stderr / old.stderr, np.sqrt(8.0), rtol=0.1)
    np.testing.assert_allclose(new.tau, 8.0 * old.tau, rtol=0.2)


# --- commands that do not apply to a study config -------------------------------


CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@pytest.mark.parametrize("command", ["calibrate", "test"])
def test_calibrate_and_test_refuse_a_study_config(command, tmp_path, capsys):
    from mcrender import cli

    path = tmp_path / "study.toml"
    path.write_text(STUDY, encoding="utf-8")
    out = tmp_path / "out"
    argv = [command, str(path)] + (["-o", str(out)] if command == "calibrate" else [])
    assert cli.main(argv) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert str(path) in lines[0] and f"mcrender {command}" in lines[0]
    assert "experiment configs with analytic scenes" in lines[0]
    assert "mcmc-study" in lines[0]
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == [
        "study.toml"
    ]
    # an experiment config is not refused by the guard
    from mcrender.studies import calibration

    calibration.require_experiment(config.load(CONFIGS / "calibration.toml"), command)
