"""Scripted reruns: a logged training run from its config, or a slice of a sweep's grid.

`rerun_run` downloads the run's `config.yaml` artifact (the resolved training and algorithm
configs) and trains again with exactly those settings, logging a new run tagged `rerun_of`.
`rerun_slice` runs the grid points of a sweep file that match `key=value,...` as a new sweep
(named `<sweep>-rerun-<slice>`), so a single ablation cell can be repeated on demand.
"""

from __future__ import annotations

import tempfile
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import yaml

from didrive.platform.sweep import load_sweep, run_sweep
from didrive.platform.tracking import TrackingConfig

# Lazy (docs/notes/architecture-imports.md): mlflow, torch (train, launch, registry).


def rerun_run(run_id: str, out: Path, tracking: TrackingConfig) -> tuple[str, Path]:
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    from didrive.algorithms.registry import make_config
    from didrive.platform.launch import train_tracked
    from didrive.platform.train import CONFIG_NAME, TrainConfig

    client = MlflowClient(tracking_uri=tracking.resolved_uri())
    try:
        run = client.get_run(run_id)
    except MlflowException:
        raise ValueError(f"rerun: no run {run_id!r} in {tracking.resolved_uri()}") from None
    if run.data.tags.get("kind") != "train":
        raise ValueError(f"rerun: run {run_id} is a {run.data.tags.get('kind')!r} run; "
                         "reruns re-execute training runs")
    with tempfile.TemporaryDirectory() as tmp:
        local = client.download_artifacts(run_id, CONFIG_NAME, tmp)
        facts = yaml.safe_load(Path(local).read_text())
    known = {f.name for f in fields(TrainConfig)}
    train = TrainConfig(**{k: v for k, v in facts["train"].items() if k in known})
    target = Path(out) / f"rerun-{run_id[:8]}"
    train = replace(train, out=str(target), progress=False, existing="refuse")
    algorithm = make_config(train.algo, facts["algorithm"])
    result = train_tracked(train, algorithm, tracking, tags={"rerun_of": run_id})
    assert result.run_id is not None
    return result.run_id, target


def parse_slice(text: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"--only {text!r}: expected key=value[,key=value...]")
        out[key.strip()] = yaml.safe_load(value)
    return out


def rerun_slice(
    path: Path, only: str, size: str, out: Path, tracking: TrackingConfig, address: str | None
) -> Any:
    sweep = load_sweep(path, size)
    wanted = parse_slice(only)
    unknown = sorted(set(wanted) - set(sweep.grid))
    if unknown:
        raise ValueError(f"--only: {', '.join(unknown)} not in the grid of {path} "
                         f"({', '.join(sweep.grid)})")
    grid = dict(sweep.grid)
    for key, value in wanted.items():
        if value not in grid[key]:
            raise ValueError(f"--only {key}={value}: not a grid value ({grid[key]})")
        grid[key] = [value]
    label = "-".join(f"{k}{v}" for k, v in wanted.items()) or "all"
    sliced = replace(sweep, name=f"{sweep.name}-rerun-{label}", grid=grid)
    return run_sweep(sliced, out, tracking, address=address)
