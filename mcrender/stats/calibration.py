"""Measured error rates of the bias test: calibration under the null, power against
a known bias.

A test is only worth its stated error rates, so they are measured here.  For an
estimator known to be unbiased on an analytic scene (exact reference from the closed
forms of :mod:`mcrender.scenes.analytic`) the test the toolkit runs
(:func:`~mcrender.stats.tests.mean_test` on ``n`` samples) is repeated on ``R``
independent replications:

* the number of rejections ``K`` is Binomial(R, alpha) for a calibrated test; the
  report gives the rate ``K / R`` with its exact Clopper-Pearson interval
  (:func:`clopper_pearson`), which must cover alpha;
* the ``R`` p-values must be uniform on (0, 1): Kolmogorov-Smirnov test
  (``scipy.stats.kstest``); a t-test that is calibrated at one alpha only, or whose
  p-values pile up near 0 or 1, fails it.

For FixedDepth(N), whose bias ``-sum_{k>N} L_k`` is exact
(:func:`~mcrender.scenes.analytic.truncation_bias`), the rejection rate against the
*unbiased* reference is the test's power; it is measured on a grid of sample counts
and compared with the power of the two-sided t-test at the exact standard deviation
(:func:`t_test_power`, noncentral t).  Heavy-tailed rows (closed form says infinite
variance, or :func:`~mcrender.stats.tests.diagnose` flags them) get the same
measurement, which shows why they are reported "not testable": their rejection rate
and p-values are off.

Replications are independent because sample ``s`` of query ``q`` reads stream
address ``(seed, q, s, ...)``: :func:`replicate` runs ``R`` copies of the query ray
as ``R`` queries in **one** compiled :func:`~mcrender.stats.harness.run` and gets
``R`` independent sets of moments.  The power grid ``n_0 2^j`` (``j = 0..J``) is one
run too: ``R 2^J`` queries of ``n_0`` samples, replication ``r`` at ``n_0 2^j`` the
exact merge of its first ``2^j`` queries (nested: the grid points of one replication
share samples, so they are correlated, but each is exactly a replication of the test
at its ``n``).

The pure functions (:func:`clopper_pearson`, :func:`rejection_summary`,
:func:`t_test_power`, :func:`power_from_blocks`) work on numpy arrays; the driver
:func:`calibrate` runs a config.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from scipy import stats as _st

from mcrender.stats import harness, tests
from mcrender.stats import moments as mom
from mcrender.types import Ray

__all__ = [
    "RateSummary",
    "clopper_pearson",
    "rejection_summary",
    "t_test_power",
    "power_from_blocks",
    "replicate",
    "check_arguments",
    "require_experiment",
    "CalibrationResult",
    "calibrate",
    "DEFAULT_REPLICATIONS",
    "DEFAULT_ALPHA",
    "POWER_POINTS",
]

#: Replications the issue asks for (at least); fewer only draw a warning.
DEFAULT_REPLICATIONS = 1000
#: Level of the calibrated test: the config's family-wise 1e-4 would give 0.1
#: expected rejections in 1000 replications, too few to measure a rate.
DEFAULT_ALPHA = 0.05
#: Grid of the power curve: n / 2^(POWER_POINTS - 1) ... n, doubling.
POWER_POINTS = 7
#: Samples of the pooled tail-index estimate of each row (harness.samples; at most
#: R x n).
TAIL_SAMPLES = 100_000
#: Level of the KS test of the p-values in a row's verdict.
KS_LEVEL = 1e-3
#: Channel of the luminance in harness statistics.
_Y = 3


class RateSummary(NamedTuple):
    """Rejections of ``R`` replications: count, rate and its exact interval."""

    rejections: int
    replications: int
    rate: float
    ci_low: float
    ci_high: float


def clopper_pearson(k: Any, n: Any, level: float = 0.95) -> tuple[Any, Any]:
    """Exact (Clopper-Pearson) confidence interval of a binomial proportion.

    The interval ``[B(a/2; k, n - k + 1), B(1 - a/2; k + 1, n - k)]`` with ``B`` the
    Beta quantile and ``a = 1 - level``; the lower end is 0 for ``k = 0`` and the
    upper 1 for ``k = n``.  It covers the true proportion with probability at least
    ``level`` for every proportion (Clopper & Pearson 1934).

    Args:
        k: Successes (array or scalar), ``0 <= k <= n``.
        n: Trials, ``n >= 1``.
        level: Confidence level in (0, 1).

    Returns:
        ``(low, high)``, float arrays (numpy scalars for scalar input).

    References:
        C. J. Clopper, E. S. Pearson, "The use of confidence or fiducial limits
        illustrated in the case of the binomial", Biometrika 26(4), 404-413, 1934.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    k = np.asarray(k, np.float64)
    n = np.asarray(n, np.float64)
    if np.any(n < 1) or np.any((k < 0) | (k > n)):
        raise ValueError("clopper_pearson: need 0 <= k <= n and n >= 1")
    a = 1.0 - level
    with np.errstate(invalid="ignore"):
        low = np.where(k > 0, _st.beta.ppf(a / 2, k, n - k + 1), 0.0)
        high = np.where(k < n, _st.beta.ppf(1 - a / 2, k + 1, n - k), 1.0)
    return low[()] if low.ndim == 0 else low, high[()] if high.ndim == 0 else high


def rejection_summary(reject: Any, level: float = 0.95) -> RateSummary:
    """The rejection rate of a boolean array of replications with its interval."""
    r = np.asarray(reject, bool).ravel()
    if r.size < 1:
        raise ValueError("rejection_summary: no replication")
    k = int(r.sum())
    low, high = clopper_pearson(k, r.size, level)
    return RateSummary(k, int(r.size), k / r.size, float(low), float(high))


def t_test_power(bias: float, sd: float, n: Any, alpha: float) -> Any:
    """Power of the two-sided one-sample t-test against a true shift ``bias``.

    With normal samples of standard deviation ``sd``, ``T = (mean - ref) / (s /
    sqrt(n))`` is noncentral t with ``n - 1`` degrees of freedom and noncentrality
    ``delta = bias sqrt(n) / sd``; the test rejects when ``|T| > t_{1-alpha/2, n-1}``:

        power = P(T > t_crit) + P(T < -t_crit).

    For non-normal samples this is the large-``n`` approximation (the CLT makes the
    mean normal; the skewness of the samples moves the two tails by O(1/sqrt(n))).
    ``sd = 0`` gives power 1 for any non-zero bias (the exact comparison).

    Args:
        bias: True mean minus the tested reference.
        sd: Standard deviation of one sample.
        n: Sample counts (array), ``>= 2``.
        alpha: Level of the test.

    Returns:
        Power at each ``n`` (float array; numpy scalar for scalar ``n``).
    """
    n = np.asarray(n, np.float64)
    if sd == 0.0:
        out = np.full(n.shape, 1.0 if bias != 0.0 else alpha)
    else:
        df = n - 1.0
        delta = abs(bias) * np.sqrt(n) / sd
        crit = _st.t.isf(alpha / 2.0, df)
        out = _st.nct.sf(crit, df, delta) + _st.nct.cdf(-crit, df, delta)
    return out[()] if out.ndim == 0 else out


def power_from_blocks(
    blocks: mom.Moments, reference: float, alpha: float, level: float = 0.95
) -> list[tuple[float, RateSummary]]:
    """Rejection rates at doubling sample counts from ``[R, 2^J]`` block moments.

    Replication ``r`` at grid point ``j`` pools blocks ``[0, 2^j)`` of row ``r``
    (exact merge), and is tested against ``reference`` at level ``alpha``.

    Returns:
        ``[(n_j, RateSummary), ...]`` for ``j = 0..J``.
    """
    h = mom.to_host(blocks)
    r, width = h.count.shape
    if width & (width - 1):
        raise ValueError(f"power_from_blocks: {width} blocks is not a power of 2")
    out = []
    j = 1
    while j <= width:
        pooled = mom.reduce(mom.Moments(*(f[:, :j] for f in h)), axis=1)
        test = tests.mean_test(pooled, reference, alpha)
        out.append((float(pooled.count[0]), rejection_summary(test.reject, level)))
        j *= 2
    return out


def replicate(
    estimator,
    scene,
    ray: Ray,
    params,
    n: int,
    replications: int,
    seed: int,
    on_chunk: Callable[[int], None] | None = None,
) -> mom.Moments:
    """Luminance moments ``[replications]`` of ``replications`` independent runs of
    ``n`` samples: query ``r`` (stream address ``(seed, r, ...)``) is replication
    ``r``; one compiled harness run for all of them."""
    origin = np.broadcast_to(np.asarray(ray.origin, np.float32), (replications, 3))
    direction = np.broadcast_to(
        np.asarray(ray.direction, np.float32), (replications, 3)
    )
    res = harness.run(
        estimator, scene, Ray(np.array(origin), np.array(direction)), params, n,
        seed=seed, record_depth=1, on_chunk=on_chunk,
    )  # fmt: skip
    return mom.Moments(*(np.asarray(f, np.float64)[:, _Y] for f in res.estimate))


def check_arguments(replications: int, samples: int, alpha: float) -> list[str]:
    """Validates the arguments; returns warnings (ValueError names a bad one)."""
    if int(replications) != replications or replications < 2:
        raise ValueError(f"--replications must be an integer >= 2, got {replications}")
    if int(samples) != samples or samples < 2:
        raise ValueError(f"--samples must be an integer >= 2, got {samples}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"--alpha must lie in (0, 1), got {alpha:g}")
    warnings = []
    if replications < DEFAULT_REPLICATIONS:
        warnings.append(
            f"{replications} replications: below {DEFAULT_REPLICATIONS} the rejection "
            "rate is measured to worse than ±1.4% (at alpha = 0.05)"
        )
    if alpha * replications < 5:
        warnings.append(
            f"alpha x replications = {alpha * replications:.3g}: fewer than 5 "
            "rejections expected, the rate's interval is wide"
        )
    if samples < 100:
        warnings.append(f"{samples} samples: too few for the tail diagnostics")
    return warnings


class CalibrationResult(NamedTuple):
    rows: list[dict]  # one per estimator row
    power: list[dict]  # one per (biased row, grid point)
    p_values: dict  # label -> list of R p-values
    metadata: dict


def _luminance(rgb) -> float:
    return float(np.dot(harness.LUMINANCE, np.asarray(rgb, np.float64)))


def require_experiment(cfg, command: str = "calibrate") -> None:
    """Refuse a config of another kind (``kind = "mcmc-study"``) before any work.

    ``calibrate`` and ``test`` need an experiment config with analytic scenes (a
    closed form per row); a study config has neither.

    Raises:
        mcrender.config.ConfigError: naming the file, its kind and the command.
    """
    if hasattr(cfg, "scenes") and hasattr(cfg, "estimators"):
        return  # an experiment config (mcrender.config.ExperimentConfig)
    from mcrender.config import ConfigError

    kind = getattr(cfg, "kind", type(cfg).__name__)

    raise ConfigError(
        cfg.source, "kind",
        f"{kind!r}: `mcrender {command}` applies to experiment configs with "
        f"analytic scenes (closed forms), not to a {kind!r} config; run it with "
        f"`mcrender run {cfg.source}`",
    )  # fmt: skip


def total_samples(cfg, replications: int, samples: int) -> int:
    """Samples :func:`calibrate` takes (the progress bar's total)."""
    require_experiment(cfg)
    rows = sum(1 for s in cfg.scenes if not s.is_mesh) * len(cfg.estimators)
    return rows * replications * samples


def calibrate(
    cfg,
    replications: int = DEFAULT_REPLICATIONS,
    samples: int | None = None,
    alpha: float = DEFAULT_ALPHA,
    seed: int | None = None,
    on_samples: Callable[[int], None] | None = None,
    tail_samples: int = TAIL_SAMPLES,
) -> CalibrationResult:
    """Measures rejection rates of the bias test on every analytic row of ``cfg``.

    Rows are classified: ``unbiased`` (roulette or throughput termination with a
    finite variance), ``heavy-tailed`` (the closed form says the variance is
    infinite, the pooled samples' Hill tail index is significantly below 4, or
    :func:`~mcrender.stats.tests.diagnose` flags most replications) and ``biased``
    (FixedDepth(N), exact bias).  Each gets ``replications`` runs of ``samples``
    samples (default: the config's), tested at level ``alpha`` against the exact
    value (``biased``: also the power grid).  Mesh scenes have no closed form and are
    skipped.

    Returns:
        :class:`CalibrationResult` (rows and power points are JSON-ready dicts).
    """
    from mcrender import runner
    from mcrender.scenes import analytic

    require_experiment(cfg)
    n = int(cfg.samples if samples is None else samples)
    seed = int(cfg.seed if seed is None else seed)
    check_arguments(replications, n, alpha)
    started = time.perf_counter()
    ray = runner.query_ray(cfg)
    rows: list[dict] = []
    power: list[dict] = []
    p_values: dict = {}
    skipped = 0
    for scene_cfg in cfg.scenes:
        if scene_cfg.is_mesh:
            skipped += len(cfg.estimators)
            continue
        scene = scene_cfg.build()
        in_cap = analytic.first_point_in_cap(scene, ray)
        exact_l = _luminance(analytic.radiance(scene, in_cap))
        for est_cfg in cfg.estimators:
            estimator, params = est_cfg.build()
            theory = runner.theory_columns(scene, est_cfg, in_cap)
            label = f"{scene_cfg.label} {est_cfg.label}"
            fixed = est_cfg.termination == "fixed"
            bias = (
                _luminance(analytic.truncation_bias(scene, est_cfg.depth, in_cap))
                if fixed
                else 0.0
            )
            if fixed:
                blocks_n = max(2, n // 2 ** (POWER_POINTS - 1))
                width = 2 ** (POWER_POINTS - 1)
                m_blocks = replicate(
                    estimator, scene, ray, params, blocks_n, replications * width,
                    seed, on_chunk=_scaled(on_samples, n, blocks_n * width),
                )  # fmt: skip
                m_blocks = mom.Moments(
                    *(f.reshape(replications, width) for f in m_blocks)
                )
                m = mom.reduce(m_blocks, axis=1)
                n_row = blocks_n * width  # n rounded down to the grid
            else:
                n_row = n
                m = replicate(
                    estimator, scene, ray, params, n, replications, seed,
                    on_chunk=on_samples,
                )  # fmt: skip
            test = tests.mean_test(m, exact_l, alpha)
            per_rep = tests.diagnose(m)
            flagged = ~np.asarray(per_rep.reliable) & ~np.asarray(test.exact)
            pooled = mom.reduce(m)
            pooled_sd = float(np.sqrt(mom.variance(pooled)))
            tail = _tail(
                estimator, scene, ray, params, min(tail_samples, replications * n),
                seed,
            )  # fmt: skip
            finite = theory["finite_variance_theory"]
            variance_theory = theory["variance_theory"]
            sd = (
                math.sqrt(variance_theory)
                if variance_theory is not None and math.isfinite(variance_theory)
                else pooled_sd
            )
            heavy_tail = bool(tests.heavier_than(tail))
            exact = bool(np.all(test.exact))
            if fixed:
                kind = "biased"
            elif finite is False or heavy_tail or np.mean(flagged) > 0.5:
                kind = "heavy-tailed"
            else:
                kind = "unbiased"
            rate = rejection_summary(test.reject)
            p = np.asarray(test.p_value, np.float64)
            ks = _st.kstest(p, "uniform") if not exact else None
            z = _st.norm.isf(alpha / 2.0) + _st.norm.ppf(0.8)
            row = {
                "label": label,
                "scene_label": scene_cfg.label,
                "estimator": est_cfg.label,
                "kind": kind,
                "termination": est_cfg.termination,
                "q": est_cfg.q,
                "depth": est_cfg.depth,
                "n": n_row,
                "replications": replications,
                "alpha": alpha,
                "reference": exact_l,
                "expected_bias": bias,
                "rejections": rate.rejections,
                "rejection_rate": rate.rate,
                "rate_ci_low": rate.ci_low,
                "rate_ci_high": rate.ci_high,
                "alpha_in_ci": rate.ci_low <= alpha <= rate.ci_high,
                "ks_statistic": None if ks is None else float(ks.statistic),
                "ks_p_value": None if ks is None else float(ks.pvalue),
                "exact": exact,
                "flagged_share": float(np.mean(flagged)),
                "finite_variance_theory": finite,
                "variance_theory": variance_theory,
                "variance_pooled": pooled_sd**2,
                "tail_index": _finite(tail.index),
                "tail_index_stderr": _finite(tail.stderr),
                "tail_discrete": bool(tail.discrete),
                "detectable_bias": z * sd / math.sqrt(n_row),
                "theoretical_power": float(t_test_power(bias, sd, n_row, alpha))
                if fixed
                else None,
            }
            row["verdict"] = _verdict(row)
            rows.append(row)
            p_values[label] = p.tolist()
            if fixed and not exact:  # zero variance: the exact comparison, power 1
                for n_j, r_j in power_from_blocks(m_blocks, exact_l, alpha):
                    power.append({
                        "label": label,
                        "n": int(n_j),
                        "rejections": r_j.rejections,
                        "replications": r_j.replications,
                        "rejection_rate": r_j.rate,
                        "rate_ci_low": r_j.ci_low,
                        "rate_ci_high": r_j.ci_high,
                        "power_theory": float(t_test_power(bias, sd, n_j, alpha)),
                        "expected_bias": bias,
                        "sd": sd,
                        "alpha": alpha,
                    })  # fmt: skip
    metadata = {
        "config_source": cfg.source,
        "config_name": cfg.name,
        "replications": replications,
        "samples": n,
        "alpha": alpha,
        "seed": seed,
        "power_points": POWER_POINTS,
        "tail_samples": tail_samples,
        "ks_level": KS_LEVEL,
        "skipped_mesh_rows": skipped,
        "wall_seconds": time.perf_counter() - started,
        **{k: v for k, v in runner.run_metadata(cfg, 0.0, alpha).items()
           if k in ("mcrender_version", "jax_version", "numpy_version", "python",
                    "platform", "devices", "date", "git_commit")},
    }  # fmt: skip
    return CalibrationResult(rows, power, p_values, metadata)


def _scaled(on_samples, n: int, taken: int):
    """Progress in units of the row's nominal R x n (the power run takes R x taken)."""
    if on_samples is None:
        return None
    return lambda done: on_samples(done * n // taken)


def _tail(estimator, scene, ray, params, count: int, seed: int) -> tests.TailIndex:
    """Hill tail index of ``count`` pooled samples (an independent stream: seed+1)."""
    if count < 2 * tests.MIN_TAIL_K:
        nan = float("nan")
        return tests.TailIndex(nan, nan, 0, False)
    x, _ = harness.samples(
        estimator, scene, ray, params, count, seed=(seed + 1) % 2**32, record_depth=1
    )
    y = np.asarray(x, np.float64)[0] @ np.asarray(harness.LUMINANCE)
    return tests.tail_index(y)


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _verdict(row: dict) -> str:
    rate = (
        f"{row['rejection_rate']:.3f} [{row['rate_ci_low']:.3f}, "
        f"{row['rate_ci_high']:.3f}]"
    )
    if row["exact"]:
        return "zero variance: exact comparison"
    if row["kind"] == "biased":
        th = row["theoretical_power"]
        agree = row["rate_ci_low"] - 0.02 <= th <= row["rate_ci_high"] + 0.02
        return f"power {rate}, theory {th:.3f}" + ("" if agree else " (!)")
    ks_ok = row["ks_p_value"] is not None and row["ks_p_value"] > KS_LEVEL
    if row["kind"] == "heavy-tailed":
        return (
            f"NOT TESTABLE (heavy tail): rate {rate} vs alpha, "
            f"{'p-values uniform' if ks_ok else 'p-values not uniform'}, "
            f"{row['flagged_share']:.0%} of replications flagged"
        )
    if row["alpha_in_ci"] and ks_ok:
        return "calibrated"
    return "MISCALIBRATED"


#: Columns of the calibration results.csv (one row per estimator row).
CSV_COLUMNS = (
    "label", "kind", "n", "replications", "alpha", "reference", "expected_bias",
    "rejections", "rejection_rate", "rate_ci_low", "rate_ci_high", "alpha_in_ci",
    "ks_statistic", "ks_p_value", "exact", "flagged_share", "finite_variance_theory",
    "variance_theory", "variance_pooled", "tail_index", "tail_index_stderr",
    "tail_discrete", "detectable_bias", "theoretical_power", "verdict",
    "scene_label", "estimator", "termination", "q", "depth",
)  # fmt: skip
#: Columns of power.csv (one row per biased row and grid point).
POWER_COLUMNS = (
    "label", "n", "rejections", "replications", "rejection_rate", "rate_ci_low",
    "rate_ci_high", "power_theory", "expected_bias", "sd", "alpha",
)  # fmt: skip


def _table(header: tuple[str, ...], lines: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(h), *(len(x[i]) for x in lines)) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return [fmt.format(*header), fmt.format(*("-" * w for w in widths))] + [
        fmt.format(*x) for x in lines
    ]


def format_report(res: CalibrationResult) -> str:
    """The tables ``mcrender calibrate`` prints: one line per row, then the power
    curves, then what the figures mean."""
    md = res.metadata
    out = [
        f"calibration of the bias test (t-test of the mean against the exact L) on "
        f"{md['config_name']}: R = {md['replications']} replications of n = "
        f"{md['samples']} samples each, alpha = {md['alpha']:g}, seed {md['seed']}",
        "",
    ]
    lines = []
    for r in res.rows:
        ks = "-" if r["ks_p_value"] is None else f"{r['ks_p_value']:.3g}"
        tail = "-" if r["tail_index"] is None else f"{r['tail_index']:.3g}"
        if r["tail_index"] is not None and r["tail_discrete"]:
            tail += " (lattice)"
        lines.append((
            r["label"], r["kind"], f"{r['rejections']}/{r['replications']}",
            f"{r['rejection_rate']:.3f} [{r['rate_ci_low']:.3f}, "
            f"{r['rate_ci_high']:.3f}]",
            ks, f"{r['flagged_share']:.0%}", tail, r["verdict"],
        ))  # fmt: skip
    out += _table(
        ("configuration", "kind", "rejected", "rate [95% CI]", "KS p", "flagged",
         "tail index", "verdict"),
        lines,
    )  # fmt: skip
    if res.power:
        out += ["", "power against the sample count (FixedDepth(N): exact bias)"]
        lines = [
            (
                p["label"], f"{p['expected_bias']:+.4g}", str(p["n"]),
                f"{p['rejection_rate']:.3f} [{p['rate_ci_low']:.3f}, "
                f"{p['rate_ci_high']:.3f}]",
                f"{p['power_theory']:.3f}",
            )
            for p in res.power
        ]  # fmt: skip
        out += _table(("configuration", "bias", "n", "rate [95% CI]", "theory"), lines)
    out += [
        "",
        "rate: share of replications the test rejected at alpha, with its exact "
        "Clopper-Pearson 95% interval; a calibrated test has alpha inside it and "
        f"uniform p-values (KS p above {md['ks_level']:g}).  flagged: replications "
        "the tail diagnostics mark not testable.  theory: power of the t-test at the "
        "exact variance (noncentral t).",
    ]
    return "\n".join(out)
