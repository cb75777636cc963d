"""Checkpoints: one torch file with the weights, the resolved config, the spec and a version.

Loaded with `torch.load(weights_only=True)` (no pickled code). Every way a file can be wrong
(missing, truncated, not ours, another format version, another algorithm, another observation
layout, weights that do not fit) is a `CheckpointError` naming the file and the problem.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from didrive.algorithms.base import Algorithm, Spec
from didrive.algorithms.config import ConfigError, to_dict, with_overrides
from didrive.algorithms.registry import (
    ALGORITHM_NAMES,
    algorithm_module,
    make_algorithm,
    make_config,
    moved_overrides,
)

FORMAT = "didrive-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with the file named in the message."""

    def __init__(self, path: Path | str, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the rebuilt algorithm plus what was stored beside its weights."""

    algorithm: Algorithm
    name: str
    step: int
    meta: dict[str, Any]
    """Free-form run facts (training config, seed, git revision, reward scale, dataset)."""


def save_checkpoint(
    path: Path | str, algorithm: Algorithm, step: int, meta: Mapping[str, Any] | None = None,
    trainer: Mapping[str, Any] | None = None,
) -> Path:
    """Write atomically (temporary file, then rename): a crash never leaves half a checkpoint.
    `trainer`: what a resumed training needs beyond the weights (its generators, the
    algorithm's training-only state); kept out of the final checkpoint that acting reads."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "algorithm": algorithm.name,
        "config": to_dict(algorithm.config),
        "spec": algorithm.spec.to_dict(),
        "step": int(step),
        "meta": dict(meta or {}),
        "state": algorithm.state_dict(),
    }
    if trainer is not None:
        payload["trainer"] = dict(trainer)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: Path | str) -> dict[str, Any]:
    """The raw payload, checked for format and version (weights not yet loaded)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, OSError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CheckpointError(
            path, f"not a readable checkpoint (truncated or corrupt?): {first}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(path, "not a DiDrive checkpoint")
    if payload.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            path, f"checkpoint format version {payload.get('version')}, this code reads "
            f"{FORMAT_VERSION}"
        )
    for key in ("algorithm", "config", "spec", "state", "step"):
        if key not in payload:
            raise CheckpointError(path, f"checkpoint lacks {key!r}")
    if payload["algorithm"] not in ALGORITHM_NAMES:
        raise CheckpointError(path, f"unknown algorithm {payload['algorithm']!r}")
    return payload


def with_legacy_defaults(name: str, raw: Mapping[str, Any]) -> dict[str, Any]:
    """A stored config with the algorithm's `LEGACY_DEFAULTS` filled in where it lacks them:
    settings added later whose new default would change what an old checkpoint does."""
    legacy = getattr(algorithm_module(name), "LEGACY_DEFAULTS", {})
    return {**legacy, **raw}


def load_checkpoint(
    path: Path | str,
    *,
    expect_algorithm: str | None = None,
    expect_layout: Mapping[str, tuple[int, int]] | None = None,
    overrides: Sequence[str] = (),
) -> Checkpoint:
    """Rebuild the algorithm from a checkpoint, refusing one that does not fit what is expected.

    `overrides` (dotted key=value) change the stored config before the weights are loaded: for
    settings that leave the weights' shapes alone, such as the sampler, its steps, the guidance
    scale or the number of candidates. A bad key or value raises ConfigError naming it; one
    that changes a shape is refused with a CheckpointError that says so.
    """
    payload = read_checkpoint(path)
    name = payload["algorithm"]
    if expect_algorithm is not None and name != expect_algorithm:
        raise CheckpointError(path, f"checkpoint of {name!r}, expected {expect_algorithm!r}")
    try:
        spec = Spec.from_dict(payload["spec"])
        config = make_config(name, with_legacy_defaults(name, payload["config"]))
    except (ConfigError, KeyError, TypeError, ValueError) as error:
        raise CheckpointError(
            path, f"stored config or spec does not fit this code: {error}"
        ) from None
    if overrides:
        config = with_overrides(config, moved_overrides(name, list(overrides)))
    if expect_layout is not None:
        wanted = {key: tuple(span) for key, span in expect_layout.items()}
        if dict(spec.layout) != wanted:
            raise CheckpointError(
                path, f"observation layout {dict(spec.layout)} differs from expected {wanted}"
            )
    algorithm = make_algorithm(name, spec, config)
    try:
        algorithm.load_state_dict(payload["state"])
    except (RuntimeError, KeyError, ValueError, TypeError) as error:
        first = str(error).strip().splitlines()[0]
        if overrides:
            raise CheckpointError(
                path, f"the overrides {' '.join(overrides)} change the shape of {name!r}'s "
                f"weights ({first}); only settings that keep the weights can be overridden"
            ) from None
        raise CheckpointError(
            path, f"weights do not fit {name!r} with the stored config: {first}"
        ) from None
    return Checkpoint(algorithm, name, int(payload["step"]), dict(payload.get("meta", {})))
