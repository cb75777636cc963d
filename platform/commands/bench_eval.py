"""`didrive bench eval [--checkpoint C] [--json]`: evaluation scaling and the policy's share."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from didrive.platform.commands import emit_report

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.eval.


def cmd_bench_eval(args: argparse.Namespace) -> int:
    from didrive.platform.bench.eval import run_eval_bench

    report = run_eval_bench(
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
        episodes=args.episodes,
        max_steps=args.max_steps,
        vehicles=args.vehicles,
        seed=args.seed,
        lockstep=args.lockstep,
        overrides=tuple(args.overrides),
    )

    emit_report(report, args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `eval` to `didrive bench`."""
    del commands
    kind = bench.add_parser("eval", help="evaluation episodes/min with 1 vs 2 workers")
    kind.add_argument("--checkpoint", help="policy to time (default: untrained paper-size DiDrive)")
    kind.add_argument("--episodes", type=int, default=16,
                      help="at least 2 lockstep groups per worker, or 2 workers cannot both work")
    kind.add_argument("--max-steps", type=int, default=200)
    kind.add_argument("--vehicles", type=int, default=40)
    kind.add_argument("--seed", type=int, default=0)
    kind.add_argument("--lockstep", type=int, default=4, help="episodes per batched group")
    kind.add_argument("--json", action="store_true")
    kind.add_argument("overrides", nargs="*", metavar="key=value",
                      help="acting changes of the policy's config (e.g. inference_dtype=bfloat16)")
    kind.set_defaults(func=cmd_bench_eval)
