"""`didrive bench steering --checkpoint C [--episodes N] [--json]`: row A against row E."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from didrive.platform.commands import (
    add_existing_arguments,
    emit_report,
    existing_mode,
    parse_densities,
)

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.steering.


def cmd_bench_steering(args: argparse.Namespace) -> int:
    from didrive.platform.bench.steering import run_steering_bench

    if not args.out and (args.resume or args.overwrite):
        raise ValueError("--resume / --overwrite: go with --out")

    scales = tuple(float(s) for s in args.guidance_scales.split(",")) if args.guidance_scales \
        else (None,)
    report = run_steering_bench(
        Path(args.checkpoint),
        maps=tuple(m.strip() for m in args.map.split(",") if m.strip()),
        vehicles=tuple(parse_densities(args.vehicles)),
        episodes=args.episodes,
        max_steps=args.max_steps,
        seed=args.seed,
        lockstep=args.lockstep,
        workers=args.workers,
        rules=tuple(r.strip() for r in args.rules.split(",") if r.strip()),
        scales=scales,
        out=Path(args.out) if args.out else None,
        existing=existing_mode(args),
    )
    emit_report(report, args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `steering` to `didrive bench`."""
    del commands
    kind = bench.add_parser(
        "steering", help="does 3DICE change the closed loop: row A vs row E, paired episodes")
    kind.add_argument("--checkpoint", required=True, help="a stage-2 DiDrive checkpoint")
    kind.add_argument("--map", default="town03,town05")
    kind.add_argument("--vehicles", default="60")
    kind.add_argument("--episodes", type=int, default=30, help="per map and density")
    kind.add_argument("--max-steps", type=int, default=1000)
    kind.add_argument("--seed", type=int, default=0, help="evaluation seed (paired episodes)")
    kind.add_argument("--lockstep", type=int, default=16)
    kind.add_argument("--workers", type=int, default=2)
    kind.add_argument("--rules", default="mean,lcb,min,first",
                      help="selection rules of the E variants")
    kind.add_argument("--guidance-scales", default="",
                      help="comma-separated guidance scales (default: the checkpoint's)")
    kind.add_argument("--out", help="directory for every variant's rows and steering.json")
    add_existing_arguments(kind, "continue the variants' evaluations kept in --out (a variant "
                           "finished before is read back; its episodes per minute are then "
                           "its first sitting's)", "variants' evaluations")
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_steering)
