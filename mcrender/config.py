"""Experiment configs: TOML files mapped onto frozen dataclasses, strictly validated.

A config is *data*: it is parsed with :mod:`tomllib`, never evaluated.  Every key is
checked (unknown keys, wrong types, values outside their domain, missing fields), and
the first problem is raised as a :class:`ConfigError` naming the file and the key, e.g.
``configs/q.toml: estimators[2].q: must lie in (0, 1), got 1.5``.

Layout of a config::

    name = "quickstart"          # optional, defaults to the file name
    description = "..."          # optional
    seed = 1                     # stream seed (uint32)
    samples = 100000             # samples per configuration
    record_depth = 8             # rows of per-depth statistics (last: all deeper)
    alpha = 1e-4                 # level of the bias tests (Sidak-split over the rows)

    [scene]
    type = "furnace"             # "furnace" | "cap"
    radius = 1.0
    albedo = 0.8                 # a number, [[r, g, b]], or a list (a sweep)
    emission = 1.0
    area_fraction = 0.25         # cap only

    [query]                      # the ray whose radiance is estimated
    origin = [0.0, 0.0, 0.0]
    direction = [0.0, 0.0, 1.0]

    [[estimators]]               # one or more; a list value in an entry is a grid axis
    estimator = "path"
    direction_sampling = "cosine"   # "cosine" | "uniform"
    nee = false
    mis = "none"                 # "none" | "balance" | "power" (needs nee)
    scoring = "collision"        # "collision" | "terminal"
    termination = "roulette"     # "fixed" | "roulette" | "throughput"
    q = [0.1, 0.3, 0.5]          # roulette
    start_depth = 0              # roulette / throughput: deterministic bounces first
    depth = 4                    # fixed: N
    max_survival = 0.95          # throughput

    [plot]
    kind = "mean-ci"             # "mean-ci", "variance-vs-q", "bias-vs-depth", "none"
    fit = false                  # variance-vs-q: Bayesian fit of V(q), C(q) and q*
    fit_cost_tolerance = 0.0     # fit: relative model error of the cost model
"""

from __future__ import annotations

import datetime
import itertools
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

from mcrender import limits

__all__ = [
    "ConfigError",
    "SceneConfig",
    "QueryConfig",
    "EstimatorConfig",
    "ExperimentConfig",
    "load",
    "loads",
    "to_toml",
]

#: Largest config file read (a config is a page of TOML; this refuses a device or a
#: huge file before reading it into memory).
MAX_CONFIG_BYTES = 1 << 22
SCENE_TYPES = ("furnace", "cap", "mesh")
TERMINATIONS = ("fixed", "roulette", "throughput")
PLOT_KINDS = (
    "mean-ci",
    "variance-vs-q",
    "bias-vs-depth",
    "per-term",
    "shadow-roulette",
    "none",
)


class ConfigError(ValueError):
    """A config problem; ``str()`` is one line naming the file and the key."""

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key, self.message = source, key, message
        where = f"{source}: {key}: " if key else f"{source}: "
        super().__init__(where + message)


@dataclass(frozen=True)
class SceneConfig:
    type: str
    radius: float = 1.0
    albedo: tuple[float, ...] = (0.8,)
    emission: tuple[float, ...] = (1.0,)
    area_fraction: float = 1.0
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    path: str = ""  # mesh: built-in scene name, file or folder
    width: int | None = None  # mesh: image resolution (default: the scene camera's)
    height: int | None = None
    pixel: tuple[int, int] | None = None  # mesh: one pixel (row, col) as the query
    spp: int | None = None  # mesh image: samples per pixel (default: ``samples``)

    @property
    def is_mesh(self) -> bool:
        return self.type == "mesh"

    def load(self):
        """A mesh scene as loaded (scene, camera, ...); SceneError names the file."""
        from mcrender.scenes import mesh

        return mesh.load(self.path)

    def build(self):
        """The scene pytree (raises SceneError for values outside their domain)."""
        from mcrender.scenes import analytic

        if self.is_mesh:
            return self.load().scene
        albedo = self.albedo[0] if len(self.albedo) == 1 else self.albedo
        emission = self.emission[0] if len(self.emission) == 1 else self.emission
        return analytic.cap_sphere(
            self.radius, albedo, emission, self.area_fraction, self.center
        )

    @property
    def label(self) -> str:
        if self.is_mesh:
            name = Path(self.path).name or self.path
            return name + ("" if self.pixel is None else f" pixel{list(self.pixel)}")
        albedo = "/".join(f"{a:g}" for a in self.albedo)
        if self.type == "cap":
            return f"cap(rho={albedo}, a={self.area_fraction:g})"
        return f"furnace(rho={albedo})"


@dataclass(frozen=True)
class QueryConfig:
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class EstimatorConfig:
    estimator: str = "path"
    direction_sampling: str = "cosine"
    nee: bool = False
    mis: str = "none"
    scoring: str = "collision"
    termination: str = "roulette"
    q: float | None = None
    start_depth: int = 0
    depth: int | None = None
    max_survival: float = 0.95
    light_selection: str = "power"

    shadow_roulette: bool = False  # path + NEE: roulette on the shadow ray
    shadow_threshold: float | None = None  # luminance at which P(trace) = 1
    shadow_floor: float = 0.1  # smallest P(trace) of a light sample with c > 0

    emitter_weight: float = 0.0  # area: P(vertex j < k drawn on a light)
    last_emitter_weight: float = 1.0  # area: P(last vertex drawn on a light)

    def options(self):
        from mcrender.estimators import area, path

        if self.estimator == "area":
            return area.AreaOptions(light_selection=self.light_selection)
        return path.PathOptions(
            direction_sampling=self.direction_sampling,
            nee=self.nee,
            scoring=self.scoring,
            mis=self.mis,
            light_selection=self.light_selection,
            shadow_roulette=self.shadow_roulette,
        )

    def shadow(self):
        """The traced shadow-ray roulette parameters (inactive unless enabled)."""
        from mcrender import termination as t

        if not self.shadow_roulette:
            return t.NO_SHADOW_ROULETTE
        return t.shadow_roulette(self.shadow_threshold, self.shadow_floor)

    def build(self):
        """(estimator, traced params) for this configuration."""
        from mcrender.estimators import area, path, registry

        options = self.options()
        estimator = registry.build(self.estimator, **vars(options))
        if self.estimator == "area":
            params = area.AreaParams.make(
                self.policy(), self.emitter_weight, self.last_emitter_weight
            )
        else:
            params = path.PathParams(self.policy(), self.shadow())
        return estimator, params

    def policy(self):
        from mcrender import termination as t

        if self.termination == "fixed":
            return t.FixedDepth(self.depth)
        if self.termination == "roulette":
            return t.RussianRoulette(self.q, self.start_depth)
        return t.ThroughputRoulette(self.start_depth, self.max_survival)

    @property
    def depth_column(self) -> int:
        """N for fixed depth, the start depth N0 for roulette."""
        return self.depth if self.termination == "fixed" else self.start_depth

    @property
    def label(self) -> str:
        opts = self.options().label
        if self.estimator == "area":
            opts += f"(w={self.emitter_weight:g},w_last={self.last_emitter_weight:g})"
        if self.shadow_roulette:
            opts += f"(t={self.shadow_threshold:g},floor={self.shadow_floor:g})"
        if self.termination == "fixed":
            return f"{opts} N={self.depth}"
        if self.termination == "roulette":
            start = f" N0={self.start_depth}" if self.start_depth else ""
            return f"{opts} q={self.q:g}{start}"
        return f"{opts} throughput-rr N0={self.start_depth} pmax={self.max_survival:g}"


@dataclass(frozen=True)
class ExperimentConfig:
    name: str
    scenes: tuple[SceneConfig, ...]
    estimators: tuple[EstimatorConfig, ...]
    description: str = ""
    seed: int = 0
    samples: int = 100_000
    record_depth: int = 8
    alpha: float = 1e-4
    query: QueryConfig = field(default_factory=QueryConfig)
    plot: str = "mean-ci"
    #: variance-vs-q: fit the roulette model to the measured points (mcrender.mcmc.fit)
    fit: bool = False
    fit_cost_tolerance: float = 0.0
    source: str = "<config>"
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    def with_overrides(self, samples: int | None = None, seed: int | None = None):
        raw = dict(self.raw)
        if samples is not None:
            raw["samples"] = samples
        if seed is not None:
            raw["seed"] = seed
        return replace(
            self,
            samples=self.samples if samples is None else samples,
            seed=self.seed if seed is None else seed,
            raw=raw,
        )


# --- validation helpers -------------------------------------------------------


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise ConfigError(self.source, key, message)

    def table(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {_kind(value)}")
        return value

    def keys(self, table: dict, allowed, key: str) -> None:
        for k in table:
            if k not in allowed:
                prefix = f"{key}." if key else ""
                known = ", ".join(sorted(allowed))
                self.fail(f"{prefix}{k}", f"unknown key (known keys: {known})")

    def integer(self, value, key: str, minimum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer, got {_kind(value)} {value!r}")
        if minimum is not None and value < minimum:
            self.fail(key, f"must be >= {minimum}, got {value}")
        return value

    def number(self, value, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"must be a number, got {_kind(value)} {value!r}")
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value!r}")
        return float(value)

    def boolean(self, value, key: str) -> bool:
        if not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {_kind(value)} {value!r}")
        return value

    def string(self, value, key: str, choices=None) -> str:
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {_kind(value)} {value!r}")
        if choices is not None and value not in choices:
            self.fail(
                key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}"
            )
        return value

    def vector(self, value, key: str) -> tuple[float, float, float]:
        if not isinstance(value, list) or len(value) != 3:
            self.fail(key, f"must be a list of 3 numbers, got {value!r}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(value))


def _kind(value) -> str:
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a table",
    }.get(type(value), type(value).__name__)


def _axis(value) -> list:
    """A grid axis: lists expand, scalars are one-point axes."""
    return list(value) if isinstance(value, list) else [value]


# --- scenes -------------------------------------------------------------------

_SCENE_KEYS = {"type", "radius", "albedo", "emission", "area_fraction", "center"}
_MESH_KEYS = {"type", "path", "width", "height", "pixel", "spp"}


def _scenes(c: _Checker, raw) -> tuple[SceneConfig, ...]:
    """``[scene]`` (one table) or ``[[scene]]`` (several); albedo lists sweep."""
    if isinstance(raw, list):
        if not raw:
            c.fail("scene", "must not be an empty list")
        out: list[SceneConfig] = []
        for i, table in enumerate(raw):
            out += _scene_table(c, table, f"scene[{i}]")
        return tuple(out)
    return tuple(_scene_table(c, raw, "scene"))


def _scene_table(c: _Checker, raw, key: str) -> list[SceneConfig]:
    table = c.table(raw, key)
    if "type" not in table:
        c.fail(f"{key}.type", f"missing (one of {', '.join(SCENE_TYPES)})")
    kind = c.string(table["type"], f"{key}.type", SCENE_TYPES)
    if kind == "mesh":
        return [_mesh_table(c, table, key)]
    c.keys(table, _SCENE_KEYS, key)
    radius = c.number(table.get("radius", 1.0), f"{key}.radius")
    if radius <= 0:
        c.fail(f"{key}.radius", f"must be > 0, got {radius:g}")
    if kind == "furnace":
        if "area_fraction" in table:
            c.fail(f"{key}.area_fraction", "only a 'cap' scene has an emitting cap")
        fraction = 1.0
    else:
        fraction = c.number(table.get("area_fraction", 0.25), f"{key}.area_fraction")
        if not 0.0 < fraction <= 1.0:
            c.fail(f"{key}.area_fraction", f"must lie in (0, 1], got {fraction:g}")
    center = c.vector(table.get("center", [0.0, 0.0, 0.0]), f"{key}.center")
    emission = _colour(c, table.get("emission", 1.0), f"{key}.emission", sweep=False)
    for e in emission[0]:
        if e < 0:
            c.fail(f"{key}.emission", f"must be >= 0, got {e:g}")
    scenes = []
    for albedo in _colour(c, table.get("albedo", 0.8), f"{key}.albedo", sweep=True):
        for a in albedo:
            if not 0.0 <= a < 1.0:
                c.fail(f"{key}.albedo", f"must lie in [0, 1), got {a:g}")
        scenes.append(SceneConfig(kind, radius, albedo, emission[0], fraction, center))
    return scenes


def _mesh_table(c: _Checker, table: dict, key: str) -> SceneConfig:
    from mcrender.scenes import mesh

    c.keys(table, _MESH_KEYS, key)
    if "path" not in table:
        c.fail(f"{key}.path", "missing (a built-in scene name or a scene file/folder)")
    spec = c.string(table["path"], f"{key}.path")
    if spec not in mesh.builtin_scenes():
        # a relative path is relative to the config file, not to the working directory
        base = Path(c.source).parent if not c.source.startswith("<") else Path.cwd()
        candidate = Path(spec) if Path(spec).is_absolute() else base / spec
        if not candidate.exists():
            known = ", ".join(mesh.builtin_scenes())
            c.fail(
                f"{key}.path",
                f"no such file or built-in scene {spec!r} (built-in: {known})",
            )
        spec = str(candidate)
    size = {}
    for k in ("width", "height", "spp"):
        if k in table:
            size[k] = c.integer(table[k], f"{key}.{k}", 1)
    pixel = None
    if "pixel" in table:
        value = table["pixel"]
        if not isinstance(value, list) or len(value) != 2:
            c.fail(f"{key}.pixel", f"must be [row, column], got {value!r}")
        pixel = tuple(c.integer(v, f"{key}.pixel", 0) for v in value)
    return SceneConfig(type="mesh", path=spec, pixel=pixel, **size)


def _colour(c: _Checker, value, key: str, sweep: bool) -> list[tuple[float, ...]]:
    """A number, an RGB triple written [[r, g, b]], or (sweep) a list of numbers."""
    if isinstance(value, list):
        if not value:
            c.fail(key, "must not be empty")
        if all(isinstance(v, list) for v in value):
            out = []
            for i, v in enumerate(value):
                if len(v) != 3:
                    c.fail(f"{key}[{i}]", f"an RGB value has 3 numbers, got {v!r}")
                out.append(tuple(c.number(x, f"{key}[{i}]") for x in v))
            if not sweep and len(out) != 1:
                c.fail(key, "takes one value here (no sweep)")
            return out
        numbers = [c.number(v, f"{key}[{i}]") for i, v in enumerate(value)]
        if not sweep:
            if len(numbers) != 3:
                c.fail(key, f"must be a number or 3 numbers (RGB), got {value!r}")
            return [tuple(numbers)]
        return [(v,) for v in numbers]
    return [(c.number(value, key),)]


# --- estimators ---------------------------------------------------------------

_ESTIMATOR_KEYS = {
    "light_selection",
    "emitter_weight",
    "last_emitter_weight",
    "estimator",
    "direction_sampling",
    "nee",
    "mis",
    "scoring",
    "termination",
    "q",
    "start_depth",
    "depth",
    "max_survival",
    "shadow_roulette",
    "shadow_threshold",
    "shadow_floor",
}
_GRID_KEYS = _ESTIMATOR_KEYS - {"estimator"}


def _estimators(c: _Checker, raw) -> tuple[EstimatorConfig, ...]:
    from mcrender.estimators import path, registry

    if not isinstance(raw, list) or not raw:
        c.fail("estimators", "must be a non-empty list of [[estimators]] tables")
    out: list[EstimatorConfig] = []
    for i, entry in enumerate(raw):
        key = f"estimators[{i}]"
        entry = c.table(entry, key)
        c.keys(entry, _ESTIMATOR_KEYS, key)
        name = c.string(
            entry.get("estimator", "path"), f"{key}.estimator", registry.names()
        )
        axes = {k: _axis(v) for k, v in entry.items() if k in _GRID_KEYS}
        for k, values in axes.items():
            if not values:
                c.fail(f"{key}.{k}", "an empty list gives no configuration")
        names = list(axes)
        for combo in itertools.product(*(axes[k] for k in names)):
            values = dict(zip(names, combo, strict=True))
            out.append(_estimator(c, key, name, values, path))
    return tuple(out)


def _estimator(c: _Checker, key: str, name: str, v: dict, path) -> EstimatorConfig:
    g = f"{key}."
    termination = c.string(
        v.get("termination", "roulette"), g + "termination", TERMINATIONS
    )
    cfg = EstimatorConfig(
        estimator=name,
        direction_sampling=c.string(
            v.get("direction_sampling", "cosine"),
            g + "direction_sampling",
            path.DIRECTION_SAMPLING,
        ),
        nee=c.boolean(v.get("nee", False), g + "nee"),
        mis=c.string(v.get("mis", "none"), g + "mis", path.MIS),
        scoring=c.string(v.get("scoring", "collision"), g + "scoring", path.SCORING),
        light_selection=c.string(
            v.get("light_selection", "power"),
            g + "light_selection",
            ("power", "uniform", "area"),
        ),
        termination=termination,
        start_depth=c.integer(v.get("start_depth", 0), g + "start_depth", 0),
        max_survival=c.number(v.get("max_survival", 0.95), g + "max_survival"),
    )
    if name == "area":
        for k in ("direction_sampling", "nee", "mis", "scoring"):
            if k in v:
                c.fail(g + k, "does not apply to the area (per-term) estimator")
        for k in ("emitter_weight", "last_emitter_weight"):
            if k in v:
                w = c.number(v[k], g + k)
                if not 0.0 <= w <= 1.0:
                    c.fail(g + k, f"must lie in [0, 1], got {w:g}")
                cfg = replace(cfg, **{k: w})
    else:
        for k in ("emitter_weight", "last_emitter_weight"):
            if k in v:
                c.fail(g + k, "applies to estimator = 'area' only")
        cfg = _shadow(c, g, v, cfg)
    if cfg.mis != "none" and not cfg.nee:
        c.fail(g + "mis", "needs nee = true (MIS weights NEE against BSDF sampling)")
    if termination == "fixed":
        for k in ("q", "start_depth", "max_survival"):
            if k in v:
                c.fail(g + k, "does not apply to termination = 'fixed' (use depth)")
        if "depth" not in v:
            c.fail(g + "depth", "missing (fixed-depth truncation needs N)")
        cfg = replace(cfg, depth=c.integer(v["depth"], g + "depth", 0))
    elif termination == "roulette":
        for k in ("depth", "max_survival"):
            if k in v:
                c.fail(g + k, "does not apply to termination = 'roulette'")
        if "q" not in v:
            c.fail(g + "q", "missing (roulette needs its termination probability)")
        q = c.number(v["q"], g + "q")
        if not 0.0 < q < 1.0:
            c.fail(g + "q", f"must lie in (0, 1), got {q:g}")
        cfg = replace(cfg, q=q)
    else:
        for k in ("depth", "q"):
            if k in v:
                c.fail(g + k, "does not apply to termination = 'throughput'")
        if not 0.0 < cfg.max_survival < 1.0:
            c.fail(g + "max_survival", f"must lie in (0, 1), got {cfg.max_survival:g}")
    return cfg


def _shadow(c: _Checker, g: str, v: dict, cfg: EstimatorConfig) -> EstimatorConfig:
    """Shadow-ray roulette keys of a path estimator (needs nee = true)."""
    on = c.boolean(v.get("shadow_roulette", False), g + "shadow_roulette")
    if not on:
        for k in ("shadow_threshold", "shadow_floor"):
            if k in v:
                c.fail(g + k, "needs shadow_roulette = true")
        return cfg
    if not cfg.nee:
        c.fail(g + "shadow_roulette", "needs nee = true (it acts on the shadow ray)")
    if "shadow_threshold" not in v:
        c.fail(g + "shadow_threshold", "missing (shadow roulette needs a threshold)")
    threshold = c.number(v["shadow_threshold"], g + "shadow_threshold")
    if not threshold >= 0.0:
        c.fail(g + "shadow_threshold", f"must be >= 0, got {threshold:g}")
    floor = c.number(v.get("shadow_floor", 0.1), g + "shadow_floor")
    if not 0.0 < floor <= 1.0:
        c.fail(
            g + "shadow_floor",
            f"must lie in (0, 1] (a zero floor never tests some lights), got {floor:g}",
        )
    return replace(
        cfg, shadow_roulette=True, shadow_threshold=threshold, shadow_floor=floor
    )


# --- whole config -------------------------------------------------------------

_TOP_KEYS = {
    "name",
    "description",
    "seed",
    "samples",
    "record_depth",
    "alpha",
    "scene",
    "query",
    "estimators",
    "plot",
}


def loads(text: str, source: str = "<config>") -> ExperimentConfig:
    """Parse and validate a config from TOML text."""
    c = _Checker(source)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(source, "", f"invalid TOML: {err}") from None
    except RecursionError:  # tomllib recurses into nested arrays and tables
        raise ConfigError(source, "", "invalid TOML: nested too deeply") from None
    if raw.get("kind") == "mcmc-study":  # its own schema: mcrender.mcmc.study
        from mcrender.mcmc import study

        return study.parse(raw, source)
    c.keys(raw, _TOP_KEYS, "")
    if "scene" not in raw:
        c.fail("scene", "missing ([scene] table with a type)")
    if "estimators" not in raw:
        c.fail("estimators", "missing (at least one [[estimators]] table)")
    name = experiment_name(c, raw)
    seed = c.integer(raw.get("seed", 0), "seed", 0)
    if seed >= 2**32:
        c.fail("seed", f"must be < 2**32, got {seed}")
    samples = c.integer(raw.get("samples", 100_000), "samples", 1)
    if samples > limits.MAX_SAMPLES:
        c.fail("samples", f"must be <= 2**53 (exact in float64), got {samples}")
    record_depth = c.integer(raw.get("record_depth", 8), "record_depth", 1)
    if record_depth > 64:
        c.fail("record_depth", f"must be <= 64, got {record_depth}")
    alpha = c.number(raw.get("alpha", 1e-4), "alpha")
    if not 0.0 < alpha < 1.0:
        c.fail("alpha", f"must lie in (0, 1), got {alpha:g}")
    query = QueryConfig()
    if "query" in raw:
        table = c.table(raw["query"], "query")
        c.keys(table, {"origin", "direction"}, "query")
        direction = c.vector(
            table.get("direction", list(query.direction)), "query.direction"
        )
        if math.fsum(x * x for x in direction) <= 0.0:
            c.fail("query.direction", "must not be the zero vector")
        query = QueryConfig(
            origin=c.vector(table.get("origin", list(query.origin)), "query.origin"),
            direction=direction,
        )
    plot = "mean-ci"
    fit, fit_tolerance = False, 0.0
    if "plot" in raw:
        table = c.table(raw["plot"], "plot")
        c.keys(table, {"kind", "fit", "fit_cost_tolerance"}, "plot")
        plot = c.string(table.get("kind", "mean-ci"), "plot.kind", PLOT_KINDS)
        fit = c.boolean(table.get("fit", False), "plot.fit")
        if fit and plot != "variance-vs-q":
            c.fail("plot.fit", f"applies to kind = 'variance-vs-q', not {plot!r}")
        if "fit_cost_tolerance" in table:
            if not fit:
                c.fail("plot.fit_cost_tolerance", "needs fit = true")
            fit_tolerance = c.number(
                table["fit_cost_tolerance"], "plot.fit_cost_tolerance"
            )
            if not 0.0 <= fit_tolerance < 1.0:
                c.fail(
                    "plot.fit_cost_tolerance",
                    f"must lie in [0, 1), got {fit_tolerance:g}",
                )
    scenes = _scenes(c, raw["scene"])
    for s in scenes:
        if s.is_mesh:
            continue
        o = [query.origin[i] - s.center[i] for i in range(3)]
        if math.fsum(x * x for x in o) >= s.radius**2:
            c.fail("query.origin", "must lie strictly inside the sphere")
    return ExperimentConfig(
        name=name,
        description=c.string(raw.get("description", ""), "description"),
        seed=seed,
        samples=samples,
        record_depth=record_depth,
        alpha=alpha,
        scenes=scenes,
        estimators=_estimators(c, raw["estimators"]),
        query=query,
        plot=plot,
        fit=fit,
        fit_cost_tolerance=fit_tolerance,
        source=source,
        raw=raw,
    )


def experiment_name(c: _Checker, raw: dict) -> str:
    """The experiment's name: a plain name, since it becomes the folder
    ``runs/<name>`` (a path or ``..`` would put the output, and replace a folder,
    elsewhere).  Without a ``name`` key, the config file's name made plain."""
    if "name" not in raw:
        return default_name(c.source)
    try:
        return limits.check_name(c.string(raw["name"], "name"))
    except ValueError as err:
        c.fail("name", str(err).removeprefix("name "))


def default_name(source: str) -> str:
    """A plain name from a config's file name: characters outside letters, digits and
    ``-_.`` become ``_``, leading and trailing ``._-`` go, at most
    :data:`mcrender.limits.MAX_NAME_LENGTH` characters; ``config`` if nothing is
    left (e.g. for ``<config>`` text)."""
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(source).stem)
    stem = stem.strip("._-")[: limits.MAX_NAME_LENGTH]
    return stem if limits.is_plain_name(stem) else "config"


def load(path: str | Path) -> ExperimentConfig:
    """Read and validate a config file (ConfigError names the file on any problem)."""
    path = Path(path)
    try:
        if path.exists() and not path.is_file():
            raise ConfigError(str(path), "", "not a regular file")
        if path.exists() and path.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(str(path), "", f"larger than {MAX_CONFIG_BYTES} bytes")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "", "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(str(path), "", f"cannot read: {err}") from None
    return loads(text, str(path))


def to_toml(raw: dict) -> str:
    """Write a parsed config back as TOML that parses to the same table.

    ``tomllib.loads(to_toml(raw)) == raw`` for any table of TOML values (strings with
    any character, including control characters and quotes, are escaped; keys that
    are not bare are quoted; nested tables and arrays of tables get headers), so the
    ``config.toml`` of an output folder reruns the run it records.
    """
    lines: list[str] = []
    _toml_table(lines, (), raw)
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_table(lines: list[str], path: tuple[str, ...], table: dict) -> None:
    """Append ``table`` (at dotted ``path``): its plain values, then its sub-tables
    and arrays of tables under their own headers."""
    nested = []
    for k, v in table.items():
        if not isinstance(k, str):
            raise TypeError(f"TOML keys are strings, got {k!r}")
        if isinstance(v, dict) or _is_table_array(v):
            nested.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in nested:
        header = ".".join(_toml_key(p) for p in (*path, k))
        for entry in [v] if isinstance(v, dict) else v:
            lines += ["", f"[[{header}]]" if isinstance(v, list) else f"[{header}]"]
            _toml_table(lines, (*path, k), entry)


def _is_table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n",
                 "\f": "\\f", "\r": "\\r"}  # fmt: skip


def _toml_string(text: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped."""
    out = []
    for ch in text:
        if ch in _TOML_ESCAPES:
            out.append(_TOML_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_value(v) -> str:
    """One TOML value (inline tables for dicts inside arrays)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)  # inf, -inf, nan and exponents are TOML floats too
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        items = (f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items())
        return "{" + ", ".join(items) + "}"
    if isinstance(v, datetime.date | datetime.time):
        return v.isoformat()
    raise TypeError(f"cannot write {type(v).__name__} as TOML")
