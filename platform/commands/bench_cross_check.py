"""`didrive bench cross-check --data D --out DIR [--algo iql,td3_bc] [--seeds 0,1,2]`: our IQL
and TD3-BC against d3rlpy's, trained alike and scored in closed loop on the scenario suite."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from didrive.platform.commands import emit_report

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.cross_check (d3rlpy).


def cmd_bench_cross_check(args: argparse.Namespace) -> int:
    from didrive.platform.bench.cross_check import run_cross_check

    def listed(text: str) -> list[str]:
        return [part.strip() for part in text.split(",") if part.strip()]

    try:
        seeds = [int(s) for s in listed(args.seeds)]
    except ValueError:
        raise ValueError(f"--seeds: comma-separated integers, got {args.seeds!r}") from None
    report = run_cross_check(
        Path(args.data), Path(args.out), algorithms=listed(args.algo), seeds=seeds,
        steps=args.steps, instances=args.instances, suite=args.suite, workers=args.workers,
        with_variants=not args.no_variants)
    emit_report(report, args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `cross-check` to `didrive bench`."""
    del commands
    kind = bench.add_parser(
        "cross-check", help="our IQL / TD3-BC against d3rlpy 2.8.1's in closed loop (suite)")
    kind.add_argument("--data", required=True, help="dataset directory (the study's)")
    kind.add_argument("--out", required=True,
                      help="run folder: trainings, evaluations, cross_check.json (resumes)")
    kind.add_argument("--algo", default="iql,td3_bc")
    kind.add_argument("--seeds", default="0,1,2", help="training seeds")
    kind.add_argument("--steps", type=int, default=24_000,
                      help="updates of every side (default: study v2's)")
    kind.add_argument("--instances", type=int, default=28, help="suite instances per cell")
    kind.add_argument("--suite", default="safety-v2")
    kind.add_argument("--workers", type=int, default=2)
    kind.add_argument("--no-variants", action="store_true",
                      help="ours and d3rlpy's only (no variant moving one of our settings)")
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_cross_check)
