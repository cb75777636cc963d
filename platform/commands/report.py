"""`didrive report RESULTS... --out DIR [--runs RUN...] [--video CKPT_A CKPT_B]
[--detect-success 0.10] [--detect-return R]`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from didrive.platform.evaluate.driver import PolicySource
from didrive.platform.tracking import resolve_tracking_uri
from didrive.platform.world.config import WorldConfig

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): report, world.video, mlflow.


def register(commands: Any, bench: Any) -> None:
    """Add `report`."""
    del bench
    report = commands.add_parser(
        "report", help="paper tables (Markdown + LaTeX) and figures from stored evaluation results"
    )
    report.add_argument("results", nargs="*", help="evaluation directories (didrive evaluate)")
    report.add_argument("--experiment", help="build from the evaluate runs of this MLflow "
                        "experiment instead (their logged evaluation artifacts)")
    report.add_argument("--tracking-uri", help="MLflow store for --experiment")
    report.add_argument("--rows", default="episodes", choices=ROW_KINDS,
                        help="with --experiment: which evaluate runs (random episodes, branch "
                        "points or a scenario suite's instances; they are reported apart)")
    report.add_argument("--out", required=True)
    report.add_argument("--runs", nargs="*", default=[], help="training run dirs (curves)")
    report.add_argument("--panel-vehicles", type=int, default=60,
                        help="density of the CMCM/RGSE diagnostic panels (paper: complex, 60)")
    report.add_argument("--detect-success", type=float, metavar="RATE",
                        help="print the paired episodes each comparison against DiDrive would "
                        "need for this success difference to be its minimum detectable one "
                        "(80 %% power, two-sided alpha 0.05), e.g. 0.10 for 10 points")
    report.add_argument("--detect-return", type=float, metavar="RETURN",
                        help="the same for a return difference, in return units")
    report.add_argument("--video", nargs=2, metavar=("CKPT_A", "CKPT_B"),
                        help="side-by-side GIF of two checkpoints on the same episode seed")
    report.add_argument("--video-map", default="town03")
    report.add_argument("--video-vehicles", type=int, default=60)
    report.add_argument("--video-seed", type=int, default=0)
    report.add_argument("--video-steps", type=int, default=300)
    report.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from didrive.platform.report import write_report

    out = Path(args.out)
    results = [Path(p) for p in args.results]
    if args.experiment:
        results += download_evaluations(resolve_tracking_uri(args.tracking_uri),
                                        args.experiment, out / "mlflow-results", args.rows)
    if not results:
        raise ValueError("report: give evaluation directories or --experiment NAME")
    detect = detect_targets(args)
    written = write_report(results, out, [Path(p) for p in args.runs], args.panel_vehicles,
                           detect)
    if detect:
        from didrive.platform.report import DETECT_NAME

        print((out / DETECT_NAME).read_text())
    if args.video:
        written.append(side_by_side(args, out))
    for path in written:
        print(f"wrote {path}")
    return 0


def detect_targets(args: argparse.Namespace) -> dict[str, float]:
    """{metric: difference} of `--detect-success` / `--detect-return`; each must be > 0."""
    targets = {metric: value for metric, value in (("success", args.detect_success),
                                                    ("return", args.detect_return))
               if value is not None}
    for metric, value in targets.items():
        if value <= 0 or (metric == "success" and value > 1):
            rate = " and <= 1 (a rate: 0.10 is 10 points)" if metric == "success" else ""
            raise ValueError(f"--detect-{metric}: a difference > 0{rate}, got {value:g}")
    return targets


ROW_KINDS = ("episodes", "branches", "suite")
"""The evaluate runs' `rows` tags (a run logged before the tag existed holds episodes)."""


def download_evaluations(uri: str, experiment: str, target: Path, rows: str = "episodes"
                         ) -> list[Path]:
    """Every FINISHED evaluate run's `evaluation/` artifacts whose rows are `rows`, one
    directory per run."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        raise ValueError(f"--experiment: no experiment {experiment!r} in {uri}")
    runs = client.search_runs(
        [found.experiment_id],
        filter_string="tags.kind = 'evaluate' and attributes.status = 'FINISHED'",
    )
    chosen = [run for run in runs if run.data.tags.get("rows", "episodes") == rows]
    if not chosen:
        raise ValueError(f"--experiment {experiment!r}: no finished evaluate runs of {rows}")
    out = []
    for run in chosen:
        local = target / run.info.run_id
        local.mkdir(parents=True, exist_ok=True)
        client.download_artifacts(run.info.run_id, "evaluation", str(local))
        out.append(local / "evaluation")
    return out


def side_by_side(args: argparse.Namespace, out: Path) -> Path:
    from didrive.platform.world.video import record_side_by_side

    sources = [PolicySource.from_checkpoint(Path(p)) for p in args.video]
    labels = [s.label if s.meta.get("ablation_row") in (None, "E")
              else f"{s.label}[{s.meta['ablation_row']}]" for s in sources]
    policies = [(label, source.build()) for label, source in zip(labels, sources, strict=True)]
    world = WorldConfig(map=args.video_map, vehicles=args.video_vehicles)
    path = out / f"side_by_side_{labels[0]}_vs_{labels[1]}.gif"
    record_side_by_side(world, policies, args.video_seed, path, max_steps=args.video_steps)
    return path
