"""Plain-dataclass configs from JSON, with errors that name the field (standard library only).

The car side must not depend on pushjax (whose package may grow JAX imports), so hardware keeps this
small loader of its own: nested dataclasses, ``Optional`` fields, numbers, strings, booleans and
lists. Each config's ``check()`` (if any) validates ranges after loading.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hardware.udp import is_loopback


class ConfigError(ValueError):
    """A config field that is unknown, of the wrong type, or out of range."""


def require(cond: bool, path: str, message: str) -> None:
    """Raises :class:`ConfigError` naming ``path`` unless ``cond``."""
    if not cond:
        raise ConfigError(f"{path}: {message}")


def require_key_off_loopback(path: str, bind: str, authenticated: bool, allow_unauthenticated: bool) -> None:
    """Raises :class:`ConfigError` naming ``path`` when ``bind`` is not loopback and the link has no
    key (unless ``allow_unauthenticated``): anyone on the network could otherwise send the packets."""
    require(
        is_loopback(bind) or authenticated or allow_unauthenticated,
        path,
        f"'{bind}' is not loopback: set key_file or key_env (or allow_unauthenticated: true)",
    )


def in_range(path: str, value: float, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> None:
    """Checks a finite number lies in [lo, hi] (``(lo, hi]`` with ``lo_open``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    left = "(" if lo_open else "["
    require(
        ok,
        path,
        f"{value!r} is out of range; allowed {left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]",
    )


def _coerce(path: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None:
            require(type(None) in args, path, "must not be null")
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(path, value, inner[0])
    if dataclasses.is_dataclass(hint):
        require(isinstance(value, Mapping), path, f"expected an object, got {type(value).__name__}")
        return from_dict(hint, value, f"{path}.")
    if hint is bool:
        require(isinstance(value, bool), path, f"expected true/false, got {value!r}")
        return value
    if hint is int:
        require(isinstance(value, int) and not isinstance(value, bool), path, f"expected an integer, got {value!r}")
        return value
    if hint is float:
        require(
            isinstance(value, (int, float)) and not isinstance(value, bool), path, f"expected a number, got {value!r}"
        )
        return float(value)
    if hint is str:
        require(isinstance(value, str), path, f"expected a string, got {value!r}")
        return value
    if origin in (tuple, list):
        require(isinstance(value, (list, tuple)), path, f"expected a list, got {value!r}")
        args = typing.get_args(hint)
        if origin is tuple and args and args[-1] is not Ellipsis:
            require(len(value) == len(args), path, f"expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(f"{path}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        return tuple(_coerce(f"{path}[{i}]", v, item) for i, v in enumerate(value))
    if origin is dict or hint is dict:
        require(isinstance(value, Mapping), path, f"expected an object, got {value!r}")
        return dict(value)
    return value


def from_dict(cls, data: Mapping[str, Any], path: str = ""):
    """Builds dataclass ``cls`` from ``data``; unknown keys and bad values raise ConfigError."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        require(key in names, f"{path}{key}", f"unknown field; expected one of {', '.join(sorted(names))}")
    kwargs = {k: _coerce(f"{path}{k}", v, hints[k]) for k, v in data.items()}
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if callable(check):
        check(path)
    return obj


def load_json(cls, file: str | Path | None):
    """Loads ``cls`` from a JSON file (defaults when ``file`` is None)."""
    if file is None:
        return from_dict(cls, {})
    path = Path(file)
    if not path.is_file():
        raise ConfigError(f"--config: no such file '{file}'")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"--config '{file}': not valid JSON ({e})") from None
    require(isinstance(data, Mapping), "--config", "the file must hold a JSON object")
    return from_dict(cls, data)


def to_dict(obj) -> dict:
    """The config as plain JSON-ready data."""
    return dataclasses.asdict(obj)
