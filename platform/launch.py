"""Start one training run as its config says: in this process (`train.train`) or on
`data_parallel` Ray Train workers (`distributed.train_data_parallel`, which run `train` in each
worker), tracked as an MLflow run or not.

The one entry point of the CLI, the sweep's trials, the pipeline's jobs and reruns. It sits
above both `train` and `distributed`, so the dependency goes one way: the launcher imports the
training loop, the loop never imports the launcher.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from didrive.algorithms.config import to_dict
from didrive.platform.ablation import row_of
from didrive.platform.distributed import TrackedRunRef, check_ready, train_data_parallel
from didrive.platform.tracking import TrackingConfig, metrics_hook, tracked_run, train_params
from didrive.platform.train import (
    CHECKPOINT_NAME,
    CONFIG_NAME,
    METRICS_NAME,
    Hook,
    TrainConfig,
    TrainResult,
    run_facts,
    train,
)


def train_tracked(
    config: TrainConfig,
    algorithm_config: Any,
    tracking: TrackingConfig | None,
    *,
    hooks: Sequence[Hook] = (),
    tags: dict[str, Any] | None = None,
    name: str | None = None,
    started: Callable[[], None] | None = None,
) -> TrainResult:
    """`train` as an MLflow run (params, per-step metrics, config/metrics/checkpoint artifacts),
    named `name` (default train-<algo>-seed<seed>).

    With `tracking` None or disabled the run is not tracked. The artifacts written so far are
    uploaded even when training fails; the run is then FAILED.
    `started()` runs as the training processes start: here at once, or on rank 0 of a
    data-parallel run once its workers got their CPUs (`distributed.train_data_parallel`).
    """
    if config.data_parallel == 1 and started is not None:
        started()
    if tracking is None or not tracking.enabled:
        if config.data_parallel > 1:
            return train_data_parallel(config, algorithm_config, hooks=hooks, started=started)
        return train(config, algorithm_config, hooks=hooks)
    if config.data_parallel > 1:
        check_ready(config, algorithm_config)  # before an MLflow run is opened

    facts = run_facts(config, algorithm_config)
    raw = to_dict(algorithm_config)
    run_tags = {
        "algorithm": config.algo,
        "ablation_row": row_of(raw) if config.algo == "didrive" else None,
        "seed": config.seed,
        "dataset": config.data,
        "dataset_fingerprint": facts["dataset_fingerprint"],
        "run_dir": config.out,
        **(tags or {}),
    }
    name = name or f"train-{config.algo}-seed{config.seed}"
    out = Path(config.out)
    with tracked_run(tracking, "train", name, train_params(facts), run_tags) as run:
        try:
            # MLflow first: a caller's hook may not return (Tune's ASHA stops a trial inside
            # tune.report), and the line it stopped at must be logged already
            def tag_resumed(step: int) -> None:
                if step:
                    run.set_tags({"resumed_from_step": step})

            if config.data_parallel > 1:  # rank 0 reopens the run and logs to it
                ref = TrackedRunRef(tracking.resolved_uri(), run.run_id, run.experiment_id)
                result = train_data_parallel(config, algorithm_config, hooks=hooks, tracked=ref,
                                             started=started)
            else:
                result = train(config, algorithm_config, hooks=[metrics_hook(run), *hooks],
                               on_start=tag_resumed)
            result.run_id = run.run_id
        finally:
            run.log_artifact(out / CONFIG_NAME)
            run.log_artifact(out / METRICS_NAME)
            run.log_artifact(out / CHECKPOINT_NAME, "checkpoints")
            run.log_artifacts(out / "checkpoints", "checkpoints")
    return result
