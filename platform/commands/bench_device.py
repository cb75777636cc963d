"""`didrive bench device --device cuda`: each algorithm on a device against the CPU (parity)
and its updates/s there; exits 1 when a parity check fails (`scripts/gpu-check`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from didrive.algorithms.registry import ALGORITHM_NAMES
from didrive.platform.commands import emit_report
from didrive.platform.commands.bench_train import parse_batch_sizes

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.device.


def cmd_bench_device(args: argparse.Namespace) -> int:
    from didrive.platform.bench.device import run_device_bench

    algorithms = tuple(a.strip() for a in args.algorithms.split(",") if a.strip())
    unknown = sorted(set(algorithms) - set(ALGORITHM_NAMES))
    if unknown or not algorithms:
        raise ValueError(f"--algorithms: unknown {unknown}; choose from {list(ALGORITHM_NAMES)}")
    if args.updates < 1 or args.speed_steps < 1:
        raise ValueError("--updates and --speed-steps: must be >= 1")
    report = run_device_bench(args.device, Path(args.data) if args.data else None, args.updates,
                              parse_batch_sizes(args.batch_sizes), args.speed_steps, args.seed,
                              algorithms)
    emit_report(report, args.json)
    return 0 if report["passed"] else 1


def register(commands: Any, bench: Any) -> None:
    """Add `device` to `didrive bench`."""
    del commands
    kind = bench.add_parser(
        "device", help="every algorithm on --device against the CPU (same seed, same "
        "minibatches): parity within a tolerance, and updates/s on both")
    kind.add_argument("--device", default="cuda", help="the device to check (default cuda)")
    kind.add_argument("--data", help="dataset directory (default: collect a small one)")
    kind.add_argument("--updates", type=int, default=200, help="parity updates per algorithm")
    kind.add_argument("--batch-sizes", default="256,1024", help="first one is the parity's")
    kind.add_argument("--speed-steps", type=int, default=20, help="timed updates per cell")
    kind.add_argument("--algorithms", default=",".join(ALGORITHM_NAMES))
    kind.add_argument("--seed", type=int, default=0)
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_device)
