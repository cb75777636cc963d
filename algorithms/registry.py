"""The seven algorithms by name: one module each, each exposing `Config` and `ALGORITHM`.

Modules are imported on demand, so asking for one algorithm never imports the others.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Mapping
from types import ModuleType
from typing import Any

from didrive.algorithms.base import Algorithm, Spec
from didrive.algorithms.config import ConfigError, from_dict, with_overrides

ALGORITHM_NAMES: tuple[str, ...] = (
    "didrive",
    "iql",
    "cql",
    "optidice",
    "td3_bc",
    "qgpo",
    "diffusion_ql",
)
COMPILABLE: tuple[str, ...] = ("didrive", "iql", "cql", "optidice", "td3_bc")
"""The algorithms whose update has a compiled form (`ALGORITHM.compilable`), named here so
that messages and help texts can list them without importing every module."""


def algorithm_module(name: str) -> ModuleType:
    """The module of one algorithm; ValueError listing the names for anything else."""
    if name not in ALGORITHM_NAMES:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHM_NAMES)}")
    module = f"didrive.algorithms.{name}"
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        if error.name != module:
            raise
        missing = f"algorithm {name!r} is not part of this build ({module} missing)"
        raise ValueError(missing) from None


def declared_diagnostics(name: str) -> tuple[str, ...]:
    """The per-state diagnostics an algorithm's `diagnose` returns (`ALGORITHM.diagnostics`),
    which the evaluator averages into rows and summaries."""
    return tuple(algorithm_module(name).ALGORITHM.diagnostics)


def config_class(name: str) -> type:
    return algorithm_module(name).Config  # type: ignore[no-any-return]


def make_config(
    name: str,
    raw: Mapping[str, Any] | None = None,
    overrides: list[str] | Mapping[str, Any] | None = None,
) -> Any:
    """Defaults, then a nested mapping (a YAML file), then dotted overrides; validated. Old
    names of moved settings are read where they live now (`with_moved_keys`)."""
    config = from_dict(config_class(name), with_moved_keys(name, raw or {}))
    return with_overrides(config, moved_overrides(name, overrides)) if overrides else config


def with_moved_keys(name: str, raw: Mapping[str, Any]) -> dict[str, Any]:
    """A nested config mapping with the top-level keys the algorithm has moved into a section
    (its module's `MOVED_KEYS`, old name -> new dotted name) put there: a stored config
    written before the move still builds."""
    out = dict(raw)
    for old, new in getattr(algorithm_module(name), "MOVED_KEYS", {}).items():
        if old not in out:
            continue
        *sections, leaf = new.split(".")
        node = out
        for section in sections:
            node[section] = dict(node.get(section) or {})
            node = node[section]
        if leaf in node:
            raise ConfigError(f"{old} and {new} both given; {old} is the old name of {new}")
        node[leaf] = out.pop(old)
    return out


def moved_overrides(
    name: str, overrides: Iterable[str] | Mapping[str, Any]
) -> list[str] | dict[str, Any]:
    """Dotted overrides with the old names of moved settings (`with_moved_keys`) renamed."""
    moved: Mapping[str, str] = getattr(algorithm_module(name), "MOVED_KEYS", {})
    if isinstance(overrides, Mapping):
        return {moved.get(key, key): value for key, value in overrides.items()}
    renamed = []
    for pair in overrides:
        key, sep, value = pair.partition("=")
        renamed.append(f"{moved.get(key.strip(), key)}{sep}{value}")
    return renamed


def make_algorithm(
    name: str,
    spec: Spec,
    config: Any | None = None,
    seed: int = 0,
    precision: str = "float32",
    compile: bool = False,  # noqa: A002 (the setting's name everywhere: TrainConfig.compile)
    optimizer: str = "adam",
    weight_decay: float = 0.0,
) -> Algorithm:
    """Build an algorithm from its (resolved) config (the default config when None), training
    in `precision` ("float32", or "bfloat16" mixed precision: `AgentBase.autocast`) with
    `optimizer` (OPTIMIZERS; "adam" is what each reference uses) and `weight_decay`, each
    training step one compiled graph when `compile` (`AgentBase.set_compile`; COMPILABLE)."""
    module = algorithm_module(name)
    cls = module.ALGORITHM
    algorithm = cls(config if config is not None else module.Config(), spec, seed=seed)
    algorithm.set_precision(precision)
    if (optimizer, weight_decay) != ("adam", 0.0):
        algorithm.set_optimizer(optimizer, weight_decay)
    if compile:
        algorithm.set_compile(True)
    return algorithm  # type: ignore[no-any-return]
