"""The `didrive` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from didrive.data.layout import OBS_DIM, layout_table
from didrive.platform.allocator import keep_freed_memory
from didrive.platform.commands import DEFAULT_DENSITIES, emit, parse_densities
from didrive.platform.tracking import sigterm_raises
from didrive.platform.world import ENV_IDS
from didrive.platform.world.config import MAP_NAMES, WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.maps import map_info
from didrive.platform.world.policies import ExpertPolicy, make_policy

# Lazy for `didrive --help` (docs/notes/architecture-imports.md): bench.sim, world.rollout,
# world.video.

# -- subcommands ---------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace) -> int:
    """Main job until the pipeline lands: the expert on both maps, a summary and a video each."""
    from didrive.platform.world.video import record_episode

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    densities = parse_densities(args.vehicles)
    report = expert_report(list(MAP_NAMES), densities, args.episodes, args.seed)
    for map_name in MAP_NAMES:
        path = out / f"expert_{map_name}.gif"
        summary = record_episode(
            WorldConfig(map=map_name, vehicles=densities[-1]),
            ExpertPolicy(),
            seed=args.seed,
            path=path,
            max_steps=args.video_steps,
        )
        print(f"video {path}  ({summary.steps} steps, return {summary.episode_return:.1f})")
    (out / "expert_summary.json").write_text(json.dumps(report["results"], indent=2))
    print(f"summary {out / 'expert_summary.json'}")
    return 0


def expert_report(
    maps: list[str], densities: list[int], episodes: int, seed: int
) -> dict[str, Any]:
    """Run the expert for `episodes` per (map, density); print a line per cell as it goes."""
    from didrive.platform.world.rollout import run_episode

    results: list[dict[str, Any]] = []
    for map_name in maps:
        for vehicles in densities:
            env = DrivingEnv(WorldConfig(map=map_name, vehicles=vehicles))
            summaries = [
                run_episode(env, ExpertPolicy(), seed=seed + episode) for episode in range(episodes)
            ]
            env.close()
            cell = summarise(map_name, vehicles, summaries)
            results.append(cell)
            print(
                f"{map_name:7s} {vehicles:3d} vehicles: success {cell['success_rate']:.0%} "
                f"({cell['episodes']} ep), return {cell['mean_return']:.0f}, "
                f"distance {cell['mean_distance']:.0f} m, collisions {cell['collisions']}, "
                f"off-road {cell['offroad']}"
            )
    return {"results": results}


def summarise(map_name: str, vehicles: int, summaries: list) -> dict[str, Any]:
    n = len(summaries)
    return {
        "map": map_name,
        "vehicles": vehicles,
        "episodes": n,
        "success_rate": sum(s.success for s in summaries) / n,
        "mean_return": sum(s.episode_return for s in summaries) / n,
        "mean_distance": sum(s.distance for s in summaries) / n,
        "collisions": sum(s.crashed for s in summaries),
        "offroad": sum(s.offroad for s in summaries),
        "failed_seeds": [s.seed for s in summaries if not s.success],
    }


def cmd_video(args: argparse.Namespace) -> int:
    from didrive.platform.world.video import record_episode

    summary = record_episode(
        WorldConfig(map=args.map, vehicles=args.vehicles),
        make_policy(args.policy),
        seed=args.seed,
        path=Path(args.out),
        max_steps=args.steps,
    )
    print(f"wrote {args.out}: {json.dumps(summary.to_dict())}")
    return 0


def cmd_world_info(args: argparse.Namespace) -> int:
    payload = {
        "env_ids": ENV_IDS,
        "observation_dim": OBS_DIM,
        "observation_layout": layout_table(),
        "maps": {name: dataclasses.asdict(map_info(name)) for name in ENV_IDS},
        "defaults": WorldConfig().to_dict(),
    }
    print(json.dumps(payload, indent=2, default=str))
    return 0


def cmd_bench_expert(args: argparse.Namespace) -> int:
    maps = [part for part in args.maps.split(",") if part]
    report = expert_report(maps, parse_densities(args.vehicles), args.episodes, args.seed)
    lowest = {m: min(c["success_rate"] for c in report["results"] if c["map"] == m) for m in maps}
    report["min_success_rate"] = lowest
    emit([f"lowest success rate per map: {lowest}"], report, args.json)
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from didrive.platform.bench.sim import run_sim_bench

    report = run_sim_bench(
        steps=args.steps, seed=args.seed, densities=parse_densities(args.vehicles)
    )
    emit(report.pop("lines"), report, args.json)
    return 0 if report["identical"] else 1


# -- parser --------------------------------------------------------------------------------------


COMMAND_MODULES: tuple[str, ...] = (
    "collect",
    "data",
    "train",
    "evaluate",
    "report",
    "pipeline",
    "study",
    "sweep",
    "bench_train",
    "bench_policy",
    "bench_eval",
    "bench_steering",
    "bench_device",
    "bench_throughput",
    "bench_allocator",
    "bench_suite",
    "bench_flow",
    "bench_cross_check",
    "bench_data_parallel",
)
"""Modules of didrive.platform.commands whose register(commands, bench) adds subcommands."""


def _add_command_modules(subparsers: Any, bench_kinds: Any) -> None:
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"didrive.platform.commands.{name}")
        module.register(subparsers, bench_kinds)


def _add_bench(subparsers: Any) -> Any:
    bench = subparsers.add_parser("bench", help="benchmarks (human lines; --json adds a JSON line)")
    kinds = bench.add_subparsers(dest="bench", required=True)

    sim = kinds.add_parser("sim", help="stock vs fast simulator, identity and steps/s")
    sim.add_argument("--steps", type=int, default=300, help="steps per (map, density)")
    sim.add_argument("--vehicles", default=DEFAULT_DENSITIES)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--json", action="store_true")
    sim.set_defaults(func=cmd_bench_sim)

    expert = kinds.add_parser("expert", help="expert success rate per map and density")
    expert.add_argument("--maps", default="town03,town05")
    expert.add_argument("--vehicles", default=DEFAULT_DENSITIES)
    expert.add_argument("--episodes", type=int, default=20)
    expert.add_argument("--seed", type=int, default=1000)
    expert.add_argument("--json", action="store_true")
    expert.set_defaults(func=cmd_bench_expert)
    return kinds


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="didrive", description="DiDrive: safe offline RL for autonomous driving"
    )
    subparsers = parser.add_subparsers(dest="command", required=True)

    demo = subparsers.add_parser("demo", help="main job: expert on both maps + videos")
    demo.add_argument("--out", default="runs/demo")
    demo.add_argument("--vehicles", default=DEFAULT_DENSITIES)
    demo.add_argument("--episodes", type=int, default=3)
    demo.add_argument("--video-steps", type=int, default=300)
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=cmd_demo)

    video = subparsers.add_parser("video", help="record a GIF of a policy on a map")
    video.add_argument("--map", default="town03")
    video.add_argument("--vehicles", type=int, default=40)
    video.add_argument("--policy", default="expert")
    video.add_argument("--seed", type=int, default=0)
    video.add_argument("--steps", type=int, default=300)
    video.add_argument("--out", default="runs/video.gif")
    video.set_defaults(func=cmd_video)

    world = subparsers.add_parser("world", help="the driving world")
    world_commands = world.add_subparsers(dest="world", required=True)
    info = world_commands.add_parser("info", help="maps, env ids, observation layout, defaults")
    info.set_defaults(func=cmd_world_info)

    bench_kinds = _add_bench(subparsers)
    _add_command_modules(subparsers, bench_kinds)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    keep_freed_memory()
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func

    try:
        with sigterm_raises():  # a preempted node's SIGTERM unwinds like Ctrl-C
            return func(args)
    except ValueError as error:
        print(f"didrive: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (tracking's handler raises it)
        print("didrive: interrupted; a tracked run ended KILLED", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
