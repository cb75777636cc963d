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

DEFAULT_RUNS = "runs/study"
DEFAULT_RESULTS = "docs/results/study"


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
    study.add_argument("--runs", default=DEFAULT_RUNS,
                       help=f"pipeline runs, one seedN/ each (default {DEFAULT_RUNS})")
    study.add_argument("--results", default=DEFAULT_RESULTS,
                       help=f"exported summaries and the report (default {DEFAULT_RESULTS})")
    study.add_argument("--workers", type=int, default=2)
    study.add_argument("--address", help="an existing Ray cluster (default: local Ray)")
    add_device_argument(study, "training and learned policies' evaluation")
    add_stall_argument(study)
    add_tracking_arguments(study)
    study.set_defaults(func=cmd_study)


def cmd_study(args: argparse.Namespace) -> int:
    from didrive.platform.study import rebuild_report, run_reference_rows, run_study_seed

    if args.reference:
        try:
            written = run_reference_rows(Path(args.results), workers=args.workers,
                                         address=args.address)
        except stage_errors() as error:
            print(f"didrive: error: {error}", file=sys.stderr)
            return 1
        written += rebuild_report(Path(args.results))
        for path in written:
            print(f"wrote {path}")
        return 0
    tracking = tracking_from_args(args)
    if not tracking.enabled:
        raise ValueError("study: tracking is part of the study; drop --no-tracking")
    try:
        written = run_study_seed(args.seed, Path(args.runs), Path(args.results), tracking,
                                 workers=args.workers, address=args.address,
                                 stall_seconds=args.stall_timeout, device=args.device,
                                 argv=sys.argv[1:])
    except stage_errors() as error:
        print(f"didrive: error: {error}", file=sys.stderr)
        return 1
    for path in written:
        print(f"wrote {path}")
    print(dashboard_line(tracking))
    return 0
