"""Unit tests of the variance-versus-q fit (mcrender.mcmc.fit): model, likelihood,
validation of the fit's settings and of the config keys that ask for it."""

import itertools

import numpy as np
import pytest

from mcrender import studies
from mcrender.config import ConfigError
from mcrender.scenes import analytic
from mcrender.stats import fit
from mcrender.termination import RouletteConfig

Q = np.array([0.03, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9])

CASES = [
    c
    for c in itertools.product(
        ("furnace", "cap"),
        ("cosine", "uniform"),
        (False, True),
        ("collision", "terminal"),
        (0, 1, 3),
        (True, False),
    )  # fmt: skip
    # outside the closed form's domain: uniform sampling without NEE on the cap; a
    # furnace query always starts in the emitter
    if not (c[0] == "cap" and c[1] == "uniform" and not c[2])
    and not (c[0] == "furnace" and not c[5])
]


@pytest.mark.parametrize("kind,ds,nee,scoring,n0,in_cap", CASES)
def test_model_reproduces_estimator_moments_at_the_true_theta(
    kind, ds, nee, scoring, n0, in_cap
):
    scene = analytic.cap_sphere(1.0, 0.7, 1.3, 1.0 if kind == "furnace" else 0.25)
    model, truth = fit.sphere_model(scene, nee, ds, scoring, n0, in_cap)
    theta = np.array([[truth[n] for n in model.free]])
    got = fit.model_moments(model, model.params(theta), Q)
    for i, q in enumerate(Q):
        surv = RouletteConfig(float(q), n0).survival(0.7, True)
        th = analytic.estimator_moments(scene, surv, ds, nee, scoring, in_cap)
        assert bool(got.finite[0, i]) == th.finite_variance
        np.testing.assert_allclose(got.mean[0, i], th.mean, rtol=1e-12)
        np.testing.assert_allclose(got.rays[0, i], th.rays_per_sample, rtol=1e-12)
        if th.finite_variance:
            np.testing.assert_allclose(got.variance[0, i], th.variance, rtol=1e-10)
        else:
            assert np.isinf(got.variance[0, i])


@pytest.mark.parametrize("n0,memory", [(0, 0.0), (2, 0.0), (2, 0.6), (5, 0.3)])
def test_cost_model_is_the_series_with_escapes(n0, memory):
    free = ("hit", "first_hit", "hit_memory")
    model = fit.RouletteModel(nee=True, start_depth=n0, free=free)
    h, h1, q = 0.8, 0.5, 0.3
    theta = np.array([[h, h1, memory]])
    got = fit.model_moments(model, model.params(theta), np.array([q]))
    # E[S] = sum_j P(continue at vertex j): p_i = 1 (i < N0), 1 - q after; the ray
    # leaving vertex i hits with h_i = h + (h1 - h) memory^i
    k = np.arange(400)
    p = np.where(k < n0, 1.0, 1.0 - q)
    h_i = h + (h1 - h) * memory**k
    reach = np.concatenate([[1.0], np.cumprod(h_i)[:-1]])
    bounces = np.sum(np.cumprod(p) * reach)
    np.testing.assert_allclose(got.rays[0, 0], 1 + 2 * bounces, rtol=1e-9)


def _noiseless(model, truth, rel=0.05):
    theta = np.array([[truth[n] for n in model.free]])
    m = fit.model_moments(model, model.params(theta), Q)
    finite = m.finite[0]
    var = np.where(finite, m.variance[0], 10.0)  # a heavy-tail "measurement"
    return fit.MeasuredPoints(
        q=Q, variance=var, variance_stderr=rel * var, reliable=finite,
        rays=m.rays[0], rays_stderr=0.01 * m.rays[0], mean=float(m.mean[0, 0]),
        mean_stderr=1e-3 * float(m.mean[0, 0]),
    )  # fmt: skip


def test_likelihood_is_maximal_at_the_truth_on_noiseless_data():
    scene = analytic.cap_sphere(albedo=0.7, area_fraction=0.3)
    model, truth = fit.sphere_model(scene, nee=False, start_depth=1)
    data = _noiseless(model, truth)
    assert (~data.reliable).any()  # lower bounds in the infinite-variance region
    t = np.array([truth[n] for n in model.free])
    ll0 = fit.log_likelihood(model, data, t[None])[0]
    assert ll0 == pytest.approx(0.0, abs=1e-9)
    rng = np.random.default_rng(0)
    for step in (1e-3, 1e-2, 1e-1):
        near = t * (1 + step * rng.standard_normal((64, t.size)))
        assert np.all(fit.log_likelihood(model, data, near) < ll0)
    x = fit._optimum(model, data, np.random.default_rng(1))
    best = fit._natural(model, data, x)
    np.testing.assert_allclose(best, t, rtol=2e-3)


def test_lower_bounds_and_infinite_model_variance():
    scene = analytic.cap_sphere(albedo=0.7, area_fraction=0.3)
    model, truth = fit.sphere_model(scene, nee=False)
    data = _noiseless(model, truth)
    t = np.array([[truth[n] for n in model.free]])
    # a reliable point where the model's variance is infinite is impossible
    forced = data._replace(reliable=np.ones_like(data.reliable))
    assert fit.log_likelihood(model, forced, t)[0] == -np.inf
    # a lower bound far above a finite model variance costs a lot
    low = data._replace(variance=np.where(data.reliable, data.variance * 100, 10.0),
                        reliable=np.zeros_like(data.reliable))  # fmt: skip
    assert fit.log_likelihood(model, low, t)[0] < -100


def test_q_star_matches_a_scan_of_the_closed_form():
    scene = analytic.cap_sphere(albedo=0.7, area_fraction=0.3)
    model, truth = fit.sphere_model(scene, nee=False, start_depth=1)
    grid = np.linspace(0.01, 0.6, 591)
    theta = np.array([[truth[n] for n in model.free]])
    got = fit.q_star(model, model.params(theta), grid)[0]
    eff = []
    for q in grid:
        surv = RouletteConfig(float(q), 1).survival(0.7, True)
        th = analytic.estimator_moments(scene, surv, "cosine", False, "collision")
        eff.append(1 / (th.variance * th.rays_per_sample) if th.finite_variance else 0)
    assert got == grid[int(np.argmax(eff))]


def test_chain_too_short_is_refused():
    scene = analytic.cap_sphere(albedo=0.7, area_fraction=0.3)
    model, truth = fit.sphere_model(scene, nee=False, start_depth=1)
    data = _noiseless(model, truth)
    with pytest.raises(fit.ChainTooShort, match="autocorrelation"):
        fit.fit_variance_vs_q(
            data, model, np.random.default_rng(2), burn=10, steps=40, max_steps=40
        )


@pytest.mark.parametrize(
    "kwargs,words",
    [
        ({"free": ("rho", "albedo")}, "unknown parameter 'albedo'"),
        ({"free": ()}, "at least one"),
        ({"free": ("rho", "rho")}, "repeated"),
        ({"free": ("first",), "nee": False}, "collision scoring with NEE"),
        ({"scoring": "absorbing"}, "scoring"),
        ({"start_depth": -1}, "start_depth"),
        ({"cost_tolerance": 1.5}, "cost_tolerance"),
        ({"values": {"rho": 0.5}}, "missing the fixed value"),
    ],
)
def test_model_settings_are_validated(kwargs, words):
    args = {"nee": True, **kwargs}
    with pytest.raises(fit.FitError, match=words):
        fit.RouletteModel(**args)


def test_walkers_and_rows_are_validated():
    scene = analytic.cap_sphere(albedo=0.7, area_fraction=0.3)
    model, truth = fit.sphere_model(scene, nee=False)
    data = _noiseless(model, truth)
    with pytest.raises(fit.FitError, match="walkers must be even"):
        fit.fit_variance_vs_q(data, model, np.random.default_rng(0), walkers=7)
    with pytest.raises(fit.FitError, match="walkers must be even"):
        fit.fit_variance_vs_q(data, model, np.random.default_rng(0), walkers=4)
    row = {"variant": "a", "scene_label": "s", "termination": "roulette", "q": 0.1,
           "variance": 1.0, "variance_stderr": 0.1, "rays_per_sample": 3.0,
           "rays_stderr": 0.01, "mean": 1.0, "stderr": 0.01}  # fmt: skip
    with pytest.raises(fit.FitError, match="mix several values of 'variant'"):
        fit.points_from_rows([row, {**row, "variant": "b"}])
    with pytest.raises(fit.FitError, match="at least 3"):
        fit.points_from_rows([row, {**row, "q": 0.2}])
    with pytest.raises(fit.FitError, match="no 'rays_stderr'"):
        fit.points_from_rows([{**row, "rays_stderr": None}] * 3)
    rows = [{**row, "q": q, "reliable": q < 0.3} for q in (0.1, 0.2, 0.3, 0.4)]
    rows[1]["finite_variance_theory"] = False
    points = fit.points_from_rows(rows)
    assert points.reliable.tolist() == [True, False, False, False]


BASE = """
samples = 100
[scene]
type = "cap"
[[estimators]]
termination = "roulette"
q = [0.1, 0.5]
"""


def test_config_fit_keys():
    cfg = studies.loads(BASE + '[plot]\nkind = "variance-vs-q"\nfit = true\n'
                        "fit_cost_tolerance = 0.02\n", "f.toml")  # fmt: skip
    assert cfg.study.fit and cfg.study.fit_cost_tolerance == 0.02
    assert studies.build(cfg).independent_streams
    plain = studies.loads(BASE + '[plot]\nkind = "variance-vs-q"\n', "f.toml")
    assert not plain.study.fit and not studies.build(plain).independent_streams


@pytest.mark.parametrize(
    "plot,key,words",
    [
        ('kind = "variance-vs-q"\nfit = 1', "plot.fit", "true or false"),
        ('kind = "mean-ci"\nfit = true', "plot.fit", "unknown key"),
        ('kind = "variance-vs-q"\nfit_cost_tolerance = 0.1', "plot.fit_cost_tolerance",
         "needs fit = true"),
        ('kind = "variance-vs-q"\nfit = true\nfit_cost_tolerance = 1.5',
         "plot.fit_cost_tolerance", "[0, 1)"),
        ('kind = "variance-vs-q"\nfit = true\nfit_cost_tolerance = "x"',
         "plot.fit_cost_tolerance", "must be a number"),
        ('kind = "variance-vs-q"\nfits = true', "plot.fits", "unknown key"),
    ],
)  # fmt: skip
def test_config_fit_errors_name_the_key(plot, key, words):
    with pytest.raises(ConfigError) as err:
        studies.loads(BASE + "[plot]\n" + plot + "\n", "bad.toml")
    assert err.value.key == key and words in err.value.message


def test_runner_fits_the_sweep_and_the_plot_draws_it(tmp_path):
    from mcrender.studies import variance_vs_q

    text = BASE.replace("q = [0.1, 0.5]", "q = [0.1, 0.2, 0.3, 0.45, 0.7]")
    text = text.replace("samples = 100", "samples = 4000\nseed = 5")
    cfg = studies.loads(text + '[plot]\nkind = "variance-vs-q"\nfit = true\n',
                        "f.toml")  # fmt: skip
    result = studies.build(cfg).run(cfg)
    assert all(r.rays_stderr > 0 for r in result.rows)
    (entry,) = result.analysis["fits"]
    summary = entry["fit"]
    assert set(summary["theta"]) == {"rho", "emission", "fraction"}
    low, high = summary["q_star"]["ci95"]
    assert 0.1 <= low <= summary["q_star"]["median"] <= high <= 0.7
    assert 0.1 <= summary["exact_q_star"] <= 0.7  # from the closed-form curve
    assert len(summary["bands"]["variance"]) == 5
    paths = variance_vs_q.variance_vs_q(
        result.rows, result.analysis["theory_curves"], tmp_path / "v",
        fits=result.analysis["fits"],
    )  # fmt: skip
    assert all(p.stat().st_size > 0 for p in paths)
