"""A retried Tune trial continues from the checkpoint it last reported, not from update 0."""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch
from mlflow import MlflowClient
from test_reliability_sweep import kill_the_trial_once, runs
from test_resume import assert_identical_state

from didrive.algorithms.checkpoint import read_checkpoint
from didrive.platform.cli import main
from didrive.platform.sweep import restore_trial_checkpoint, trial_checkpoint

SWEEP = """\
name: tiny
algo: td3_bc
data: {path: ds}
train: {steps: 3000, log_every: 10, eval_every: 250, checkpoint_every: 250, eval_episodes: 1,
        eval_max_steps: 10}
overrides: {td3_bc: {batch_size: 32}}
max_failures: 1
grid: {seed: [0]}
"""


def test_a_trial_checkpoint_restored_elsewhere_resumes_bit_for_bit(
    driving_dataset: Path, tmp_path: Path
) -> None:
    """What a trial reports to Tune, put into an empty directory (a retry on another node),
    resumes to the weights of the run that was never stopped."""
    args = ["train", "--algo", "td3_bc", "--data", str(driving_dataset), "--steps", "20",
            "--checkpoint-every", "10", "--log-every", "5", "--no-progress", "--no-tracking"]
    assert main([*args, "--out", str(tmp_path / "whole"), "batch_size=16"]) == 0
    with tempfile.TemporaryDirectory() as folder:
        trial_checkpoint(tmp_path / "whole", 10, Path(folder))
        assert restore_trial_checkpoint(Path(folder), tmp_path / "elsewhere") == 10
        assert restore_trial_checkpoint(Path(folder), tmp_path / "elsewhere") == 0  # not newer
    assert main([*args, "--out", str(tmp_path / "elsewhere"), "--resume", "batch_size=16"]) == 0
    resumed = read_checkpoint(tmp_path / "elsewhere" / "checkpoint.pt")
    whole = read_checkpoint(tmp_path / "whole" / "checkpoint.pt")
    assert_identical_state(resumed["state"], whole["state"])
    assert torch.equal(resumed["state"]["generator"], whole["state"]["generator"])


def test_a_killed_trial_resumes_from_its_last_reported_checkpoint(
    driving_dataset: Path, tmp_path: Path
) -> None:
    import shutil

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    shutil.copytree(driving_dataset, tmp_path / "ds")
    (tmp_path / "sweep.yaml").write_text(SWEEP)
    client = MlflowClient(uri)

    def reported_a_checkpoint() -> bool:  # the 500 report carries the 250 checkpoint
        training = [r for r in runs(uri, "train") if r.info.status == "RUNNING"]
        return any(max((m.step for m in client.get_metric_history(
            r.info.run_id, "eval/return")), default=0) >= 750 for r in training)

    first, retry = kill_the_trial_once(tmp_path, uri, reported_a_checkpoint)
    assert first.info.status == "FAILED" and retry.info.status == "FINISHED"
    resumed = int(retry.data.tags["resumed_from_step"])
    assert resumed >= 500  # not update 0
    history = MlflowClient(uri).get_metric_history(retry.info.run_id, "critic_loss")
    assert min(m.step for m in history) == resumed + 10  # the retry redid nothing before it
    trial = next((tmp_path / "out" / "tiny" / "trials").iterdir())
    steps = [int(line.split(",")[0].split(":")[1]) for line in
             (trial / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(10, 3001, 10))  # every line once
