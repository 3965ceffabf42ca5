"""Studies: what a config's ``[plot] kind`` (or top-level ``kind``) names.

=====================  ==============================================================
study                  what it measures
=====================  ==============================================================
``mean-ci``            mean ± CI of each configuration against the exact L (default)
``none``               the table and result files only
``variance-vs-q``      roulette: variance, cost, efficiency against q (+ Bayesian fit)
``bias-vs-depth``      truncation bias against N, roulette beside it, MSE against rays
``per-term``           per-term sum (area formulation) against path tracing, per k
``shadow-roulette``    roulette on NEE shadow rays: rays saved against variance added
``qmc-convergence``    randomised QMC: error against N per sampler, fitted exponents
``ears``               every termination policy on images: equal-cost efficiency,
                       equal-time relMSE, training time, learned factors (EARS, ADRRS)
``mcmc-study``         Markov chains against independent estimators (own schema)
``calibration``        rejection rates and power of the bias test (calibrate)
=====================  ==============================================================

``STUDIES`` is the registry (fed by this package and the ``mcrender.studies`` entry
points); :func:`load` / :func:`loads` read a config and validate it whole, the
study's own ``[plot]`` keys included: that is what the command line calls.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from mcrender import config as config_lib
from mcrender.plugins import Registry
from mcrender.schema import Checker, ConfigError
from mcrender.studies import (
    calibration,
    ears,
    mcmc,
    mean_ci,
    per_term,
    qmc_convergence,
    shadow_roulette,
    truncation,
    variance_vs_q,
)
from mcrender.studies.base import Study

__all__ = ["STUDIES", "BUILTIN", "Study", "load", "loads", "build", "embedded_configs"]

BUILTIN = {
    s.name: s
    for s in (
        mean_ci.MeanCI,
        variance_vs_q.VarianceVsQ,
        truncation.BiasVsDepth,
        per_term.PerTerm,
        shadow_roulette.ShadowRouletteStudy,
        qmc_convergence.QMCConvergence,
        ears.EarsStudy,
        mean_ci.NoPlot,
        mcmc.MCMCStudy,
        calibration.Calibration,
    )
}

STUDIES = Registry("study", "mcrender.studies", lambda: Study, lambda: BUILTIN)


def loads(text: str, source: str = "<config>"):
    """Parse and validate a config from TOML text, its study's settings included.

    A top-level ``kind = NAME`` names a study with a schema of its own; otherwise
    the config is an experiment (:func:`mcrender.config.from_raw`) and
    ``[plot] kind`` names the study that analyses it.
    """
    raw = config_lib.parse_toml(text, source)
    c = Checker(source)
    if "kind" in raw:
        own = [name for name, s in STUDIES.items() if s.own_schema]
        name = c.string(raw["kind"], "kind", own)
        return STUDIES.get(name).parse(raw, source)
    cfg = config_lib.from_raw(raw, source)
    experiment = [name for name, s in STUDIES.items() if not s.own_schema]
    c.string(cfg.plot, "plot.kind", experiment)
    return STUDIES.get(cfg.plot).with_settings(cfg)


def embedded_configs() -> list[str]:
    """Names of the configs shipped inside the package."""
    folder = resources.files("mcrender") / "data" / "configs"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load(spec: str | Path | None = None):
    """A config from a TOML file, or the embedded config of that name (default:
    ``quickstart``); ConfigError names the file on any problem."""
    spec = "quickstart" if spec is None else str(spec)
    path = Path(spec)
    # the name first: a path too long for the file system makes exists() raise
    if path.suffix != ".toml" and spec in embedded_configs() and not path.exists():
        text = resources.files("mcrender") / "data" / "configs" / f"{spec}.toml"
        return loads(text.read_text(encoding="utf-8"), f"<embedded {spec}>")
    return loads(config_lib.read_text(path), str(path))


def build(cfg) -> Study:
    """The study of a config loaded by :func:`load`/:func:`loads`."""
    name = getattr(cfg, "kind", None) or cfg.plot
    try:
        study_cls = STUDIES.get(name)
    except KeyError as err:
        raise ConfigError(cfg.source, "plot.kind", str(err).strip("'\"")) from None
    return study_cls(getattr(cfg, "study", None))
