"""The learned policies ``ears`` and ``adrrs``, their cache, training and scene.

Fast and deterministic (small training budgets, fixed seeds):

* untrained, both policies are throughput roulette (every code path works);
* the cache's scatter-adds, winsorising and cell lookup;
* both policies roulette where the cached future is small and split where it is
  large (count > 1 happens), and a policy whose factor never drops below 1 (the
  known failure of released code: roulette silently off) is caught by the same check;
* trained on the cap sphere, EARS's factors after the first vertex are ρ (its
  weight-window fixed point) and the closed-form efficiency of what it learns is
  compared with the efficiency-optimal constant q* of the variance-vs-q study;
* training addresses are disjoint from the render's; configs, labels, registry;
* the skylight-room generator reproduces the shipped scene.
"""

from __future__ import annotations

import math
from importlib import resources

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import schema
from mcrender import termination as T
from mcrender.estimators import path
from mcrender.scenes import analytic, mesh, skylight
from mcrender.stats import harness
from mcrender.studies.variance_vs_q import THEORY_Q
from mcrender.termination import cache as cache_lib
from mcrender.termination import training
from mcrender.types import Ray

RAY = Ray(np.zeros(3, np.float32), np.array([0.0, 0.0, 1.0], np.float32))
RHO = 0.6


def _cap():
    return analytic.cap_sphere(albedo=RHO, area_fraction=0.3)


def _factors(policy, throughput, points, depth=1):
    tp = jnp.broadcast_to(jnp.asarray(throughput, jnp.float32), points.shape)

    def one(t, p):
        return T.survival_probability(policy, t, depth, p, jnp.zeros(3))

    return np.asarray(jax.vmap(one)(tp, jnp.asarray(points, jnp.float32)))


def _sphere_points(n, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def does_roulette_and_split(factors) -> tuple[bool, bool]:
    """(some factor < 1, some factor > 1): a learned policy must do both."""
    f = np.asarray(factors)
    return bool(np.any(f < 1.0 - 1e-6)), bool(np.any(f > 1.0 + 1e-6))


# --- untrained: throughput roulette -----------------------------------------------


@pytest.mark.parametrize(
    "cfg", [T.EarsConfig(), T.AdrrsConfig()], ids=["ears", "adrrs"]
)
def test_untrained_policies_are_throughput_roulette(cfg):
    policy = cfg.build(_cap())
    ref = T.ThroughputRoulette(0, T.ears.FALLBACK_SURVIVAL)
    pts = _sphere_points(64)
    for t in ([0.3, 0.2, 0.1], [0.9, 1.2, 0.5], [0.0, 0.0, 0.0]):
        np.testing.assert_array_equal(_factors(policy, t, pts), _factors(ref, t, pts))
    assert policy.policy.max_factor == T.split.R_MAX
    assert "records=0" in T.describe(policy)


def test_untrained_policy_runs_in_the_path_estimator():
    est, params = path.PathConfig(nee=True).build(T.EarsConfig().build(_cap()))
    values, _ = harness.samples(est, _cap(), RAY, params, 64, seed=1)
    assert np.all(np.isfinite(np.asarray(values)))


# --- the cache ----------------------------------------------------------------------


def test_cache_accumulates_and_winsorises():
    cache = cache_lib.empty(((0, 0, 0), (1, 1, 1)), resolution=2, min_count=1)
    p = jnp.array([[0.1, 0.1, 0.1], [0.9, 0.9, 0.9]], jnp.float32)
    cells = jax.vmap(lambda q: cache_lib.cell_index(cache, q, 0))(p)
    assert int(cells[0]) == 0 and int(cells[1]) == 7
    # 30 records of 1 in cell 0 and one firefly of 1e6: clamped at 20 x the mean
    cell = jnp.array([0] * 31 + [7], jnp.int32)
    value = jnp.array([1.0] * 30 + [1e6, 2.0], jnp.float32)
    cost = jnp.full(32, 3.0, jnp.float32)
    valid = jnp.ones(32, bool).at[-1].set(True)
    out = cache_lib.accumulate(cache, cell, value, cost, valid, 20.0, 1.0)
    out = cache_lib.with_query_stats(out, 1.0, 1.0, 1.0)
    s0 = cache_lib.lookup(out, p[0], 0)
    s7 = cache_lib.lookup(out, p[1], 5)  # one depth bin: every depth reads it
    assert float(out.count.reshape(-1)[0]) == 31
    provisional = (30.0 + 1e6) / 31.0
    assert float(s0.mean) == pytest.approx((30.0 + 20.0 * provisional) / 31, 1e-5)
    assert float(s7.mean) == 2.0 and float(s7.second) == 4.0 and float(s7.cost) == 3
    assert bool(s0.known) and bool(s7.known)
    # unknown without the query statistics
    assert not bool(cache_lib.lookup(cache, p[0], 0).known)


def test_cache_bounds_and_size_limits():
    lo, hi = cache_lib.scene_bounds(mesh.load("cornell-box").scene)
    assert np.all(lo < -0.99) and np.all(hi > 0.99)
    with pytest.raises(ValueError, match="cells"):
        cache_lib.empty(_cap(), resolution=200)
    with pytest.raises(schema.SettingError):
        T.EarsConfig(resolution=64, depth_bins=16)


# --- roulette and splitting where they should -------------------------------------


def _two_cell_cache():
    """x < 0.5: a cell whose future is bright (M2 = 100), x >= 0.5: dark (M2 = 1e-4);
    I = 1, V = 1, C = 4, c = 2."""
    cache = cache_lib.empty(((0, 0, 0), (1, 1, 1)), resolution=2, min_count=1)
    cells = jnp.array([0, 4], jnp.int32)  # (i=0, j=0, k=0) and (i=1, j=0, k=0)
    value = jnp.array([10.0, 0.01], jnp.float32)
    cache = cache_lib.accumulate(
        cache, cells, value, jnp.full(2, 2.0), jnp.ones(2, bool), 1e9, 1.0
    )
    return cache_lib.with_query_stats(cache, 1.0, 1.0, 4.0)


BRIGHT = np.array([[0.25, 0.25, 0.25]])
DARK = np.array([[0.75, 0.25, 0.25]])


@pytest.mark.parametrize("name", ["ears", "adrrs"])
def test_policies_roulette_where_dark_and_split_where_bright(name):
    cache = _two_cell_cache()
    policy = T.EARS(cache) if name == "ears" else T.ADRRS(cache)
    t = [0.5, 0.5, 0.5]
    bright, dark = _factors(policy, t, BRIGHT)[0], _factors(policy, t, DARK)[0]
    assert dark < 1.0 < bright
    if name == "ears":  # r = T sqrt(M2 C / (V c)) = 0.5 sqrt(100 * 2) = 7.07
        assert bright == pytest.approx(0.5 * math.sqrt(200.0), 1e-5)
        assert dark == pytest.approx(0.05)  # r_min
    else:  # t = T M1 / I = 5 above the window's 2s/(1+s) = 1.67: r = 5
        assert bright == pytest.approx(5.0, 1e-5)
    # count > 1 happens, E[count] = r
    u = jnp.linspace(0.0, 1.0, 1000, endpoint=False)
    v = T.vertex(jnp.int32(1), jnp.asarray(t, jnp.float32), jnp.asarray(BRIGHT[0]))
    counts = np.asarray(jax.vmap(lambda x: T.decide(policy, v, x).count)(u))
    assert counts.max() > 1 and counts.mean() == pytest.approx(bright, abs=2e-3)
    assert does_roulette_and_split([bright, dark]) == (True, True)


def test_roulette_always_off_is_detected():
    """The failure of released code: survival probabilities always >= 1, so
    roulette is silently off.  The check must flag it (negative control), and
    trained policies must pass it."""
    cache = _two_cell_cache()

    def broken(params, v):  # the factor of EARS floored at 1
        return jnp.maximum(T.ears.ears_factor(params, v), 1.0)

    policy = T.bind(T.TerminationPolicy("broken", broken, 8.0), T.EARS(cache).params)
    pts = np.concatenate([BRIGHT, DARK])
    assert does_roulette_and_split(_factors(policy, [0.5] * 3, pts)) == (False, True)
    good = does_roulette_and_split(_factors(T.EARS(cache), [0.5] * 3, pts))
    assert good == (True, True)


# --- the cap sphere: what EARS learns against the closed-form optimum ------------


@pytest.fixture(scope="module")
def cap_ears():
    cfg = T.EarsConfig(train_samples=1 << 13, train_iterations=3)
    result = cfg.train(path.PathConfig(nee=False), _cap(), RAY, seed=7)
    return cfg, result


def _closed_form_q_star(scene):
    """argmax_q 1 / (V(q) C(q)) of constant roulette from depth 0 on the closed
    forms of the variance-vs-q study (its THEORY_Q grid)."""
    best, q_best = -1.0, None
    for q in THEORY_Q:
        survival = T.RouletteConfig(float(q)).survival(RHO, True)
        m = analytic.estimator_moments(scene, survival)
        if m.finite_variance and m.variance > 0:
            eff = 1.0 / (m.variance * m.rays_per_sample)
            if eff > best:
                best, q_best = eff, float(q)
    return q_best, best


def test_ears_on_the_cap_sphere_learns_survival_rho_after_the_first_vertex(cap_ears):
    """On the sphere every cell is alike, so r_k = K T_k and, with T_{k+1} = ρ T_k /
    r_k, r_k = ρ for k >= 1 (module doc of termination.ears).  Measured: the factors
    the trained policy gives along the deterministic throughput sequence, averaged
    over vertices uniform on the sphere; their closed-form efficiency is compared
    with the constant-q optimum (q* is global, EARS's model local: EARS may do
    better or worse, the test reports both and bounds the gap)."""
    cfg, result = cap_ears
    policy = cfg.bind(result.cache)
    scene = _cap()
    pts = _sphere_points(512)
    first_point = np.array([[0.0, 0.0, 1.0]])
    t = RHO
    factors = []
    for k in range(6):
        where = first_point if k == 0 else pts
        r = float(np.mean(_factors(policy, [t] * 3, where, depth=k)))
        factors.append(r)
        t = t * RHO / r
    tail = np.array(factors[1:])
    np.testing.assert_allclose(tail, RHO, rtol=0.15)
    q_star, eff_star = _closed_form_q_star(scene)
    ears = analytic.estimator_moments(scene, np.array(factors[:2] + [RHO]))
    eff_ears = 1.0 / (ears.variance * ears.rays_per_sample)
    print(f"EARS factors {np.round(factors, 3)}; closed-form q* = {q_star:.3g} "
          f"(survival {1 - q_star:.3g}), efficiency {eff_star:.4g}; EARS's "
          f"(r_0={factors[0]:.3g}, then {RHO}) {eff_ears:.4g}")  # fmt: skip
    assert 0.0 < q_star < 1.0
    assert 0.5 < eff_ears / eff_star < 2.0


def test_trained_policy_roulettes_and_splits_somewhere(cap_ears):
    cfg, result = cap_ears
    policy = cfg.bind(result.cache)
    pts = _sphere_points(256)
    low = _factors(policy, [0.05] * 3, pts)
    high = _factors(policy, [5.0] * 3, pts)
    assert does_roulette_and_split(np.concatenate([low, high])) == (True, True)
    summary = cache_lib.summary(result.cache)
    assert summary["filled_cells"] > 0 and summary["train_seconds"] > 0
    assert len(result.history) == 3 and result.samples_per_query == 1 << 13


# --- addresses, configs, registry ---------------------------------------------------


def test_training_addresses_are_disjoint_from_the_render():
    words = {training.training_seed(s, i) for s in range(20) for i in range(8)}
    assert len(words) == 160 and not (words & set(range(20)))


def test_registered_with_settings_labels_and_columns():
    assert T.BUILTIN["ears"] is T.EarsConfig and T.BUILTIN["adrrs"] is T.AdrrsConfig
    assert {"resolution", "train_iterations", "r_min", "r_max"} <= T.EarsConfig.keys()
    assert "window" in T.AdrrsConfig.keys()
    cfg = T.AdrrsConfig(window=3.0, r_max=1.0)
    assert cfg.build().policy.max_factor == 1.0  # roulette only: no branch stack
    assert cfg.columns()["window"] == 3.0 and "s=3" in cfg.label
    assert cfg.unbiased
    with pytest.raises(ValueError):
        T.EARS(cache_lib.empty(_cap()), r_min=0.0)


def test_trained_takes_a_camera(tmp_path):
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(4, 4)
    cfg = T.AdrrsConfig(resolution=4, train_iterations=1, train_samples=64)
    policy = cfg.trained(path.PathConfig(nee=True), loaded.scene, cam, seed=1,
                         record_depth=4)  # fmt: skip
    s = cache_lib.summary(policy.params.cache)
    assert s["records"] > 0 and s["query_mean"] > 0
    rays = training.camera_queries(cam)
    assert rays.origin.shape == (16, 3)


# --- the scene ------------------------------------------------------------------------


def test_skylight_generator_reproduces_the_shipped_scene(tmp_path):
    skylight.write(tmp_path)
    shipped = resources.files("mcrender") / "data" / "scenes" / skylight.NAME
    for name in ("scene.obj", "scene.mtl", "camera.json"):
        assert (tmp_path / name).read_text() == (shipped / name).read_text(), name
    loaded = mesh.load(skylight.NAME)
    assert skylight.NAME in mesh.builtin_scenes()
    assert loaded.scene.v0.shape[0] < 500 and loaded.camera is not None


# --- per-pixel normalisation --------------------------------------------------------


def test_query_stats_read_the_vertex_query_with_the_image_wide_fallback():
    cache = cache_lib.with_query_stats(
        _two_cell_cache(), 1.0, 1.0, 4.0,
        (np.array([2.0, 0.0, 0.5]), np.array([4.0, 0.0, 0.25]),
         np.array([8.0, 0.0, 2.0])),
    )  # fmt: skip
    for query, want in [(0, (2.0, 4.0, 8.0)), (1, (1.0, 1.0, 4.0)),
                        (2, (0.5, 0.25, 2.0)), (7, (1.0, 1.0, 4.0))]:  # fmt: skip
        got = cache_lib.query_stats(cache, jnp.uint32(query))
        np.testing.assert_allclose([float(x) for x in got], want)
    # EARS: r = T sqrt(M2 C_q / (V_q c)); query 2 has C/V = 8 against 4 at query 1
    policy = T.EARS(cache)
    t = jnp.full(3, 0.05, jnp.float32)

    def r(query):
        v = T.vertex(jnp.int32(1), t, jnp.asarray(BRIGHT[0]), None, jnp.uint32(query))
        return float(T.decide(policy, v, 0.0).factor)

    assert r(2) == pytest.approx(r(1) * math.sqrt(2.0), 1e-5)
    assert r(7) == pytest.approx(r(1), 1e-6)


def test_the_walks_pass_their_query_to_the_policy():
    """A factor of 0 at query 1 ends its walks at the first vertex; the other
    query's walks go on: the classic walk and the split walk (stack) alike."""
    rays = Ray(np.tile(RAY.origin, (2, 1)), np.tile(RAY.direction, (2, 1)))
    for top in (1.0, 2.0):

        def factor(params, v):
            return jnp.where(v.query == 1, 0.0, params)

        policy = T.bind(T.TerminationPolicy("by-query", factor, top), jnp.float32(0.5))
        run = harness.run(path.build(), _cap(), rays, path.PathParams(policy), 256,
                          seed=3)  # fmt: skip
        length = np.asarray(run.path_length.mean)
        assert length[1] == 0.0 and length[0] > 0.5, (top, length)


def test_training_on_an_image_learns_one_entry_per_pixel():
    loaded = mesh.load("cornell-box")
    cam = loaded.camera.with_resolution(4, 4)
    settings = path.PathConfig(nee=True)
    for per_pixel, queries in ((True, 16), (False, 1)):
        cfg = T.EarsConfig(resolution=4, train_iterations=2, train_samples=512,
                           per_pixel=per_pixel)  # fmt: skip
        cache = cfg.train(settings, loaded.scene, cam, seed=1).cache
        assert cache.pixel_mean.shape == (queries,)
        assert cache_lib.summary(cache)["queries"] == queries
        if per_pixel:
            assert np.all(np.asarray(cache.pixel_variance) > 0)
            assert np.all(np.asarray(cache.pixel_cost) >= 1.0)
    assert "image-norm" in T.EarsConfig(per_pixel=False).label
    # one query (a sphere row): one entry, the image-wide values
    result = T.EarsConfig(train_samples=256, train_iterations=1).train(
        settings, _cap(), RAY, seed=1
    )
    assert result.cache.pixel_mean.shape == (1,)
    got = cache_lib.query_stats(result.cache, jnp.uint32(0))
    want = (result.cache.query_mean, result.cache.query_variance,
            result.cache.query_cost)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_per_query_statistics_shrink_towards_the_image_wide_relative_values():
    mean, variance, rays = 2.0, 8.0, 4.0  # relative variance 2
    i_q, v_q, c_q = training._per_query(
        np.array([0.0, 1.0, 4.0]), 1e6, np.array([0.0, 2.0, 1e9]),
        np.array([1.0, 4.0, 10.0]), 2, mean, variance, rays,
    )  # fmt: skip
    # I_q: a million samples, nearly the query's own mean (a dark one stays > 0)
    assert 0.0 < i_q[0] < 1e-4 and i_q[1] == pytest.approx(1.0, 1e-5)
    # V_q from 2 samples: mostly the target 2 I_q^2, clamped to 1e3 times it
    assert v_q[1] == pytest.approx((2 * 2.0 + 8 * 2.0 * i_q[1] ** 2) / 10)
    assert v_q[2] == pytest.approx(1e3 * 2.0 * i_q[2] ** 2)
    assert c_q[0] == pytest.approx((2 * 1.0 + 8 * 4.0) / 10)
