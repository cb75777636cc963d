"""`didrive train`: one loop for all algorithms, real dataset files, checkpoints, clear errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
import yaml

from didrive.algorithms.base import NonFiniteLossError
from didrive.algorithms.checkpoint import load_checkpoint
from didrive.algorithms.registry import make_config
from didrive.data.layout import OBS_DIM
from didrive.platform.cli import main
from didrive.platform.train import TrainConfig, train

FAST = "td3_bc"
"""The quickest algorithm; the loop is the same code for all seven (the contract test covers
each algorithm's update/act/state)."""


def test_cli_trains_logs_and_checkpoints(driving_dataset: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    code = main([
        "train", "--algo", FAST, "--data", str(driving_dataset), "--out", str(out),
        "--steps", "30", "--log-every", "10", "--checkpoint-every", "20", "--no-progress",
        "batch_size=32",
    ])
    assert code == 0, capsys.readouterr().err
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == [10, 20, 30]
    assert all(line["updates_per_s"] > 0 for line in lines)
    assert all(isinstance(v, float) for line in lines for k, v in line.items() if k != "step")
    facts = yaml.safe_load((out / "config.yaml").read_text())
    assert facts["algorithm"]["batch_size"] == 32
    assert facts["train"]["steps"] == 30
    assert len(facts["dataset_fingerprint"]) == 16
    assert (out / "checkpoints" / "step_20.pt").is_file()
    loaded = load_checkpoint(out / "checkpoint.pt", expect_algorithm=FAST)
    assert loaded.step == 30
    assert loaded.meta["dataset_fingerprint"] == facts["dataset_fingerprint"]
    actions = loaded.algorithm.act(torch.zeros(4, OBS_DIM))
    assert actions.shape == (4, 2)
    assert "checkpoint" in capsys.readouterr().out


def test_bfloat16_training_is_recorded_and_its_checkpoint_acts_in_float32(
    driving_dataset: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "run"
    code = main(["train", "--algo", FAST, "--data", str(driving_dataset), "--out", str(out),
                 "--steps", "20", "--log-every", "10", "--no-progress", "--precision",
                 "bfloat16", "batch_size=32"])
    assert code == 0, capsys.readouterr().err
    facts = yaml.safe_load((out / "config.yaml").read_text())
    assert facts["train"]["precision"] == "bfloat16"
    loaded = load_checkpoint(out / "checkpoint.pt", expect_algorithm=FAST)
    assert loaded.meta["train"]["precision"] == "bfloat16"
    assert all(p.dtype == torch.float32 for p in loaded.algorithm.nets.parameters())
    assert loaded.algorithm.act(torch.zeros(3, OBS_DIM)).dtype == torch.float32
    with pytest.raises(ValueError, match="precision: must be one of float32, bfloat16"):
        TrainConfig(algo=FAST, data="d", out="o", precision="float16")


def test_compiled_training_is_recorded(driving_dataset: Path, tmp_path: Path, capsys) -> None:
    """--compile trains through compiled step graphs (paper-size networks) and says so in
    config.yaml and the checkpoint; the checkpoint acts like any other (tests/test_q_baselines.py
    shows compiled updates equal eager ones)."""
    out = tmp_path / "run"
    code = main(["train", "--algo", FAST, "--data", str(driving_dataset), "--out", str(out),
                 "--steps", "20", "--log-every", "10", "--no-progress", "--compile",
                 "batch_size=32"])
    assert code == 0, capsys.readouterr().err
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == [10, 20]
    assert yaml.safe_load((out / "config.yaml").read_text())["train"]["compile"] is True
    loaded = load_checkpoint(out / "checkpoint.pt", expect_algorithm=FAST)
    assert loaded.meta["train"]["compile"] is True
    assert loaded.algorithm.act(torch.zeros(3, OBS_DIM)).shape == (3, 2)


def test_config_file_then_overrides(tmp_path: Path, capsys) -> None:
    path = tmp_path / "algo.yaml"
    path.write_text(yaml.safe_dump({"batch_size": 64, "alpha": 1.5}))
    code = main(["train", "--algo", FAST, "--config", str(path), "alpha=3.0", "--print-config"])
    assert code == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["batch_size"] == 64
    assert printed["alpha"] == 3.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["batch_sise=32"], "no field 'batch_sise'"),
        (["batch_size=many"], "batch_size: expected an integer"),
        (["--steps", "0"], "steps: must be >= 1"),
        (["--config", "/nonexistent/algo.yaml"], "--config /nonexistent/algo.yaml"),
        # one step: should qgpo ever compile, this fails at once instead of training for long
        (["--algo", "qgpo", "--steps", "1", "--compile"],
         "compile: qgpo's update has no compiled form"),
    ],
)
def test_bad_arguments_are_one_clear_line(
    driving_dataset: Path, tmp_path: Path, capsys, args: list[str], message: str
) -> None:
    code = main(["train", "--algo", FAST, "--data", str(driving_dataset), "--out",
                 str(tmp_path / "run"), "--no-progress", *args])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_missing_dataset_is_named(tmp_path: Path, capsys) -> None:
    code = main(["train", "--algo", FAST, "--data", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "run"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert "nope" in err
    assert "Traceback" not in err


def test_non_finite_training_stops_and_keeps_the_last_good_checkpoint(
    driving_dataset: Path, tmp_path: Path
) -> None:
    """Weights poisoned after update 30 (as a bad gradient would): the next update's loss is
    non-finite, training stops, step_20.pt survives intact and nothing newer is written."""

    def poison(step, algorithm, line):  # type: ignore[no-untyped-def]
        if step == 30:
            with torch.no_grad():
                for parameter in algorithm.trainable_parameters():
                    parameter.fill_(float("nan"))
        return None

    out = tmp_path / "run"
    config = TrainConfig(algo=FAST, data=str(driving_dataset), out=str(out), steps=60,
                         log_every=10, checkpoint_every=20, progress=False)
    with pytest.raises(NonFiniteLossError, match="update 31"):
        train(config, make_config(FAST, {"batch_size": 32}), hooks=[poison])
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_20.pt"]
    assert not (out / "checkpoint.pt").exists()
    good = load_checkpoint(out / "checkpoints" / "step_20.pt")
    assert all(torch.isfinite(p).all() for p in good.algorithm.trainable_parameters())
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert "non-finite" in last["error"]


def test_periodic_evaluation_logs_curves_without_changing_training(
    driving_dataset: Path, tmp_path: Path
) -> None:
    """eval/* metrics every 20 updates from closed-loop episodes; the losses are those of a run
    without evaluation (evaluation reseeds the policy's sampler, then restores it)."""
    algo = make_config(FAST, {"batch_size": 32})
    base = dict(algo=FAST, data=str(driving_dataset), steps=40, log_every=10, progress=False)
    train(TrainConfig(out=str(tmp_path / "plain"), **base), algo)
    train(TrainConfig(out=str(tmp_path / "eval"), eval_every=20, eval_episodes=1,
                      eval_vehicles=20, eval_max_steps=30, **base), algo)
    plain = [json.loads(x) for x in (tmp_path / "plain" / "metrics.jsonl").read_text().split("\n")
             if x]
    evals = [json.loads(x) for x in (tmp_path / "eval" / "metrics.jsonl").read_text().split("\n")
             if x]
    assert [("eval/return" in line) for line in evals] == [False, True, False, True]
    assert all(line["eval/distance"] > 0 for line in evals if "eval/return" in line)
    for a, b in zip(plain, evals, strict=True):
        assert a["critic_loss"] == b["critic_loss"]
    with pytest.raises(ValueError, match="multiple of log-every"):
        TrainConfig(out="x", eval_every=15, **base)


def test_didrive_logs_whether_3dice_steers(driving_dataset: Path, tmp_path: Path) -> None:
    """DiDrive's steering diagnostics (`DiDrive.steering` on a fixed probe of dataset states)
    join the training metrics in stage 2, finite, and not in stage 1; an evaluation row carries
    their episode means (NaN for row A, which has no guidance)."""
    from didrive.algorithms.config import with_overrides
    from didrive.algorithms.didrive import STEERING, Config
    from didrive.platform.evaluate.driver import EvalConfig
    from didrive.platform.evaluate.episode import LearnedPolicy, evaluate_in_process

    small = {"rhdif.width": 16, "rhdif.hidden": 32, "rhdif.blocks": 1, "critics": 2,
             "candidates": 4, "critic.hidden": [32], "value.hidden": [32],
             "guidance.net.hidden": [32], "batch_size": 32, "pretrain_steps": 15}
    config = TrainConfig(algo="didrive", data=str(driving_dataset), out=str(tmp_path / "run"),
                         steps=20, log_every=10, progress=False)
    result = train(config, with_overrides(Config(), small))
    lines = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert not set(STEERING) & set(lines[0])
    assert all(math.isfinite(lines[1][name]) for name in STEERING)
    assert all(math.isfinite(lines[1][f"risky/{name}"]) for name in STEERING)
    assert 0.0 < lines[1]["candidate_w_ess"] <= 1.0
    loaded = load_checkpoint(result.checkpoint)  # type: ignore[arg-type]
    plan = EvalConfig(maps=("town03",), densities=(20,), episodes=1, seed=0, max_steps=25)
    rows = evaluate_in_process(LearnedPolicy(loaded.algorithm), "didrive", plan)
    assert all(math.isfinite(rows[name][0]) for name in STEERING)


def test_training_holds_the_observations_once_and_samples_the_same_minibatches(
    driving_dataset: Path,
) -> None:
    """The training split's transitions index the loaded dataset's observation array in place
    (no copy of it, no next-observation copy), and draw exactly the minibatches that copied
    (s, s') arrays of the split would give."""
    import numpy as np

    from didrive.algorithms.replay import Transitions
    from didrive.data.loader import load_dataset
    from didrive.data.schema import EPISODE_START
    from didrive.platform.train import training_data

    dataset = load_dataset(driving_dataset, 0.3, 0, next_observations=False)
    transitions, _ = training_data(dataset, 0.05)
    assert transitions.states.data_ptr() == torch.from_numpy(dataset.observations).data_ptr()
    rows = dataset.rows("train")
    starts = dataset.episodes[EPISODE_START][dataset.train_mask[dataset.episodes[EPISODE_START]]]
    copied = Transitions.from_arrays(
        dataset.observations[rows], dataset.actions[rows], dataset.rewards[rows],
        dataset.next_observations_at(rows), dataset.terminals[rows].astype(np.float32),
        initial_rows=np.searchsorted(rows, starts), reward_scale=0.05)
    assert transitions.size == copied.size == len(rows)
    for draw in range(3):
        ours = transitions.sample(64, torch.Generator().manual_seed(draw))
        theirs = copied.sample(64, torch.Generator().manual_seed(draw))
        for name in ("observations", "actions", "rewards", "next_observations", "dones",
                     "initial_observations", "rows"):
            assert torch.equal(getattr(ours, name), getattr(theirs, name)), name
    full = transitions.next_observations  # every episode end included, not only sampled ones
    assert torch.equal(full, copied.next_observations)


def test_a_run_stored_before_a_train_field_existed_resumes_with_that_fields_default(
    tmp_path: Path,
) -> None:
    """A run trained before TrainConfig had `optimizer` and `weight_decay` had their defaults:
    its resume is accepted, and a resume under another optimiser is still refused, naming it."""
    import copy
    import dataclasses

    from didrive.platform.train import RunDirError, TrainConfig, check_same_run

    train = dataclasses.asdict(TrainConfig(algo="iql", data="ds", out="run"))
    facts = {"train": train, "algorithm": {"batch_size": 256}, "dataset_fingerprint": "abc"}
    stored = copy.deepcopy(facts)
    del stored["train"]["optimizer"], stored["train"]["weight_decay"]
    check_same_run(stored, facts, tmp_path)
    other = copy.deepcopy(facts)
    other["train"]["optimizer"] = "adamw"
    with pytest.raises(RunDirError, match=r"train\.optimizer = 'adam', this one has 'adamw'"):
        check_same_run(stored, other, tmp_path)


def test_an_address_without_data_parallel_is_refused_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from didrive.platform.cli import main

    assert main(["train", "--algo", "td3_bc", "--data", str(tmp_path / "d"), "--out",
                 str(tmp_path / "run"), "--address", "auto", "--no-tracking"]) == 2
    err = capsys.readouterr().err
    assert "--address: only with --data-parallel N > 1" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()
