"""`didrive data validate PATH` and `didrive data stats PATH [--png OUT] [--json]`.

A dataset problem is one stderr line `didrive: error: <file>: <problem>` and exit code 1, never a
traceback; the dataset code raises DatasetError (a ValueError) with that message.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from didrive.data.errors import DatasetError
from didrive.platform.commands import emit

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): data.validate, data.stats.


def register(commands: Any, bench: Any) -> None:
    """Add the `data` command group (no benchmarks)."""
    del bench
    data = commands.add_parser("data", help="offline datasets: validate shards, statistics")
    kinds = data.add_subparsers(dest="data", required=True)

    validate = kinds.add_parser(
        "validate", help="check a dataset directory or shard: schema, values, manifest"
    )
    validate.add_argument("path", help="dataset directory (with manifest.json) or one .h5 shard")
    validate.add_argument("--json", action="store_true", help="add a JSON line with the report")
    validate.set_defaults(func=cmd_validate)

    stats = kinds.add_parser("stats", help="episodes/steps per policy and density, reward tails")
    stats.add_argument("path", help="dataset directory (with manifest.json) or one .h5 shard")
    stats.add_argument("--png", metavar="OUT", help="also write a histogram PNG to OUT")
    stats.add_argument("--json", action="store_true", help="add a JSON line with every table")
    stats.set_defaults(func=cmd_stats)


def fail(message: str) -> int:
    """Print the one error line and return the exit code for a dataset problem."""
    print(f"didrive: error: {message}", file=sys.stderr)
    return 1


def cmd_validate(args: argparse.Namespace) -> int:
    from didrive.data.validate import validate_dataset

    try:
        report = validate_dataset(args.path)
    except OSError as error:
        return fail(f"{args.path}: {error.strerror or error}")
    payload = {
        "ok": report.ok,
        "path": str(report.path),
        "shards": len(report.shards),
        "episodes": report.episodes,
        "steps": report.steps,
        "problems": [str(problem) for problem in report.problems],
        "notes": list(report.notes),
    }
    if not report.ok:
        first, *rest = report.problems
        more = f" (and {len(rest)} more problem(s), listed on stdout)" if rest else ""
        emit([f"also: {problem}" for problem in rest], payload, args.json)
        return fail(f"{first}{more}")
    lines = [
        f"OK {report.path}: {report.episodes} episodes, {report.steps} steps "
        f"in {len(report.shards)} shard(s)",
        *(f"note: {note}" for note in report.notes),
    ]
    emit(lines, payload, args.json)
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from didrive.data.stats import dataset_stats, histogram_png

    try:
        stats = dataset_stats(args.path)
        lines = stats.to_text().splitlines()
        payload = stats.to_dict()
        if args.png:
            payload["png"] = str(histogram_png(stats, args.png))
            lines.append(f"histogram {args.png}")
    except DatasetError as error:
        return fail(str(error))
    except OSError as error:
        return fail(f"{args.path}: {error.strerror or error}")
    emit(lines, payload, args.json)
    return 0
