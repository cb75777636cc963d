"""`didrive pipeline [--preset small|paper|smoke] [--out DIR] [--address A]`: the main job."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any


def register(commands: Any, bench: Any) -> None:
    """Add `pipeline`."""
    from didrive.algorithms.base import PRECISIONS
    from didrive.algorithms.registry import COMPILABLE
    from didrive.platform.tracking import add_tracking_arguments

    del bench
    pipeline = commands.add_parser(
        "pipeline",
        help="main job: collect -> train (DiDrive + baselines) -> evaluate both maps -> report",
    )
    pipeline.add_argument("--preset", default="small",
                          help="small (5-8 min on 2 cores), paper (full study), smoke (tests)")
    pipeline.add_argument("--out", default="runs/pipeline")
    pipeline.add_argument("--workers", type=int, default=2)
    pipeline.add_argument("--address", help="an existing Ray cluster (default: local Ray)")
    pipeline.add_argument("--precision", choices=PRECISIONS,
                          help="training arithmetic of every method (default: the preset's, "
                          "float32); bfloat16 is mixed precision")
    pipeline.add_argument("--compile", action=argparse.BooleanOptionalAction,
                          help=f"compiled training steps for {', '.join(COMPILABLE)} "
                          "(default: the preset's; on for paper)")
    add_tracking_arguments(pipeline)
    pipeline.set_defaults(func=cmd_pipeline)


def cmd_pipeline(args: argparse.Namespace) -> int:
    from didrive.platform.pipeline import preset, run_pipeline
    from didrive.platform.tracking import tracking_from_args

    tracking = tracking_from_args(args)
    if not tracking.enabled:
        raise ValueError("pipeline: tracking is part of the main job; drop --no-tracking")
    config = preset(args.preset)
    if args.precision:
        config = dataclasses.replace(config, precision=args.precision)
    if args.compile is not None:
        config = dataclasses.replace(config, compile=args.compile)
    result = run_pipeline(config, Path(args.out), tracking, workers=args.workers,
                          address=args.address)
    print()
    print(result.tables.read_text())
    stages = ", ".join(f"{k} {v:.0f} s" for k, v in result.stage_seconds.items())
    print(f"pipeline {config.name} finished in {result.seconds / 60:.1f} min ({stages})")
    print(f"report: {result.tables.parent}")
    print(f"MLflow: parent run {result.run_id} in experiment {tracking.experiment!r}; open the "
          f"dashboard with  mlflow ui --backend-store-uri {tracking.resolved_uri()}")
    return 0
