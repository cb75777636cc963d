"""Subcommand groups of the `didrive` CLI, one module per domain.

Each module defines `register(commands, bench)`, adding its subcommands to the top-level parser
and its benchmarks under `didrive bench`; cli.py lists the modules in COMMAND_MODULES and loads
them. The helpers the commands share live here, never in cli.py (test_layering: no module imports
the module that loads it). Imports sit at the top, except the few whose cost `didrive --help`
measurably pays (docs/notes/architecture-imports.md); each module names those once.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from didrive.algorithms.devices import DEVICE_CHOICES
from didrive.data.atomic import json_safe

DEFAULT_DENSITIES = "20,40,60"


def parse_densities(text: str) -> list[int]:
    """'20,40,60' -> [20, 40, 60]; ValueError naming --vehicles for anything else."""
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"--vehicles: expected comma-separated integers, got {text!r}") from None
    if not values or any(value <= 0 for value in values):
        raise ValueError(f"--vehicles: every density must be > 0, got {text!r}")
    return values


def emit(lines: Sequence[str], payload: dict[str, Any], as_json: bool) -> None:
    """Human-readable lines, then (with --json) the payload as the last line."""
    for line in lines:
        print(line)
    if as_json:  # valid JSON: an undefined statistic (NaN) is null
        print(json.dumps(json_safe(payload), sort_keys=True, allow_nan=False))


def emit_report(report: dict[str, Any], as_json: bool) -> None:
    """A bench report {"lines": [...], **payload}: its lines, then (with --json) the payload."""
    payload = dict(report)
    emit(payload.pop("lines"), payload, as_json)


def add_existing_arguments(parser: Any, resume_help: str, what: str) -> None:
    """`--resume` / `--overwrite` for a command that writes into a directory that may hold an
    earlier run of it; neither: refuse to touch it."""
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--resume", action="store_true", help=resume_help)
    existing.add_argument("--overwrite", action="store_true",
                          help=f"delete the {what} in --out first (default: refuse to touch it)")


def existing_mode(args: Any) -> str:
    """The `existing` setting (`refuse`, `resume` or `overwrite`) the flags ask for."""
    return "resume" if args.resume else "overwrite" if args.overwrite else "refuse"


def device_help(what: str) -> str:
    return (f"where {what} runs: {DEVICE_CHOICES} (auto: the first CUDA device where there is "
            "one, else the CPU)")


def add_device_argument(parser: Any, what: str) -> None:
    """`--device auto|cpu|cuda[:N]` (`didrive.algorithms.devices`), default auto."""
    parser.add_argument("--device", default="auto", help=device_help(what))
