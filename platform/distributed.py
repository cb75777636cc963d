"""One training run as N data-parallel workers on Ray Train (`TrainConfig.data_parallel`).

`train_data_parallel` runs the one training loop (`didrive.platform.train.train`) on N Ray
Train workers (`TorchTrainer`, a gloo process group on CPUs). Every worker loads the dataset,
builds the same agent from the same seed and draws the same full minibatch, indices and noise
from the same generators; `AgentBase.optimise` gives each its contiguous slice and averages
the gradients (`didrive.algorithms.reducer.GroupReducer`), so the weights stay equal on every
worker and equal one process's on the whole batch up to float rounding.

It stays one run: rank 0 alone writes config.yaml, metrics.jsonl, the checkpoints and the
MLflow metrics (and runs the hooks); the others write nothing. A worker that dies takes the
group down; Ray Train (`FailureConfig(max_failures)`) starts it again, and every worker
continues from the latest step checkpoint exactly as `--resume` does, so no update is lost
or repeated.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import ray
import ray.util
import torch.distributed as dist
from ray._raylet import PlacementGroupID
from ray.util.placement_group import (
    PlacementGroup,
    placement_group_table,
    remove_placement_group,
)

from didrive.algorithms.checkpoint import read_checkpoint
from didrive.algorithms.reducer import GroupReducer
from didrive.algorithms.registry import algorithm_module
from didrive.data.atomic import write_text_atomic
from didrive.platform.raycluster import init_ray
from didrive.platform.tracking import TrackedRun, metrics_hook
from didrive.platform.train import (
    CHECKPOINT_NAME,
    METRICS_NAME,
    Hook,
    TrainConfig,
    TrainResult,
    check_run_dir,
    clear_run,
    continuing,
    train,
)

# Lazy (docs/notes/architecture-imports.md): Ray Train (+1 s after `didrive --help`, which
# loads ray and torch already), mlflow (+2.8 s); only a run's driver and its workers use them.

RESTARTS = 2
"""Times Ray Train starts the worker group again after a worker fails (`FailureConfig`)."""
RAY_TRAIN_DIR = "ray_train"
"""Ray Train's own result folder inside the run directory."""
PLACEMENT_GROUP_NAME = "placement_group"
"""In RAY_TRAIN_DIR: the id of the placement group holding the workers' CPUs (rank 0 writes it
as the workers start; `release_workers`)."""


@dataclasses.dataclass(frozen=True)
class TrackedRunRef:
    """An open MLflow run as rank 0 reopens it (a client does not travel to a worker)."""

    uri: str
    run_id: str
    experiment_id: str


def check_data_parallel(config: TrainConfig, algorithm_config: Any) -> None:
    """The refusals of a data-parallel run, one line each, before Ray or any data is touched
    (the CPUs the cluster has for it: `check_workers_fit`)."""
    workers = config.data_parallel
    batch_size = int(algorithm_config.batch_size)
    if batch_size % workers:
        raise ValueError(f"data-parallel: batch_size {batch_size} does not divide into "
                         f"{workers} workers (each takes an equal share of every minibatch)")
    if not algorithm_module(config.algo).ALGORITHM.data_parallel:
        raise ValueError(f"data-parallel: {config.algo}'s whole-batch statistics are not yet "
                         "routed through the reducer; train it with data_parallel=1")
    if config.compile:
        raise ValueError("data-parallel: compiled steps have no gradient all-reduce; train "
                         "with compile off")
    if config.device not in ("auto", "cpu"):
        raise ValueError(f"data-parallel: trains on CPUs (gloo); device {config.device!r}")


def check_ready(config: TrainConfig, algorithm_config: Any) -> None:
    """Every refusal of a data-parallel run, before any data is loaded or an MLflow run is
    opened: its settings, its run directory, then (Ray started or joined) the cluster's
    CPUs."""
    check_data_parallel(config, algorithm_config)
    check_run_dir(config)
    init_ray(None, os.cpu_count() or 1)
    check_workers_fit(config.data_parallel, config.threads)


def check_workers_fit(workers: int, threads: int) -> None:
    """ValueError in one line when the alive Ray nodes cannot hold `workers` workers of
    `threads` CPUs each (a worker is placed on one node), which Ray Train would wait for
    forever."""
    nodes = [int(node["Resources"].get("CPU", 0)) for node in ray.nodes() if node.get("Alive")]
    room = sum(cpus // threads for cpus in nodes)
    if workers > room:
        raise ValueError(f"data-parallel: {workers} workers × {threads} threads need "
                         f"{workers * threads} CPUs; this Ray cluster has room for {room} such "
                         f"workers ({sum(nodes)} CPUs on {len(nodes)} nodes)")


def train_data_parallel(
    config: TrainConfig,
    algorithm_config: Any,
    *,
    hooks: Sequence[Hook] = (),
    tracked: TrackedRunRef | None = None,
    restarts: int = RESTARTS,
    reducer_type: type[GroupReducer] = GroupReducer,
    started: Callable[[], None] | None = None,
) -> TrainResult:
    """`train` as `config.data_parallel` workers; the hooks run on rank 0 (they travel to it
    pickled). Raises what a worker raised when the restarts are spent. `reducer_type`: the
    workers' reducer (a test passes one whose statistics stay local, to show they matter).
    `started()` runs on rank 0 as the workers start, which may be long after this call
    while they queue for their CPUs (a pipeline job marks its attempt started there)."""
    check_ready(config, algorithm_config)
    out = Path(config.out).resolve()
    if config.existing == "overwrite":  # once, here: the workers then start it fresh
        clear_run(out)
    payload = {"config": dataclasses.replace(config, out=str(out)),
               "algorithm_config": algorithm_config, "hooks": list(hooks), "tracked": tracked,
               "reducer_type": reducer_type, "started": started}
    release_workers(out)
    began = time.perf_counter()
    run_workers(_worker, payload, config.data_parallel, config.threads, out / RAY_TRAIN_DIR,
                restarts)
    return finished_run(out, time.perf_counter() - began)


def run_workers(loop: Callable[[dict[str, Any]], None], payload: dict[str, Any], workers: int,
                threads: int, storage: Path, restarts: int = 0) -> None:
    """`loop(payload)` on `workers` Ray Train workers of `threads` CPUs each, in one gloo
    process group (torch.distributed is initialised when `loop` starts); the group started
    again up to `restarts` times after a worker fails, then what it raised is raised here."""
    from ray.train import FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    trainer = TorchTrainer(
        loop,
        train_loop_config=payload,
        torch_config=TorchConfig(backend="gloo"),
        scaling_config=ScalingConfig(num_workers=workers, use_gpu=False,
                                     resources_per_worker={"CPU": threads}),
        run_config=RunConfig(storage_path=str(storage), name="run",
                             failure_config=FailureConfig(max_failures=restarts)),
    )
    outcome = trainer.fit()
    if outcome.error is not None:
        raise outcome.error


def release_workers(out: Path) -> None:
    """Free the CPUs that an earlier driver of the run in `out`, killed while its workers ran
    (a pipeline job's cancelled or lost attempt), left reserved: the placement group rank 0
    recorded. Ray frees the group of a dead creator (Ray Train's controller, an actor) only
    once the whole Ray job has ended too, and Ray Train's own cleaner asks Ray's State API,
    which a local Ray without the dashboard does not serve; the next attempt would wait for
    those CPUs forever. A group already removed (its job ended, or a finished run) is left."""
    try:
        recorded = (out / RAY_TRAIN_DIR / PLACEMENT_GROUP_NAME).read_text().strip()
    except OSError:
        return
    group = PlacementGroup(PlacementGroupID(bytes.fromhex(recorded)))
    if placement_group_table(group).get("state") not in (None, "REMOVED"):
        remove_placement_group(group)


def finished_run(out: Path, seconds: float) -> TrainResult:
    """The result of a run that rank 0 finished, from its files (what it wrote is the run)."""
    checkpoint = out / CHECKPOINT_NAME
    lines = [json.loads(line) for line in (out / METRICS_NAME).read_text().splitlines()]
    final = {name: value for name, value in lines[-1].items()
             if name != "step" and isinstance(value, float | int)} if lines else {}
    return TrainResult(out=out, steps=int(read_checkpoint(checkpoint)["step"]),
                       checkpoint=checkpoint, final_metrics=final, seconds=seconds)


def _worker(payload: dict[str, Any]) -> None:
    """One worker: agree with rank 0 on fresh start or resume (rank 0 looks at the run
    directory before anyone writes to it), then the training loop with a group reducer."""
    import ray.train

    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    config: TrainConfig = payload["config"]
    if rank == 0:
        group = ray.util.get_current_placement_group()
        if group is not None:
            storage = Path(config.out) / RAY_TRAIN_DIR
            storage.mkdir(parents=True, exist_ok=True)
            write_text_atomic(storage / PLACEMENT_GROUP_NAME, group.id.hex() + "\n")
        if payload["started"] is not None:
            payload["started"]()
    decision = [continuing(Path(config.out)) if rank == 0 else None]
    dist.broadcast_object_list(decision, src=0)
    config = dataclasses.replace(config, existing=decision[0], progress=False)
    hooks: list[Hook] = []
    on_start = None
    if rank == 0:
        hooks = list(payload["hooks"])
        if payload["tracked"] is not None:
            run = _reopen(payload["tracked"])
            hooks = [metrics_hook(run), *hooks]

            def on_start(step: int) -> None:
                if step:
                    run.set_tags({"resumed_from_step": step})

    train(config, payload["algorithm_config"], hooks=hooks, on_start=on_start,
          reducer=payload["reducer_type"](rank, world))


def _reopen(ref: TrackedRunRef) -> Any:
    from mlflow import MlflowClient

    return TrackedRun(MlflowClient(tracking_uri=ref.uri), ref.run_id, ref.experiment_id)
