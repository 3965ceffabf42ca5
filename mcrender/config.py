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
    estimator = "path"           # a registered estimator (mcrender.plugins.ESTIMATORS)
    direction_sampling = "cosine"   # ... and the keys that estimator declares
    nee = false
    termination = "roulette"     # a registered policy (mcrender.plugins.TERMINATION)
    q = [0.1, 0.3, 0.5]          # ... and the keys that policy declares

    [plot]
    kind = "mean-ci"             # a registered study (mcrender.studies.STUDIES)
    fit = false                  # ... and the keys that study declares

The keys of an ``[[estimators]]`` entry are declared by the plugins it names: this
module knows none of them (``mcrender.schema`` parses and validates each from its
declaration).  A key that another estimator or policy owns is an error naming it.
The ``[plot]`` table is kept as data here and validated by its study
(:func:`mcrender.studies.loads`, which is what the command line calls).
"""

from __future__ import annotations

import datetime
import itertools
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from mcrender import limits, schema
from mcrender.estimators.base import EstimatorConfig
from mcrender.plugins import ESTIMATORS, SAMPLERS, TERMINATION
from mcrender.sampling.samplers import IndependentConfig, SamplerConfig
from mcrender.scenes import analytic, mesh
from mcrender.schema import Checker, ConfigError
from mcrender.termination import PolicyConfig

__all__ = [
    "ConfigError",
    "SceneConfig",
    "QueryConfig",
    "EstimatorEntry",
    "ExperimentConfig",
    "load",
    "loads",
    "from_raw",
    "to_toml",
]

#: Largest config file read (a config is a page of TOML; this refuses a device or a
#: huge file before reading it into memory).
MAX_CONFIG_BYTES = 1 << 22
SCENE_TYPES = ("furnace", "cap", "mesh")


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
        return mesh.load(self.path)

    def build(self):
        """The scene pytree (raises SceneError for values outside their domain)."""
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
class EstimatorEntry:
    """One estimator configuration of a config: an estimator's settings, a
    termination policy's settings and a sampler's (all plugins, typed records)."""

    estimator: EstimatorConfig
    policy: PolicyConfig
    sampler: SamplerConfig = field(default_factory=IndependentConfig)

    def build(self):
        """(estimator walk, traced params) for this configuration."""
        return self.estimator.build(self.policy.build())

    def build_for(self, scene, rays, seed: int, record_depth: int = 8):
        """:meth:`build` for a run on ``scene`` with query ``rays`` (a Ray, or the
        image's Camera): a learned policy trains on them first
        (:meth:`~mcrender.termination.PolicyConfig.trained`)."""
        policy = self.policy.trained(self.estimator, scene, rays, seed, record_depth)
        return self.estimator.build(policy)

    @property
    def label(self) -> str:
        return " ".join(
            filter(None, [self.estimator.label, self.policy.label, self.sampler.label])
        )

    @property
    def variant(self) -> str:
        """The configuration without its swept number (q or N): a plot series."""
        return " ".join(
            filter(
                None, [self.estimator.variant, self.policy.variant, self.sampler.label]
            )
        )

    def columns(self) -> dict:
        """The result columns that describe this configuration (declared by the
        estimator, the policy and the sampler)."""
        return {
            "termination": self.policy.name,
            **self.estimator.columns(),
            **self.policy.columns(),
            **self.sampler.columns(),
        }

    def to_table(self) -> dict:
        """The ``[[estimators]]`` entry of this one configuration."""
        return {
            "estimator": self.estimator.name,
            **self.estimator.to_table(),
            "termination": self.policy.name,
            **schema.to_table(self.policy),
            "sampler": self.sampler.name,
            **schema.to_table(self.sampler),
        }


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
    #: the study that analyses and plots the rows (``[plot] kind``)
    plot: str = "mean-ci"
    #: the other keys of ``[plot]``, validated by the study (mcrender.studies.loads)
    plot_table: dict = field(default_factory=dict, compare=False)
    #: the study's settings, once validated (None: not yet)
    study: Any = field(default=None, compare=False)
    source: str = "<config>"
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    def with_overrides(self, samples: int | None = None, seed: int | None = None):
        raw = dict(self.raw)
        if samples is not None:
            raw["samples"] = samples
        if seed is not None:
            raw["seed"] = seed
        out = replace(
            self,
            samples=self.samples if samples is None else samples,
            seed=self.seed if seed is None else seed,
            raw=raw,
        )
        check_sample_counts(out)
        return out


def check_sample_counts(cfg: ExperimentConfig) -> None:
    """Each configuration's sample count (``samples``, or a scene's ``spp``) must
    split into its sampler's replicates (ConfigError names the key)."""
    for scene in cfg.scenes:
        image = scene.is_mesh and scene.pixel is None
        count = (scene.spp or cfg.samples) if image else cfg.samples
        key = "scene.spp" if image and scene.spp else "samples"
        for entry in cfg.estimators:
            problem = entry.sampler.check_samples(count)
            if problem is not None:
                raise ConfigError(cfg.source, key, f"{problem} (in {entry.label!r})")


# --- validation helpers -------------------------------------------------------


def _axis(value) -> list:
    """A grid axis: lists expand, scalars are one-point axes."""
    return list(value) if isinstance(value, list) else [value]


# --- scenes -------------------------------------------------------------------

_SCENE_KEYS = {"type", "radius", "albedo", "emission", "area_fraction", "center"}
_MESH_KEYS = {"type", "path", "width", "height", "pixel", "spp"}


def _scenes(c: Checker, raw) -> tuple[SceneConfig, ...]:
    """``[scene]`` (one table) or ``[[scene]]`` (several); albedo lists sweep."""
    if isinstance(raw, list):
        if not raw:
            c.fail("scene", "must not be an empty list")
        out: list[SceneConfig] = []
        for i, table in enumerate(raw):
            out += _scene_table(c, table, f"scene[{i}]")
        return tuple(out)
    return tuple(_scene_table(c, raw, "scene"))


def _scene_table(c: Checker, raw, key: str) -> list[SceneConfig]:
    table = c.table(raw, key)
    if "type" not in table:
        c.fail(f"{key}.type", f"missing (one of {', '.join(SCENE_TYPES)})")
    kind = c.string(table["type"], f"{key}.type", SCENE_TYPES)
    if kind == "mesh":
        return [mesh_table(c, table, key)]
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


def mesh_table(c: Checker, table: dict, key: str) -> SceneConfig:
    c.keys(table, _MESH_KEYS, key)
    if "path" not in table:
        c.fail(f"{key}.path", "missing (a built-in scene name or a scene file/folder)")
    spec = c.string(table["path"], f"{key}.path")
    if spec not in mesh.builtin_scenes():
        # a relative path is relative to the config file, not to the working directory
        base = Path(c.source).parent if not c.source.startswith("<") else Path.cwd()
        candidate = Path(spec) if Path(spec).is_absolute() else base / spec
        try:
            found = candidate.exists()
        except OSError as err:  # a name too long for the file system, ...
            c.fail(f"{key}.path", f"{spec!r} cannot be read ({err.strerror})")
        if not found:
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


def _colour(c: Checker, value, key: str, sweep: bool) -> list[tuple[float, ...]]:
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

_ENTRY_KEYS = ("estimator", "termination", "sampler")


def _plugin_keys(registry) -> dict[str, set[str]]:
    return {name: plugin.keys() for name, plugin in registry.items()}


def _estimators(c: Checker, raw) -> tuple[EstimatorEntry, ...]:
    if not isinstance(raw, list) or not raw:
        c.fail("estimators", "must be a non-empty list of [[estimators]] tables")
    estimator_keys = _plugin_keys(ESTIMATORS)
    policy_keys = _plugin_keys(TERMINATION)
    sampler_keys = _plugin_keys(SAMPLERS)
    known = set(_ENTRY_KEYS).union(
        *estimator_keys.values(), *policy_keys.values(), *sampler_keys.values()
    )
    out: list[EstimatorEntry] = []
    for i, entry in enumerate(raw):
        key = f"estimators[{i}]"
        entry = c.table(entry, key)
        # the plugins first: an unknown key may be a setting of an unknown plugin
        name = c.string(
            entry.get("estimator", "path"), f"{key}.estimator", ESTIMATORS.names()
        )
        for policy in _axis(entry.get("termination", "roulette")):
            c.string(policy, f"{key}.termination", TERMINATION.names())
        for sampler in _axis(entry.get("sampler", "independent")):
            c.string(sampler, f"{key}.sampler", SAMPLERS.names())
        c.keys(entry, known, key)
        axes = {k: _axis(v) for k, v in entry.items() if k != "estimator"}
        for k, values in axes.items():
            if not values:
                c.fail(f"{key}.{k}", "an empty list gives no configuration")
        names = list(axes)
        for combo in itertools.product(*(axes[k] for k in names)):
            values = dict(zip(names, combo, strict=True))
            out.append(
                _entry(c, key, name, values, estimator_keys, policy_keys, sampler_keys)
            )
    return tuple(out)


def _entry(c: Checker, key, name, values, estimator_keys, policy_keys, sampler_keys):
    """One configuration: the estimator's keys to it, the policy's to the policy,
    the sampler's to the sampler."""
    policy_name = c.string(
        values.get("termination", "roulette"), f"{key}.termination", TERMINATION.names()
    )
    sampler_name = c.string(
        values.get("sampler", "independent"), f"{key}.sampler", SAMPLERS.names()
    )
    own, policy_own = estimator_keys[name], policy_keys[policy_name]
    sampler_own = sampler_keys[sampler_name]
    for k in values:
        if k in _ENTRY_KEYS or k in own or k in policy_own or k in sampler_own:
            continue
        for kind, chosen, keys in (
            ("termination", policy_name, policy_keys),
            ("sampler", sampler_name, sampler_keys),
        ):
            if any(k in ks for ks in keys.values()):
                theirs = ", ".join(sorted(keys[chosen])) or "none"
                c.fail(
                    f"{key}.{k}",
                    f"does not apply to {kind} = {chosen!r} (its keys: {theirs})",
                )
        c.fail(f"{key}.{k}", f"does not apply to estimator = {name!r}")
    estimator = ESTIMATORS.get(name).parse(
        {k: v for k, v in values.items() if k in own}, c, key
    )
    policy = _policy(c, key, TERMINATION.get(policy_name), values, policy_own)
    sampler = _policy(c, key, SAMPLERS.get(sampler_name), values, sampler_own)
    return EstimatorEntry(estimator, policy, sampler)


def _policy(c: Checker, key, cls, values, own):
    return schema.parse(cls, {k: v for k, v in values.items() if k in own}, c, key)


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


def parse_toml(text: str, source: str) -> dict:
    """The TOML table of a config (ConfigError on invalid TOML)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(source, "", f"invalid TOML: {err}") from None
    except RecursionError:  # tomllib recurses into nested arrays and tables
        raise ConfigError(source, "", "invalid TOML: nested too deeply") from None


def read_text(path: str | Path) -> str:
    """A config file's text (ConfigError names the file if it cannot be read)."""
    path = Path(path)
    try:
        if path.exists() and not path.is_file():
            raise ConfigError(str(path), "", "not a regular file")
        if path.exists() and path.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(str(path), "", f"larger than {MAX_CONFIG_BYTES} bytes")
        # a byte-order mark (Windows editors write one) is not part of the TOML
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(str(path), "", "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(str(path), "", f"cannot read: {err}") from None


def loads(text: str, source: str = "<config>") -> ExperimentConfig:
    """Parse and validate an experiment config from TOML text (the ``[plot]``
    table's study keys are left to :func:`mcrender.studies.loads`)."""
    return from_raw(parse_toml(text, source), source)


def from_raw(raw: dict, source: str = "<config>") -> ExperimentConfig:
    """Validate a parsed experiment config."""
    c = Checker(source)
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
    plot, plot_table = "mean-ci", {}
    if "plot" in raw:
        plot_table = dict(c.table(raw["plot"], "plot"))
        plot = c.string(plot_table.pop("kind", "mean-ci"), "plot.kind")
    scenes = _scenes(c, raw["scene"])
    for s in scenes:
        if s.is_mesh:
            continue
        o = [query.origin[i] - s.center[i] for i in range(3)]
        # products, not ``**``: a radius of 1e308 squares to inf (refused below, as
        # not representable in float32), where ``**`` raised OverflowError
        if math.fsum(x * x for x in o) >= s.radius * s.radius:
            c.fail("query.origin", "must lie strictly inside the sphere")
    cfg = ExperimentConfig(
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
        plot_table=plot_table,
        source=source,
        raw=raw,
    )
    check_sample_counts(cfg)
    return cfg


def experiment_name(c: Checker, raw: dict) -> str:
    """The experiment's name: a plain name, since it becomes the folder
    ``runs/<name>`` (a path or ``..`` would put the output, and replace a folder,
    elsewhere).  Without a ``name`` key, the config file's name made plain."""
    if "name" not in raw:
        return default_name(c.source)
    name = c.string(raw["name"], "name")  # a ConfigError of its own
    try:
        return limits.check_name(name)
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
    """Read and validate an experiment config file (ConfigError names the file)."""
    return loads(read_text(path), str(path))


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
