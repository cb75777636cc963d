"""`didrive train --algo A --data PATH --out DIR [--config FILE] [key=value ...]`.

The algorithm's config is its defaults, then the YAML file (the algorithm's nested mapping, or a
run's config.yaml whose `algorithm:` section is used), then dotted `key=value` overrides.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

import yaml

from didrive.algorithms.base import OPTIMIZERS, PRECISIONS, NonFiniteLossError
from didrive.algorithms.config import to_dict
from didrive.algorithms.registry import ALGORITHM_NAMES, COMPILABLE, make_config
from didrive.platform.commands import add_existing_arguments, device_help, existing_mode
from didrive.platform.launch import train_tracked
from didrive.platform.raycluster import init_ray
from didrive.platform.tracking import add_tracking_arguments, tracking_from_args
from didrive.platform.train import RETURN_RANGE, TrainConfig
from didrive.platform.world.scenarios import SUITES


def register(commands: Any, bench: Any) -> None:
    """Add `train` (no benchmarks)."""
    del bench

    train = commands.add_parser(
        "train", help="train an offline RL algorithm on a dataset (checkpoints, metrics.jsonl)"
    )
    train.add_argument("--algo", required=True, choices=ALGORITHM_NAMES)
    train.add_argument("--data", help="dataset directory (manifest.json) or one .h5 shard")
    train.add_argument("--out", help="run directory (config.yaml, metrics.jsonl, checkpoints)")
    train.add_argument("--config", help="YAML file with algorithm settings")
    choices = {"precision": PRECISIONS, "optimizer": tuple(OPTIMIZERS),
               "eval_suite": tuple(SUITES)}
    add_train_config_arguments(train, train_flags(), choices=choices,
                               types={"reward_scale": reward_scale_arg, "eval_suite": str,
                                      "keep_steps": steps_arg})
    add_existing_arguments(train, "continue the run in --out from its latest step checkpoint "
                           "(the same command otherwise; the result equals an uninterrupted "
                           "run)", "run")
    train.add_argument("--address", help="with --data-parallel: the Ray cluster its workers run "
                       "on ('auto', 'ray://head:10001'; default: a local Ray)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.add_argument(
        "--print-config", action="store_true", help="print the resolved algorithm config and exit"
    )
    add_tracking_arguments(train)
    train.add_argument("overrides", nargs="*", metavar="key=value", help="algorithm config fields")
    train.set_defaults(func=cmd_train)


def algorithm_config(args: argparse.Namespace) -> Any:
    raw: dict[str, Any] = {}
    if args.config:
        path = Path(args.config)
        try:
            loaded = yaml.safe_load(path.read_text())
        except OSError as error:
            raise ValueError(f"--config {path}: {error.strerror or error}") from None
        except yaml.YAMLError as error:
            raise ValueError(f"--config {path}: not valid YAML ({error})") from None
        if isinstance(loaded, dict) and isinstance(loaded.get("algorithm"), dict):
            loaded = loaded["algorithm"]
        if not isinstance(loaded, dict):
            raise ValueError(f"--config {path}: expected a mapping of settings")
        raw = loaded
    return make_config(args.algo, raw, args.overrides)


def cmd_train(args: argparse.Namespace) -> int:
    config = algorithm_config(args)
    if args.print_config:
        print(yaml.safe_dump(to_dict(config), sort_keys=False), end="")
        return 0
    if not args.data or not args.out:
        raise ValueError("train: --data and --out are required (unless --print-config)")

    run = TrainConfig(algo=args.algo, data=args.data, out=args.out,
                      progress=not args.no_progress, existing=existing_mode(args),
                      **{name: getattr(args, name) for name in train_flags()})
    if args.address is not None:
        if run.data_parallel == 1:
            raise ValueError("--address: only with --data-parallel N > 1 (a one-process run "
                             "trains here)")
        init_ray(args.address, os.cpu_count() or 1)  # the workers' cluster, joined before
    try:
        tracking = tracking_from_args(args)
        result = train_tracked(run, config, tracking)
    except KeyboardInterrupt:
        print(f"didrive: interrupted; continue with the same command and --resume (from the "
              f"latest checkpoint in {Path(args.out) / 'checkpoints'})", file=sys.stderr)
        return 130
    except NonFiniteLossError as error:
        print(
            f"didrive: error: training stopped: {error}; checkpoints written so far are kept in "
            f"{Path(args.out) / 'checkpoints'}",
            file=sys.stderr,
        )
        return 1
    final = ", ".join(f"{k}={v:.4g}" for k, v in list(result.final_metrics.items())[:6])
    print(f"trained {args.algo} for {result.steps} updates in {result.seconds:.1f} s ({final})")
    print(f"checkpoint {result.checkpoint}")
    print(f"metrics {Path(args.out) / 'metrics.jsonl'}")
    if result.run_id:
        print(f"mlflow run {result.run_id} in {tracking.resolved_uri()} "
              f"(experiment {args.experiment!r}; `mlflow ui --backend-store-uri "
              f"{tracking.resolved_uri()}`)")
    return 0


NOT_FLAGS = ("algo", "data", "out", "progress", "existing")
"""TrainConfig fields whose flags have another shape: --algo, --data and --out are checked
first, --no-progress and --resume / --overwrite say the others differently."""


def train_flags() -> dict[str, str | None]:
    """Every other TrainConfig field, as `--field-name`, with its help (None: the name says it;
    tests/test_cli.py checks that no field is left out)."""
    return {
        "steps": "gradient updates in total",
        "seed": None,
        "reward_scale": "factor on rewards, or return_range (horizon / episode return range "
                        "of the training split, CORL's IQL preprocessing)",
        "validation_fraction": None,
        "log_every": None,
        "checkpoint_every": None,
        "keep_checkpoints": "step checkpoints kept on disk, the newest (0: all)",
        "keep_steps": "comma-separated updates whose step checkpoints are also written and "
                      "kept (a run evaluated at an intermediate point too)",
        "threads": "torch threads, the CPUs the run holds (didrive bench throughput "
                   "measures 1 and 2 for a plan); with --data-parallel, each worker's",
        "data_parallel": "train this one run as N data-parallel workers on Ray Train (each "
                         "the gradient of 1/N of every minibatch, averaged; one run directory "
                         "and MLflow run); not --workers, which elsewhere counts independent "
                         "episode actors",
        "precision": "bfloat16: mixed-precision training (bf16 matmuls, float32 weights)",
        "compile": f"each training step one torch.compile graph ({', '.join(COMPILABLE)}; same "
                   "maths, faster updates after a first-update compile)",
        "optimizer": "each algorithm's reference trains with adam",
        "weight_decay": "L2 under adam, decoupled under adamw",
        "device": device_help("training"),
        "eval_every": "closed-loop evaluation every N updates (eval/* learning curves)",
        "eval_episodes": None,
        "eval_map": None,
        "eval_vehicles": None,
        "eval_max_steps": None,
        "eval_seed": None,
        "eval_suite": "also score a scenario suite's instances at every evaluation (suite/* "
                      "curves: the pass rate and its standard error)",
        "eval_suite_instances": "instances per family and map of --eval-suite",
        "eval_loss_every": "held-out (validation) losses every N updates, heldout/* (0: never)",
        "eval_loss_samples": "validation transitions of the held-out losses",
    }


def add_train_config_arguments(
    parser: argparse.ArgumentParser, helps: dict[str, str | None],
    choices: dict[str, Any], types: dict[str, Any],
) -> None:
    """`--field-name` for each TrainConfig field in `helps`, its type and default taken from the
    dataclass (a bool field is an on/off switch), so the CLI cannot drift from the config."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    for name, text in helps.items():
        default = defaults[name]
        flag = "--" + name.replace("_", "-")
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                                help=text)
            continue
        parser.add_argument(flag, type=types.get(name, type(default)), default=default,
                            choices=choices.get(name),
                            help=f"{text + ' ' if text else ''}(default {default})")


def steps_arg(text: str) -> tuple[int, ...]:
    """'6500,12000' -> (6500, 12000)."""
    try:
        return tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"comma-separated update counts, got {text!r}") from None


def reward_scale_arg(text: str) -> float | str:
    """A number, or the name of a scale resolved from the dataset."""
    if text.replace("-", "_") == RETURN_RANGE:
        return RETURN_RANGE
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a number or {RETURN_RANGE}, got {text!r}") from None
