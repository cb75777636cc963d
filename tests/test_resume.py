"""`didrive train --resume`: a training process killed with SIGKILL between checkpoints
continues from its latest one and ends with the weights, optimiser state and metrics of a run
that was never stopped, bit for bit, for every algorithm; an existing run directory is never
reused silently."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from test_algorithm_contract import SMALL

from didrive.algorithms.checkpoint import read_checkpoint
from didrive.algorithms.registry import ALGORITHM_NAMES, make_config
from didrive.platform.cli import main
from didrive.platform.train import TrainConfig, train

STEPS, CHECKPOINT_EVERY, LOG_EVERY, KILL_AT = 30, 15, 5, 25
"""The kill comes 10 updates after the checkpoint at 15: those updates and their metrics
lines are lost with the process and must be redone exactly."""
RESUME_OVERRIDES: dict[str, dict[str, Any]] = {
    "didrive": {**SMALL["didrive"], "pretrain_steps": 10},  # stage 2 from update 11
    # QGPO staged: the behaviour model frozen at 10, support actions cached from then on
    "qgpo": {"behavior_updates": 10, "critic_start": 10, "support_actions": 4,
             "candidates": 4},
}
KILLED = f"""
import json, os, signal, sys
from didrive.algorithms.registry import make_config
from didrive.platform.train import TrainConfig, train
config, algo, overrides = json.loads(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
def kill(step, algorithm, line):
    if step == {KILL_AT}:
        os.kill(os.getpid(), signal.SIGKILL)
train(TrainConfig(**config), make_config(algo, {{"batch_size": 16}}, overrides), hooks=[kill])
"""


def _config(algo: str, data: Path, out: Path, **extra: Any) -> dict[str, Any]:
    return {"algo": algo, "data": str(data), "out": str(out), "steps": STEPS,
            "checkpoint_every": CHECKPOINT_EVERY, "log_every": LOG_EVERY, "progress": False,
            **extra}


def _overrides(algo: str) -> list[str]:
    return [f"{k}={json.dumps(v) if isinstance(v, list) else v}"
            for k, v in RESUME_OVERRIDES.get(algo, {}).items()]


def _metric_lines(path: Path) -> list[dict[str, Any]]:
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    return [{k: v for k, v in line.items() if k != "updates_per_s"} for line in lines]


def assert_identical_state(have: dict[str, Any], want: dict[str, Any], where: str = "") -> None:
    assert have.keys() == want.keys(), where
    for key, value in want.items():
        if isinstance(value, dict):
            assert_identical_state(have[key], value, f"{where}.{key}")
        elif isinstance(value, torch.Tensor):
            assert torch.equal(have[key], value), f"{where}.{key}"
        else:
            assert have[key] == value, f"{where}.{key}"


@pytest.mark.parametrize("algo", ALGORITHM_NAMES)
def test_sigkill_then_resume_equals_an_uninterrupted_run(
    algo: str, driving_dataset: Path, tmp_path: Path
) -> None:
    overrides = {k: v for k, v in RESUME_OVERRIDES.get(algo, {}).items()}
    algorithm_config = make_config(algo, {"batch_size": 16}, overrides)
    reference = train(TrainConfig(**_config(algo, driving_dataset, tmp_path / "whole")),
                      algorithm_config)

    out = tmp_path / "killed"
    killed = subprocess.run(
        [sys.executable, "-c", KILLED, json.dumps(_config(algo, driving_dataset, out)), algo,
         json.dumps(overrides)], capture_output=True, text=True, timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert (out / "checkpoints" / f"step_{CHECKPOINT_EVERY}.pt").is_file()
    assert not (out / "checkpoint.pt").exists()
    written = [line["step"] for line in _metric_lines(out / "metrics.jsonl")]
    assert written == [5, 10, 15, 20]  # 25's line was not written: the kill came in its hook

    args = ["train", "--algo", algo, "--data", str(driving_dataset), "--out", str(out),
            "--steps", str(STEPS), "--checkpoint-every", str(CHECKPOINT_EVERY),
            "--log-every", str(LOG_EVERY), "--no-progress", "--no-tracking", "batch_size=16",
            *_overrides(algo)]
    assert main([*args, "--resume"]) == 0

    resumed, whole = read_checkpoint(out / "checkpoint.pt"), read_checkpoint(
        reference.checkpoint)  # type: ignore[arg-type]
    assert resumed["step"] == whole["step"] == STEPS
    assert_identical_state(resumed["state"], whole["state"])
    assert _metric_lines(out / "metrics.jsonl") == _metric_lines(tmp_path / "whole" /
                                                                  "metrics.jsonl")


def test_an_existing_run_is_refused_overwritten_or_resumed_never_mixed(
    driving_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    args = ["train", "--algo", "td3_bc", "--data", str(driving_dataset), "--out", str(out),
            "--steps", "10", "--checkpoint-every", "5", "--log-every", "5", "--no-progress",
            "--no-tracking", "batch_size=16"]
    assert main([*args, "--resume"]) == 2  # nothing to resume
    assert "no checkpoint to resume" in capsys.readouterr().err
    assert main(args) == 0
    first = (out / "checkpoint.pt").read_bytes()

    assert main(args) == 2
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--resume" in err and "--overwrite" in err
    assert (out / "checkpoint.pt").read_bytes() == first  # untouched

    assert main([*args, "--resume"]) == 0  # finished: nothing left to do
    assert (out / "checkpoint.pt").read_bytes() == first

    assert main([*args, "--resume", "--seed", "1"]) == 2  # another plan: refused, named
    assert "train.seed = 0" in capsys.readouterr().err
    assert main([*args[:-1], "--resume", "batch_size=16", "alpha=1.0"]) == 2
    assert "algorithm.alpha = 2.5" in capsys.readouterr().err

    (out / "checkpoints" / "step_5.pt").write_bytes(b"")  # a stale file of the earlier run
    assert main([*args, "--overwrite", "--seed", "1"]) == 0
    facts = read_checkpoint(out / "checkpoint.pt")["meta"]
    assert facts["train"]["seed"] == 1
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["step_5.pt"]
    assert read_checkpoint(out / "checkpoints" / "step_5.pt")["meta"]["train"]["seed"] == 1


def test_a_resume_refuses_another_algorithms_run(driving_dataset: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    common = ["--data", str(driving_dataset), "--out", str(out), "--steps", "10",
              "--checkpoint-every", "5", "--log-every", "5", "--no-progress", "--no-tracking",
              "batch_size=16"]
    (out / "checkpoints").mkdir(parents=True)
    assert main(["train", "--algo", "iql", *common]) == 0
    (out / "checkpoint.pt").unlink()
    assert main(["train", "--algo", "td3_bc", "--resume", *common]) == 2
    assert "is a iql checkpoint, this run trains td3_bc" in capsys.readouterr().err


def test_sigterm_on_train_is_one_line_and_the_run_resumes(driving_dataset: Path,
                                                           tmp_path: Path) -> None:
    """`didrive train` stopped by SIGTERM (a preempted node) exits 130 with one line saying how
    to continue, no traceback, and the same command with --resume finishes the run."""
    import time

    out = tmp_path / "run"
    args = ["train", "--algo", "td3_bc", "--data", str(driving_dataset), "--out", str(out),
            "--steps", "3000", "--checkpoint-every", "100", "--log-every", "50",
            "--no-progress", "--no-tracking", "batch_size=16"]
    process = subprocess.Popen([sys.executable, "-m", "didrive.platform.cli", *args],
                               stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 300
    while not (out / "checkpoints" / "step_100.pt").is_file():
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "--resume" in err
    assert not (out / "checkpoint.pt").exists()
    assert main([*args[:-1], "--resume", "batch_size=16"]) == 0
    assert read_checkpoint(out / "checkpoint.pt")["step"] == 3000
    steps = [line["step"] for line in _metric_lines(out / "metrics.jsonl")]
    assert steps == list(range(50, 3001, 50))  # none lost, none twice


def test_only_the_newest_checkpoints_are_kept_and_they_resume(driving_dataset: Path,
                                                              tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["train", "--algo", "td3_bc", "--data", str(driving_dataset), "--out", str(out),
            "--steps", "30", "--checkpoint-every", "5", "--keep-checkpoints", "2",
            "--log-every", "5", "--no-progress", "--no-tracking", "batch_size=16"]
    assert main(args) == 0
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_20.pt",
                                                                       "step_25.pt"]
    (out / "checkpoint.pt").unlink()
    assert main([*args[:-1], "--resume", "batch_size=16"]) == 0  # from 25, to the same end
    assert read_checkpoint(out / "checkpoint.pt")["step"] == 30
