"""`didrive pipeline [--preset small|paper|smoke] [--out DIR] [--address A] [--plan [--json]]`:
the main job, or with `--plan` its work and cost without running it."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from didrive.algorithms.base import PRECISIONS
from didrive.algorithms.registry import COMPILABLE
from didrive.platform.commands import add_device_argument, emit
from didrive.platform.commands.report import detect_targets
from didrive.platform.convergence import DEFAULT_CURVE, load_curve
from didrive.platform.evaluate.driver import EvaluateError
from didrive.platform.figures import figures_table
from didrive.platform.jobs import STALL_SECONDS, StalledJobError
from didrive.platform.provenance import machine
from didrive.platform.tracking import add_tracking_arguments, dashboard_line, tracking_from_args

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): pipeline, plan, power,
# collect.

DEFAULT_CLUSTER = "sweeps/cluster.yaml"
DEFAULT_NODES = "1,4,16"


def add_plan_arguments(parser: Any) -> None:
    """`--plan`, `--json`, `--cluster`, `--nodes`, `--figures` (shared with `didrive sweep`)."""
    parser.add_argument("--plan", action="store_true",
                        help="print each stage's work, CPU-hours from measured throughputs and "
                        "wall time on N cluster nodes; runs nothing (no Ray, no MLflow, no files)")
    parser.add_argument("--json", action="store_true",
                        help="with --plan: the plan as JSON as the last line")
    parser.add_argument("--cluster", default=DEFAULT_CLUSTER,
                        help="with --plan: a Ray cluster file whose node types to plan for "
                        f"(default {DEFAULT_CLUSTER})")
    parser.add_argument("--nodes", default=DEFAULT_NODES,
                        help="with --plan: node counts per node type (default "
                        f"{DEFAULT_NODES}, and the type's max_workers)")
    parser.add_argument("--figures", default=None,
                        help="with --plan: throughputs measured on the machine at hand by "
                        "didrive bench throughput --out FILE (default: the file in "
                        "sweeps/figures measured on this CPU model, else the built-in table)")


def print_plan(lines: list[str], payload: dict[str, Any], as_json: bool) -> None:
    emit(lines, payload, as_json)


def register(commands: Any, bench: Any) -> None:
    """Add `pipeline`."""
    del bench
    pipeline = commands.add_parser(
        "pipeline",
        help="main job: collect -> train (DiDrive + baselines) -> evaluate both maps -> report",
    )
    pipeline.add_argument("--preset", default="small",
                          help="small (minutes), study (one seed of the committed study, <= 150 "
                          "min on 2 cores), study-v2 (one seed of the pre-registered v2), paper "
                          "(full study, a cluster), smoke (tests)")
    pipeline.add_argument("--out", default="runs/pipeline")
    pipeline.add_argument("--seed", type=int,
                          help="training seed of every method (default: the preset's, 0); the "
                          "dataset and the evaluation episodes stay the preset's, so seeds "
                          "run in separate sittings pair up in `didrive report`")
    pipeline.add_argument("--workers", type=int, default=2)
    pipeline.add_argument("--address", help="an existing Ray cluster (default: local Ray)")
    pipeline.add_argument("--precision", choices=PRECISIONS,
                          help="training arithmetic of every method (default: the preset's, "
                          "float32); bfloat16 is mixed precision")
    pipeline.add_argument("--compile", action=argparse.BooleanOptionalAction,
                          help=f"compiled training steps for {', '.join(COMPILABLE)} "
                          "(default: the preset's; on for paper)")
    pipeline.add_argument("--threads", metavar="N|LABEL=N,...",
                          help="torch threads of each training run, the CPUs its Ray task asks "
                          "for: N for every method, LABEL=N for one (e.g. 1,didrive=4; default "
                          "the preset's, 1). The plan prices them from `didrive bench "
                          "throughput` figures, extrapolated beyond 2 threads")
    pipeline.add_argument("--data-parallel", metavar="N|LABEL=N,...",
                          help="data-parallel workers of each training run, as --threads (e.g. "
                          "didrive=4; a bare N for the methods whose algorithm trains "
                          "data-parallel, all seven): one run on N Ray Train workers of "
                          "--threads CPUs each, eager, its batch split N ways (it must divide); "
                          "--plan prices it (the update split N ways plus each update's "
                          "gradient all-reduce)")
    add_device_argument(pipeline, "training and learned policies' evaluation")
    add_stall_argument(pipeline)
    add_plan_arguments(pipeline)
    add_sizing_arguments(pipeline)
    pipeline.add_argument("--curve", default=str(DEFAULT_CURVE), metavar="DIR",
                          help="with --plan: row A's convergence curve (scripts/"
                          "convergence_curve), from which the plan sizes the converged study: "
                          "DiDrive's stage 1 at the curve's best epochs on this preset's "
                          f"dataset, on each target at its best --data-parallel (default "
                          f"{DEFAULT_CURVE}, left out where it does not exist; '' for none)")
    add_tracking_arguments(pipeline)
    pipeline.set_defaults(func=cmd_pipeline)


def add_sizing_arguments(parser: argparse.ArgumentParser) -> None:
    """`--detect-success`, `--detect-return`, `--detect-from` (with --plan: size the evaluation)."""
    parser.add_argument("--detect-success", type=float, metavar="RATE",
                        help="with --plan: the episodes per cell at which this paired success "
                        "difference against DiDrive is detectable (80 %% power, two-sided "
                        "alpha 0.05), e.g. 0.10 for 10 points")
    parser.add_argument("--detect-return", type=float, metavar="RETURN",
                        help="with --plan: the same for a return difference, in return units")
    parser.add_argument("--detect-from", nargs="+", metavar="RESULTS",
                        help="with --detect-*: the variance of the paired differences in these "
                        "evaluation directories (default: the study's, as the notes state it)")


def sizings(args: argparse.Namespace, current_episodes: int) -> list[Any]:
    """The `power.Sizing` of each `--detect-*` given; refuses them without --plan."""
    from didrive.platform import power

    targets = detect_targets(args)
    if args.detect_from and not targets:
        raise ValueError("--detect-from: goes with --detect-success or --detect-return")
    if targets and not args.plan:
        raise ValueError("--detect-*: goes with --plan (it sizes the evaluation of a plan)")
    out = []
    for metric, difference in targets.items():
        variance = (power.variance_from_results([Path(p) for p in args.detect_from], metric)
                    if args.detect_from else power.NOTES_VARIANCE[metric])
        out.append(power.size_evaluation(difference, variance, current_episodes))
    return out


def stage_errors() -> tuple[type[Exception], ...]:
    """The errors a stage stops the pipeline with, each a whole sentence for the user."""
    from didrive.platform.collect.driver import CollectError, ShardTimeoutError

    return CollectError, ShardTimeoutError, EvaluateError, StalledJobError


def add_stall_argument(parser: argparse.ArgumentParser) -> None:
    """`--stall-timeout`: the bound on a started training job's silence (`platform.jobs`)."""
    parser.add_argument("--stall-timeout", type=float, default=STALL_SECONDS, metavar="SECONDS",
                        help="a started training job that writes no metrics line or checkpoint "
                        "for this long is cancelled and resumed from its latest checkpoint "
                        f"(default {STALL_SECONDS:g})")


def cmd_pipeline(args: argparse.Namespace) -> int:
    from didrive.platform.pipeline import preset, run_pipeline, with_data_parallel, with_threads

    if args.json and not args.plan:
        raise ValueError("--json: goes with --plan (the pipeline prints its tables)")
    if args.figures and not args.plan:
        raise ValueError("--figures: goes with --plan (the figures price a plan)")
    config = preset(args.preset)
    if args.precision:
        config = dataclasses.replace(config, precision=args.precision)
    if args.compile is not None:
        config = dataclasses.replace(config, compile=args.compile)
    if args.seed is not None:
        config = dataclasses.replace(config, seed=args.seed)
    if args.threads is not None:
        config = with_threads(config, args.threads)
    if args.data_parallel is not None:
        config = with_data_parallel(config, args.data_parallel)
    sized = sizings(args, config.eval_episodes)
    if args.plan:
        return plan_pipeline(config, args, sized)
    tracking = tracking_from_args(args)
    if not tracking.enabled:
        raise ValueError("pipeline: tracking is part of the main job; drop --no-tracking")
    try:
        result = run_pipeline(config, Path(args.out), tracking, workers=args.workers,
                              address=args.address, stall_seconds=args.stall_timeout,
                              device=args.device)
    except stage_errors() as error:
        print(f"didrive: error: {error}", file=sys.stderr)
        return 1
    print()
    print(result.tables.read_text())
    stages = ", ".join(f"{k} {v:.0f} s" for k, v in result.stage_seconds.items())
    print(f"pipeline {config.name} finished in {result.seconds / 60:.1f} min ({stages})")
    print(f"report: {result.tables.parent}")
    print(f"MLflow: parent run {result.run_id} in experiment {tracking.experiment!r}")
    print(dashboard_line(tracking))
    return 0


def plan_pipeline(config: Any, args: argparse.Namespace, sized: Sequence[Any] = ()) -> int:
    """`--plan`: the preset's work and cost, printed, with the evaluation sized to each
    `--detect-*` difference; nothing runs."""
    from didrive.platform import plan, power

    if args.workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {args.workers}")
    targets, extra = plan.targets_for(Path(args.cluster), plan.parse_nodes(args.nodes),
                                      plan.local_target(args.workers))
    figures, source = figures_table(Path(args.figures) if args.figures else None, machine())
    built = plan.pipeline_plan(config, figures, source)
    lines, payload = plan.present(built, targets, extra)

    def evaluate_hours(episodes: int) -> str:
        sized_plan = plan.pipeline_plan(dataclasses.replace(config, eval_episodes=episodes),
                                        figures, source)
        assert sized_plan.evaluate is not None
        return plan.cpu_hours([i for j in sized_plan.evaluate.jobs for i in j.work])

    for sizing in sized:
        lines += power.sizing_lines(sizing, evaluate_hours)
    if sized:
        payload["sizing"] = [dataclasses.asdict(sizing) for sizing in sized]
    lines += power.power_lines(built, config.eval_suite, config.eval_suite_instances)
    if args.curve and Path(args.curve).is_dir():
        converged, payload["converged"] = plan.converged_lines(
            config, built, load_curve(Path(args.curve)), targets)
        lines += converged
    print_plan(lines, payload, args.json)
    return 0
