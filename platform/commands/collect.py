"""`didrive collect` (offline dataset with Ray collector actors) and `didrive bench collect`."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

from didrive.algorithms.config import flatten
from didrive.platform.commands import add_existing_arguments, emit_report, existing_mode
from didrive.platform.provenance import dataset_fingerprint
from didrive.platform.tracking import add_tracking_arguments, maybe_tracked_run, tracking_from_args

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): collect (Ray), bench.collect.

PRESET_NAMES = ("tiny", "paper")
OVERRIDES: dict[str, str] = {
    "map": "map",
    "vehicles": "densities",
    "episodes": "episodes",
    "seed": "seed",
    "expert_fraction": "expert_fraction",
    "shard_episodes": "shard_episodes",
    "max_steps": "max_steps",
    "traffic": "traffic",
    "background_speeds": "background_speeds",
    "scenario_fraction": "scenario_fraction",
    "scenario_suite": "scenario_suite",
    "expert_prediction": "expert_prediction",
}
"""CLI argument -> CollectConfig field; a flag given on the command line overrides the preset."""


def parse_density_list(text: str) -> tuple[int, ...]:
    """'20,40,60' -> (20, 40, 60); ValueError naming --vehicles for anything else."""
    try:
        values = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ValueError(f"--vehicles: expected comma-separated integers, got {text!r}") from None
    if not values:
        raise ValueError(f"--vehicles: expected comma-separated integers, got {text!r}")
    return values


def parse_speed_range(text: str) -> tuple[float, float]:
    """'2,12' -> (2.0, 12.0); ValueError naming --background-speeds for anything else (the
    range itself is checked by CollectConfig)."""
    try:
        low, high = (float(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"--background-speeds: expected LOW,HIGH in m/s, got {text!r}") from None
    return low, high


PARSERS: dict[str, Any] = {"vehicles": parse_density_list,
                           "background_speeds": parse_speed_range}
"""CLI argument -> its text's parser (the others arrive typed by argparse)."""


def resolve_config(args: argparse.Namespace) -> Any:
    """The CollectConfig of a `collect` command line: the preset (if any) plus explicit flags."""
    from didrive.platform.collect import PRESETS, CollectConfig

    if args.preset is None and args.episodes is None:
        raise ValueError("--episodes: required unless a --preset is given")
    values: dict[str, Any] = {}
    for argument, field in OVERRIDES.items():
        value = getattr(args, argument)
        if value is not None:
            parse = PARSERS.get(argument)
            values[field] = parse(value) if parse else value
    base = PRESETS[args.preset] if args.preset else CollectConfig()
    return dataclasses.replace(base, **values)


def cmd_collect(args: argparse.Namespace) -> int:
    from didrive.platform.collect import CollectError, RunOptions, collect, format_seconds

    config = resolve_config(args)
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    options = RunOptions(
        workers=workers,
        address=args.address,
        existing=existing_mode(args),
        progress=not args.no_progress,
        shard_timeout=args.shard_timeout,
    )

    out = Path(args.out)
    params = flatten({"collect": config.to_dict(), "run": {"workers": workers,
                                                           "existing": options.existing}})
    tags = {"map": config.map, "density": ",".join(map(str, config.densities)),
            "seed": config.seed, "dataset": str(out)}
    try:
        with maybe_tracked_run(tracking_from_args(args), "collect", f"collect-{out.name}",
                               params, tags) as run:
            result = collect(config, out, options)
            if run is not None:
                run.set_tags({"dataset_fingerprint": dataset_fingerprint(out)})
                run.log_metrics({"episodes": result.manifest.total_episodes,
                                 "steps": result.manifest.total_steps,
                                 "steps_per_s": result.steps_per_s,
                                 "failed_attempts": len(result.failures)}, step=0)
                run.log_artifact(out / "manifest.json")
    except CollectError as error:
        print(f"didrive: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            f"didrive: interrupted; {out} keeps only complete shards, finish with --resume",
            file=sys.stderr,
        )
        return 130
    manifest = result.manifest
    print(
        f"dataset {out}: {manifest.total_episodes} episodes, {manifest.total_steps:,} steps in "
        f"{len(manifest.shards)} shards ({len(result.shards_written)} written, "
        f"{len(result.shards_kept)} kept); this run {result.steps:,} steps in "
        f"{format_seconds(result.seconds)} ({result.steps_per_s:,.0f} steps/s)"
        + (f"; {len(result.failures)} failed attempt(s) redone" if result.failures else "")
    )
    return 0


def cmd_bench_collect(args: argparse.Namespace) -> int:
    from didrive.platform.bench.collect import run_collect_bench

    report = run_collect_bench(
        episodes=args.episodes,
        max_steps=args.max_steps,
        densities=parse_density_list(args.vehicles),
        seed=args.seed,
        shard_episodes=args.shard_episodes,
        repeats=args.repeats,
    )

    emit_report(report, args.json)
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add `collect` to the top-level commands and `collect` to `didrive bench`."""
    collect = commands.add_parser(
        "collect",
        help="collect an offline dataset with Ray collector actors (HDF5 shards + manifest)",
        description="Episodes are planned from --seed alone (seeds, densities, policy labels); "
        "shards are written atomically and the manifest after each, so an interrupted run "
        "finishes with --resume. Flags override the --preset's values.",
    )
    collect.add_argument("--out", required=True, help="dataset directory")
    collect.add_argument("--preset", choices=PRESET_NAMES, help="tiny (CI) or paper (>7k ep)")
    collect.add_argument("--map", help="town03 (training, default) or town05")
    collect.add_argument("--vehicles", help="densities, comma-separated (default 20,40,60)")
    collect.add_argument("--episodes", type=int, help="episodes (required without --preset)")
    collect.add_argument("--seed", type=int, help="dataset seed (default 0)")
    collect.add_argument("--expert-fraction", type=float, help="expert share (default 0.8)")
    collect.add_argument("--shard-episodes", type=int, help="episodes per shard (default 50)")
    collect.add_argument("--max-steps", type=int, help="episode horizon (default 1000)")
    collect.add_argument("--traffic", help="background traffic model: v2 (default) or v1, the "
                         "world datasets before 2026-12-23 were collected in")
    collect.add_argument("--background-speeds", metavar="LOW,HIGH",
                         help="background target speeds drawn uniformly in this range [m/s] "
                         "(default the world's 4,6.5: traffic at about the ego's pace; wider "
                         "gives closing and slow traffic, a heavier-tailed dataset)")
    collect.add_argument("--scenario-fraction", type=float,
                         help="share of episodes staged from --scenario-suite's families on "
                         "--map instead of a random scene (default 0; instances no evaluation "
                         "runs)")
    collect.add_argument("--scenario-suite", help="the suite staged episodes come from "
                         "(default safety-v2)")
    collect.add_argument("--expert-prediction", choices=("straight", "route"),
                         help="how the expert predicts other vehicles: straight (default, every "
                         "dataset before 2026-12-24) or route, along their planned lanes")
    collect.add_argument("--workers", type=int, help="collector actors (default: CPU count)")
    collect.add_argument("--address", help="existing Ray cluster (default: start a local Ray)")
    add_existing_arguments(collect, "finish an interrupted --out: keep its complete shards "
                           "(same plan) and collect the rest", "dataset")
    collect.add_argument("--no-progress", action="store_true", help="no progress bar")
    collect.add_argument(
        "--shard-timeout",
        type=float,
        default=None,
        help="seconds before a shard's actor is presumed stuck, killed and the shard redone",
    )

    add_tracking_arguments(collect)
    collect.set_defaults(func=cmd_collect)

    kind = bench.add_parser(
        "collect", help="collection steps/s with 1 and 2 workers, scaling, bare env rate"
    )
    kind.add_argument("--episodes", type=int, default=12, help="episodes per run")
    kind.add_argument("--max-steps", type=int, default=200, help="episode horizon")
    kind.add_argument("--vehicles", default="40", help="densities, comma-separated")
    kind.add_argument("--shard-episodes", type=int, default=6,
                      help="episodes per shard (6: two shards of 12 episodes, one per worker)")
    kind.add_argument("--repeats", type=int, default=2, help="best of this many runs each")
    kind.add_argument("--seed", type=int, default=0)
    kind.add_argument("--json", action="store_true")
    kind.set_defaults(func=cmd_bench_collect)
