"""Subcommand groups of the `didrive` CLI, one module per domain.

Each module defines `register(commands, bench)`, adding its subcommands to the top-level parser
and its benchmarks under `didrive bench`; heavy imports stay inside the command functions so that
`didrive --help` is fast. cli.py lists the modules in COMMAND_MODULES.
"""

from __future__ import annotations

from typing import Any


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
    from didrive.algorithms.devices import DEVICE_CHOICES

    return (f"where {what} runs: {DEVICE_CHOICES} (auto: the first CUDA device where there is "
            "one, else the CPU)")


def add_device_argument(parser: Any, what: str) -> None:
    """`--device auto|cpu|cuda[:N]` (`didrive.algorithms.devices`), default auto."""
    parser.add_argument("--device", default="auto", help=device_help(what))
