"""`didrive sweep FILE [--size smoke] [--address A] [--resume] [--max-concurrent N] [--plan]` and
`didrive rerun RUN_ID | --sweep FILE --only key=value,...`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from didrive.platform.commands.pipeline import add_plan_arguments, print_plan
from didrive.platform.figures import figures_table
from didrive.platform.provenance import machine
from didrive.platform.tracking import add_tracking_arguments, tracking_from_args

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): sweep, rerun, plan.


def register(commands: Any, bench: Any) -> None:
    """Add `sweep` and `rerun`."""
    del bench
    sweep = commands.add_parser("sweep", help="a Ray Tune sweep from a YAML file (sweeps/*.yaml)")
    sweep.add_argument("file", help="sweep file, e.g. sweeps/ablation.yaml")
    sweep.add_argument("--size", default="full", help="a size named in the file (e.g. smoke)")
    sweep.add_argument("--out", default="runs/sweeps", help="results root (<out>/<sweep name>)")
    sweep.add_argument("--address", help="an existing Ray cluster (default: local Ray)")
    sweep.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    sweep.add_argument("--max-concurrent", type=int, help="trials at once (default: all CPUs)")
    add_plan_arguments(sweep)
    add_tracking_arguments(sweep)
    sweep.set_defaults(func=cmd_sweep)

    rerun = commands.add_parser("rerun", help="re-execute a logged run, or a slice of a sweep")
    rerun.add_argument("run_id", nargs="?", help="an MLflow training run id")
    rerun.add_argument("--sweep", help="a sweep file whose grid slice to rerun")
    rerun.add_argument("--only", help="grid slice, e.g. row=C,seed=1")
    rerun.add_argument("--size", default="full")
    rerun.add_argument("--out", default="runs/reruns")
    rerun.add_argument("--address")
    add_tracking_arguments(rerun)
    rerun.set_defaults(func=cmd_rerun)


def cmd_sweep(args: argparse.Namespace) -> int:
    from didrive.platform.sweep import load_sweep, run_sweep

    if args.json and not args.plan:
        raise ValueError("--json: goes with --plan")
    if args.figures and not args.plan:
        raise ValueError("--figures: goes with --plan (the figures price a plan)")
    sweep = load_sweep(Path(args.file), args.size)
    if args.plan:
        return plan_sweep(sweep, args)
    try:
        result = run_sweep(sweep, Path(args.out), tracking_from_args(args), address=args.address,
                           resume=args.resume, max_concurrent=args.max_concurrent)
    except KeyboardInterrupt:
        print(f"didrive: interrupted; the sweep's MLflow runs ended KILLED, continue it with "
              f"`didrive sweep {args.file} --size {args.size} --resume`", file=sys.stderr)
        return 130
    print(f"sweep {result.name}: {result.finished}/{result.trials} trials finished; "
          f"results {result.out / 'results.json'}; MLflow parent run {result.parent_run_id}")
    if result.best:
        print(f"best {sweep.metric} = {result.best['metric']:.4g} with {result.best['config']}")
    return 0 if result.finished == result.trials else 1


def plan_sweep(sweep: Any, args: argparse.Namespace) -> int:
    """`--plan`: the sweep's trials, their work and cost, printed; nothing runs."""
    from didrive.platform import plan

    if args.max_concurrent is not None and args.max_concurrent < 1:
        raise ValueError(f"--max-concurrent: must be >= 1, got {args.max_concurrent}")
    cpus = os.cpu_count() or 1
    local = plan.local_target(min(plan.SWEEP_COLLECT_WORKERS, cpus), cpus, args.max_concurrent)
    targets, extra = plan.targets_for(Path(args.cluster), plan.parse_nodes(args.nodes), local,
                                      args.max_concurrent)
    figures, source = figures_table(Path(args.figures) if args.figures else None, machine())
    lines, payload = plan.present(plan.sweep_plan(sweep, figures, source), targets, extra)
    print_plan(lines, payload, args.json)
    return 0


def cmd_rerun(args: argparse.Namespace) -> int:
    from didrive.platform.rerun import rerun_run, rerun_slice

    tracking = tracking_from_args(args)
    if args.sweep:
        if args.run_id:
            raise ValueError("rerun: give a RUN_ID or --sweep, not both")
        result = rerun_slice(Path(args.sweep), args.only or "", args.size, Path(args.out),
                             tracking, args.address)
        print(f"rerun of {args.sweep} [{args.only}]: {result.finished}/{result.trials} trials; "
              f"MLflow parent run {result.parent_run_id}")
        return 0 if result.finished == result.trials else 1
    if not args.run_id:
        raise ValueError("rerun: give a RUN_ID or --sweep FILE --only ...")
    new_run, out = rerun_run(args.run_id, Path(args.out), tracking)
    print(f"reran {args.run_id} as MLflow run {new_run} in {out}")
    return 0
