"""Study: every termination policy on triangle images, at equal cost and equal time
(``[plot] kind = "ears"``).

For each ``[[scene]]`` (a triangle scene's whole image) and each ``[[estimators]]``
entry (one termination policy each; the *first* entry is the baseline, classic
throughput roulette in the shipped config):

1. the policy is built for the image (a learned policy, EARS or ADRRS, trains its
   cache first: :meth:`~mcrender.termination.PolicyConfig.trained`; the training's
   wall time, compilation of the recording walk included, is a column) and renders
   ``spp`` samples per pixel (the scene's ``spp`` or the config's ``samples``) at
   the config's seed: every policy reads the same stream;
2. **equal cost**: efficiency 1 / (mean pixel variance × rays per sample), the
   variance being the per-sample variance of the pixel luminance; also per second
   (render seconds, compilation excluded);
3. **equal time**: each policy renders again with spp_i = max(4, round(spp × t_0 /
   t_i)) samples per pixel, t_i the render seconds of its step-1 image and t_0 the
   baseline's, so that every policy gets the baseline's render seconds (corrected
   once from the new render's own seconds where it is more than 25 % off: render
   time is not proportional to spp; the seconds it took over the baseline's are the
   ``equal_time_ratio`` column; the training time is *not* charged: it is reported
   beside); its error is the
   relative MSE against a reference, relMSE = mean over pixels of
   (I - I_ref)² / (I_ref² + ε) in luminance (ε = ``epsilon``, 0.01 by default);
4. the **reference** is the baseline policy at ``reference_spp`` samples per pixel
   at seed + 1 (a stream independent of the compared renders); the relMSE it adds
   by its own noise, mean over pixels of Var(I_ref) / (I_ref² + ε), is reported as
   the floor of every relMSE;
5. **what was learned**: for each policy with a cache, the factor r it gives at
   each pixel's first vertex (r < 1 roulette, r > 1 splitting; see
   :func:`~mcrender.termination.training.first_vertex_factors`) as an EXR and a
   heat map.

Settings (``[plot]`` keys): ``reference_spp``, ``epsilon``, ``equal_time``
(false: skip step 3).  Resolution and spp are the scenes' ``width``, ``height``,
``spp`` and the config's ``samples``.

Files: ``config.toml``, ``results.json``, ``results.csv`` (one row per scene ×
policy), ``ears.png``/``.svg`` (efficiency and equal-time relMSE, relative to the
baseline), one EXR (+ previews) per step-1 render, ``NN-reference.exr`` per scene,
``*.factors.exr`` and ``*.factors.png`` per learned policy.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mcrender import runner, schema
from mcrender.config import ConfigError
from mcrender.io import exr, images, plots, results
from mcrender.io.plots import plt
from mcrender.render import render
from mcrender.scenes import SceneError
from mcrender.stats import harness, tests
from mcrender.studies.base import Study, text_table, write_config
from mcrender.termination import training

__all__ = ["EarsStudy", "EarsSettings", "EarsResult", "COLUMNS", "relative_mse",
           "ears_plot"]  # fmt: skip

#: the fewest samples per pixel of an equal-time render: a policy slower than the
#: baseline by more than spp / 4 gets more than the baseline's seconds (its
#: ``equal_time_seconds`` says how many); fewer samples would make the relMSE the
#: square of a few fireflies, and the harness compiles another program for them
MIN_EQUAL_TIME_SPP = 4

#: the columns of results.csv, in order
COLUMNS = (
    "scene", "policy", "label", "spp", "mean", "variance", "rays_per_sample",
    "seconds_per_sample", "efficiency_rays", "efficiency_seconds",
    "efficiency_vs_baseline", "efficiency_seconds_vs_baseline", "train_seconds",
    "equal_time_spp",
    "equal_time_seconds",
    "equal_time_ratio", "rel_mse", "rel_mse_stderr", "rel_mse_expected",
    "rel_mse_gain", "reference_floor", "factor_min", "factor_median", "factor_max",
    "split_fraction", "image", "factors_image",
)  # fmt: skip


@dataclass(frozen=True)
class EarsSettings:
    reference_spp: int = schema.setting(
        schema.Integer(2, 1 << 24),
        "samples per pixel of the reference image (the first policy, seed + 1)",
        default=1024,
    )  # fmt: skip
    epsilon: float = schema.setting(
        schema.Number(0.0, math.inf, open_low=True),
        "relMSE = mean of (I - I_ref)^2 / (I_ref^2 + epsilon), luminance",
        default=1e-2,
    )  # fmt: skip
    equal_time: bool = schema.setting(
        schema.Boolean(),
        "render each policy again for the first policy's render seconds",
        default=True,
    )  # fmt: skip


@dataclass
class EarsResult:
    config: object
    rows: list[dict]
    metadata: dict
    #: {"name", "image", "label"}: step-1 renders and the references
    renders: list[dict] = field(default_factory=list)
    #: {"name", "factors" [H, W], "label"}: first-vertex factors of learned policies
    factors: list[dict] = field(default_factory=list)


def relative_mse(y, y_ref, epsilon: float, variance_ref=None, n_ref: int = 1):
    """(mean relMSE, its standard error over pixels, the reference's floor).

    relMSE_j = (y_j - ref_j)² / (ref_j² + ε); the floor is mean_j Var(ref_j) /
    (ref_j² + ε), the part of E[relMSE] due to the reference's own noise (None
    without ``variance_ref``, the per-sample variance of each reference pixel).
    """
    y, y_ref = (np.asarray(a, np.float64).reshape(-1) for a in (y, y_ref))
    scale = y_ref**2 + epsilon
    per = (y - y_ref) ** 2 / scale
    stderr = float(np.std(per, ddof=1) / math.sqrt(per.size)) if per.size > 1 else 0.0
    floor = None
    if variance_ref is not None:
        floor = float(np.mean(np.asarray(variance_ref).reshape(-1) / n_ref / scale))
    return float(np.mean(per)), stderr, floor


def _equal_time(image, budget: float, render_at):
    """The render of ``image``'s policy closest to ``budget`` render seconds.

    spp is first scaled by the seconds ratio of ``image`` (spp' = spp × budget /
    seconds, at least :data:`MIN_EQUAL_TIME_SPP`); the render time is not
    proportional to spp (a walk of vectorised lanes lasts as long as its longest
    lane, a fixed part at low spp), so a render more than 25 % off the budget is
    corrected once from its own seconds.
    """
    chosen = image
    for _ in range(2):
        spp = max(MIN_EQUAL_TIME_SPP,
                  round(chosen.spp * budget / max(chosen.seconds, 1e-12)))  # fmt: skip
        if spp == chosen.spp:
            break
        chosen = render_at(spp)
        if abs(chosen.seconds / budget - 1.0) <= 0.25:
            break
    return chosen


def _luminance_image(image):
    y = image.rgb.reshape(-1, 3) @ np.asarray(harness.LUMINANCE)
    y_var = np.asarray(image.result.per_sample_variance)[:, runner.Y]
    return y, y_var


class EarsStudy(Study):
    name = "ears"
    summary = (
        "termination policies (classic, constant, split, EARS, ADRRS) on images: "
        "equal-cost efficiency, equal-time relMSE, training time, learned factors"
    )
    Settings = EarsSettings

    # --- configs ------------------------------------------------------------------

    @classmethod
    def with_settings(cls, cfg):
        cfg = super().with_settings(cfg)
        for scene_cfg in cfg.scenes:
            if not scene_cfg.is_mesh or scene_cfg.pixel is not None:
                raise ConfigError(
                    cfg.source, "scene",
                    f"{scene_cfg.label}: the ears study renders whole images; every "
                    "[[scene]] must be type = \"mesh\" without pixel",
                )  # fmt: skip
            if (scene_cfg.spp or cfg.samples) < 2:
                raise ConfigError(
                    cfg.source, "samples",
                    "the ears study needs 2 or more samples per pixel (a variance)",
                )  # fmt: skip
        return cfg

    def total_samples(self, cfg) -> int:
        compared = runner.total_samples(cfg)  # also checks the images fit in memory
        pixels = 0
        for scene_cfg in cfg.scenes:
            try:
                cam = runner._camera(cfg, scene_cfg, scene_cfg.load())
            except SceneError as err:
                raise ConfigError(cfg.source, "scene.path", str(err)) from None
            pixels += cam.width * cam.height
        return compared * (2 if self.settings.equal_time else 1) + (
            pixels * self.settings.reference_spp
        )

    # --- running ------------------------------------------------------------------

    def run(self, cfg, on_samples=None) -> EarsResult:
        started = time.perf_counter()
        s = self.settings
        rows: list[dict] = []
        renders: list[dict] = []
        factors: list[dict] = []
        for scene_cfg in cfg.scenes:
            try:
                loaded = scene_cfg.load()
            except SceneError as err:
                raise ConfigError(cfg.source, "scene.path", str(err)) from None
            scene, cam = loaded.scene, runner._camera(cfg, scene_cfg, loaded)
            spp = scene_cfg.spp or cfg.samples
            built, scene_rows = [], []
            for entry in cfg.estimators:
                policy = entry.policy.trained(entry.estimator, scene, cam, cfg.seed)
                estimator, params = entry.estimator.build(policy)
                built.append((estimator, params))
                image = render(estimator, scene, cam, params, spp, seed=cfg.seed,
                               on_chunk=on_samples)  # fmt: skip
                name = f"{len(renders):02d}-{runner._slug(scene_cfg.label)}-" + (
                    runner._slug(entry.policy.label)
                )
                label = f"{scene_cfg.label} {entry.label}"
                renders.append({"name": name, "image": image, "label": label})
                y, y_var = _luminance_image(image)
                variance = float(np.mean(y_var))
                seconds = image.seconds / (spp * cam.num_pixels)
                row = {
                    "scene": scene_cfg.label, "policy": entry.policy.name,
                    "label": entry.label, "spp": spp, "mean": float(np.mean(y)),
                    "variance": variance,
                    "rays_per_sample": image.rays_per_sample,
                    "seconds_per_sample": seconds,
                    "efficiency_rays": float(
                        tests.efficiency(variance, image.rays_per_sample)),
                    "efficiency_seconds": float(tests.efficiency(variance, seconds)),
                    "train_seconds": None, "image": f"{name}.exr",
                    "factors_image": None,
                }  # fmt: skip
                cache = getattr(policy.params, "cache", None)
                if cache is not None:  # a learned policy: what it learned
                    row["train_seconds"] = float(cache.train_seconds)
                    r = training.first_vertex_factors(policy, scene, cam)
                    factors.append({"name": f"{name}.factors", "factors": r,
                                    "label": label})  # fmt: skip
                    seen = r[r > 0.0]
                    row.update(
                        factors_image=f"{name}.factors.exr",
                        factor_min=float(seen.min()) if seen.size else None,
                        factor_median=float(np.median(seen)) if seen.size else None,
                        factor_max=float(seen.max()) if seen.size else None,
                        split_fraction=float(np.mean(seen > 1.0)) if seen.size
                        else None,
                    )  # fmt: skip
                scene_rows.append((row, image))
            # --- the reference: the baseline policy at reference_spp, seed + 1 ----
            ref_estimator, ref_params = built[0]
            reference = render(ref_estimator, scene, cam, ref_params,
                               s.reference_spp, seed=(cfg.seed + 1) % 2**32,
                               on_chunk=on_samples)  # fmt: skip
            renders.append({
                "name": f"{len(renders):02d}-{runner._slug(scene_cfg.label)}-reference",
                "image": reference,
                "label": f"{scene_cfg.label} reference "
                         f"{cfg.estimators[0].label} {s.reference_spp} spp",
            })  # fmt: skip
            y_ref, var_ref = _luminance_image(reference)
            base_row, base_image = scene_rows[0]
            budget = base_image.seconds
            for (row, image), (estimator, params) in zip(scene_rows, built,
                                                            strict=True):  # fmt: skip
                row.update(
                    efficiency_vs_baseline=row["efficiency_rays"]
                    / base_row["efficiency_rays"],
                    efficiency_seconds_vs_baseline=row["efficiency_seconds"]
                    / base_row["efficiency_seconds"],
                )
                chosen = image
                if s.equal_time:
                    render_at = functools.partial(
                        render, estimator, scene, cam, params, seed=cfg.seed,
                        on_chunk=on_samples,
                    )  # fmt: skip
                    chosen = _equal_time(image, budget, render_at)
                row.update(
                    equal_time_spp=chosen.spp, equal_time_seconds=chosen.seconds,
                    equal_time_ratio=chosen.seconds / budget,
                )  # fmt: skip
                y_eq, var_eq = _luminance_image(chosen)
                err, err_se, floor = relative_mse(y_eq, y_ref, s.epsilon, var_ref,
                                                  s.reference_spp)  # fmt: skip
                expected = float(np.mean(var_eq / chosen.spp / (y_ref**2 + s.epsilon)))
                row.update(
                    rel_mse=err,
                    rel_mse_stderr=err_se,
                    rel_mse_expected=expected + floor,
                    reference_floor=floor,
                )
            for row, _ in scene_rows:
                row["rel_mse_gain"] = base_row["rel_mse"] / row["rel_mse"] if (
                    row["rel_mse"] > 0) else None  # fmt: skip
                rows.append({c: row.get(c) for c in COLUMNS})
        metadata = runner.run_metadata(cfg, time.perf_counter() - started, cfg.alpha)
        metadata["ears_study"] = {
            **dataclasses.asdict(s),
            "baseline": cfg.estimators[0].label,
            "reference_seed": (cfg.seed + 1) % 2**32,
            "equal_time": "spp_i = max(4, round(spp x t_baseline / t_i)), t the "
            "render seconds of the equal-spp image (compilation and training "
            "excluded), corrected once from its own seconds if more than 25 % off; "
            "equal_time_ratio: the seconds it took / the baseline's",
            "rel_mse": "mean over pixels of (Y - Y_ref)^2 / (Y_ref^2 + epsilon)",
        }  # fmt: skip
        return EarsResult(cfg, rows, metadata, renders, factors)

    # --- output -------------------------------------------------------------------

    def write(self, result: EarsResult, folder: Path) -> list[str]:
        cfg = result.config
        write_config(folder, cfg)
        results.write_json(folder / "results.json", {
            "metadata": result.metadata, "results": result.rows,
        })  # fmt: skip
        results.write_csv(folder / "results.csv", result.rows, COLUMNS)
        for item in result.renders:
            images.write_render(folder / f"{item['name']}.exr", item["image"],
                                item["label"], cfg.seed)  # fmt: skip
        for item in result.factors:
            r = item["factors"]
            exr.write_exr(
                folder / f"{item['name']}.exr", np.repeat(r[..., None], 3, axis=-1),
                attributes={"quantity": "factor r at each pixel's first vertex",
                            "policy": item["label"]},
            )  # fmt: skip
            plots.heat_map(
                r, folder / f"{item['name']}.png",
                "first-vertex factor r (log; < 1 roulette, > 1 split)", log=True,
            )  # fmt: skip
        title = schema.printable(cfg.description or cfg.name)
        plotted = ears_plot(result.rows, folder / "ears", title)
        written = ["config.toml", "results.json", "results.csv"]
        written += [p.name for p in plotted]
        written.append(f"{len(result.renders)} EXR images with PNG previews")
        if result.factors:
            written.append(f"{len(result.factors)} factor images (EXR, PNG)")
        return written

    def report(self, result: EarsResult) -> str:
        cfg, s = result.config, self.settings
        description = schema.printable(cfg.description)
        lines = [f"{cfg.name}: {description}" if cfg.description else cfg.name]
        lines.append(format_ears_table(result.rows))
        meta = result.metadata["ears_study"]
        lines.append(
            f"\nefficiency: 1/(mean pixel variance x rays per sample), equal spp; x "
            f"base: relative to the first policy ({meta['baseline']}); x base (s): "
            "the same per render second (the equal-time gain the variances predict). "
            "equal time: each policy renders spp_eq = max(4, round(spp x t_base / "
            "t)) samples per pixel for the baseline's render seconds (corrected once "
            "if 25 % off; 'time': the seconds it took / the baseline's; compilation "
            "and training excluded; seconds measured on this machine). relMSE: "
            f"mean over pixels of (Y - Y_ref)^2 / (Y_ref^2 + {s.epsilon:g}), "
            "reference: the baseline at "
            f"{s.reference_spp} spp, seed {meta['reference_seed']}; floor: the part "
            "due to the reference's noise; gain: baseline relMSE / relMSE."
        )
        return "\n".join(lines)


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def format_ears_table(rows: list[dict]) -> str:
    """One line per scene × policy."""
    header = ("scene", "policy", "spp", "rays/spp", "variance", "efficiency",
              "x base", "x base (s)", "s/spp", "eq-time spp", "time", "relMSE",
              "(floor)", "gain", "train s", "r first vertex")  # fmt: skip
    lines = []
    for r in rows:
        factor = "-" if r["factor_median"] is None else (
            f"{r['factor_min']:.2g}..{r['factor_median']:.2g}..{r['factor_max']:.2g}"
            f" ({100 * r['split_fraction']:.0f}% split)"
        )  # fmt: skip
        lines.append((
            r["scene"], r["label"], str(r["spp"]), f"{r['rays_per_sample']:.2f}",
            f"{r['variance']:.4g}", f"{r['efficiency_rays']:.4g}",
            f"{r['efficiency_vs_baseline']:.3g}",
            f"{r['efficiency_seconds_vs_baseline']:.3g}",
            f"{r['seconds_per_sample']:.3g}",
            str(r["equal_time_spp"]), f"{r['equal_time_ratio']:.2g}",
            f"{r['rel_mse']:.4g} ± {r['rel_mse_stderr']:.2g}",
            _fmt(r["reference_floor"], ".2g"), _fmt(r["rel_mse_gain"], ".3g"),
            _fmt(r["train_seconds"], ".3g"), factor,
        ))  # fmt: skip
    return text_table(header, lines)


def ears_plot(rows: list[dict], stem: str | Path, title: str = "") -> list[Path]:
    """Two panels of grouped bars, one group per scene, one bar per policy: the
    equal-spp efficiency 1/(variance × rays) and the equal-time relMSE, each
    relative to the scene's first policy (the baseline), on log axes."""
    stem = Path(stem)
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    policies = list(dict.fromkeys(r["label"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(14.0, 4.8), layout="constrained")
    width = 0.8 / max(len(policies), 1)
    panels = (
        ("efficiency_vs_baseline", "efficiency 1/(variance × rays) / baseline's"),
        ("rel_mse", "equal-time relMSE / baseline's (lower is better)"),
    )
    for ax, (key, ylabel) in zip(axes, panels, strict=True):
        for j, label in enumerate(policies):
            values = []
            for scene in scenes:
                base = next(r for r in rows if r["scene"] == scene)
                row = next((r for r in rows if r["scene"] == scene
                            and r["label"] == label), None)  # fmt: skip
                value = None if row is None else row[key]
                if key == "rel_mse" and value is not None and base[key]:
                    value = value / base[key]
                values.append(value)
            x = np.arange(len(scenes)) + (j - (len(policies) - 1) / 2) * width
            ax.bar(x, plots.numbers(values), width, label=label)
        ax.set_xticks(np.arange(len(scenes)), scenes)
        ax.set_yscale("log")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y", which="both")
    axes[0].legend(fontsize=7)
    fig.suptitle(title or "termination policies at equal cost and equal time")
    return plots.save(fig, stem)
