"""`didrive bench suite`: expert and exploration pass rates per scenario family and map."""

from __future__ import annotations

import argparse
from typing import Any

from didrive.platform.commands import emit_report

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.suite.


def cmd_bench_suite(args: argparse.Namespace) -> int:
    from didrive.platform.bench.suite import run_suite_bench

    report = run_suite_bench(suite=args.suite, instances=args.instances,
                             families=tuple(args.family or ()))
    if not args.rows:
        report.pop("rows")
    emit_report(report, args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `suite` to `didrive bench`."""
    kind = bench.add_parser(
        "suite", help="scenario suite calibration: expert vs exploration pass rate per family")
    kind.add_argument("--suite", default=None,
                      help="a suite of scenarios.SUITES (default: scenarios.DEFAULT_SUITE)")
    kind.add_argument("--instances", type=int, default=None,
                      help="instances per (family, map) cell (default: the suite's)")
    kind.add_argument("--family", action="append",
                      help="only this family (repeatable; default: every family of the suite)")
    kind.add_argument("--rows", action="store_true", help="add every instance's row to --json")
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_suite)
