"""One configuration mechanism for every command.

Configs are frozen dataclasses whose defaults follow the thesis. Each field may carry bounds or a
set of choices in its metadata (see :func:`param`); they are checked when an instance is built, so a
config in hand is always valid. Configs load from JSON (``--config FILE.json``) and take dotted
overrides (``--set scene.block_mass=0.9``). Errors name the field and the allowed range.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A config field that does not exist, or holds a value of the wrong type or range."""


def any_given(obj, names) -> bool:
    """Whether any of the fields ``names`` of ``obj`` is not None (a variation or range is given)."""
    return any(getattr(obj, name) is not None for name in names)


def whole_ratio(longer: float, shorter: float) -> int | None:
    """``longer / shorter`` when it is a whole number >= 1 (to 1e-6, for float periods), else None."""
    ratio = longer / shorter
    n = round(ratio)
    return int(n) if n >= 1 and abs(ratio - n) <= 1e-6 else None


def param(
    default: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    choices: Iterable[Any] | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with validation metadata.

    Args:
      default: the default value (thesis default where the thesis has one).
      lo, hi: inclusive bounds (exclusive with ``lo_open`` / ``hi_open``); ``None`` = unbounded.
      choices: the allowed values, for string enums.
      doc: one line shown by ``pushjax config show --doc``.
    """
    meta = {
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "hi_open": hi_open,
        "choices": tuple(choices) if choices is not None else None,
        "doc": doc,
    }
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple or a nested config as a default, not a mutable container")
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(meta: Mapping[str, Any]) -> str:
    if meta.get("choices") is not None:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("lo_open") else "["
    right = ")" if meta.get("hi_open") else "]"
    return f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{right}"


def _kind_text(value: Any) -> str:
    """What a field without a numeric range takes, from its default."""
    if isinstance(value, bool):
        return "true or false"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, tuple):
        return "a list"
    return "a number" if isinstance(value, (int, float)) else "any"


def _check_scalar(path: str, value: Any, meta: Mapping[str, Any]) -> None:
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{path}={value!r} is not allowed; expected {_range_text(meta)}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    if not math.isfinite(value):
        raise ConfigError(f"{path}={value!r} must be finite; allowed range {_range_text(meta)}")
    lo, hi = meta.get("lo"), meta.get("hi")
    bad_lo = lo is not None and (value <= lo if meta.get("lo_open") else value < lo)
    bad_hi = hi is not None and (value >= hi if meta.get("hi_open") else value > hi)
    if bad_lo or bad_hi:
        raise ConfigError(f"{path}={value!r} is out of range; allowed {_range_text(meta)}")


def _type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(path: str, value: Any, hint: Any) -> Any:
    """Converts a JSON / command-line value to the field's declared type, or raises ConfigError."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None and len(args) < len(typing.get_args(hint)):
            return None
        errors = []
        for arg in args:
            try:
                return _coerce(path, value, arg)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{path}={value!r} has the wrong type; expected {hint}")
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path} must be a mapping of {hint.__name__} fields, got {value!r}")
        return from_dict(hint, value, _prefix=path)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}={value!r} must be a list")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{path}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{path} must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(f"{path}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{path}={value!r} must be true or false")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{path}={value!r} must be an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}={value!r} must be a number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}={value!r} must be a string")
        return value
    return value


class Validated:
    """Mixin for frozen config dataclasses: checks every field's type and range on construction.

    Subclasses may define ``_check(self)`` for cross-field rules; it raises :class:`ConfigError`.
    """

    def __post_init__(self) -> None:
        hints = _type_hints(type(self))
        name = type(self).__name__
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            path = f"{name}.{f.name}"
            coerced = _coerce(path, value, hints[f.name])
            if coerced is not value:
                object.__setattr__(self, f.name, coerced)
            if not dataclasses.is_dataclass(coerced):
                _check_scalar(f.name, coerced, f.metadata)
        check = getattr(self, "_check", None)
        if check is not None:
            check()


def from_dict(cls: type, data: Mapping[str, Any], _prefix: str = "") -> Any:
    """Builds config ``cls`` from a (possibly partial) nested mapping; unknown keys are errors."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    hints = _type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        path = f"{_prefix}.{key}" if _prefix else key
        if key not in names:
            raise _unknown_field(cls, path, key, names)
        kwargs[key] = _coerce(path, value, hints[key])
    try:
        return cls(**kwargs)
    except ConfigError as e:
        raise ConfigError(f"{_prefix + '.' if _prefix else ''}{e}") from None


def _unknown_field(cls: type, path: str, key: str, known) -> ConfigError:
    """The error for field ``key`` (at dotted ``path``) that ``cls`` lacks; a config class may map
    its former field names to their new places in a class attribute ``_moved``."""
    moved = getattr(cls, "_moved", {}).get(key)
    if moved is not None:
        return ConfigError(f"config field '{path}' has moved to '{path[: -len(key)]}{moved}'")
    return ConfigError(f"unknown config field '{path}'; known: {', '.join(sorted(known))}")


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain JSON-ready nested dicts (tuples become lists)."""

    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(cfg)


def _parse_value(text: str) -> Any:
    """Command-line value: JSON where it parses (numbers, true/false, lists), else the raw string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def override(cfg: Any, assignments: Iterable[str]) -> Any:
    """Applies ``field.sub=value`` overrides to a config and returns the new, validated config."""
    data = to_dict(cfg)
    for item in assignments:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like field.sub=value")
        dotted, raw = item.split("=", 1)
        keys = dotted.strip().split(".")
        node, cls = data, type(cfg)
        for depth, key in enumerate(keys):
            path = ".".join(keys[: depth + 1])
            fields = {f.name for f in dataclasses.fields(cls)}
            if key not in fields:
                raise _unknown_field(cls, path, key, fields)
            hint = _type_hints(cls)[key]
            if depth == len(keys) - 1:
                if dataclasses.is_dataclass(hint):
                    raise ConfigError(f"'{path}' is a section; set one of its fields, e.g. {path}.x=1")
                node[key] = _parse_value(raw)
            else:
                if not dataclasses.is_dataclass(hint):
                    raise ConfigError(f"'{path}' is a value, not a section")
                node, cls = node[key], hint
    return from_dict(type(cfg), data)


def load(cls: type, path: str | Path | None = None, overrides: Iterable[str] = (), base: Any = None) -> Any:
    """``base`` (default ``cls()``), updated by a JSON file (if given) and then by ``--set`` overrides.

    Every value the file or an override names is kept, whether or not it equals a default."""
    cfg = cls() if base is None else base
    if path is not None:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except IsADirectoryError:
            raise ConfigError(f"config file {path} is a directory, not a JSON file") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"config file {path} cannot be read: {e}") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"config file {path} is not valid JSON: {e}") from None
        if not isinstance(data, Mapping):
            raise ConfigError(f"config file {path} must hold a JSON object")
        cfg = from_dict(cls, data if base is None else _merged(to_dict(base), data))
    return override(cfg, overrides)


def differences(a, b, prefix: str = ""):
    """Yields ``"dotted.name (a on disk, b now)"`` for every leaf where nested mappings ``a`` (a
    stored record) and ``b`` (the current one) differ."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for k in sorted(set(a) | set(b)):
            yield from differences(a.get(k), b.get(k), f"{prefix}{k}.")
    elif a != b:
        yield f"{prefix[:-1]} ({a!r} on disk, {b!r} now)"


def _merged(into: dict, data: Mapping) -> dict:
    """``into`` with ``data``'s entries laid over it, nested mappings merged key by key."""
    out = dict(into)
    for key, value in data.items():
        out[key] = _merged(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), dict) else value
    return out


def describe(cls: type, prefix: str = "") -> list[tuple[str, Any, str, str]]:
    """(dotted name, default, allowed range, doc) for every leaf field of ``cls``."""
    rows = []
    default = cls()
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            rows += describe(type(value), name + ".")
        else:
            numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
            bounded = (
                f.metadata.get("choices") is not None
                or f.metadata.get("lo") is not None
                or f.metadata.get("hi") is not None
            )
            allowed = _range_text(f.metadata) if numeric or bounded else _kind_text(value)
            rows.append((name, value, allowed, f.metadata.get("doc", "")))
    return rows
