"""Config -> scenes × estimator configurations -> results (rows of measured figures).

For each scene of the config and each estimator configuration, the runner takes
``samples`` samples with :func:`mcrender.stats.harness.run`, and reports the mean with
its confidence interval, the variance with its standard error, the bias against the
closed form with a t-test, the cost (rays and seconds per sample, compilation
excluded), the efficiency 1/(variance × seconds per sample) and tail diagnostics:
those of the moments, and on analytic scenes the Hill tail index of up to 2^16
further raw samples, at most the walk steps of the moments run
(:func:`_tail_samples`); an index significantly below 4 makes the row "not
testable" like the moment checks do.

Randomised-QMC rows (R >= 2 replicates) get the same Hill check, on independent raw
samples of the same estimator: every point of a scrambled stream is marginally
uniform, so one sample of an RQMC row has exactly the law of one independent sample
of the estimator, and the per-sample tail index is the same.  An infinite fourth
moment (index below 4) makes the R replicate means heavy-tailed as well, and their
spread, hence the t-test on R - 1 degrees of freedom, unreliable: such a row is "not
testable" like an independent one.  The moment checks (count, largest share, error
of the variance), calibrated for n >~ 1e4 raw samples, do not apply to a handful of
replicate means, whose few degrees of freedom the t distribution already accounts
for: an RQMC row is judged by the Hill index (and the closed form's finiteness).

Scalar columns are the luminance Y of the RGB estimate (equal to every channel in a
grey scene).  The bias tests of one experiment share the family-wise level ``alpha``:
each row is tested at the Sidak level alpha_1 = 1 - (1 - alpha)^(1/rows).
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

import jax
import numpy as np

import mcrender
from mcrender import limits
from mcrender.config import ConfigError, EstimatorEntry, ExperimentConfig
from mcrender.render import render
from mcrender.rows import Row, Terms
from mcrender.scenes import SceneError, analytic
from mcrender.scenes import camera as camera_lib
from mcrender.stats import distributions, harness, moments, tests
from mcrender.types import Ray

__all__ = [
    "ExperimentResult",
    "run_experiment",
    "total_samples",
    "query_ray",
    "theory_columns",
    "run_metadata",
    "Y",
]

#: Index of the luminance channel in harness statistics.
Y = 3
#: Raw samples per analytic row for the Hill tail index (:func:`_tail_samples`), at
#: most (k = sqrt(m) = 256 order statistics at 2^16); 0 turns the check off.
TAIL_SAMPLES = 1 << 16
#: ... drawn in batches of this many (one compiled kernel per estimator) ...
TAIL_BATCH = 1 << 10
#: ... while their walk steps stay within this multiple of the moments run's (a
#: vmapped walk step costs more than a harness step, see _tail_samples).
TAIL_COST = 0.5


@dataclass
class ExperimentResult:
    config: ExperimentConfig
    rows: list[Row]
    per_bounce: list[Terms]
    metadata: dict
    #: rendered images of triangle scenes: {"name", "image", "row"}
    images: list[dict] = field(default_factory=list)
    #: what the config's study adds (theory curves, fits...), JSON-ready data
    analysis: dict = field(default_factory=dict)


def _luminance(rgb) -> float:
    rgb = np.asarray(rgb, np.float64)
    return float(np.dot(harness.LUMINANCE, rgb))


def query_ray(cfg: ExperimentConfig) -> Ray:
    """The config's query ray (direction normalised) of its analytic scenes."""
    d = np.asarray(cfg.query.direction, np.float64)
    d = d / np.linalg.norm(d)
    return Ray(np.asarray(cfg.query.origin, np.float32), d.astype(np.float32))


def total_samples(cfg: ExperimentConfig) -> int:
    """Samples the experiment takes (a pixel of an image counts as a query).

    Called before any work: it also refuses (ConfigError) an image too large for the
    memory (:func:`mcrender.limits.check_image`).  A Python int: counts beyond 2^31
    are fine (the harness addresses samples with 64-bit indices)."""
    total = 0
    for scene_cfg in cfg.scenes:
        queries = 1
        if scene_cfg.is_mesh:
            try:
                cam = _camera(cfg, scene_cfg, scene_cfg.load())
            except SceneError as err:
                raise ConfigError(cfg.source, "scene.path", str(err)) from None
            queries = cam.width * cam.height
            if scene_cfg.pixel is None:
                try:  # refused before any work, with the memory figure
                    limits.check_image(
                        cam.width, cam.height, "scene.width/height", cfg.record_depth
                    )
                except ValueError as err:
                    raise ConfigError(cfg.source, "scene", str(err)) from None
                total += (scene_cfg.spp or cfg.samples) * queries * len(cfg.estimators)
                continue
            queries = 1
        total += cfg.samples * queries * len(cfg.estimators)
    return total


def run_experiment(
    cfg: ExperimentConfig,
    on_samples: Callable[[int], None] | None = None,
    independent_streams: bool = False,
    lanes: int = harness.DEFAULT_LANES,
    tail_check: bool = True,
) -> ExperimentResult:
    """Run every (scene, estimator configuration) of ``cfg``; no file is written.

    By default every configuration of a scene reads the same stream (seed), so
    comparisons between them are less noisy; ``independent_streams`` gives
    configuration i the seed ``seed + i`` instead (a fit whose likelihood takes the
    points as independent needs it).  ``lanes`` are the walks each harness chunk
    steps at once (a study that runs many small sample counts passes a small,
    fixed number, so that every count reuses one compiled program);
    ``tail_check = False`` skips the Hill tail index (its raw-sample kernel is one
    more compilation per configuration).
    """
    started = time.perf_counter()
    ray = query_ray(cfg)
    n_rows = len(cfg.scenes) * len(cfg.estimators)
    alpha_row = float(tests.sidak(cfg.alpha, n_rows))
    rows: list[Row] = []
    per_bounce: list[Terms] = []
    images: list[dict] = []
    try:
        _run_rows(cfg, ray, alpha_row, rows, per_bounce, images, on_samples,
                  independent_streams, lanes, tail_check)  # fmt: skip
        stop = None
    except harness.Stopped as err:  # a time limit: the rows so far (see below)
        stop = err
    metadata = run_metadata(cfg, time.perf_counter() - started, alpha_row)
    metadata["tail_index_samples"] = {  # how the rows' tail_index was measured
        "max": TAIL_SAMPLES, "batch": TAIL_BATCH, "cost": TAIL_COST,
        "addresses": "samples [n, n + tail_samples) of each row's query and seed "
        "(the independent stream, also for randomised-QMC rows; n = R x N there)",
    }  # fmt: skip
    if stop is not None:
        metadata.update(_partial_metadata(cfg, rows, stop))
    for row in rows:
        row.alpha_per_row = alpha_row
    return ExperimentResult(cfg, rows, per_bounce, metadata, images)


def _partial_metadata(cfg, rows, stop: harness.Stopped) -> dict:
    """results.json's account of a run stopped at its time limit: the rows it has
    (complete ones, and the one it stopped in with the samples it holds), the rows
    never started (left out), and how to go on."""
    if not rows:
        raise stop  # nothing to write but the checkpoint
    asked = getattr(stop, "asked", None)  # None: stopped before a row had a chunk
    total = len(cfg.scenes) * len(cfg.estimators)
    held = [{"label": r.label, "samples": int(r.n), "samples_asked": int(r.n)}
            for r in rows]  # fmt: skip
    last = "its last row is complete"
    if asked is not None:
        held[-1]["samples_asked"] = int(asked)
        last = f"its last row holds {rows[-1].n} of {asked} samples"
    return {
        "partial": True,
        "partial_note": (
            f"stopped at the time limit: {last}; {len(rows)} of {total} rows have "
            "results (the rows never started are left out); continue with the same "
            "command and --resume"
        ),
        "rows_total": total,
        "rows_held": held,
    }


def _run_rows(cfg, ray, alpha_row, rows, per_bounce, images, on_samples,
              independent_streams, lanes, tail_check) -> None:  # fmt: skip
    """The rows of :func:`run_experiment`, appended to ``rows`` (a row stopped at
    a time limit holds its partial statistics; then :class:`harness.Stopped`)."""
    for scene_cfg in cfg.scenes:
        if scene_cfg.is_mesh and scene_cfg.pixel is None:
            _run_images(cfg, scene_cfg, rows, images, on_samples, per_bounce, lanes)
            continue
        if scene_cfg.is_mesh:
            # one pixel's centre ray as the query; no closed form to test against
            try:
                loaded = scene_cfg.load()
            except SceneError as err:
                raise ConfigError(cfg.source, "scene.path", str(err)) from None
            scene = loaded.scene
            cam = _camera(cfg, scene_cfg, loaded)
            row_i, col_i = scene_cfg.pixel
            if not (0 <= row_i < cam.height and 0 <= col_i < cam.width):
                raise ConfigError(
                    cfg.source,
                    "scene.pixel",
                    f"{scene_cfg.pixel} is outside the {cam.width}x{cam.height} image",
                )
            pixel_ray = camera_lib.ray(
                cam, row_i * cam.width + col_i, np.array([0.5, 0.5], np.float32)
            )
            query = Ray(np.asarray(pixel_ray.origin), np.asarray(pixel_ray.direction))
            reference = ref_terms = in_cap = None
        else:
            try:
                scene = scene_cfg.build()
            except SceneError as err:
                raise ConfigError(cfg.source, "scene", str(err)) from None
            query = ray
            in_cap = analytic.first_point_in_cap(scene, ray)
            reference = _luminance(analytic.radiance(scene, in_cap))
            ref_terms = analytic.terms(scene, cfg.record_depth, in_cap)
        for i, entry in enumerate(cfg.estimators):
            seed = (cfg.seed + i) % 2**32 if independent_streams else cfg.seed
            estimator, params = entry.build_for(scene, query, seed, cfg.record_depth)
            replicates = entry.sampler.replicates
            result = harness.run(
                estimator,
                scene,
                query,
                params,
                entry.sampler.points(cfg.samples),
                seed=seed,
                record_depth=cfg.record_depth,
                lanes=lanes,
                on_chunk=on_samples,
                stream=entry.sampler.build(),
                replicates=replicates,
            )
            # raw samples for the Hill index; independent ones for randomised QMC
            # too (a scrambled point has the law of an independent one)
            tail = (
                None
                if reference is None or not tail_check or result.partial
                else _tail_samples(estimator, scene, query, params, result, seed)
            )
            row, bounce = _row(
                cfg,
                scene_cfg,
                scene,
                entry,
                result,
                reference,
                ref_terms,
                in_cap,
                alpha_row,
                tail,
            )
            rows.append(row)
            per_bounce.append(bounce)
            if result.partial:  # stopped by the time limit: no further row
                row.verdict = (f"PARTIAL ({row.n} of {result.asked} samples, "
                               f"time limit): {row.verdict}")  # fmt: skip
                _stop_at(result.asked)


def _camera(cfg: ExperimentConfig, scene_cfg, loaded):
    cam = loaded.camera
    if cam is None:
        raise ConfigError(
            cfg.source,
            "scene.path",
            f"{loaded.source}: the scene has no camera (camera.json)",
        )
    return _resized(cfg, scene_cfg, cam)


def _resized(cfg, scene_cfg, cam):
    """``cam`` at the config's ``scene.width``/``scene.height`` (where given): a size
    refused by the camera (too many pixels) names those keys."""
    if not (scene_cfg.width or scene_cfg.height):
        return cam
    try:
        return cam.with_resolution(
            scene_cfg.width or cam.width, scene_cfg.height or cam.height
        )
    except SceneError as err:
        keys = [f"scene.{k}" for k in ("width", "height") if getattr(scene_cfg, k)]
        raise ConfigError(cfg.source, "/".join(keys), str(err)) from None


def _run_images(
    cfg, scene_cfg, rows, images, on_samples, per_bounce, lanes=harness.DEFAULT_LANES
) -> None:
    """One image per estimator configuration on a triangle scene (no closed form)."""
    try:
        loaded = scene_cfg.load()
    except SceneError as err:
        raise ConfigError(cfg.source, "scene.path", str(err)) from None
    cam = _camera(cfg, scene_cfg, loaded)
    spp = scene_cfg.spp or cfg.samples
    for entry in cfg.estimators:
        estimator, params = entry.build_for(
            loaded.scene, cam, cfg.seed, cfg.record_depth
        )
        image = render(
            estimator,
            loaded.scene,
            cam,
            params,
            spp,
            seed=cfg.seed,
            on_chunk=on_samples,
            lanes=lanes,
            record_depth=cfg.record_depth,
            stream=entry.sampler.build(),
            replicates=entry.sampler.replicates,
        )
        y_mean = image.rgb @ np.asarray(harness.LUMINANCE)
        # per pixel: the variance of a sample (or, for randomised QMC, its
        # equivalent: N x the variance of a replicate mean), so y_var / spp is the
        # squared error of a pixel either way
        y_var = np.asarray(image.result.per_sample_variance)[:, Y]
        variance = float(np.mean(y_var))
        held = image.samples.reshape(-1).astype(np.float64)  # a time limit: fewer
        seconds = image.seconds / float(held.sum())
        name = f"{len(images):02d}-{_slug(entry.label)}"
        row = Row(
            scene="mesh", albedo=None, area_fraction=None,
            scene_label=scene_cfg.label, entry=entry,
            label=f"{scene_cfg.label} {entry.label}", variant=entry.variant,
            n=image.spp,
            mean=float(np.mean(y_mean)),
            stderr=float(np.sqrt(np.sum(y_var / held)) / y_var.size),
            variance=variance,
            rays_per_sample=image.rays_per_sample,
            path_length=image.path_length,
            seconds_per_sample=seconds,
            efficiency=float(tests.efficiency(variance, seconds)),
            efficiency_rays=float(tests.efficiency(variance, image.rays_per_sample)),
            verdict="image (no closed form)",
            error_dof=_dof(image.result),
            image=f"{name}.exr",
        )  # fmt: skip
        rows.append(row)
        images.append({"name": name, "image": image, "row": row})
        # whole-image statistics of each term: pixel means and variances averaged
        pb = moments.Moments(*(np.asarray(f)[:, :, Y] for f in image.result.per_bounce))
        pixels = pb.count.shape[0]
        scale = image.result.points if image.result.replicates else 1
        per_bounce.append(Terms(
            label=row.label,
            k=list(range(cfg.record_depth)),
            mean=np.mean(pb.mean, axis=0).tolist(),
            stderr=(np.sqrt(np.sum(moments.variance(pb) / pb.count, axis=0))
                    / pixels).tolist(),
            variance=np.mean(moments.variance(pb) * scale, axis=0).tolist(),
            reference=None,
            cost=[entry.estimator.term_cost(k) for k in range(cfg.record_depth)],
            variant=entry.variant,
            scene_label=scene_cfg.label + " (whole image)",
        ))  # fmt: skip
        if image.partial:  # stopped by the time limit: written as it is, no more
            row.verdict = (
                f"PARTIAL ({int(held.sum())} of {spp * held.size} "
                f"samples, {image.spp}+ spp, time limit): {row.verdict}"
            )
            _stop_at(image.asked)


def _stop_at(asked: int):
    """Raise the session's :class:`harness.Stopped` after a partial last row of
    ``asked`` samples (a query's, or a pixel's)."""
    stop = harness.stopped()
    stop.asked = asked
    raise stop


def _slug(text: str) -> str:
    keep = [ch if ch.isalnum() or ch in "=.-" else "-" for ch in text]
    return "-".join(filter(None, "".join(keep).split("-")))


def _select(m: moments.Moments, index) -> moments.Moments:
    return moments.Moments(*(np.asarray(f)[index] for f in m))


def _tail_samples(estimator, scene, query, params, result, seed) -> np.ndarray | None:
    """Luminance of ``m`` raw samples of the row's estimator, for the Hill tail index
    of :func:`mcrender.stats.tests.diagnose` (issue 6).

    Moments cannot show a heavy tail that has not produced its outliers yet; order
    statistics can (``tests.tail_index``: ``k = sqrt(m)`` of them, standard error
    ``alpha / m^(1/4)``, so a 16x smaller ``m`` only doubles it).

    Addresses: ``(seed, query 0, s)`` with ``s`` in ``[n, n + m)`` of the
    independent stream: the stream of the moments run but *disjoint* from its
    samples ``[0, n)``, independent of the tested mean, so the decision "testable or
    not" does not select on the t statistic (the t-test keeps its level among the
    rows called testable).  Only when ``n + TAIL_SAMPLES`` would pass the harness's
    int32 offset (a run of ~2^31 samples) are the run's own first samples reused.
    A randomised-QMC row (``n = R x N``) read other streams, at the replicates' seed
    words: the same independent samples are then the per-sample law of its
    estimator (see the module doc), at addresses disjoint from the run's.

    Cost: ``harness.samples`` runs a ``vmap`` of whole walks, as long as the longest
    walk of its batch, so the samples come in batches of ``b = min(n,
    TAIL_BATCH)`` (one compiled kernel per static estimator configuration: ``b`` is
    fixed per run, the params, seed and offset are traced).  Batches are added, up
    to ``m = TAIL_SAMPLES``, while the walk steps they cost (``b`` x (longest walk
    + 1) each) stay within ``TAIL_COST`` x the steps of the moments run (``n`` x
    (mean path length + 1)); at least one batch.  Deterministic: the cost is
    counted from the batches' path lengths, not from a clock.  (The batch size was
    chosen by measurement: benchmarks/README.md, "Figures that were in module
    docstrings".)

    None (no tail check) for a zero-variance row (nothing to check), fewer than
    ``2 * MIN_TAIL_K`` samples, or ``TAIL_SAMPLES = 0``.
    """
    est = _select(result.estimate, (0, Y))
    n = int(result.n)
    b = min(n, TAIL_BATCH, TAIL_SAMPLES)
    if b < 2 * tests.MIN_TAIL_K or tests.negligible_variance(
        float(moments.variance(est)), float(est.mean)
    ):
        return None
    budget = TAIL_COST * n * (float(result.path_length.mean[0]) + 1.0)
    start = n if n + TAIL_SAMPLES <= 2**31 - 1 else 0
    lum = np.asarray(harness.LUMINANCE, np.float64)
    parts: list[np.ndarray] = []
    spent = 0.0
    while True:
        x, info = harness.samples(
            estimator, scene, query, params, b, seed=seed, record_depth=1,
            first_sample=start + len(parts) * b,
        )  # fmt: skip
        parts.append(np.asarray(x, np.float64)[0] @ lum)
        steps = b * (float(np.max(info.path_length)) + 1.0)
        spent += steps
        if (len(parts) + 1) * b > TAIL_SAMPLES or spent + steps > budget:
            break
    return np.concatenate(parts)


def _row(
    cfg, scene_cfg, scene, entry: EstimatorEntry, result, reference, ref_terms, in_cap,
    alpha, tail=None,
):  # fmt: skip
    est = _select(result.estimate, (0, Y))
    known = reference is not None
    test = tests.mean_test(est, reference if known else est.mean, alpha=alpha)
    # a sample's variance, or for randomised QMC its equivalent (N x the variance of
    # a replicate mean): efficiencies compare across samplers
    scale = result.points if result.replicates else 1
    variance = float(moments.variance(est)) * scale
    rays = float(result.rays.mean[0])
    seconds = result.seconds / result.n
    # with raw samples diagnose adds the Hill check (index significantly below 4:
    # unreliable), which _verdict turns into "not testable" like the moment checks
    diag = tests.diagnose(est, samples=tail, **_replicate_guard(result))
    lattice = None if tail is None else bool(tests.tail_index(tail).discrete)
    expected_bias = 0.0 if known else None
    expected = test
    truncation = entry.policy.truncation_depth
    if known and truncation is not None:
        expected_bias = _luminance(analytic.truncation_bias(scene, truncation, in_cap))
        expected = tests.mean_test(est, reference + expected_bias, alpha=alpha)
    row = Row(
        scene=scene_cfg.type,
        albedo=scene_cfg.albedo[0]
        if len(scene_cfg.albedo) == 1
        else "/".join(f"{a:g}" for a in scene_cfg.albedo),
        area_fraction=scene_cfg.area_fraction,
        scene_label=scene_cfg.label,
        entry=entry,
        label=f"{scene_cfg.label} {entry.label}",
        variant=entry.variant,
        n=result.n,
        mean=float(est.mean),
        stderr=float(moments.stderr(est)),
        ci_low=float(test.ci_low),
        ci_high=float(test.ci_high),
        variance=variance,
        variance_stderr=float(moments.variance_stderr(est)) * scale,
        error_dof=_dof(result),
        reference=reference,
        bias=float(est.mean) - reference if known else None,
        expected_bias=expected_bias,
        detectable_bias=_detectable_bias(est, alpha),
        p_value=float(test.p_value) if known else None,
        reject=bool(test.reject) if known else False,
        p_value_expected=float(expected.p_value) if known else None,
        verdict=_verdict(entry, test, expected, diag)
        if known
        else "no closed form" + ("" if diag.reliable else " (!)"),
        exact=bool(test.exact),
        rays_per_sample=rays,
        rays_stderr=float(moments.stderr(result.rays)[0]),
        path_length=float(result.path_length.mean[0]),
        seconds_per_sample=seconds,
        efficiency=float(tests.efficiency(variance, seconds)),
        efficiency_rays=float(tests.efficiency(variance, rays)),
        kurtosis=_float(moments.excess_kurtosis(est)),
        max_share=_float(moments.max_share(est)),
        tail_index=_index(diag.tail_index),
        tail_index_stderr=_index(diag.tail_index_stderr),
        tail_discrete=lattice,
        tail_samples=0 if tail is None else int(np.size(tail)),
        reliable=bool(diag.reliable),
        diagnostics="; ".join(diag.reasons),
        **theory_columns(scene, entry, in_cap),
    )
    if row.finite_variance_theory is False:
        row.reliable = False
        row.diagnostics = "; ".join(
            filter(
                None,
                ["the closed form says the variance is infinite", row.diagnostics],
            )
        )
        if truncation is None:
            row.verdict = "NOT TESTABLE at this budget (!)"
    pb = _select(result.per_bounce, (0, slice(None), Y))
    bounce = Terms(
        label=row.label,
        k=list(range(cfg.record_depth)),
        mean=np.asarray(pb.mean, float).tolist(),
        stderr=np.asarray(moments.stderr(pb), float).tolist(),
        variance=(np.asarray(moments.variance(pb), float) * scale).tolist(),
        reference=None
        if ref_terms is None
        else _bounce_reference(scene, entry, cfg.record_depth, in_cap),
        cost=[entry.estimator.term_cost(k) for k in range(cfg.record_depth)],
        variant=entry.variant,
        scene_label=scene_cfg.label,
    )
    return row, bounce


def _replicate_guard(result) -> dict:
    """diagnose's thresholds for a row: the defaults, but for R replicate means only
    R >= 2 and finite moments (plus the Hill check of the raw samples): see the
    module doc."""
    if not result.replicates:
        return {}
    return dict(
        min_count=2, max_share_threshold=math.inf, variance_rse_threshold=math.inf
    )


def _dof(result) -> int:
    """Degrees of freedom of a row's error bar: n - 1, or R - 1 for R replicates."""
    return (result.replicates or result.n) - 1


def _bounce_reference(scene, entry, rows: int, in_cap: bool) -> list[float]:
    """Closed form of each per-depth row: L_k, zero beyond a truncation depth N, and
    the last row Σ_{k >= rows-1} L_k up to N (luminance)."""
    last = entry.policy.truncation_depth
    out = []
    for k in range(rows - 1):
        out.append(
            0.0
            if last is not None and k > last
            else _luminance(analytic.term(scene, k, in_cap))
        )
    tail = analytic.tail(scene, rows - 1, in_cap)
    if last is not None:
        tail = (
            tail - analytic.tail(scene, last + 1, in_cap)
            if last >= rows - 1
            else np.zeros(3)
        )
    out.append(_luminance(tail))
    return out


THEORY_COLUMNS = ("variance_theory", "rays_theory", "path_length_theory",
                  "finite_variance_theory", "efficiency_rays_theory")  # fmt: skip


def theory_columns(scene, entry: EstimatorEntry, in_cap) -> dict:
    """Closed-form variance and cost, where the estimator has a closed form for the
    policy on this scene (its ``moments`` hook), else None."""
    th = entry.estimator.moments(scene, entry.policy, in_cap)
    if th is None:
        return dict.fromkeys(THEORY_COLUMNS)
    variance = th.variance if th.finite_variance else math.inf
    return {
        "variance_theory": variance,
        "rays_theory": th.rays_per_sample,
        "path_length_theory": th.path_length,
        "finite_variance_theory": th.finite_variance,
        "efficiency_rays_theory": float(tests.efficiency(variance, th.rays_per_sample)),
    }


def _verdict(entry, test, expected, diag) -> str:
    """One phrase: what the bias test says, read against what theory predicts."""
    exact = " (zero variance)" if test.exact else ""
    if entry.policy.truncation_depth is not None:
        if expected.reject:
            return "BIAS NOT AS PREDICTED" + exact
        seen = "biased as predicted" if test.reject else "bias too small to see"
        return seen + exact
    if not diag.reliable and not test.exact:
        # heavy tail: the t-test's error rates do not hold (DESIGN.md §3, §5)
        return "NOT TESTABLE at this budget (!)"
    return ("BIASED" if test.reject else "no bias detected") + exact


def _detectable_bias(est, alpha: float, power: float = 0.8) -> float:
    """Smallest |bias| the t-test detects with probability ``power`` at level alpha:
    (z_{1-alpha/2} + z_power) x standard error (normal approximation)."""
    z = distributions.norm_isf(alpha / 2.0) + distributions.norm_ppf(power)
    return float(z * moments.stderr(est))


def _float(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _index(x) -> float | None:
    """A tail index: inf kept (a bounded tail; "inf" in the CSV), NaN -> None."""
    x = float(x)
    return None if math.isnan(x) else x


def run_metadata(cfg: ExperimentConfig, wall: float, alpha_row: float) -> dict:
    """The metadata block of results.json (config, versions, levels, wall time)."""
    return {
        "mcrender_version": mcrender.__version__,
        "jax_version": jax.__version__,
        "numpy_version": np.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "seed": cfg.seed,
        "samples": cfg.samples,
        "alpha": cfg.alpha,
        "alpha_per_row": alpha_row,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "wall_seconds": wall,
        "config_source": cfg.source,
        "git_commit": _git_commit(),
    }


def _git_commit() -> str | None:
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None
