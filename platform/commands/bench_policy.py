"""`didrive bench policy`: DiDrive decision latency and training throughput (one CPU thread)."""

from __future__ import annotations

import argparse
from typing import Any

from didrive.platform.commands import emit_report

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.policy.


def cmd_bench_policy(args: argparse.Namespace) -> int:
    from didrive.platform.bench.policy import run_policy_bench

    report = run_policy_bench(repeats=args.repeats, train_steps=args.train_steps, seed=args.seed,
                              bf16=args.bf16)
    emit_report(report, args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `policy` to `didrive bench`."""
    kind = bench.add_parser(
        "policy",
        help="DiDrive decision latency (15 steps, 32 candidates, 16 critics) and train steps/s",
    )
    kind.add_argument("--repeats", type=int, default=100, help="timed decisions per variant")
    kind.add_argument("--train-steps", type=int, default=5, help="timed updates per stage")
    kind.add_argument("--seed", type=int, default=0)
    kind.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                      help="time the bf16 figures too (default: where the CPU has AMX bf16; "
                      "elsewhere they take about ten times float32's time)")
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_policy)
