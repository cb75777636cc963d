"""`didrive study --seed N [--runs DIR] [--results DIR]`: one seed of the committed study."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from didrive.platform.commands import add_device_argument
from didrive.platform.commands.pipeline import add_stall_argument, stage_errors
from didrive.platform.tracking import add_tracking_arguments, dashboard_line, tracking_from_args

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): study.

DEFAULT_RUNS = "runs/{preset}"
DEFAULT_RESULTS = "docs/results/{preset}"


def register(commands: Any, bench: Any) -> None:
    """Add `study`."""
    del bench
    study = commands.add_parser(
        "study",
        help="one training seed of the study preset (continues an interrupted one), its "
        "summaries exported and the report over every exported seed rebuilt",
    )
    what = study.add_mutually_exclusive_group(required=True)
    what.add_argument("--seed", type=int, help="training seed")
    what.add_argument("--reference", action="store_true",
                      help="instead of a seed: the expert and a stopped ego on the study's "
                      "episodes in both traffic models (v1, v2) into RESULTS/reference/, and "
                      "the report rebuilt")
    study.add_argument("--preset", default="study",
                       help="which study: v1 (study, the default) or the pre-registered v2 "
                       "(study-v2, docs/results/study-v2/PLAN.md)")
    study.add_argument("--runs", help="pipeline runs, one seedN/ each (default "
                       f"{DEFAULT_RUNS.format(preset='PRESET')})")
    study.add_argument("--results", help="exported summaries and the report (default "
                       f"{DEFAULT_RESULTS.format(preset='PRESET')})")
    study.add_argument("--workers", type=int, default=2)
    study.add_argument("--address", help="an existing Ray cluster (default: local Ray)")
    add_device_argument(study, "training and learned policies' evaluation")
    add_stall_argument(study)
    add_tracking_arguments(study)
    study.set_defaults(func=cmd_study)


def cmd_study(args: argparse.Namespace) -> int:
    from didrive.platform.pipeline import preset
    from didrive.platform.study import (
        STUDY_PRESETS,
        rebuild_report,
        run_reference_rows,
        run_study_seed,
    )

    if args.preset not in STUDY_PRESETS:
        raise ValueError(f"--preset: {args.preset!r} is not a study; choose one of "
                         f"{', '.join(STUDY_PRESETS)}")
    runs = Path(args.runs or DEFAULT_RUNS.format(preset=args.preset))
    results = Path(args.results or DEFAULT_RESULTS.format(preset=args.preset))
    if args.reference:
        try:
            written = run_reference_rows(results, workers=args.workers,
                                         address=args.address, study=preset(args.preset))
        except stage_errors() as error:
            print(f"didrive: error: {error}", file=sys.stderr)
            return 1
        written += rebuild_report(results, args.preset)
        for path in written:
            print(f"wrote {path}")
        return 0
    tracking = tracking_from_args(args)
    if not tracking.enabled:
        raise ValueError("study: tracking is part of the study; drop --no-tracking")
    try:
        written = run_study_seed(args.seed, runs, results, tracking,
                                 workers=args.workers, address=args.address,
                                 stall_seconds=args.stall_timeout, device=args.device,
                                 argv=sys.argv[1:], study_preset=args.preset)
    except stage_errors() as error:
        print(f"didrive: error: {error}", file=sys.stderr)
        return 1
    for path in written:
        print(f"wrote {path}")
    print(dashboard_line(tracking))
    return 0
