"""`didrive bench throughput (--preset P | --sweep FILE) [--out F]`: the rates a plan uses,
measured on this machine, as a figures file for `--plan --figures F`."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.throughput, pipeline, plan,
# sweep.


def cmd_bench_throughput(args: argparse.Namespace) -> int:
    from didrive.platform.bench.throughput import run_throughput_bench
    from didrive.platform.pipeline import preset
    from didrive.platform.plan import pipeline_plan, sweep_plan
    from didrive.platform.sweep import load_sweep

    if not args.preset and not args.sweep:
        raise ValueError("throughput: name the plan to measure for: --preset P and/or --sweep "
                         "FILE")
    out = Path(args.out) if args.out else None
    if out is not None and not out.parent.is_dir():
        raise ValueError(f"--out: no directory {out.parent} for {out.name}")
    plans = [pipeline_plan(preset(name)) for name in args.preset]
    plans += [sweep_plan(load_sweep(Path(path), args.size)) for path in args.sweep]
    command = command_line(args)
    log = (lambda line: print(line, file=sys.stderr)) if args.json else print
    payload = run_throughput_bench(plans, command, data=Path(args.data) if args.data else None,
                                   steps=args.steps, eval_steps=args.eval_steps,
                                   collect_steps=args.collect_steps, log=log,
                                   threads=parse_threads(args.threads))
    if out is not None:
        out.write_text(json.dumps(payload, indent=1) + "\n")
        log(f"figures: {out} ({len(payload['figures'])}); plan with them: didrive pipeline "
            f"--preset P --plan --figures {out}")
    if args.json:
        print(json.dumps(payload))
    if payload["failed"]:
        log(f"{len(payload['failed'])} figures could not be measured (listed under 'failed'): "
            f"{', '.join(payload['failed'])}")
        return 1
    return 0


def parse_threads(text: str) -> tuple[int, ...]:
    """'1,2' -> (1, 2); ValueError naming --threads otherwise."""
    try:
        counts = tuple(sorted({int(part) for part in text.split(",") if part.strip()}))
    except ValueError:
        raise ValueError(f"--threads: expected comma-separated integers, got {text!r}") from None
    if not counts or counts[0] < 1:
        raise ValueError(f"--threads: every count must be >= 1, got {text!r}")
    return counts


def command_line(args: argparse.Namespace) -> str:
    """The command these arguments are, as a user would type it (for the figures' record)."""
    words = ["didrive", "bench", "throughput"]
    words += [w for name in args.preset for w in ("--preset", name)]
    words += [w for path in args.sweep for w in ("--sweep", path)]
    for flag, value in (("--size", args.size), ("--data", args.data), ("--out", args.out)):
        if value:
            words += [flag, value]
    words += ["--steps", str(args.steps), "--eval-steps", str(args.eval_steps),
              "--collect-steps", str(args.collect_steps), "--threads", args.threads]
    return shlex.join(words)


def register(commands: Any, bench: Any) -> None:
    """Add `throughput` to `didrive bench`."""
    del commands
    kind = bench.add_parser(
        "throughput",
        help="every rate the plan of a preset or sweep file uses, measured on this machine "
        "(a figures file for --plan --figures)",
    )
    kind.add_argument("--preset", action="append", default=[],
                      help="a pipeline preset whose plan's figures to measure (repeatable)")
    kind.add_argument("--sweep", action="append", default=[],
                      help="a sweep file whose plan's figures to measure (repeatable)")
    kind.add_argument("--size", default=None, help="the sweep files' named size")
    kind.add_argument("--out", help="write the figures file here")
    kind.add_argument("--data", help="training dataset (default: collect a small one)")
    kind.add_argument("--steps", type=int, default=10,
                      help="timed updates per training figure (after 2 warm-up updates)")
    kind.add_argument("--threads", default="1,2",
                      help="torch thread counts each training figure is measured at (the "
                      "planner fits its thread scaling to the 1- and 2-thread pairs)")
    kind.add_argument("--eval-steps", type=int, default=200,
                      help="steps per evaluation episode (2 lockstep groups per figure)")
    kind.add_argument("--collect-steps", type=int, default=200,
                      help="steps per collection episode (12 episodes)")
    kind.add_argument("--json", action="store_true",
                      help="the figures file's contents as JSON as the last line")
    kind.set_defaults(func=cmd_bench_throughput)
