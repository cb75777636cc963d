"""Dataclass configs: nested dicts in and out, dotted overrides, and clear errors at the boundary.

Every algorithm's `Config` is a (possibly nested) dataclass of plain fields. Sweeps and the CLI
set fields by dotted name (`rgse.enabled=false`, `alpha=0.5`); a YAML file is a nested mapping of
the same names. Unknown names and values of the wrong type are refused with a message naming the
field, never passed on to fail later inside torch.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

import yaml

C = TypeVar("C")


class ConfigError(ValueError):
    """A config value or key that does not fit the dataclass."""


def to_dict(config: Any) -> dict[str, Any]:
    """Nested plain dict of a dataclass config (tuples become lists, for JSON/YAML)."""
    out: dict[str, Any] = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value):
            out[field.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[field.name] = list(value)
        else:
            out[field.name] = value
    return out


def flatten(raw: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{'rgse': {'enabled': True}} -> {'rgse.enabled': True} (for MLflow params and sweeps)."""
    out: dict[str, Any] = {}
    for key, value in raw.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def from_dict(cls: type[C], raw: Mapping[str, Any], *, where: str = "") -> C:
    """Build `cls` from a nested mapping; missing keys keep their defaults, unknown keys fail."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {field.name: field for field in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where or cls.__name__}: unknown key(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(fields))}"
        )
    values = {
        name: _coerce(hints[name], value, f"{where}{name}") for name, value in raw.items()
    }
    try:
        return cls(**values)
    except (TypeError, ValueError) as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"{where or cls.__name__}: {error}") from None


def with_overrides(config: C, overrides: Iterable[str] | Mapping[str, Any]) -> C:
    """A copy of `config` with dotted `key=value` strings (or a {dotted: value} map) applied.

    String values are parsed as YAML scalars (`true`, `3e-4`, `[1, 2]`), so the command line and
    sweep files mean the same thing.
    """
    items = overrides.items() if isinstance(overrides, Mapping) else _parse_pairs(overrides)
    raw = to_dict(config)
    for dotted, value in items:
        _set_dotted(raw, dotted, value)
    return from_dict(type(config), raw)


def stage_updates(config: Any, steps: int) -> list[tuple[str, str, int]]:
    """(stage key, label, updates) of a run of `steps` updates, as the algorithm's config
    declares them (`Config.stage_updates`: DiDrive, QGPO); one stage ("", "updates", steps)
    where it declares none."""
    declared = getattr(config, "stage_updates", None)
    return list(declared(steps)) if declared is not None else [("", "updates", steps)]


def _parse_pairs(pairs: Iterable[str]) -> list[tuple[str, Any]]:
    out = []
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {pair!r}: expected key=value")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError:
            value = text
        out.append((key.strip(), value))
    return out


def _set_dotted(raw: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = raw
    for depth, part in enumerate(parents):
        child = node.get(part)
        if not isinstance(child, dict):
            where = ".".join(parents[: depth + 1])
            raise ConfigError(f"override {dotted!r}: {where!r} is not a config section")
        node = child
    if leaf not in node:
        section = ".".join(parents) or "config"
        raise ConfigError(
            f"override {dotted!r}: no field {leaf!r} in {section}; known: {', '.join(sorted(node))}"
        )
    if isinstance(node[leaf], dict) and not isinstance(value, Mapping):
        raise ConfigError(f"override {dotted!r}: {dotted!r} is a section, set one of its fields")
    node[leaf] = value


def _coerce(hint: Any, value: Any, name: str) -> Any:
    """Check (and where lossless, convert) one value against its type hint."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if dataclasses.is_dataclass(value):
            return value
        return from_dict(hint, value, where=f"{name}.")  # type: ignore[arg-type]
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(option, value, name)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is typing.Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{name}: expected one of {list(allowed)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        item = args[0] if args else Any
        return tuple(_coerce(item, element, name) for element in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    return value
