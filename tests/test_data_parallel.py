"""Data-parallel training on Ray Train (`TrainConfig.data_parallel`, `platform/distributed.py`):
2 workers (gloo, a local Ray with 2 CPUs) train as one process on the whole minibatch, for
TD3-BC, IQL and DiDrive through both stages; a whole-batch statistic left unreduced breaks
that; a worker killed after a checkpoint is restarted by Ray Train and the run ends as an
uninterrupted one; bad settings are one line before any work."""

from __future__ import annotations

import json
import os
import re
import signal
from pathlib import Path
from typing import Any

import pytest
import torch
from mlflow import MlflowClient
from test_algorithm_contract import SMALL

from didrive.algorithms.checkpoint import read_checkpoint
from didrive.algorithms.reducer import GroupReducer
from didrive.algorithms.registry import make_config
from didrive.platform.cli import main
from didrive.platform.distributed import train_data_parallel
from didrive.platform.train import TrainConfig, train

RAY_WORKER_LOG = re.compile(r"^(\x1b\[[0-9;]*m)?\(\w+ pid=\d+")
"""A worker's log line that Ray forwards to the driver's stderr (colour code, then its name)."""

STEPS, LOG_EVERY, CHECKPOINT_EVERY, KILL_AT, BATCH = 20, 5, 10, 15, 16
OVERRIDES: dict[str, dict[str, Any]] = {
    "td3_bc": {},
    "iql": {},
    "didrive": {**SMALL["didrive"], "pretrain_steps": 8},  # stage 2 from update 9
}
TOLERANCE = 1e-4
"""Largest |Δ| allowed between a weight trained by 2 workers and by one process on the whole
batch: the two sum the same gradient in another order (float32 rounding, ~1e-7 relative per
update), which Adam's g / √v can magnify where a gradient is near 0; 20 updates of lr 3e-4
move a weight by up to 6e-3, so a statistic computed on half the batch shows far above it."""


@pytest.fixture(scope="module", autouse=True)
def local_ray():  # type: ignore[no-untyped-def]
    from didrive.platform.raycluster import init_ray

    started = init_ray(None, 2)
    yield
    if started:
        import ray

        ray.shutdown()


def _config(algo: str, data: Path, out: Path, **extra: Any) -> TrainConfig:
    return TrainConfig(algo=algo, data=str(data), out=str(out), steps=STEPS,
                       log_every=LOG_EVERY, checkpoint_every=CHECKPOINT_EVERY,
                       eval_loss_every=0, progress=False, **extra)


def _algorithm_config(algo: str) -> Any:
    return make_config(algo, {"batch_size": BATCH}, OVERRIDES[algo])


def _weights(out: Path) -> dict[str, torch.Tensor]:
    nets = read_checkpoint(out / "checkpoint.pt")["state"]["nets"]
    return {name: tensor for name, tensor in nets.items() if tensor.is_floating_point()}


def _largest_difference(a: Path, b: Path) -> float:
    first, second = _weights(a), _weights(b)
    assert set(first) == set(second)
    return max(float((first[name] - second[name]).abs().max()) for name in first)


def _metric_lines(out: Path) -> list[dict[str, Any]]:
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in line.items() if k != "updates_per_s"} for line in lines]


@pytest.fixture(scope="module")
def single(driving_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Each algorithm trained by one process on the whole batch: the reference."""
    outs = {}
    for algo in OVERRIDES:
        out = tmp_path_factory.mktemp(f"single-{algo}")
        train(_config(algo, driving_dataset, out), _algorithm_config(algo))
        outs[algo] = out
    return outs


@pytest.fixture(scope="module")
def parallel(driving_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Each algorithm trained by 2 data-parallel workers through `didrive train
    --data-parallel 2`, tracked in MLflow (experiment `dp-<algo>`)."""
    outs = {}
    for algo in OVERRIDES:
        out = tmp_path_factory.mktemp(f"parallel-{algo}") / "run"
        overrides = [f"{k}={json.dumps(v) if isinstance(v, list) else v}"
                     for k, v in OVERRIDES[algo].items()]
        code = main(["train", "--algo", algo, "--data", str(driving_dataset), "--out", str(out),
                     "--steps", str(STEPS), "--log-every", str(LOG_EVERY), "--checkpoint-every",
                     str(CHECKPOINT_EVERY), "--eval-loss-every", "0", "--no-progress",
                     "--data-parallel", "2", "--experiment", f"dp-{algo}",
                     f"batch_size={BATCH}", *overrides])
        assert code == 0
        outs[algo] = out
    return outs


@pytest.mark.parametrize("algo", list(OVERRIDES))
def test_two_workers_train_as_one_process_on_the_whole_batch(
    algo: str, single: dict[str, Path], parallel: dict[str, Path]
) -> None:
    difference = _largest_difference(single[algo], parallel[algo])
    assert difference <= TOLERANCE, f"{algo}: weights differ by {difference}"
    lines, reference = _metric_lines(parallel[algo]), _metric_lines(single[algo])
    assert [line["step"] for line in lines] == [5, 10, 15, 20]  # one file, written once
    for line, expected in zip(lines, reference, strict=True):
        assert set(line) == set(expected)
        for name, value in expected.items():  # the logged losses are the whole batch's
            if name.endswith("_loss"):
                assert line[name] == pytest.approx(value, rel=1e-3, abs=1e-5), name
    client = MlflowClient()  # the session's store (conftest)
    experiment = client.get_experiment_by_name(f"dp-{algo}")
    assert experiment is not None
    (run,) = client.search_runs([experiment.experiment_id])  # one MLflow run
    assert run.info.status == "FINISHED"
    history = client.get_metric_history(run.info.run_id, "updates_per_s")
    assert [point.step for point in history] == [5, 10, 15, 20]  # logged by rank 0 alone


def test_a_whole_batch_statistic_left_unreduced_breaks_the_equivalence(
    driving_dataset: Path, single: dict[str, Path], tmp_path: Path
) -> None:
    """TD3-BC's λ = α / mean|Q| taken over each worker's half only: the weights leave the
    tolerance (so the equivalence test can fail)."""

    class LocalStatistics(GroupReducer):
        def mean(self, x: torch.Tensor) -> torch.Tensor:
            return x.mean()

        def var(self, x: torch.Tensor) -> torch.Tensor:
            return x.var()

    out = tmp_path / "run"
    train_data_parallel(_config("td3_bc", driving_dataset, out, data_parallel=2),
                        _algorithm_config("td3_bc"), reducer_type=LocalStatistics)
    assert _largest_difference(single["td3_bc"], out) > 10 * TOLERANCE


def test_a_killed_worker_is_restarted_from_the_checkpoint_and_the_run_ends_unchanged(
    driving_dataset: Path, parallel: dict[str, Path], tmp_path: Path
) -> None:
    """Rank 0 SIGKILLs itself at update 15, 5 after the checkpoint at 10, on the first
    attempt: Ray Train restarts the group, which continues from update 10."""
    marker = tmp_path / "killed"

    def kill_once(step: int, algorithm: Any, line: dict[str, float]) -> None:
        if step == KILL_AT and not marker.exists():
            marker.write_text("killed")
            os.kill(os.getpid(), signal.SIGKILL)

    out = tmp_path / "run"
    train_data_parallel(_config("td3_bc", driving_dataset, out, data_parallel=2),
                        _algorithm_config("td3_bc"), hooks=[kill_once])
    assert marker.exists()
    assert _metric_lines(out) == _metric_lines(parallel["td3_bc"])
    assert _largest_difference(out, parallel["td3_bc"]) == 0.0


@pytest.mark.parametrize(("extra", "message"), [
    (["--data-parallel", "3"], "batch_size 16 does not divide into 3 workers"),
    (["--data-parallel", "4"], "4 workers × 1 threads need 4 CPUs; this Ray cluster has room "
                               "for 2"),
    (["--data-parallel", "2", "--threads", "2"], "2 workers × 2 threads need 4 CPUs"),
])
def test_bad_settings_are_one_line_before_any_work(
    extra: list[str], message: str, driving_dataset: Path, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "run"
    code = main(["train", "--algo", "td3_bc", "--data", str(driving_dataset), "--out", str(out),
                 "--steps", "4", "--no-progress", *extra, "batch_size=16"])
    error = capsys.readouterr().err.strip()
    assert code != 0
    # the command's own lines: the module's local Ray forwards worker logs of earlier tests'
    # runs to this stderr now and then (`(PlacementGroupCleaner pid=…) …`), which are not ours
    ours = [line for line in error.splitlines() if not RAY_WORKER_LOG.match(line)]
    assert len(ours) == 1 and message in ours[0], error
    assert not out.exists()
