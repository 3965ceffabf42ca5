"""Coverage of the Bayesian variance-versus-q fit on the cap sphere (exact truth known).

Measured points: the path estimator with NEE and uniform direction sampling on the cap
sphere (rho = 0.5, a = 0.3), roulette after N0 = 2 bounces, 12 values of q (4 of them
where the variance is infinite or its 4th moment is, which the tail diagnostics flag:
they enter as lower bounds), n = 20000 samples each with its own seed (independent
points, as the likelihood assumes).  The fit (emcee, fixed seed) frees rho and the NEE
emission term mu = rho a L_e; kappa = 4/3 is the known second moment of the uniform
sampler's weight.

Claim: the 99.9% credible intervals of rho, mu and q* cover the exact values (q* from
:func:`mcrender.scenes.analytic.estimator_moments`, maximised independently of the
fit's own model code), and the goodness of fit does not reject the right model at
1e-3.  alpha: the nominal miss rate of a 99.9% interval, 1e-3 per quantity, so
<= 4e-3 for the four checks together (union bound) for a calibrated posterior; the
seeds are fixed, so the outcome is repeatable.  (The 95% intervals of the summary
are what users read; a suite cannot afford their 5% false alarms per check.)

Negative controls (must be detected, by a goodness-of-fit p-value below 1e-3 or by a
95% interval that misses the truth):
* a cost model that ignores the shadow rays (1 ray per bounce instead of 2);
* the measured variances misscaled by 2 (a factor the model cannot absorb, since the
  mean pins mu / (1 - rho)).
"""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from mcrender import termination
from mcrender.estimators import path
from mcrender.scenes import analytic
from mcrender.stats import fit, harness, moments, tests
from mcrender.termination import RouletteConfig
from mcrender.types import Ray

pytestmark = pytest.mark.statistical

LEVEL = 0.999  # credible level of the coverage checks; nominal miss rate 1e-3 each
DETECT = 1e-3  # goodness-of-fit level of the negative controls
RAY = Ray(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
N = 20_000
N0 = 2
Q = np.array([0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.85])


@pytest.fixture(scope="module")
def setup(seed_for):
    seed = seed_for("test_fit_coverage.py::cap-sphere-sweep")
    scene = analytic.cap_sphere(albedo=0.5, area_fraction=0.3)
    in_cap = analytic.first_point_in_cap(scene, RAY)
    est = path.build(path.PathOptions(direction_sampling="uniform", nee=True))
    cols = []
    for i, q in enumerate(Q):
        params = path.PathParams(termination.RussianRoulette(float(q), N0))
        r = harness.run(est, scene, RAY, params, N, seed=(seed + i) % 2**32,
                        record_depth=1)  # fmt: skip
        y = moments.Moments(*(np.asarray(f)[0, 3] for f in r.estimate))
        cols.append((
            float(moments.variance(y)), float(moments.variance_stderr(y)),
            bool(tests.diagnose(y).reliable), float(r.rays.mean[0]),
            float(moments.stderr(r.rays)[0]), float(y.mean), float(moments.stderr(y)),
        ))  # fmt: skip
    var, var_se, ok, rays, rays_se, mean, mean_se = map(
        np.array, zip(*cols, strict=True)
    )
    best = int(np.argmin(np.where(ok, mean_se, np.inf)))
    points = fit.MeasuredPoints(
        Q, var, var_se, ok.astype(bool), rays, rays_se, mean[best], mean_se[best]
    )
    model, truth = fit.sphere_model(
        scene, nee=True, direction_sampling="uniform", start_depth=N0, in_cap=in_cap
    )
    return scene, in_cap, points, model, truth, seed


def _exact_q_star(scene, in_cap, lo, hi):
    def neg_log_eff(q):
        surv = RouletteConfig(float(q), N0).survival(0.5, True)
        th = analytic.estimator_moments(scene, surv, "uniform", True, "collision",
                                        in_cap)  # fmt: skip
        if not th.finite_variance:
            return 1e9
        return float(np.log(th.variance * th.rays_per_sample))

    return minimize_scalar(neg_log_eff, bounds=(lo, hi), method="bounded",
                           options={"xatol": 1e-5}).x  # fmt: skip


def _interval(x):
    """The central ``LEVEL`` credible interval of posterior samples ``x``."""
    return tuple(np.quantile(x, [(1 - LEVEL) / 2, (1 + LEVEL) / 2]))


def _covers(interval, value):
    return interval[0] <= value <= interval[1]


def test_posterior_covers_exact_theta_and_q_star(setup):
    scene, in_cap, points, model, truth, seed = setup
    assert (~points.reliable).sum() >= 3  # the infinite-variance side is exercised
    result = fit.fit_variance_vs_q(points, model, np.random.default_rng(seed))
    s = result.summary(bands=False)
    q_exact = _exact_q_star(scene, in_cap, float(Q.min()), float(Q.max()))
    assert 0.2 < q_exact < 0.35  # an interior optimum, not an edge of the sweep
    assert tuple(result.names) == tuple(model.free)
    for i, name in enumerate(result.names):
        interval = _interval(result.samples[:, i])
        assert _covers(interval, truth[name]), (name, interval, s["theta"])
    q_interval = _interval(result.q_star)
    assert _covers(q_interval, q_exact), (q_exact, q_interval, s["q_star"])
    assert s["p_value"] > DETECT  # the right model is not rejected
    assert s["walkers"] % 2 == 0 and s["walkers"] >= 2 * model.dim
    assert min(s["tau"].values()) > 0 and 0.1 < s["acceptance"] < 0.9


def test_negative_control_cost_without_shadow_rays(setup):
    scene, in_cap, points, model, truth, seed = setup
    wrong = fit.RouletteModel(**{**vars(model), "rays_per_bounce": 1.0})
    s = fit.fit_variance_vs_q(points, wrong, np.random.default_rng(seed)).summary(
        bands=False
    )
    q_exact = _exact_q_star(scene, in_cap, float(Q.min()), float(Q.max()))
    detected = s["p_value"] < DETECT or not _covers(s["q_star"]["ci95"], q_exact)
    assert detected, s


def test_negative_control_variance_misscaled(setup):
    scene, in_cap, points, model, truth, seed = setup
    doubled = points._replace(
        variance=2 * points.variance, variance_stderr=2 * points.variance_stderr
    )
    s = fit.fit_variance_vs_q(doubled, model, np.random.default_rng(seed)).summary(
        bands=False
    )
    missed = [n for n in model.free if not _covers(s["theta"][n]["ci95"], truth[n])]
    assert s["p_value"] < DETECT or missed, s
