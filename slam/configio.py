"""Config dataclasses <-> plain nested dictionaries, shared by `slam.config` and the sections it nests
(`slam.priors.config.DepthPriorConfig`), which therefore never import `slam.config` itself.

`from_dict` accepts partial dictionaries (missing keys keep their defaults) and rejects unknown keys and
values of the wrong type with a `ConfigError` naming the key path (``mapping.iterations``).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Literal, TypeVar

from treegen.errors import TreegenError


class ConfigError(TreegenError):
    """A configuration value or key that cannot be used; the message names its key path."""


Config = TypeVar("Config")


def to_dict(config: Any) -> dict[str, Any]:
    """Nested plain dictionary (YAML/JSON-safe) of a config dataclass."""
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return to_dict(value)
    if isinstance(value, tuple):
        return list(value)
    return value


def from_dict(cls: type[Config], data: dict[str, Any], path: str = "") -> Config:
    """Build `cls` from a (partial) nested dictionary; unknown keys and wrong types raise ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"config{' key ' + repr(path) if path else ''} must be a mapping, got {_kind(data)}"
        )
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields), key=str)
    if unknown:
        key = _join(path, str(unknown[0]))
        raise ConfigError(
            f"unknown config key {key!r} (known keys{' of ' + path if path else ''}: {', '.join(fields)})"
        )
    values = {name: _convert(hints[name], data[name], _join(path, name)) for name in data}
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{path + ': ' if path else ''}{exc}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config {path or 'root'}: {exc}") from None


def _convert(hint: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, path)
    if origin is Literal:
        if value not in typing.get_args(hint):
            choices = ", ".join(repr(c) for c in typing.get_args(hint))
            raise ConfigError(f"config key {path!r} must be one of {choices}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, path)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key {path!r} must be true or false, got {_kind(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {path!r} must be an integer, got {_kind(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"config key {path!r} must be a finite number, got {_kind(value)}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {path!r} must be a string, got {_kind(value)}")
        return value
    raise ConfigError(f"config key {path!r} has an unsupported type {hint!r}")  # a bug in a config class


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _kind(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"
