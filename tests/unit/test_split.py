"""Splitting in the path walk: the branch stack, its bound, the split and per-depth
policies, their settings and their errors (fast, deterministic)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcrender import cli, config, plugins
from mcrender import termination as T
from mcrender.estimators import path
from mcrender.scenes import analytic
from mcrender.stats import harness
from mcrender.types import Ray

RAY = Ray(np.zeros(3, np.float32), np.array([0, 0, 1], np.float32))
FURNACE = analytic.furnace_sphere(albedo=0.5)
CAP = analytic.cap_sphere(albedo=0.6, area_fraction=0.3)


def _samples(policy, n=64, scene=FURNACE, seed=7, **options):
    est = path.build(path.PathOptions(**options))
    values, info = harness.samples(
        est, scene, RAY, path.PathParams(policy), n, seed=seed, record_depth=4
    )
    return np.asarray(values)[0], jax.tree.map(lambda x: np.asarray(x)[0], info)


# --- the walk without a stack is the walk of before -----------------------------------

# Per-sample values (16 samples, RGB float32, little-endian hex) of the cap sphere
# (albedo 0.6, a = 0.3), seed 7, recorded at commit 5c277bc, before the branch stack;
# three re-recorded when azimuths moved to warps.cos_sin_turns (835b248), which changed
# their last bits (at most 8.9e-8 relative, checked when re-recording).
GOLDEN = {
    "roulette": (
        {},
        lambda: (T.RussianRoulette(0.3, 1), None),
        (
            "cdcccc3fcdcccc3fcdcccc3f6a74a93f6a74a93f6a74a93fcdcccc3fcdcccc3fcdcccc3fca40"
            "fa3fca40fa3fca40fa3f0000803f0000803f0000803fcdcccc3fcdcccc3fcdcccc3f0000803f"
            "0000803f0000803f2855f03f2855f03f2855f03f0000803f0000803f0000803f0000803f0000"
            "803f0000803fcdcccc3fcdcccc3fcdcccc3fcdcccc3fcdcccc3fcdcccc3f1ed4c13f1ed4c13f"
            "1ed4c13f0000803f0000803f0000803fbc9c0240bc9c0240bc9c02401e1f09401e1f09401e1f"
            "0940"
        ),
    ),
    "roulette-uniform-nee-mis": (
        {"direction_sampling": "uniform", "nee": True, "mis": "balance"},
        lambda: (T.RussianRoulette(0.4), None),
        (
            "30f5913f30f5913f30f5913f932adb3f932adb3f932adb3fce189e3fce189e3fce189e3f0000"
            "803f0000803f0000803fdae89b3fdae89b3fdae89b3f0000803f0000803f0000803f0000803f"
            "0000803f0000803f0af528400af528400af528405ea2c83f5ea2c83f5ea2c83f0000803f0000"
            "803f0000803fbaa89b3fbaa89b3fbaa89b3f82e9973f82e9973f82e9973f0000803f0000803f"
            "0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000"
            "803f"
        ),
    ),
    "fixed-nee": (
        {"nee": True},
        lambda: (T.FixedDepth(3), None),
        (
            "8d28ad3f8d28ad3f8d28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8d28"
            "ad3f8d28ad3f8d28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f"
            "8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28"
            "ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8d28ad3f8d28ad3f8d28ad3f8e28ad3f8e28ad3f"
            "8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28ad3f8e28"
            "ad3f"
        ),
    ),
    "throughput-terminal": (
        {"scoring": "terminal"},
        lambda: (T.ThroughputRoulette(1), None),
        (
            "0000f83f0000f83f0000f83f0000803f0000803f0000803f0000f83f0000f83f0000f83f0000"
            "803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f"
            "0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000"
            "803f0000803f0000f83f0000f83f0000f83f0000f83f0000f83f0000f83f0100604001006040"
            "010060400000803f0000803f0000803f0100604001006040010060400000803f0000803f0000"
            "803f"
        ),
    ),
    "shadow-roulette": (
        {"nee": True, "shadow_roulette": True},
        lambda: (T.RussianRoulette(0.25), T.shadow_roulette(0.5, 0.2)),
        (
            "0000004000000040000000400000c03f0000c03f0000c03f0000c03f0000c03f0000c03f0000"
            "803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000c03f"
            "0000c03f0000c03f207e903f207e903f207e903f0000004000000040000000400000803f0000"
            "803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f0000803f"
            "0000803f0000803f0000803f0000803f0000c03f0000c03f0000c03f90794040907940409079"
            "4040"
        ),
    ),
}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_policies_that_do_not_split_give_the_same_values_as_before(name):
    options, make, hexes = GOLDEN[name]
    policy, shadow = make()
    params = (
        path.PathParams(policy) if shadow is None else path.PathParams(policy, shadow)
    )
    est = path.build(path.PathOptions(**options))
    values, _ = harness.samples(est, CAP, RAY, params, 16, seed=7, record_depth=4)
    got = np.asarray(values, np.float32)[0]
    want = np.frombuffer(bytes.fromhex(hexes), np.float32).reshape(16, 3)
    if jax.default_backend() == "cpu":
        np.testing.assert_array_equal(got, want)
    else:  # another backend may round differently (STYLE §5: never bit-for-bit)
        np.testing.assert_allclose(got, want, rtol=1e-5)


@pytest.mark.parametrize(
    "policy, stack",
    [
        (T.RussianRoulette(0.5), False),
        (T.FixedDepth(2), False),
        (T.ThroughputRoulette(1), False),
        (T.Split(0.5), False),
        (T.PerDepth([1, 0.5]), False),
        (T.PerDepth([2, 0.5]), True),
        (T.Split(1.5, 0, 3), True),
    ],
)
def test_only_a_policy_that_may_split_gets_a_branch_stack(policy, stack):
    state = path.build().init(None, FURNACE, RAY, path.PathParams(policy))
    assert isinstance(state, path.BranchState) == stack
    if stack:
        assert state.stack.depth.shape == (path.DEFAULT_BRANCH_STACK,)


def test_split_below_one_is_roulette_bit_for_bit():
    """r = 0.5 and q = 0.5 are exact in float32: the same walk, the same bits."""
    a, ia = _samples(T.Split(0.5, 1), scene=CAP, nee=True)
    b, ib = _samples(T.RussianRoulette(0.5, 1), scene=CAP, nee=True)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ia.rays, ib.rays)


# --- stack mechanics ------------------------------------------------------------------


@pytest.mark.parametrize("capacity, rays", [(16, 15), (2, 14), (1, 10)])
def test_every_branch_is_walked_and_counted(capacity, rays):
    """Furnace, cosine sampling, r = 2 at depths 0..2 then stop: every sample makes
    1 + 2 + 4 + 8 = 15 vertices (one ray each) when the stack holds them, and is
    exactly L_0 + L_1 + L_2 + L_3 = 1.875 whatever the capacity: a full stack cuts the
    factor to r' = 1 (no split) and reweights, so the estimate stays exact.
    Capacity 1: x_0 splits, then each branch finds its vertices at depths 1..3
    splitting only where the stack is empty: 1 + 3 + 3 + 3 = 10 vertices (capacity 2:
    1 + 3 + 3 + 7 = 14, counted by hand)."""
    values, info = _samples(T.Split(2.0, 0, 3), n=8, branch_stack=capacity)
    np.testing.assert_allclose(values, 1.875, rtol=1e-6)
    assert set(info.rays.tolist()) == {rays}


@pytest.mark.parametrize("capacity, rays", [(2, 13), (1, 9)])
def test_a_split_vertex_takes_one_slot_whatever_its_count(capacity, rays):
    """r = 3 at depths 0 and 1: 1 + 3 + 9 = 13 vertices with two slots (one per split
    vertex: x_0's two waiting continuations share one).  With one slot, x_0's slot
    stays taken until its last continuation resumes: continuations 0 and 1 cannot
    split at x_1 (2 vertices each), the last one can (1 + 3): 1 + 2 + 2 + 4 = 9.
    Exactly L_0 + L_1 + L_2 = 1.75 either way."""
    values, info = _samples(T.Split(3.0, 0, 2), n=8, branch_stack=capacity)
    np.testing.assert_allclose(values, 1.75, rtol=1e-6)
    assert set(info.rays.tolist()) == {rays}


def test_a_split_with_nee_traces_one_shadow_ray_per_continuation():
    values, info = _samples(T.Split(2.0, 0, 3), n=8, nee=True)
    np.testing.assert_allclose(values, 1.875, rtol=1e-6)
    assert set(info.rays.tolist()) == {15 + 14}  # 14 continuations, each a shadow ray


def test_continuations_have_their_own_addresses_and_replay():
    """On the cap sphere the two continuations of the first vertex find different
    points (an estimate with one of them in the cap exists), and a sample's value
    depends on its address only (replayed: the same bits).  (The path-regenerating
    harness takes the same addresses: the statistical tests average it.)"""
    policy = T.Split(2.0, 0, 1)
    values, _ = _samples(policy, n=1024, scene=CAP)
    le = 1.0
    half = 0.5 * 0.6 * le  # one continuation in the cap: (1/2) ρ L_e
    first = values[:, 0] - np.round(values[:, 0] - 2 * half)  # drop L_0 if any
    assert np.any(np.isclose(first, half, atol=1e-5))
    again, _ = _samples(policy, n=1024, scene=CAP)
    np.testing.assert_array_equal(values, again)


@pytest.mark.parametrize("limit", [1.0, 2.0, 3.5])
def test_decide_with_a_limit_cuts_the_factor_and_stays_unbiased(limit):
    policy = T.PerDepth([3.0, 0.5])
    grid = (np.arange(4096) / 4096).astype(np.float32)
    d = jax.vmap(lambda u: T.decide(policy, T.vertex(0, jnp.ones(3)), u, limit=limit))(
        grid
    )
    r = min(3.0, limit)
    count = np.asarray(d.count)
    assert count.max() <= np.ceil(limit)
    assert np.mean(count * np.asarray(d.weight)) == pytest.approx(1.0, abs=1e-3)
    assert float(d.factor[0]) == pytest.approx(r)


def test_per_depth_and_split_do_roulette_and_split_where_they_should():
    """The released-code failure of this field (every survival probability above 1:
    roulette silently off) must not happen: the counts drawn at each depth."""
    grid = (np.arange(4096) / 4096).astype(np.float32)

    def counts(policy, depth):
        d = jax.vmap(lambda u: T.decide(policy, T.vertex(depth, jnp.ones(3)), u))(grid)
        return np.asarray(d.count)

    table = T.PerDepth([4.0, 1.0, 0.6])
    assert set(counts(table, 0)) == {4}
    assert set(counts(table, 1)) == {1}
    for k in (2, 9, 500):
        c = counts(table, k)
        assert set(c) == {0, 1} and np.mean(c) == pytest.approx(0.6, abs=1e-3)
    split = T.Split(2.5, 1, 6)
    assert set(counts(split, 0)) == {1}
    assert set(counts(split, 3)) == {2, 3}
    assert np.mean(counts(split, 3)) == pytest.approx(2.5, abs=1e-3)
    assert set(counts(split, 6)) == {0}
    assert set(counts(T.Split(0.7, 2), 5)) == {0, 1}


@pytest.mark.parametrize("name", sorted(T.BUILTIN))
def test_every_unbiased_builtin_policy_ends_its_walks_by_roulette(name):
    """Deep in the furnace every policy's factor is < 1 (roulette is on)."""
    settings = {
        "fixed": dict(depth=3),
        "roulette": dict(q=0.3),
        "throughput": dict(),
        "split": dict(factor=0.8),
        "per-depth": dict(factors="2,0.7"),
        "ears": dict(),  # untrained: throughput roulette (no closed-form sequence)
        "adrrs": dict(),
    }[name]
    cfg = T.BUILTIN[name](**settings)
    p = cfg.survival(0.5, True)
    if p is None:  # a learned policy: its factor at a deep furnace vertex
        beta = np.full(3, 0.5**40, np.float32)
        r = float(T.survival_probability(cfg.build(), beta, 40))
        assert 0.0 < r < 1.0
        return
    assert p[-1] < 1.0
    if cfg.unbiased:
        assert np.all(p > 0.0)


# --- settings, configs and the command line -------------------------------------------


def test_policies_are_registered():
    assert {"split", "per-depth"} <= set(plugins.TERMINATION.names())


@pytest.mark.parametrize(
    "value, table",
    [
        ("4, 1, 0.6", "4.0,1.0,0.6"),
        ([2, 0.5], "2.0,0.5"),
        (0.5, "0.5"),
        ("0.25", "0.25"),
    ],
)
def test_factors_parse_to_one_canonical_table(value, table):
    assert T.split.FACTORS.validate(value) == table


CONFIG = """
samples = 100
[scene]
type = "furnace"
albedo = 0.5
[[estimators]]
{entry}
"""


def _config(entry):
    return config.loads(CONFIG.format(entry=entry), "t.toml")


def test_configs_select_the_new_policies():
    cfg = _config('termination = "per-depth"\nfactors = [[4, 1, 0.6], "2, 0.5"]')
    tables = [e.policy.table for e in cfg.estimators]
    assert tables == [[4.0, 1.0, 0.6], [2.0, 0.5]]
    cfg = _config('termination = "split"\nfactor = [0.5, 2.0]\nmax_depth = 4')
    assert [e.policy.factor for e in cfg.estimators] == [0.5, 2.0]
    assert cfg.estimators[1].policy.truncation_depth == 4


@pytest.mark.parametrize(
    "entry, words",
    [
        ('termination = "split"\nfactor = 1.5', "estimators[0].factor: 1.5 >= 1"),
        ('termination = "split"\nfactor = 9.0', "estimators[0].factor: must lie in"),
        ('termination = "split"\nfactor = 0.0', "estimators[0].factor: must lie in"),
        (
            'termination = "split"\nfactor = 8.0\nmax_depth = 9',
            "expected vertices per sample in a closed scene",
        ),
        ('termination = "per-depth"\nfactors = [[2, 1]]', "the last factor repeats"),
        ('termination = "per-depth"\nfactors = "2, x"', "numbers separated by commas"),
        ('termination = "per-depth"\nfactors = [[9, 0.5]]', "r_0 must lie in (0, 8]"),
        ('termination = "per-depth"', "estimators[0].factors: missing"),
        ('termination = "per-depth"\nfactors = [[8, 8, 8, 8, 8, 8, 0.5]]', "cost"),
        ('termination = "roulette"\nq = 0.5\nfactor = 2.0', "does not apply"),
    ],
)
def test_config_errors_name_the_setting(entry, words):
    with pytest.raises(config.ConfigError) as err:
        _config(entry)
    assert words in str(err.value)


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: T.Split(1.0), "never ends a walk"),
        (lambda: T.Split(-1.0), "factor must lie in (0, 8]"),
        (lambda: T.Split(0.5, -1), "start_depth"),
        (lambda: T.PerDepth([]), "1 to 64 factors"),
        (lambda: T.PerDepth([0.5] * 65), "1 to 64 factors"),
        (lambda: T.PerDepth([2.0]), "the last factor repeats"),
        (lambda: T.PerDepth([0.5, np.nan]), "r_1 must lie"),
        (lambda: path.PathOptions(branch_stack=0), "branch_stack must be"),
        (lambda: path.PathOptions(split_weights="n"), "split_weights must be"),
    ],
)
def test_library_errors(make, words):
    with pytest.raises(ValueError) as err:
        make()
    assert words in str(err.value)


def test_terminal_scoring_and_the_area_estimator_refuse_a_splitting_policy():
    with pytest.raises(ValueError, match="scoring = 'terminal'"):
        _samples(T.PerDepth([2.0, 0.5]), n=2, scoring="terminal")
    # terminal scoring with a policy that does not split is the walk of before
    _samples(T.PerDepth([1.0, 0.5]), n=2, scoring="terminal")


def test_negative_control_flag_weights_one_over_n():
    """split_weights = "count": a roulette survivor weighs 1 (not 1/r), so with
    r = 0.5 from depth 0 a furnace sample of n vertices is Σ_{k<n} ρ^k, unweighted."""
    values, info = _samples(T.Split(0.5), n=64, split_weights="count")
    np.testing.assert_allclose(values[:, 0], 2.0 * (1.0 - 0.5**info.rays), rtol=1e-6)
    assert "split-weights-1/n" in path.PathOptions(split_weights="count").label


def test_render_takes_a_splitting_policy(tmp_path):
    out = tmp_path / "image.exr"
    policy = ["--termination", "per-depth", "--factors", "2,0.5"]
    argv = ["render", "cornell-box", "--spp", "1", "--width", "4", "--height", "4",
            "-o", str(out), "-q", *policy]  # fmt: skip
    assert cli.main(argv) == 0
    assert out.exists()


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--termination", "split", "--factor", "2"], "--factor: 2 >= 1"),
        (["--termination", "split", "--factor", "9"], "--factor: must lie in"),
        (["--termination", "per-depth", "--factors", "2,1"], "the last factor"),
        (["--termination", "per-depth"], "--factors: missing"),
    ],
)
def test_render_refuses_bad_settings(tmp_path, capsys, extra, words):
    out = tmp_path / "image.exr"
    argv = ["render", "cornell-box", "--spp", "1", "-o", str(out), "-q", *extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("factor, bound", [(2.0, 3), (1.5, 4)])
def test_path_length_counts_the_vertices_of_every_branch(factor, bound):
    """A split walk's path_length is the bounces of all its branches (a branching
    process: Σ_k r^k up to the bound), as the closed form counts them, in the harness
    and in the per-sample replay alike; not the depth of its last branch."""
    scene = analytic.furnace_sphere(albedo=0.8)
    ray = Ray(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
    estimator = path.build(path.PathOptions(direction_sampling="cosine"))
    params = path.PathParams(T.Split(factor, 0, bound))
    theory = analytic.estimator_moments(scene, np.array([factor] * bound + [0.0]))
    res = harness.run(estimator, scene, ray, params, 20_000, seed=5, record_depth=2)
    _, info = harness.samples(estimator, scene, ray, params, 4096, seed=5,
                              record_depth=2)  # fmt: skip
    n = np.asarray(info.path_length, np.float64).ravel()
    for measured, count in ((float(res.path_length.mean[0]), 20_000),
                            (float(n.mean()), n.size)):  # fmt: skip
        # bounces are rays - 1 here (no NEE): the same z bound as the rays' check
        sd = max(float(np.sqrt(res.path_length.m2[0] / res.path_length.count[0])), 1e-9)
        assert abs(measured - theory.path_length) <= 5 * sd / np.sqrt(count) + 1e-6
    assert float(res.path_length.mean[0]) > bound  # more than one branch's depth
    np.testing.assert_allclose(
        float(res.rays.mean[0]) - 1.0, float(res.path_length.mean[0]), rtol=1e-6
    )
