"""One loader for every configuration file: a parsed TOML/JSON mapping → a frozen dataclass.

Host configs, the control settings, the rig's endpoints file, the robot description and the
phantom files are all frozen dataclasses; :func:`load_dataclass` builds any of them (nested
dataclasses from nested tables) and checks, in this one place, what every file needs checked:

* unknown keys (a typo must not silently fall back to a default),
* missing keys (a field without a default),
* types, from the field annotations: ``bool``, ``int``, ``float`` (finite; an integer is
  accepted), ``str``, enums (by value), ``X | None``, ``tuple[X, ...]``, fixed tuples,
  ``dict[str, X]`` and nested dataclasses,
* ranges and choices, declared in the field's type: ``x_mm: Positive = 1.0``,
  ``port: Annotated[int, Range(gt=0, le=65535)]``, ``mode: Annotated[str, OneOf("fast", "paper")]``,
* relative paths (``field(metadata=path_field())``), resolved against the file's folder.

Every failure is one :class:`~shared_schema.errors.ConfigError` line that names the file and
the dotted key (``control-host.toml: can.bitrate must be an integer, got '1M'``). Checks that
tie several fields together stay in the dataclass's ``__post_init__``; a dataclass that must
also be valid when built in code (not from a file) calls :func:`check_fields` there.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import numbers
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, TypeVar

from shared_schema.errors import ConfigError

T = TypeVar("T")

PATH = "path"
EXTRA = "extra"


@dataclasses.dataclass(frozen=True)
class Range:
    """Bounds of a number: ``gt``/``ge`` below, ``lt``/``le`` above (``None``: unbounded)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def check(self, value: Any, label: str) -> None:
        """ConfigError ``<label> must be > 0, got -1`` unless ``value`` satisfies every bound."""
        if not ((self.gt is None or value > self.gt) and (self.ge is None or value >= self.ge)
                and (self.lt is None or value < self.lt) and (self.le is None or value <= self.le)):
            raise ConfigError(f"{label} must be {self}, got {value!r}")

    def __str__(self) -> str:
        parts = [f"{op} {bound:g}" for op, bound in ((">", self.gt), (">=", self.ge), ("<", self.lt),
                                                      ("<=", self.le)) if bound is not None]
        return " and ".join(parts)


@dataclasses.dataclass(frozen=True)
class OneOf:
    """The value must be one of ``choices``."""

    choices: tuple[Any, ...]

    def __init__(self, *choices: Any) -> None:
        object.__setattr__(self, "choices", tuple(choices))

    def check(self, value: Any, label: str) -> None:
        """ConfigError ``<label> must be one of …`` unless ``value`` is one of the choices."""
        if value not in self.choices:
            raise ConfigError(f"{label} must be one of {', '.join(repr(c) for c in self.choices)}, got {value!r}")


Positive = Annotated[float, Range(gt=0)]
"""A number > 0 (a length, speed, time or gain with its unit in the field's name)."""
NonNegative = Annotated[float, Range(ge=0)]
"""A number >= 0."""
PositiveInt = Annotated[int, Range(gt=0)]
"""An integer > 0."""
NonNegativeInt = Annotated[int, Range(ge=0)]
"""An integer >= 0."""
Port = Annotated[int, Range(gt=0, le=65535)]
"""A TCP or UDP port number."""


def path_field() -> dict[str, Any]:
    """Field metadata: a file path; a relative one is resolved against the config file's folder."""
    return {PATH: True}


def extra_field() -> dict[str, Any]:
    """Field metadata for a ``dict[str, Any]`` field that collects the keys no other field names."""
    return {EXTRA: True}


# ---------------------------------------------------------------------- reading files

def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a TOML file; ConfigError ``cannot read <what> …`` / ``… not valid TOML …``."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc.strerror}") from exc
    return parse_toml(text, f"{what} {path}")


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """Parse TOML text read from ``where``; ConfigError ``<where> is not valid TOML: …``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where} is not valid TOML: {exc}") from exc


def read_json_object(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a JSON file holding one object; ConfigError naming the file otherwise."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc.strerror}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{what} {path} is not JSON: {exc.msg} at line {exc.lineno}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{what} {path}: expected a JSON object, got {type(data).__name__}")
    return data


# ---------------------------------------------------------------------- the loader

_HINTS: dict[type[Any], dict[str, Any]] = {}


def _hints(cls: type[Any]) -> dict[str, Any]:
    """The resolved field annotations of ``cls``, constraints included (cached: resolving them is slow)."""
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls, include_extras=True)
    return hints


def _fields(cls: type[Any]) -> dict[str, dataclasses.Field[Any]]:
    return {f.name: f for f in dataclasses.fields(cls) if f.init}


def _required(f: dataclasses.Field[Any]) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def load_dataclass(cls: type[T], data: Any, where: str, *, prefix: str = "", base_dir: Path | None = None,
                   unknown_noun: str = "key(s)", **given: Any) -> T:
    """Build ``cls`` from the parsed mapping ``data`` of the file ``where``.

    ``prefix`` is the dotted path of ``data`` in the file (``"control."``); ``base_dir`` resolves
    relative :func:`path_field` values; ``given`` are fields the caller supplies (not read from
    the file: a key of that name in the file is unknown). Raises one-line ConfigErrors.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'the file'} must be a table, got {data!r}")
    fields = {n: f for n, f in _fields(cls).items() if n not in given}
    extra = next((n for n, f in fields.items() if f.metadata.get(EXTRA)), None)
    file_fields = {n: f for n, f in fields.items() if n != extra}
    unknown = [k for k in data if k not in file_fields]
    if unknown and extra is None:
        raise ConfigError(f"{where}: unknown {unknown_noun} {', '.join(prefix + str(k) for k in unknown)}")
    missing = [n for n, f in file_fields.items() if _required(f) and n not in data]
    if missing:
        raise ConfigError(f"{where}: missing {', '.join(prefix + n for n in missing)}")
    hints = _hints(cls)
    kwargs: dict[str, Any] = dict(given)
    for name, f in file_fields.items():
        if name in data:
            kwargs[name] = _value(f, hints[name], data[name], where, prefix + name, base_dir)
    if extra is not None:
        kwargs[extra] = {k: data[k] for k in unknown}
    try:
        return cls(**kwargs)
    except ConfigError as exc:  # a check across fields in __post_init__: add the file
        raise ConfigError(f"{where}: {exc}") from None


def check_value(cls: type[Any], name: str, value: Any, where: str, key: str | None = None) -> Any:
    """One field of ``cls`` read from a file: converted, type- and range-checked (``key``: its file name)."""
    return _value(_fields(cls)[name], _hints(cls)[name], value, where, key or name, None)


def check_fields(obj: Any, label: str) -> None:
    """For ``__post_init__``: every number finite and every range and choice of ``obj``'s fields met.

    Types are not re-checked here (code passes numpy scalars, paths, …); the loader checks them.
    """
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if value is None:
            continue
        bare, constraints = _unwrap(hints[f.name])
        if bare is float and (isinstance(value, bool) or not isinstance(value, numbers.Real)
                              or not math.isfinite(value)):
            raise ConfigError(f"{label}: {f.name} must be a finite number, got {value!r}")
        for constraint in constraints:
            constraint.check(value, f"{label}: {f.name}")


def _unwrap(hint: Any) -> tuple[Any, tuple[Range | OneOf, ...]]:
    """The bare type of ``X``, ``X | None``, ``Annotated[X, …]`` or ``Annotated[X, …] | None`` and its constraints."""
    if _is_union(hint):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            hint = args[0]
    if typing.get_origin(hint) is Annotated:
        extras = tuple(x for x in hint.__metadata__ if isinstance(x, Range | OneOf))
        return typing.get_args(hint)[0], extras
    return hint, ()


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType)


def _value(f: dataclasses.Field[Any], hint: Any, raw: Any, where: str, key: str, base_dir: Path | None) -> Any:
    value = _coerce(hint, raw, where, key, base_dir)
    if f.metadata.get(PATH) and base_dir is not None and value and not Path(value).is_absolute():
        value = str(base_dir / value)
    return value


def _coerce(hint: Any, raw: Any, where: str, key: str, base_dir: Path | None) -> Any:
    """``raw`` as ``hint`` says, or a ConfigError naming ``key``."""
    if hint is Any:
        return raw
    if _is_union(hint):
        args = typing.get_args(hint)
        others = [a for a in args if a is not type(None)]
        if len(others) != 1:
            raise TypeError(f"config loader: no rule for the union {hint!r} of {key}")  # a programming error
        if raw is None and type(None) in args:
            return None
        return _coerce(others[0], raw, where, key, base_dir)
    if typing.get_origin(hint) is Annotated:
        bare, constraints = _unwrap(hint)
        value = _coerce(bare, raw, where, key, base_dir)
        for constraint in constraints:
            constraint.check(value, f"{where}: {key}")
        return value
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(raw, hint):
            return raw
        return load_dataclass(hint, raw, where, prefix=f"{key}.", base_dir=base_dir)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(raw)
        except ValueError:
            choices = ", ".join(str(m.value) for m in hint)
            raise ConfigError(f"{where}: {key} must be one of {choices}, got {raw!r}") from None
    if hint is bool:
        if not isinstance(raw, bool):
            raise ConfigError(f"{where}: {key} must be true or false, got {raw!r}")
        return raw
    if hint is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ConfigError(f"{where}: {key} must be an integer, got {raw!r}")
        return raw
    if hint is float:
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            raise ConfigError(f"{where}: {key} must be a number, got {raw!r}")
        if not math.isfinite(raw):
            raise ConfigError(f"{where}: {key} must be a finite number, got {raw!r}")
        return float(raw)
    if hint is str:
        if not isinstance(raw, str):
            raise ConfigError(f"{where}: {key} must be a string, got {raw!r}")
        return raw
    if origin is tuple:
        if not isinstance(raw, list | tuple):
            raise ConfigError(f"{where}: {key} must be a list, got {raw!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where, f"{key}[{i}]", base_dir) for i, v in enumerate(raw))
        if len(raw) != len(args):
            raise ConfigError(f"{where}: {key} must have {len(args)} elements, got {len(raw)}")
        pairs = enumerate(zip(args, raw, strict=True))
        return tuple(_coerce(a, v, where, f"{key}[{i}]", base_dir) for i, (a, v) in pairs)
    if origin in (dict, Mapping):
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{where}: {key} must be a table, got {raw!r}")
        return {_coerce(args[0], k, where, key, base_dir): _coerce(args[1], v, where, f"{key}.{k}", base_dir)
                for k, v in raw.items()}
    raise TypeError(f"config loader: no rule for the type {hint!r} of {key}")  # a programming error
