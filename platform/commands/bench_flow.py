"""`didrive bench flow`: background traffic alone on the maps, its flow summarised."""

from __future__ import annotations

import argparse
from typing import Any

from didrive.platform.commands import emit_report, parse_densities

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.flow.


def cmd_bench_flow(args: argparse.Namespace) -> int:
    from didrive.platform.bench.flow import run_flow_bench

    maps = [part.strip() for part in args.map.split(",") if part.strip()]
    emit_report(run_flow_bench(maps, list(parse_densities(args.vehicles)), args.steps,
                               args.seed, args.fast), args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `flow` to `didrive bench`."""
    del commands
    kind = bench.add_parser("flow", help="background traffic alone: does it keep moving")
    kind.add_argument("--map", default="town03,town05", help="comma-separated maps")
    kind.add_argument("--vehicles", default="20,40,60", help="comma-separated densities")
    kind.add_argument("--steps", type=int, default=1000)
    kind.add_argument("--seed", type=int, default=0)
    kind.add_argument("--fast", action="store_true", help="on the bit-identical FastRoad")
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_flow)
