"""Study: independent area sampling, path tracing and Metropolis, per path length k.

For each k of the config, on the whole image of a triangle scene, three (or four)
estimators of the bounce-k image L_k:

* ``area``: the per-term area estimator (FixedDepth(k), its term k), ``spp`` samples
  per pixel, independent;
* ``path``: the path tracer (FixedDepth(k), its term k), ``spp`` samples per pixel;
* ``mcmc``: primary-sample-space Metropolis over the image
  (:mod:`mcrender.estimators.chains.metropolis`), I_j = P b E_π[1{pixel = j} f / f_Y]
  with b from
  independent area samples (:mod:`mcrender.stats.chains.estimate`);
* ``ensemble`` (optional): the same estimate with emcee's ensemble sampler.

Figures of merit, comparable across the three.  With N evaluations of the integrand
in all and P pixels, the *variance per sample* is v = (N / P) · mean_j Var(Î_j):
for an independent estimator this is the usual per-sample variance mean_j σ_j²; for a
chain Var(Î_j) is the autocorrelation-corrected delta-method variance, so v is the
variance *per effective sample* charged with every evaluation (chain steps, burn-in,
initial candidates, normalization).  Cost per sample: rays (1 + k per evaluation for
the area estimator and the chains, 2k with NEE for the path tracer, as in the
per-term study) and seconds (measured, compilation excluded; the area estimator is
timed on term k alone, f at uniform u in the normalization's kernel, like the
chains; the path tracer's walk to depth k is its cost of term k).  Agreement: each
image is tested against the path-traced one pixel by pixel (Σ z² ~ χ²(P)); the
area estimator's own error bars are unreliable on the Cornell box from k = 2 on
(1/r² of G: heavy tails), so it is not the reference.  Efficiency
1 / (v × cost).  An MCMC row whose chains are shorter than 50 τ for some pixel has
no variance: it says 'chain too short for its autocorrelation time'.

Config (``kind = "mcmc-study"``, strict like every config)::

    kind = "mcmc-study"
    name = "mcmc-vs-independent"
    seed = 1
    [scene]                  # a triangle scene, its whole image
    type = "mesh"
    path = "cornell-box"
    width = 8
    height = 8
    [study]
    k = [1, 2, 3]
    spp = 512                # area and path: samples per pixel
    nee = true               # path tracer with next-event estimation
    [mcmc]
    chains = 64
    steps = 20000
    burn_in = 500
    p_large = 0.3
    mutation = "kelemen"     # or "gaussian"
    scale = 0.015625         # s_2 (Kelemen) or sigma (Gaussian)
    scale_min = 0.0009765625 # s_1 (Kelemen)
    normalization_samples = 200000
    [ensemble]               # optional
    k = [1, 2]               # which k (default: all)
    walkers = 64
    steps = 2000
    burn_in = 200
"""

from __future__ import annotations

import math
import platform
import time
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

import jax
import numpy as np

import mcrender
from mcrender import config as config_lib
from mcrender import limits, runner, schema, termination
from mcrender._lazy import scipy_stats
from mcrender.estimators import area, path
from mcrender.estimators.chains import metropolis, pss
from mcrender.io import plots, results
from mcrender.io.plots import plt
from mcrender.render import render
from mcrender.scenes import SceneError
from mcrender.schema import Checker, ConfigError
from mcrender.stats import moments
from mcrender.stats import tests as stats_tests
from mcrender.stats.chains import diagnostics, ensemble, estimate
from mcrender.studies.base import Study, format_table, write_config

__all__ = ["KIND", "StudyConfig", "parse", "total_samples", "run", "METHODS"]

KIND = "mcmc-study"
METHODS = ("area", "path", "mcmc", "ensemble")
_Y = 3

_TOP = {"kind", "name", "description", "seed", "scene", "study", "mcmc", "ensemble"}
_STUDY = {"k", "spp", "nee"}
_MCMC = {"chains", "steps", "burn_in", "p_large", "mutation", "scale", "scale_min",
         "normalization_samples", "candidates"}  # fmt: skip
_ENSEMBLE = {"walkers", "steps", "burn_in", "k"}


@dataclass(frozen=True)
class StudyConfig:
    """A validated ``kind = "mcmc-study"`` config (see the module docstring)."""

    name: str
    scene: config_lib.SceneConfig
    k: tuple[int, ...]
    spp: int
    nee: bool
    chains: int
    steps: int
    burn_in: int
    p_large: float
    mutation: str
    scale: float
    scale_min: float
    normalization_samples: int
    candidates: int
    ensemble_walkers: int | None = None
    ensemble_steps: int = 2000
    ensemble_burn_in: int = 200
    ensemble_k: tuple[int, ...] = ()
    description: str = ""
    seed: int = 0
    source: str = "<config>"
    raw: dict = field(default_factory=dict, compare=False, repr=False)
    kind: str = KIND
    plot: str = "mcmc-efficiency"
    alpha: float = 1e-4

    @property
    def samples(self) -> int:
        return self.spp

    def with_overrides(self, samples: int | None = None, seed: int | None = None):
        """``--samples`` sets spp (area, path), ``--seed`` the seed."""
        raw = {k: dict(v) if isinstance(v, dict) else v for k, v in self.raw.items()}
        if samples is not None:
            raw.setdefault("study", {})["spp"] = samples
        if seed is not None:
            raw["seed"] = seed
        return replace(
            self,
            spp=self.spp if samples is None else samples,
            seed=self.seed if seed is None else seed,
            raw=raw,
        )


def parse(raw: dict, source: str) -> StudyConfig:
    """Validate a parsed TOML table as a study config (ConfigError names the key)."""
    c = Checker(source)
    c.keys(raw, _TOP, "")
    name = config_lib.experiment_name(c, raw)
    description = c.string(raw.get("description", ""), "description")
    seed = c.integer(raw.get("seed", 0), "seed", 0)
    if seed >= 2**32:
        c.fail("seed", f"must be < 2**32, got {seed}")
    if "scene" not in raw:
        c.fail("scene", "missing ([scene] table with type = 'mesh' and a path)")
    scene_t = c.table(raw["scene"], "scene")
    if scene_t.get("type") != "mesh":
        c.fail("scene.type", f"must be 'mesh' (a triangle scene), got "
                             f"{scene_t.get('type')!r}")  # fmt: skip
    scene = config_lib.mesh_table(c, scene_t, "scene")
    if scene.pixel is not None or scene.spp is not None:
        c.fail("scene.pixel" if scene.pixel else "scene.spp",
               "not used by the study (whole image; spp goes in [study])")  # fmt: skip
    study = c.table(raw.get("study", {}), "study")
    c.keys(study, _STUDY, "study")
    ks = study.get("k", [1, 2, 3])
    ks = ks if isinstance(ks, list) else [ks]
    if not ks:
        c.fail("study.k", "must not be empty")
    k = tuple(c.integer(v, "study.k", 1) for v in ks)
    if max(k) > 16:
        c.fail("study.k", f"must be <= 16, got {max(k)}")
    spp = c.integer(study.get("spp", 256), "study.spp", 2)
    nee = c.boolean(study.get("nee", True), "study.nee")
    m = c.table(raw.get("mcmc", {}), "mcmc")
    c.keys(m, _MCMC, "mcmc")

    def count(value, key: str, minimum: int) -> int:
        return c.integer(value, key, minimum, MAX_COUNT)

    chains = count(m.get("chains", 64), "mcmc.chains", 1)
    steps = count(m.get("steps", 20000), "mcmc.steps", 2)
    burn_in = count(m.get("burn_in", 500), "mcmc.burn_in", 0)
    candidates = count(m.get("candidates", 64), "mcmc.candidates", 1)
    n_b = count(m.get("normalization_samples", 200_000),
                "mcmc.normalization_samples", 2)  # fmt: skip
    dims = [2 + 3 * kk for kk in k]
    _fits(c, "mcmc.steps", chains * steps * TRACE_BYTES,
          f"{chains} chains of {steps:,} recorded steps")  # fmt: skip
    _fits(c, "mcmc.candidates", chains * candidates * 4 * (max(dims) + 4),
          f"{chains} chains of {candidates:,} candidates")  # fmt: skip
    mutation = c.string(m.get("mutation", "kelemen"), "mcmc.mutation",
                        metropolis.MUTATIONS)  # fmt: skip
    p_large = c.number(m.get("p_large", 0.3), "mcmc.p_large")
    if not 0.0 <= p_large <= 1.0:
        c.fail("mcmc.p_large", f"must lie in [0, 1], got {p_large:g}")
    scale = c.number(m.get("scale", 1.0 / 64.0), "mcmc.scale")
    if not 0.0 < scale <= 1.0:
        c.fail("mcmc.scale", f"must lie in (0, 1], got {scale:g}")
    scale_min = c.number(m.get("scale_min", 1.0 / 1024.0), "mcmc.scale_min")
    if not 0.0 < scale_min <= scale:
        c.fail("mcmc.scale_min", f"must lie in (0, scale = {scale:g}], got "
                                 f"{scale_min:g}")  # fmt: skip
    walkers, e_steps, e_burn, e_k = None, 2000, 200, ()
    if "ensemble" in raw:
        e = c.table(raw["ensemble"], "ensemble")
        c.keys(e, _ENSEMBLE, "ensemble")
        walkers = count(e.get("walkers", 64), "ensemble.walkers", 2)
        e_steps = count(e.get("steps", 2000), "ensemble.steps", 2)
        e_burn = count(e.get("burn_in", 200), "ensemble.burn_in", 0)
        eks = e.get("k", list(k))
        eks = eks if isinstance(eks, list) else [eks]
        e_k = tuple(c.integer(v, "ensemble.k", 1) for v in eks)
        for kk in e_k:
            if kk not in k:
                c.fail("ensemble.k", f"{kk} is not one of study.k = {list(k)}")
        for kk in e_k:
            dim = 2 + 3 * kk
            try:
                ensemble.check_walkers(walkers, dim)
            except ValueError as err:
                c.fail("ensemble.walkers", f"{err} (k = {kk}: d = 2 + 3k)")
            # emcee keeps every step of every walker (positions and log-probability)
            n = e_burn + e_steps
            _fits(c, "ensemble.steps", walkers * n * (dim + 1) * 8,
                  f"{walkers} walkers of {n:,} steps (k = {kk})")  # fmt: skip
    return StudyConfig(
        name=name, scene=scene, k=k, spp=spp, nee=nee, chains=chains, steps=steps,
        burn_in=burn_in, p_large=p_large, mutation=mutation, scale=scale,
        scale_min=scale_min, normalization_samples=n_b, candidates=candidates,
        ensemble_walkers=walkers, ensemble_steps=e_steps, ensemble_burn_in=e_burn,
        ensemble_k=e_k,
        description=description, seed=seed, source=source, raw=raw,
    )  # fmt: skip


def loads(text: str, source: str = "<config>") -> StudyConfig:
    return parse(config_lib.parse_toml(text, source), source)


#: Largest chain, step or sample count of the study: the chains' loops index their
#: steps with 32-bit integers (2**63 - 1 steps gave an OverflowError traceback).
MAX_COUNT = 2**31 - 1
#: Bytes a recorded step of one chain keeps until the estimate (its value and the
#: pixel and contribution it splats, with room to spare).
TRACE_BYTES = 32


def _fits(c: Checker, key: str, need: int, what: str) -> None:
    """Refuse (naming ``key``) a size whose arrays cannot fit in memory."""
    try:
        limits.check_memory(need, f"{what} need")
    except ValueError as err:
        c.fail(key, str(err))


def _load(cfg: StudyConfig):
    try:
        loaded = cfg.scene.load()
    except SceneError as err:
        raise ConfigError(cfg.source, "scene.path", str(err)) from None
    cam = loaded.camera
    if cam is None:
        raise ConfigError(
            cfg.source, "scene.path", f"{loaded.source}: the scene has no camera"
        )
    return loaded, runner._resized(cfg, cfg.scene, cam)


def total_samples(cfg: StudyConfig) -> int:
    """Integrand evaluations of the study (for the progress bar)."""
    _, cam = _load(cfg)
    per_k = 2 * cfg.spp * cam.num_pixels + cfg.normalization_samples
    per_k += cfg.chains * (cfg.candidates + cfg.burn_in + cfg.steps)
    total = per_k * len(cfg.k)
    if cfg.ensemble_walkers:
        total += (len(cfg.ensemble_k) * cfg.ensemble_walkers
                  * (cfg.ensemble_burn_in + cfg.ensemble_steps))  # fmt: skip
    return total


def _independent(cfg, method, loaded, cam, k, on_samples) -> dict:
    if method == "area":
        est = area.build(area.AreaOptions())
        params = area.AreaParams.make(termination.FixedDepth(k), 0.0, 1.0)
        rays = float(area.term_cost(k))
        label = "area (independent)"
    else:
        est = path.build(path.PathOptions(direction_sampling="cosine", nee=cfg.nee))
        params = path.PathParams(termination.FixedDepth(k))
        rays = float(2 * k if cfg.nee else 1 + k)
        label = "path tracing" + (" (NEE)" if cfg.nee else "")
    image = render(est, loaded.scene, cam, params, cfg.spp, seed=cfg.seed,
                   on_chunk=on_samples, record_depth=k + 2)  # fmt: skip
    pb = moments.Moments(*(np.asarray(f)[:, k, _Y] for f in image.result.per_bounce))
    var = np.asarray(moments.variance(pb))
    p = cam.num_pixels
    seconds = image.seconds / (cfg.spp * p)
    variance = float(np.mean(var))
    return {
        "method": method,
        "label": f"{label} k={k}",
        "mean": float(np.mean(pb.mean)),
        "stderr": float(np.sqrt(np.sum(var / cfg.spp)) / p),
        "variance": variance,
        "rays_per_sample": rays,
        "seconds_per_sample": seconds,
        "evaluations": int(cfg.spp * p),
        "pixel_mean": np.asarray(pb.mean).tolist(),
        "pixel_stderr": np.sqrt(var / cfg.spp).tolist(),
        "tail_flag": _tail_flag(pb),
    }


def _tail_flag(m: moments.Moments) -> str | None:
    """A heavy-tail warning when the diagnostics distrust some pixel's variance."""
    diag = stats_tests.diagnose(m)
    bad = ~np.asarray(diag.reliable, bool) & (np.asarray(moments.variance(m)) > 0)
    if not bad.any():
        return None
    return f"(!) heavy tail in {int(bad.sum())} of {bad.size} pixels"


def _chain_row(method, label, k, pix: estimate.PixelEstimate, b, evaluations,
               seconds, p, extra) -> dict:  # fmt: skip
    refused = sorted(pix.messages)
    row = {
        "method": method,
        "label": f"{label} k={k}",
        "mean": float(np.mean(pix.luminance)),
        "rays_per_sample": float(area.term_cost(k)),
        "seconds_per_sample": seconds / evaluations,
        "evaluations": int(evaluations),
        "b": b.b,
        "b_stderr": b.stderr,
        "tail_flag": None if b.reliable else (
            "(!) b heavy-tailed: " + "; ".join(b.diagnostics.reasons)),
        "tau_median": float(np.nanmedian(pix.tau)) if np.any(np.isfinite(pix.tau))
        else None,
        "tau_max": float(np.nanmax(pix.tau)) if np.any(np.isfinite(pix.tau)) else None,
        "pixel_mean": pix.luminance.tolist(),
        "unvisited_pixels": list(pix.unvisited),
        "pixel_stderr": [None if not np.isfinite(s) else float(s) for s in pix.stderr],
        **extra,
    }  # fmt: skip
    if refused:
        nan = float("nan")  # no number: JSON writes null, the table "nan"
        row.update(stderr=nan, variance=nan, ess_median=None,
                   note=f"{diagnostics.TOO_SHORT}: {len(refused)} of {p} pixels "
                        f"(e.g. {pix.messages[refused[0]]})")  # fmt: skip
        return row
    # a pixel no chain visited has estimate 0 and counts with variance 0 (as a
    # black pixel does for the independent estimators); the row says how many
    var_pixels = np.where(np.isfinite(pix.stderr), pix.stderr, 0.0) ** 2
    finite_tau = pix.tau[np.isfinite(pix.tau) & (pix.tau > 0)]
    row.update(
        stderr=float(np.sqrt(np.sum(var_pixels)) / p),
        variance=float(evaluations / p * np.mean(var_pixels)),
        ess_median=float(extra["states"] / np.median(finite_tau)),
        note=f"{len(pix.unvisited)} of {p} pixels never visited (estimate 0)"
        if pix.unvisited
        else None,
    )
    return row


def _mcmc(cfg, loaded, cam, k, on_samples) -> list[dict]:
    space = pss.build(loaded.scene, k, camera=cam)
    params = metropolis.MetropolisParams.make(cfg.p_large, cfg.scale, cfg.scale_min)
    options = metropolis.MetropolisOptions(cfg.mutation, cfg.candidates)
    result = estimate.run(
        space, loaded.scene, seed=cfg.seed, chains=cfg.chains, steps=cfg.steps,
        normalization_samples=cfg.normalization_samples, params=params,
        options=options, burn_in=cfg.burn_in,
    )  # fmt: skip
    ch = result.chains
    if on_samples:
        on_samples(result.evaluations)
    extra = {
        "acceptance": ch.acceptance_rate,
        "acceptance_small": ch.small_acceptance_rate,
        "acceptance_large": ch.large_acceptance_rate,
        "states": int(ch.values.size),
        "dim": space.dim,
    }
    label = f"Metropolis ({cfg.mutation}, p_large={cfg.p_large:g})"
    rows = [
        _chain_row("mcmc", label, k, result.pixels, result.b, result.evaluations,
                   result.seconds, cam.num_pixels, extra)
    ]  # fmt: skip
    if cfg.ensemble_walkers and k in cfg.ensemble_k:
        res = ensemble.run(space, loaded.scene, nwalkers=cfg.ensemble_walkers,
                           steps=cfg.ensemble_steps, seed=cfg.seed,
                           burn_in=cfg.ensemble_burn_in)  # fmt: skip
        pix = ensemble.estimate(space, loaded.scene, res, result.b)
        evaluations = res.evaluations + result.b.n
        if on_samples:
            on_samples(res.evaluations)
        extra = {
            "acceptance": float(res.acceptance_fraction.mean()),
            "states": int(res.chain.shape[0] * res.chain.shape[1]),
            "dim": space.dim,
            "emcee_tau_max": None if res.tau is None else float(np.max(res.tau)),
            "emcee_note": res.message,
        }
        label = f"emcee ensemble ({cfg.ensemble_walkers} walkers)"
        rows.append(
            _chain_row("ensemble", label, k, pix, result.b, evaluations,
                       res.seconds + result.b.seconds, cam.num_pixels, extra)
        )  # fmt: skip
    return rows, result.b


def run(cfg: StudyConfig, on_samples=None):
    """Run the study; returns a :class:`mcrender.runner.ExperimentResult`."""
    started = time.perf_counter()
    loaded, cam = _load(cfg)
    rows: list[dict] = []
    for k in cfg.k:
        group = [_independent(cfg, m, loaded, cam, k, on_samples)
                 for m in ("area", "path")]  # fmt: skip
        chain_rows, b = _mcmc(cfg, loaded, cam, k, on_samples)
        # time the area estimator on term k alone, as the chains are: f at uniform
        # u in the same compiled kernel (the normalization's samples); the render
        # walk also computes the terms 0 … k-1
        group[0]["seconds_per_sample"] = b.seconds / b.n
        group += chain_rows
        # the reference image: the path tracer (light tails; the area estimator's
        # 1/r² makes its own error bars unreliable on this scene from k = 2 on)
        ref_pixels = np.asarray(group[1]["pixel_mean"])
        ref_se = np.asarray(group[1]["pixel_stderr"])
        for row in group:
            row.update(_columns(row, k, cfg, cam, ref_pixels, ref_se))
        rows.extend(group)
    metadata = {
        "mcrender": mcrender.__version__ if hasattr(mcrender, "__version__") else None,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "devices": [str(d) for d in jax.devices()],
        "seed": cfg.seed,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "wall_seconds": time.perf_counter() - started,
        "alpha": cfg.alpha,
        "alpha_per_row": float(stats_tests.sidak(cfg.alpha, max(1, len(rows)))),
        "commit": runner._git_commit(),
        "image": [cam.width, cam.height],
    }
    for row in rows:
        row["alpha_per_row"] = metadata["alpha_per_row"]
    return runner.ExperimentResult(
        config=cfg, rows=rows, per_bounce=[], metadata=metadata
    )


def _columns(row, k, cfg, cam, ref_pixels, ref_se) -> dict:
    """Shared columns: efficiency, and agreement of the pixels with the path image."""
    variance = row["variance"]
    known = math.isfinite(variance)
    out = {
        "k": k,
        "scene_label": f"{Path(cfg.scene.path).name} {cam.width}x{cam.height}",
        "reference": None,
        "bias": None,
        "p_value": None,
        "n": row["evaluations"],
        "efficiency": float("nan"),
        "efficiency_rays": float("nan"),
        "verdict": row.get("note") or "measured",
        "exact": False,
        "reject": False,
        "reliable": known and row.get("tail_flag") is None,
    }
    if known:
        out["efficiency"] = float(
            stats_tests.efficiency(variance, row["seconds_per_sample"])
        )
        out["efficiency_rays"] = float(
            stats_tests.efficiency(variance, row["rays_per_sample"])
        )
    if row["method"] != "path" and math.isfinite(row["stderr"]):
        # the image against the path-traced image, pixel by pixel: the sum of
        # squared z's is ~chi2(P) when both are right (the MCMC pixels share b's
        # error, which the statistic treats as independent: approximate)
        mine = np.asarray(row["pixel_mean"], np.float64)
        se = np.asarray([np.nan if v is None else v for v in row["pixel_stderr"]])
        var = se**2 + ref_se**2
        ok = var > 0.0
        chi2 = float(np.sum((mine[ok] - ref_pixels[ok]) ** 2 / var[ok]))
        out["bias"] = float(np.mean(mine) - np.mean(ref_pixels))
        out["p_value"] = float(scipy_stats.chi2.sf(chi2, int(ok.sum())))
        out["chi2_vs_path"] = chi2
        verdict = "agrees with path" if out["p_value"] > cfg.alpha else (
            "DIFFERS from path")  # fmt: skip
        if row.get("tail_flag"):
            # error bars from an infinite-variance integrand estimate nothing
            verdict = f"NOT TESTABLE {row['tail_flag']}"
        out["verdict"] = verdict + (f"; {row['note']}" if row.get("note") else "")
    elif row.get("tail_flag"):
        note = f"; {row['note']}" if row.get("note") else ""
        out["verdict"] = f"{row['tail_flag']}{note}"
    return out


# --- the study plugin -------------------------------------------------------------


class MCMCStudy(Study):
    """``kind = "mcmc-study"``: a schema of its own (see the module docstring)."""

    name = KIND
    summary = "Markov chains (PSSMLT, emcee) against independent estimators, per k"
    own_schema = True

    @classmethod
    def parse(cls, raw: dict, source: str) -> StudyConfig:
        return parse(raw, source)

    def total_samples(self, cfg) -> int:
        return total_samples(cfg)

    def run(self, cfg, on_samples=None):
        return run(cfg, on_samples)

    def write(self, result, folder: Path) -> list[str]:
        cfg = result.config
        write_config(folder, cfg)
        results.write_json(folder / "results.json", {
            "metadata": result.metadata, "results": result.rows,
        })  # fmt: skip
        columns = [k for k in dict.fromkeys(k for r in result.rows for k in r)
                   if k not in ("pixel_mean", "pixel_stderr")]  # fmt: skip
        results.write_csv(folder / "results.csv", result.rows, columns)
        title = schema.printable(cfg.description or cfg.name)
        plotted = mcmc_efficiency(result.rows, folder / "mcmc_efficiency", title)
        return ["config.toml", "results.json", "results.csv"] + [
            p.name for p in plotted
        ]

    def report(self, result) -> str:
        from types import SimpleNamespace

        cfg = result.config
        rows = [SimpleNamespace(**{"reference": None, "bias": None, "p_value": None,
                                   **r}) for r in result.rows]  # fmt: skip
        description = schema.printable(cfg.description)
        head = f"{cfg.name}: {description}" if cfg.description else cfg.name
        return head + "\n" + format_table(rows)


def mcmc_efficiency(rows: list[dict], stem: str | Path, title: str = "") -> list[Path]:
    """Per k: independent area sampling, path tracing and Metropolis (mcmc.study).

    Left: variance per sample of the bounce-k image (image-averaged; for a chain,
    per effective sample, every evaluation charged).  Middle: efficiency
    1/(variance × rays).  Right: efficiency 1/(variance × seconds).  Hollow points:
    the tail diagnostics distrust the variance (heavy tail).  A method whose chains
    were too short for their autocorrelation time has no point (a hollow marker on
    the axis: refused).
    """
    stem = Path(stem)
    fig, axes = plt.subplots(1, 3, figsize=(15.0, 4.2), layout="constrained")
    methods = list(dict.fromkeys(r["method"] for r in rows))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, method in enumerate(methods):
        mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["k"])
        k = np.asarray([r["k"] for r in mine], float) + 0.04 * (i - len(methods) / 2)
        label = mine[0]["label"].rsplit(" k=", 1)[0]
        for ax, key in zip(axes, ("variance", "efficiency_rays", "efficiency"),
                           strict=True):  # fmt: skip
            y = np.asarray([np.nan if r.get(key) is None else r[key] for r in mine])
            ax.plot(k, y, "-", color=colours[i % len(colours)], label=label)
            trusted = np.asarray([bool(r.get("reliable", True)) for r in mine])
            for keep, face in ((trusted, None), (~trusted, "none")):
                ax.plot(k[keep], y[keep], "o", color=colours[i % len(colours)],
                        mfc=face)  # fmt: skip
            refused = np.isnan(y)
            if refused.any():
                ax.plot(k[refused], np.zeros(refused.sum()), "o", mfc="none",
                        color=colours[i % len(colours)], clip_on=False,
                        transform=ax.get_xaxis_transform())  # fmt: skip
    names = ("variance per (effective) sample", "efficiency 1/(variance × rays)",
             "efficiency 1/(variance × seconds)")  # fmt: skip
    for ax, name in zip(axes, names, strict=True):
        ax.set_yscale("log")
        ax.set_xlabel("path length k")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3, which="both")
        ax.set_xticks(sorted({r["k"] for r in rows}))
    axes[0].legend(fontsize=8)
    fig.suptitle(title or "Markov chain against independent estimators, per k")
    return plots.save(fig, stem)
