"""`didrive bench allocator [--rounds N] [--cell KEY=UPDATES ...] [--json]`: training
updates/s with glibc's malloc thresholds and with ours, fresh processes side by side."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from didrive.algorithms.registry import ALGORITHM_NAMES
from didrive.platform.commands import emit_report

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.allocator, bench.throughput.


def cmd_bench_allocator(args: argparse.Namespace) -> int:
    from didrive.platform.bench.allocator import DEFAULT_CELLS, run_allocator_bench

    cells = dict(cell_argument(text) for text in args.cell) if args.cell else DEFAULT_CELLS
    log = (lambda line: print(line, file=sys.stderr)) if args.json else print
    report = run_allocator_bench(Path(args.data) if args.data else None, args.rounds, cells,
                                 log=log)
    emit_report(report, args.json)
    return 0


def cell_argument(text: str) -> tuple[str, int]:
    """KEY=UPDATES, KEY a `bench throughput` training figure (train/iql/b256/float32/eager)."""
    from didrive.platform.bench.throughput import training_cell

    key, _, updates = text.partition("=")
    if training_cell(key).algo not in ALGORITHM_NAMES:  # training_cell checks the key's form
        raise ValueError(f"--cell {text!r}: no algorithm {training_cell(key).algo!r} (these "
                         f"train: {', '.join(ALGORITHM_NAMES)})")
    if not updates.isdigit() or int(updates) < 1:
        raise ValueError(f"--cell {text!r}: KEY=UPDATES with UPDATES a positive whole number")
    return key, int(updates)


def register(commands: Any, bench: Any) -> None:
    """Add `allocator` to `didrive bench`."""
    del commands
    kind = bench.add_parser("allocator", help="training updates/s with glibc's malloc "
                            "thresholds vs ours (keep or drop platform/allocator.py)")
    kind.add_argument("--data", help="dataset directory (default: 12 episodes collected here)")
    kind.add_argument("--rounds", type=int, default=8,
                      help="pairs of fresh processes per cell, the order alternating")
    kind.add_argument("--cell", action="append", default=[], metavar="KEY=UPDATES",
                      help="a training figure and its timed updates (repeatable; default: "
                           "DiDrive's two stages at batch 1024, CQL and IQL at 256)")
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_allocator)
