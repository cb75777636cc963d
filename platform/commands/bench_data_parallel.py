"""`didrive bench data-parallel`: DiDrive's stage 2 on one process and on Ray Train workers."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from didrive.platform.commands import emit_report

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.train.


def cmd_bench_data_parallel(args: argparse.Namespace) -> int:
    from didrive.platform.bench.train import data_parallel_bench, data_parallel_report

    rows = data_parallel_bench(Path(args.data) if args.data else None, args.batch_size,
                               args.steps, args.warmup)
    emit_report(data_parallel_report(rows, args.batch_size, args.steps), args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `data-parallel` to `didrive bench`."""
    del commands
    kind = bench.add_parser(
        "data-parallel",
        help="DiDrive stage-2 updates/s: 1 worker x 1 thread, 1 x 2 threads, 2 workers x 1 "
        "thread (Ray Train, gloo), side by side, with each update's all-reduce share")
    kind.add_argument("--data", help="dataset directory (default: collect a small one)")
    kind.add_argument("--batch-size", type=int, default=1024, help="the whole minibatch")
    kind.add_argument("--steps", type=int, default=8, help="timed updates per side")
    kind.add_argument("--warmup", type=int, default=2, help="untimed updates per side first")
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_data_parallel)
