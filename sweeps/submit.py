"""Entry script for running `didrive` on a Ray cluster's head node.

    ray submit sweeps/cluster.yaml sweeps/submit.py -- sweep sweeps/ablation.yaml --size smoke
    ray job submit --address http://127.0.0.1:8265 --working-dir . -- \
        python sweeps/submit.py sweep sweeps/ablation.yaml

It is `didrive` with cluster defaults, each added only when the command line leaves it out:

- `--address auto` for the commands that take one (otherwise `didrive` would start a private
  local Ray on the head instead of using the cluster);
- `--out $DIDRIVE_STORAGE/<command>` when `DIDRIVE_STORAGE` names the shared storage that every
  node mounts (sweeps/cluster.yaml sets it; Tune's `storage_path` is `--out`, and on several
  nodes it must be shared);
- a sweep FILE that does not exist relative to the working directory is looked up among the
  sweep files installed with the package (`ray submit` runs this script in the head's home
  directory, where there is no checkout).

MLFLOW_TRACKING_URI (set on every node by sweeps/cluster.yaml) is read by `didrive` itself.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path

from didrive.platform.cli import main as didrive_main

CLUSTER_COMMANDS = ("collect", "evaluate", "pipeline", "sweep", "rerun", "train")
"""Subcommands that take --address and --out (the ones that run Ray jobs; `train` only with
--data-parallel, its workers spread over the cluster)."""

STORAGE_ENV = "DIDRIVE_STORAGE"


def _has_option(args: Sequence[str], option: str) -> bool:
    return any(arg == option or arg.startswith(option + "=") for arg in args)


def _packaged_sweep(name: str) -> str | None:
    """The installed copy of sweeps/<name>.yaml, if the package ships one."""
    candidate = resources.files("didrive.sweeps") / Path(name).name
    return str(candidate) if candidate.is_file() else None


def cluster_argv(argv: Sequence[str], environ: Mapping[str, str] | None = None) -> list[str]:
    """`didrive` arguments with the cluster defaults filled in (see the module docstring)."""
    environ = os.environ if environ is None else environ
    args = list(argv)
    if not args or args[0] not in CLUSTER_COMMANDS:
        return args
    command = args[0]
    sweep_file = args[1] if command == "sweep" and len(args) > 1 else "-"
    if not sweep_file.startswith("-") and not Path(sweep_file).is_file():
        packaged = _packaged_sweep(sweep_file)
        if packaged is not None:
            args[1] = packaged
    one_process = command == "train" and not _has_option(args, "--data-parallel")
    if not _has_option(args, "--address") and not one_process:
        args += ["--address", "auto"]
    storage = environ.get(STORAGE_ENV)
    if storage and not _has_option(args, "--out"):
        args += ["--out", str(Path(storage) / command)]
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = cluster_argv(sys.argv[1:] if argv is None else argv)
    print("didrive " + " ".join(args), flush=True)
    return didrive_main(args)


if __name__ == "__main__":
    sys.exit(main())
