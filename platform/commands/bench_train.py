"""`didrive bench train`: our IQL/CQL/TD3-BC against d3rlpy 2.8.1, and steps/s of all seven."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from didrive.platform.commands import emit_report

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.train.


def parse_batch_sizes(text: str) -> tuple[int, ...]:
    """'256,1024' -> (256, 1024); ValueError naming --batch-sizes for anything else."""
    try:
        values = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ValueError(
            f"--batch-sizes: expected comma-separated integers, got {text!r}"
        ) from None
    if not values or any(value <= 0 for value in values):
        raise ValueError(f"--batch-sizes: expected positive integers, got {text!r}")
    return values


def cmd_bench_train(args: argparse.Namespace) -> int:
    from didrive.platform.bench.train import run_train_bench

    if args.steps <= 0:
        raise ValueError(f"--steps: must be > 0, got {args.steps}")
    report = run_train_bench(
        data=Path(args.data) if args.data else None,
        steps=args.steps,
        batch_sizes=parse_batch_sizes(args.batch_sizes),
        speed_steps=args.speed_steps,
        seed=args.seed,
        bf16=args.bf16,
    )

    emit_report(report, args.json)
    return 0


HEADLINE_STEPS = 100
"""Updates per side of the default cross-check: the headline (`ratio_vs_d3rlpy`) in a few
minutes; the all-algorithm table, most of a full run's time, is opt-in (`--speed-steps`)."""


def register(commands: Any, bench: Any) -> None:
    """Add `train` to `didrive bench`."""
    del commands
    kind = bench.add_parser(
        "train",
        help="our IQL/CQL/TD3-BC vs d3rlpy 2.8.1 (steps/s, ratio, offline agreement); "
        "steps/s of every algorithm",
    )
    kind.add_argument("--data", help="dataset directory (default: collect a small one)")
    kind.add_argument("--steps", type=int, default=HEADLINE_STEPS,
                      help="updates per side of the cross-check (the headline ratios)")
    kind.add_argument("--batch-sizes", default="256,1024", help="first one is the cross-check's")
    kind.add_argument(
        "--speed-steps", type=int, default=0,
        help="timed updates per cell of the all-algorithm table, which takes most of the "
        "bench's time (default 0: the headline only; 10 is a full run)",
    )
    kind.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                      help="time bf16 mixed precision too (default: where the CPU has AMX bf16; "
                      "elsewhere it runs at about a tenth of float32's rate)")
    kind.add_argument("--seed", type=int, default=0)
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_train)
