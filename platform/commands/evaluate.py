"""`didrive evaluate (--checkpoint C | --policy NAME) [--map M,…] [--vehicles …] --out DIR
[--branches [--branch-reference P] [--branch-before S,…] [--branch-random N] [--branch-horizon
T] | --suite [NAME]] [key=value …]`: the overrides change the checkpoint's config for acting
only (settings that keep the weights, e.g. `diffusion.sampler=ddim diffusion.sample_steps=5`,
`guidance_scale=2`); `--branches` scores the method from branch points of a reference policy's
episodes (evaluate/branches.py), one row per point; `--suite` on a scenario suite's staged
instances (evaluate/suite.py), one row per instance."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from didrive.platform.commands import (
    add_device_argument,
    add_existing_arguments,
    emit,
    existing_mode,
    parse_densities,
)
from didrive.platform.evaluate.branches import BranchConfig, BranchRows
from didrive.platform.evaluate.driver import (
    EPISODES,
    EvalConfig,
    EvaluateError,
    PolicySource,
    check_out,
    eval_plan,
    evaluate,
)
from didrive.platform.evaluate.risk import RISK_TTCS
from didrive.platform.evaluate.suite import SUITE_ENV_VEHICLES, SuiteRows
from didrive.platform.raycluster import worker_device
from didrive.platform.tracking import (
    add_tracking_arguments,
    maybe_tracked_run,
    summary_metrics,
    tracking_from_args,
)
from didrive.platform.world.scenarios import DEFAULT_SUITE, SUITES, suite_cells

if TYPE_CHECKING:
    from didrive.platform.evaluate.driver import RowKind


def register(commands: Any, bench: Any) -> None:
    """Add `evaluate`."""
    del bench
    evaluate = commands.add_parser(
        "evaluate", help="closed-loop evaluation on Ray evaluator actors (Parquet + summary)"
    )
    source = evaluate.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a checkpoint written by `didrive train`")
    source.add_argument("--policy", help="a world policy instead (expert, random, uniform, "
                        "stopped)")
    evaluate.add_argument("--label", help="method name in results (default: the algorithm)")
    evaluate.add_argument("--map", default="town03,town05", help="comma-separated maps")
    evaluate.add_argument("--vehicles", help=f"comma-separated densities (default "
                          f"{DEFAULT_DENSITIES}; not with --suite)")
    evaluate.add_argument("--episodes", type=int,
                          help=f"per map and density (default {DEFAULT_EPISODES}); with "
                          "--suite, instances per family and map (default the suite's)")
    evaluate.add_argument("--workers", type=int, default=2)
    evaluate.add_argument("--address", help="an existing Ray cluster (default: local Ray)")
    evaluate.add_argument("--seed", type=int, default=0, help="evaluation seed (paired episodes)")
    evaluate.add_argument("--max-steps", type=int, default=1000)
    evaluate.add_argument("--lockstep", type=int, default=4,
                          help="episodes a learned policy drives side by side, batched")
    evaluate.add_argument("--traffic", default="v2",
                          help="background traffic model: v2 (default) or v1, the world of the "
                          "v1 study, where traffic could drive into a slow ego")
    evaluate.add_argument("--risk-ttc", default=EvalConfig.risk_ttc, choices=RISK_TTCS,
                          help="the TTC of the high-risk metrics: front (the paper's, the "
                          "leader on the route) or conflict (any vehicle's predicted closest "
                          "approach, crossings and merges included); rows carry both TTCs' "
                          "near-collision and warning shares either way")
    evaluate.add_argument("--out", required=True)
    add_existing_arguments(evaluate, "finish the evaluation in --out: rerun only the episode "
                           "groups it has not kept (same settings; the result equals an "
                           "unbroken run)", "evaluation")
    add_device_argument(evaluate, "a learned policy")
    evaluate.add_argument("--group-timeout", type=float,
                          help="seconds an actor may take to run one lockstep group (to start: "
                          "at least 120 s) before it is killed and replaced and the group rerun "
                          "(default: 120 s + 50 ms per episode step of a group)")
    evaluate.add_argument("--no-progress", action="store_true")
    evaluate.add_argument("--json", action="store_true", help="add a JSON line with the summary")
    evaluate.add_argument("overrides", nargs="*", metavar="key=value",
                          help="checkpoint config changes for acting (e.g. diffusion.sampler=ddim)")
    _add_branch_arguments(evaluate)
    evaluate.add_argument_group("scenario suite").add_argument(
        "--suite", nargs="?", const=DEFAULT_SUITE, metavar="NAME",
        help=f"evaluate on a suite's staged instances instead of random episodes (default "
        f"{DEFAULT_SUITE}; one of {', '.join(SUITES)}): one row per instance, `success` its "
        "pass (no collision or off-road, the conflict cleared), summarised per family and "
        "map; --map selects the cells, --episodes the instances per cell")
    evaluate.add_argument("--suite-first", type=int, default=0, metavar="N",
                          help="with --suite: the first instance of every cell (default 0; e.g. "
                          "1000 for a set disjoint from the usual one, to choose a comparator "
                          "on)")
    add_tracking_arguments(evaluate)
    evaluate.set_defaults(func=cmd_evaluate)


BRANCH_FLAGS: dict[str, str] = {
    "reference": "--branch-reference",
    "before_failure": "--branch-before",
    "random_points": "--branch-random",
    "horizon": "--branch-horizon",
}
"""BranchConfig's fields on the command line (their defaults are BranchConfig's)."""


def _add_branch_arguments(parser: argparse.ArgumentParser) -> None:
    default = BranchConfig()
    before = ",".join(f"{s:g}" for s in default.before_failure)
    group = parser.add_argument_group(
        "branched evaluation", "--branches: a reference policy drives each planned episode; "
        "the method drives --branch-horizon steps from the world state at each branch point "
        "(the seconds before each failure of the reference, and random steps drawn from the "
        "episode seed). One row per point (start_step, point); the points depend only on "
        "--seed, the episode and these settings, so rows of methods evaluated in separate "
        "calls pair by (episode, start_step) in `didrive report`. --lockstep is the episodes "
        "per work group.")
    group.add_argument("--branches", action="store_true",
                       help="evaluate from branch points instead of whole episodes")
    group.add_argument("--branch-reference", metavar="POLICY",
                       help=f"world policy that drives to the points (default "
                       f"{default.reference})")
    group.add_argument("--branch-before", metavar="SECONDS",
                       help=f"comma-separated seconds before each failure of the reference "
                       f"(default {before}; 'none': no such points)")
    group.add_argument("--branch-random", metavar="N", type=int,
                       help=f"random points per episode (default {default.random_points})")
    group.add_argument("--branch-horizon", metavar="STEPS", type=int,
                       help=f"steps driven from each point (default {default.horizon})")


DEFAULT_DENSITIES = "20,40,60"
DEFAULT_EPISODES = 100


def row_kind(args: argparse.Namespace) -> RowKind:
    """`driver.EPISODES`, `SuiteRows` for --suite, or `BranchRows` from the --branch-* flags
    (ValueError naming the flag: a bad value, a --branch-* flag without --branches, --suite
    with --branches or --vehicles)."""
    given = {name: getattr(args, flag[2:].replace("-", "_"))
             for name, flag in BRANCH_FLAGS.items()}
    given = {name: value for name, value in given.items() if value is not None}
    if args.suite is not None:
        if args.branches:
            raise ValueError("--suite, --branches: one or the other (a suite's instances are "
                             "short staged episodes already)")
        if args.vehicles is not None:
            raise ValueError("--vehicles: not with --suite (each instance places its own "
                             "background traffic)")
    if not args.branches:
        if given:
            raise ValueError(f"{', '.join(BRANCH_FLAGS[n] for n in given)}: only with --branches")
        if args.suite is None and args.suite_first:
            raise ValueError("--suite-first: only with --suite")
        return EPISODES if args.suite is None else SuiteRows(args.suite, args.suite_first)
    if "before_failure" in given:
        given["before_failure"] = _seconds(given["before_failure"])
    return BranchRows(BranchConfig(**given))


def _seconds(text: str) -> tuple[float, ...]:
    if text.strip().lower() == "none":
        return ()
    try:
        return tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise ValueError(f"--branch-before: comma-separated seconds (or 'none'), got "
                         f"{text!r}") from None


def cmd_evaluate(args: argparse.Namespace) -> int:
    maps = tuple(part.strip() for part in args.map.split(",") if part.strip())
    kind = row_kind(args)
    suite = kind if isinstance(kind, SuiteRows) else None
    densities = (f"{SUITE_ENV_VEHICLES}" if suite else args.vehicles) or DEFAULT_DENSITIES
    episodes = args.episodes or (suite_cells(suite.suite).instances if suite
                                 else DEFAULT_EPISODES)
    config = EvalConfig(
        maps=maps,
        densities=tuple(parse_densities(densities)),
        episodes=episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        lockstep=args.lockstep,
        traffic=args.traffic,
        risk_ttc=args.risk_ttc,
    )
    if args.checkpoint:
        source = PolicySource.from_checkpoint(Path(args.checkpoint), args.label, args.overrides)
    elif args.overrides:
        raise ValueError(f"overrides {' '.join(args.overrides)} apply to a --checkpoint, "
                         f"not to --policy {args.policy}")
    else:
        source = PolicySource.from_world_policy(args.policy, args.label)
    if source.world_policy is None:
        worker_device(args.device, args.address)  # one line before any run or actor starts
    out = Path(args.out)
    existing = existing_mode(args)
    check_out(out, existing, eval_plan(source, config, kind))  # before any run or episode starts
    bar = None if args.no_progress else _bar(sum(len(g) for g in kind.groups(config)))

    params = {"eval.maps": ",".join(maps), "eval.densities": densities,
              "eval.episodes": episodes, "eval.seed": args.seed,
              "eval.max_steps": args.max_steps, "eval.workers": args.workers,
              "eval.lockstep": args.lockstep, "eval.traffic": args.traffic,
              "eval.risk_ttc": args.risk_ttc,
              **{f"eval.{key}": value for key, value in kind.plan().items()}}
    tags = {"method": source.label, "map": ",".join(maps), "density": densities,
            "rows": kind.name,
            **{k: v for k, v in source.meta.items() if k != "checkpoint"},
            "checkpoint": source.meta.get("checkpoint")}
    try:
        with maybe_tracked_run(tracking_from_args(args), "evaluate", f"evaluate-{source.label}",
                               params, tags) as run:
            result = evaluate(
                source,
                config,
                workers=args.workers,
                address=args.address,
                out=out,
                existing=existing,
                group_timeout=args.group_timeout,
                device=args.device,
                kind=kind,
                progress=None if bar is None else lambda done, total: bar.update(done - bar.n),
            )
            if run is not None:
                run.log_metrics(summary_metrics(result.summary), step=0)
                run.log_metrics({"episodes_per_minute": result.episodes_per_minute}, step=0)
                run.log_artifacts(out, "evaluation")
    except EvaluateError as error:
        print(f"didrive: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("didrive: interrupted; the evaluation's MLflow run ended KILLED; finish it with "
              "the same command and --resume", file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    lines = [
        f"{entry['method']} {entry['map']} "
        + (f"{entry['family']}: pass" if suite else f"{entry['vehicles']} vehicles: SR")
        + f" {entry['success']['mean']:.0%} "
        f"[{entry['success']['ci_low']:.0%}, {entry['success']['ci_high']:.0%}], "
        f"reward {entry['return']['mean']:.1f}, distance {entry['distance']['mean']:.0f} m, "
        f"collision {entry['collision']['mean']:.0%}, off-road {entry['offroad']['mean']:.0%}"
        for entry in result.summary
    ]
    ran, kept = result.rows.height - result.kept, f" ({result.kept} kept)" if result.kept else ""
    what = {"branches": "branch points", "suite": "instances"}.get(kind.name, "episodes")
    lines.append(
        f"{result.rows.height} {what}{kept}: {ran} run in {result.seconds:.1f} s "
        f"({result.episodes_per_minute:.1f}/min); results in {args.out}"
    )
    emit(lines, {"summary": result.summary, "failures": result.failures}, args.json)
    return 0


def _bar(total: int) -> Any:
    return tqdm(total=total, desc="evaluate", unit="ep", mininterval=1.0)
