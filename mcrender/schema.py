"""Declared settings: one description of a plugin's fields, read by configs and the CLI.

A plugin (termination policy, estimator, study) declares its host-side settings as a
frozen dataclass whose fields carry a :class:`Domain` in their metadata::

    @dataclass(frozen=True)
    class RouletteConfig:
        q: float = setting(Number(0.0, 1.0, open_low=True, open_high=True),
                           "termination probability; survivors weigh 1/(1 - q)")
        start_depth: int = setting(Integer(0, MAX_DEPTH), "bounces before roulette",
                                   default=0)

and this module turns that one declaration into the parsing and validation of a
config table (:func:`parse`, errors name the file and the key), into ``argparse``
flags (:func:`add_arguments` / :func:`from_arguments`, errors name the flag) and into
checks of the library constructors (:func:`check`).  The validation is therefore
written once per field, whoever supplies the value.

Floor 1: imports nothing from mcrender but :mod:`mcrender.limits`.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, dataclass

from mcrender.limits import MAX_DEPTH  # the depth bound of every walk

__all__ = [
    "PluginSettings",
    "MAX_DEPTH",
    "ConfigError",
    "SettingError",
    "Checker",
    "Domain",
    "Integer",
    "Number",
    "Boolean",
    "Choice",
    "ListOf",
    "setting",
    "settings_fields",
    "parse",
    "check",
    "add_arguments",
    "from_arguments",
    "kind_of",
    "printable",
]


class ConfigError(ValueError):
    """A config problem; ``str()`` is one line naming the file and the key."""

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key, self.message = source, key, message
        where = f"{source}: {key}: " if key else f"{source}: "
        super().__init__(where + message)


class SettingError(ValueError):
    """A check across settings that failed, naming the setting to blame."""

    def __init__(self, setting: str, message: str):
        self.setting, self.message = setting, message
        super().__init__(f"{setting}: {message}")


def printable(text: str) -> str:
    """``text`` with control and other unprintable characters escaped, for the
    terminal (a config's description is data: it must not move the cursor)."""
    return "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in text)


def kind_of(value) -> str:
    """'an integer', 'a string', ...: the TOML kind of a parsed value, for messages."""
    return {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        list: "a list",
        dict: "a table",
    }.get(type(value), type(value).__name__)


class Checker:
    """Validation of parsed TOML values; the first problem raises a ConfigError."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise ConfigError(self.source, key, message)

    def table(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {kind_of(value)}")
        return value

    def keys(self, table: Mapping, allowed: Iterable[str], key: str) -> None:
        allowed = set(allowed)
        for k in table:
            if k not in allowed:
                prefix = f"{key}." if key else ""
                known = ", ".join(sorted(allowed))
                self.fail(f"{prefix}{k}", f"unknown key (known keys: {known})")

    def integer(self, value, key: str, minimum: int | None = None,
                maximum: int | None = None) -> int:  # fmt: skip
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer, got {kind_of(value)} {value!r}")
        if minimum is not None and value < minimum:
            self.fail(key, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            self.fail(key, f"must be at most {maximum:,}, got {value:,}")
        return value

    def number(self, value, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"must be a number, got {kind_of(value)} {value!r}")
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value!r}")
        return float(value)

    def boolean(self, value, key: str) -> bool:
        if not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {kind_of(value)} {value!r}")
        return value

    def string(self, value, key: str, choices=None) -> str:
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {kind_of(value)} {value!r}")
        if choices is not None and value not in choices:
            self.fail(
                key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}"
            )
        return value

    def vector(self, value, key: str) -> tuple[float, float, float]:
        if not isinstance(value, list) or len(value) != 3:
            self.fail(key, f"must be a list of 3 numbers, got {value!r}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(value))


# --- domains --------------------------------------------------------------------


class Domain(abc.ABC):
    """The set of values a setting accepts.  ``validate`` returns the value as the
    setting's Python type or raises ValueError with a message *without* the key (the
    caller adds the config key or the flag)."""

    #: a boolean setting becomes a --flag/--no-flag pair on the command line
    is_flag: bool = False

    @abc.abstractmethod
    def validate(self, value):
        """The value as the setting's type, or ValueError (without the key)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """The domain in words, for help texts ("a number (0, 1)")."""


@dataclass(frozen=True)
class Integer(Domain):
    minimum: int = 0
    maximum: int | None = None

    def validate(self, value) -> int:
        if isinstance(value, str):  # from the command line
            try:
                value = int(value.strip(), 10)
            except ValueError:
                raise ValueError(f"must be an integer, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"must be an integer, got {kind_of(value)} {value!r}")
        if value < self.minimum:
            raise ValueError(f"must be >= {self.minimum}, got {value}")
        if self.maximum is not None and value > self.maximum:
            raise ValueError(f"must be <= {self.maximum}, got {value}")
        return value

    def describe(self) -> str:
        if self.maximum is None:
            return f"an integer >= {self.minimum}"
        return f"an integer in [{self.minimum}, {self.maximum}]"


#: The largest float32: a setting beyond it became inf in the kernels, with numpy's
#: "overflow encountered in cast" warnings instead of an error naming the key.
FLOAT32_MAX = 3.4028234663852886e38


@dataclass(frozen=True)
class Number(Domain):
    """A finite number in an interval (each end open or closed, or unbounded)."""

    low: float = -math.inf
    high: float = math.inf
    open_low: bool = False
    open_high: bool = False

    def validate(self, value) -> float:
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise ValueError(f"must be a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"must be a number, got {kind_of(value)} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"must be finite, got {value!r}")
        if abs(value) > FLOAT32_MAX:  # the kernels' float32 would make it inf
            raise ValueError(
                f"must be at most {FLOAT32_MAX:.7g} in magnitude (float32), "
                f"got {value:g}"
            )
        too_low = value <= self.low if self.open_low else value < self.low
        too_high = value >= self.high if self.open_high else value > self.high
        if too_low or too_high:
            bounded = self.high != math.inf
            verb = "lie in" if bounded else "be"
            raise ValueError(f"must {verb} {self.describe_interval()}, got {value:g}")
        return value

    def describe_interval(self) -> str:
        if self.high == math.inf:
            return f"{'>' if self.open_low else '>='} {self.low:g}"
        left = "(" if self.open_low else "["
        right = ")" if self.open_high else "]"
        return f"{left}{self.low:g}, {self.high:g}{right}"

    def describe(self) -> str:
        return f"a number {self.describe_interval()}"


@dataclass(frozen=True)
class Boolean(Domain):
    is_flag = True

    def validate(self, value) -> bool:
        if not isinstance(value, bool):
            raise ValueError(f"must be true or false, got {kind_of(value)} {value!r}")
        return value

    def describe(self) -> str:
        return "true or false"


@dataclass(frozen=True)
class Choice(Domain):
    choices: tuple[str, ...] = ()

    def validate(self, value) -> str:
        if not isinstance(value, str):
            raise ValueError(f"must be a string, got {kind_of(value)} {value!r}")
        if value not in self.choices:
            known = ", ".join(map(repr, self.choices))
            raise ValueError(f"must be one of {known}, got {value!r}")
        return value

    def describe(self) -> str:
        return "one of " + ", ".join(self.choices)


@dataclass(frozen=True)
class ListOf(Domain):
    """A list of values of ``item`` (a tuple in Python); on the command line, the
    values separated by commas."""

    item: Domain = dataclasses.field(default_factory=lambda: Integer())
    min_items: int = 1
    max_items: int | None = None
    #: each value strictly greater than the one before it
    increasing: bool = False

    def validate(self, value) -> tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",")]
        if not isinstance(value, list | tuple):
            raise ValueError(f"must be a list, got {kind_of(value)} {value!r}")
        items = []
        for i, v in enumerate(value):
            try:
                items.append(self.item.validate(v))
            except ValueError as err:
                raise ValueError(f"item {i}: {err}") from None
        if len(items) < self.min_items:
            raise ValueError(
                f"must have at least {self.min_items} items, got {len(items)}"
            )
        if self.max_items is not None and len(items) > self.max_items:
            raise ValueError(
                f"must have at most {self.max_items} items, got {len(items)}"
            )
        if self.increasing:
            for i in range(1, len(items)):
                if not items[i] > items[i - 1]:
                    raise ValueError(
                        f"must be increasing, got {items[i - 1]!r} then {items[i]!r}"
                    )
        return tuple(items)

    def describe(self) -> str:
        order = "increasing " if self.increasing else ""
        each = self.item.describe()
        return f"a list of {self.min_items} or more {order}items, each {each}"


# --- settings dataclasses -----------------------------------------------------------


def setting(domain: Domain, help: str, default=MISSING, flag: str | None = None):
    """A dataclass field with its domain and help text (``default`` optional: a
    setting without one is required in configs and on the command line)."""
    meta = {"domain": domain, "help": help, "flag": flag}
    return dataclasses.field(default=default, metadata=meta)


def settings_fields(cls) -> list[dataclasses.Field]:
    """The declared settings of a settings dataclass, in declaration order."""
    return [f for f in dataclasses.fields(cls) if "domain" in f.metadata]


def is_required(f: dataclasses.Field) -> bool:
    """A setting without a default (configs and the command line must give it)."""
    return f.default is MISSING and f.default_factory is MISSING


def check(cls, **values):
    """An instance of settings class ``cls`` from keyword values, each validated by
    its domain (ValueError names the field): the library constructors' check."""
    kwargs = {}
    for f in settings_fields(cls):
        if f.name in values:
            try:
                kwargs[f.name] = f.metadata["domain"].validate(values.pop(f.name))
            except ValueError as err:
                raise ValueError(f"{f.name}: {err}") from None
        elif is_required(f):
            raise ValueError(f"{f.name}: missing ({f.metadata['help']})")
    if values:
        raise ValueError(f"unknown setting(s): {', '.join(sorted(values))}")
    return cls(**kwargs)


def parse(cls, table: Mapping, checker: Checker, key: str, prefix: str = "", **extra):
    """An instance of ``cls`` from the config keys ``prefix + field`` of ``table``.

    Keys of the table that are not settings of ``cls`` are left to the caller (who
    knows which keys other plugins own).  Errors name ``key.prefix+field``.
    ``extra`` are further constructor arguments (fields that are not settings).
    """
    kwargs = dict(extra)
    for f in settings_fields(cls):
        name = prefix + f.name
        where = f"{key}.{name}" if key else name
        if name in table:
            try:
                kwargs[f.name] = f.metadata["domain"].validate(table[name])
            except ValueError as err:
                checker.fail(where, str(err))
        elif is_required(f):
            checker.fail(where, f"missing ({f.metadata['help']})")
    try:
        return cls(**kwargs)
    except SettingError as err:  # a check across fields (__post_init__)
        checker.fail(f"{key}.{prefix}{err.setting}" if key else err.setting,
                     err.message)  # fmt: skip
    except ValueError as err:
        checker.fail(key, str(err))


def config_keys(cls, prefix: str = "") -> set[str]:
    """The config keys that settings class ``cls`` owns."""
    return {prefix + f.name for f in settings_fields(cls)}


def to_table(settings, prefix: str = "") -> dict:
    """The config keys of a settings instance (the inverse of :func:`parse`)."""
    fields = settings_fields(settings)
    return {prefix + f.name: getattr(settings, f.name) for f in fields}


# --- command line -------------------------------------------------------------------


def _flag(f: dataclasses.Field, prefix: str) -> str:
    return f.metadata.get("flag") or "--" + (prefix + f.name).replace("_", "-")


def add_arguments(
    parser, cls, prefix: str = "", defaults: Mapping | None = None,
    seen: set[str] | None = None,
):  # fmt: skip
    """One ``argparse`` flag per setting of ``cls`` (values checked later, by
    :func:`from_arguments`, so that the message names the flag and the domain).

    ``defaults`` overrides the dataclass defaults shown and used on the command line;
    a destination already in ``seen`` (a setting another plugin declared too) is not
    added again, and each added one is put in it.
    """
    defaults = dict(defaults or {})
    seen = set() if seen is None else seen
    for f in settings_fields(cls):
        if (prefix + f.name) in seen:
            continue
        seen.add(prefix + f.name)
        domain = f.metadata["domain"]
        default = defaults.get(f.name, None if is_required(f) else f.default)
        shown = "" if default is None else f" (default: {default})"
        text = f"{f.metadata['help']}; {domain.describe()}{shown}"
        dest = (prefix + f.name).replace("-", "_")
        if domain.is_flag:
            import argparse

            parser.add_argument(
                _flag(f, prefix), dest=dest, action=argparse.BooleanOptionalAction,
                default=None, help=text,
            )  # fmt: skip
        else:
            parser.add_argument(
                _flag(f, prefix), dest=dest, default=None, help=text,
                metavar=f.name.upper(),
            )  # fmt: skip


def from_arguments(cls, args, prefix: str = "", defaults: Mapping | None = None):
    """The settings of ``cls`` from parsed flags; ValueError names the flag."""
    defaults = dict(defaults or {})
    kwargs = {}
    for f in settings_fields(cls):
        value = getattr(args, (prefix + f.name).replace("-", "_"), None)
        if value is None:
            if f.name in defaults:
                kwargs[f.name] = defaults[f.name]
                continue
            if is_required(f):
                raise ValueError(f"{_flag(f, prefix)}: missing ({f.metadata['help']})")
            continue
        try:
            kwargs[f.name] = f.metadata["domain"].validate(value)
        except ValueError as err:
            raise ValueError(f"{_flag(f, prefix)}: {err}") from None
    try:
        return cls(**kwargs)
    except SettingError as err:
        flag = "--" + (prefix + err.setting).replace("_", "-")
        raise ValueError(f"{flag}: {err.message}") from None


def argument_names(cls, prefix: str = "") -> set[str]:
    """The ``argparse`` destinations of settings class ``cls``."""
    return {(prefix + f.name).replace("-", "_") for f in settings_fields(cls)}


class PluginSettings:
    """The config and command-line hooks of a plugin's settings dataclass (a
    termination policy, a sampler): its keys, one flag per setting, and parsing
    from flags, all from the :func:`setting` declarations."""

    @classmethod
    def keys(cls, prefix: str = "") -> set[str]:
        """The config keys these settings own (in an ``[[estimators]]`` entry)."""
        return config_keys(cls, prefix)

    @classmethod
    def add_arguments(cls, parser, seen: set[str], defaults=None) -> None:
        add_arguments(parser, cls, defaults=defaults, seen=seen)

    @classmethod
    def from_arguments(cls, args, defaults=None):
        """The settings from parsed flags; of ``defaults`` only this class's own
        settings are used."""
        names = {f.name for f in settings_fields(cls)}
        own = {k: v for k, v in (defaults or {}).items() if k in names}
        return from_arguments(cls, args, defaults=own)

    @classmethod
    def argument_names(cls) -> set[str]:
        return argument_names(cls)
