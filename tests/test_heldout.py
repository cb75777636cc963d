"""Held-out losses (issue 28): every algorithm's training losses on validation transitions.

`Algorithm.heldout_losses` evaluates the stages `update` trains (`training_stages`) without a
gradient or a step; the training loop logs their mean over fixed validation minibatches as
`heldout/<name>` in metrics.jsonl and MLflow. Checked here: every algorithm reports finite
held-out values of the losses it trains; they are the training formula itself (on the batch and
noise `update` sees, the same numbers); training with them on is bit for bit training with them
off; the keys reach metrics.jsonl and MLflow in a real `didrive train` run; a dataset without
validation episodes is said so, once.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest
import torch
from mlflow.tracking import MlflowClient
from test_algorithm_contract import BATCH, SMALL
from toy_tasks import point_mass

from didrive.algorithms.base import AgentBase, Batch
from didrive.algorithms.checkpoint import read_checkpoint
from didrive.algorithms.registry import ALGORITHM_NAMES, make_algorithm, make_config
from didrive.platform.cli import main
from didrive.platform.train import TrainConfig, heldout_due, train

CASES: dict[str, tuple[str, dict[str, Any]]] = {
    **{name: (name, SMALL[name]) for name in ALGORITHM_NAMES},
    # QGPO with the behaviour model frozen after 2 updates: the support cache fills from
    # training rows, which held-out batches must neither read nor write.
    "qgpo_cached": ("qgpo", {"behavior_updates": 2, "critic_start": 1}),
    "didrive_joint": ("didrive", {**SMALL["didrive"], "stage2_behaviour": True}),
}
UPDATES = 4
"""Enough for TD3-BC's delayed actor, DiDrive's second stage and QGPO's frozen behaviour."""


@pytest.fixture(scope="module")
def task():  # type: ignore[no-untyped-def]
    """Episodes with non-terminal steps, so that every TD target reads a next state."""
    return point_mass(episodes=16, seed=0)


@pytest.fixture(scope="module")
def validation():  # type: ignore[no-untyped-def]
    """Transitions the agents never train on (other episodes of the same task)."""
    return point_mass(episodes=8, seed=7).transitions


def build(case: str, task, seed: int = 0) -> AgentBase:  # type: ignore[no-untyped-def]
    name, overrides = CASES[case]
    algorithm = make_algorithm(name, task.spec, make_config(name, {"batch_size": BATCH},
                                                            overrides), seed=seed)
    assert isinstance(algorithm, AgentBase)
    return algorithm


def state_of(algorithm: AgentBase) -> dict[str, Any]:
    """Everything training reads: weights, optimiser state, counters, the generator, and the
    training-only state (QGPO's support cache, of which the rows filled: the others are
    uninitialised memory)."""
    training = dict(algorithm.training_state())
    if "support_filled" in training:
        training["support_actions"] = training["support_actions"][training["support_filled"]]
    return copy.deepcopy({"state": algorithm.state_dict(), "training": training})


def assert_same_state(have: Any, want: Any, where: str = "") -> None:
    if isinstance(want, dict):
        assert have.keys() == want.keys(), where
        for key in want:
            assert_same_state(have[key], want[key], f"{where}.{key}")
    elif isinstance(want, list | tuple):
        assert len(have) == len(want), where
        for index, (a, b) in enumerate(zip(have, want, strict=True)):
            assert_same_state(a, b, f"{where}[{index}]")
    elif isinstance(want, torch.Tensor):
        assert torch.equal(have, want), where
    else:
        assert have == want, where


@pytest.mark.parametrize("case", list(CASES))
def test_every_algorithm_reports_finite_heldout_losses_and_changes_nothing(
    case: str, task, validation
) -> None:
    algorithm = build(case, task)
    sampler = torch.Generator().manual_seed(0)
    logs = [algorithm.update(task.transitions.sample(BATCH, sampler)) for _ in range(UPDATES)]
    before = state_of(algorithm)
    batch = validation.sample(BATCH, torch.Generator().manual_seed(1))
    heldout = algorithm.heldout_losses(batch, torch.Generator().manual_seed(2))
    trained = {name for log in logs[-2:] for name in log if name.endswith("_loss")}
    assert trained, "update reports its losses"
    assert trained <= set(heldout), f"losses without a held-out value: {trained - set(heldout)}"
    bad = {name: value for name, value in heldout.items() if not math.isfinite(value)}
    assert not bad, bad
    assert_same_state(state_of(algorithm), before)
    again = algorithm.heldout_losses(batch, torch.Generator().manual_seed(2))
    assert again == heldout, "the same batch and noise give the same held-out losses"


@pytest.mark.parametrize("case", list(CASES))
def test_heldout_losses_are_the_training_formula(case: str, task) -> None:
    """On a training batch, with a generator in the state the agent's own is in, the held-out
    losses of the step's first stage are the numbers `update` computes before it steps: the
    same loss functions, the same weights, the same noise. (Later stages run after an earlier
    one stepped, TD3-BC's actor after its critic, so only the first is compared.)"""
    algorithm = build(case, task)
    sampler = torch.Generator().manual_seed(0)
    for _ in range(UPDATES):
        algorithm.update(task.transitions.sample(BATCH, sampler))
    batch = dataclasses.replace(task.transitions.sample(BATCH, sampler), rows=None)
    first = algorithm.training_stages(batch, torch.Generator().manual_seed(9))[0]
    with torch.no_grad():
        first_losses, _ = first.loss_function(*first.inputs)
    noise = torch.Generator()
    noise.set_state(algorithm.generator.get_state())
    heldout = algorithm.heldout_losses(batch, noise)
    trained = copy.deepcopy(algorithm).update(batch)
    for name in first_losses:
        assert heldout[name] == trained[name], name
    # and it bites: other noise gives other numbers
    other = algorithm.heldout_losses(batch, torch.Generator().manual_seed(123))
    if case != "iql":  # IQL's losses draw no noise
        assert any(other[name] != trained[name] for name in first_losses)


@pytest.mark.parametrize("case", list(CASES))
def test_training_with_heldout_losses_is_bit_for_bit_training_without(
    case: str, task, validation
) -> None:
    plain, probed = build(case, task), build(case, task)
    plain_sampler, probed_sampler = (torch.Generator().manual_seed(0) for _ in range(2))
    batches = [validation.sample(BATCH, torch.Generator().manual_seed(1))]
    for _ in range(UPDATES + 1):
        want = plain.update(task.transitions.sample(BATCH, plain_sampler))
        probed.heldout_losses(batches[0], torch.Generator().manual_seed(2))
        assert probed.update(task.transitions.sample(BATCH, probed_sampler)) == want
    assert_same_state(state_of(probed), state_of(plain))


def test_heldout_lines_are_a_function_of_the_step() -> None:
    config = TrainConfig(algo="td3_bc", data="d", out="o", steps=95, log_every=10,
                         eval_loss_every=25)
    due = [step for step in (*range(10, 95, 10), 95) if heldout_due(step, config)]
    assert due == [30, 50, 80, 95]  # the first line at or after 25, 50, 75; the last
    with pytest.raises(ValueError, match="eval-loss-every: must be >= 0"):
        TrainConfig(algo="td3_bc", data="d", out="o", eval_loss_every=-1)
    with pytest.raises(ValueError, match="eval-loss-samples: must be >= 1"):
        TrainConfig(algo="td3_bc", data="d", out="o", eval_loss_samples=0)


def _lines(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_didrive_train_logs_heldout_losses_to_metrics_and_mlflow_and_changes_no_weight(
    driving_dataset: Path, tmp_path: Path, mlflow_store: str, capsys
) -> None:
    runs = {}
    for every in (20, 0):
        out = tmp_path / f"every{every}"
        code = main(["train", "--algo", "td3_bc", "--data", str(driving_dataset), "--out",
                     str(out), "--steps", "30", "--log-every", "10", "--no-progress",
                     "--eval-loss-every", str(every), "--eval-loss-samples", "64",
                     "--experiment", f"t-heldout-{every}", "batch_size=32"])
        assert code == 0, capsys.readouterr().err
        runs[every] = out
    lines = _lines(runs[20])
    assert [line["step"] for line in lines] == [10, 20, 30]
    assert not any(key.startswith("heldout/") for key in lines[0])
    for line in lines[1:]:
        for name in ("critic_loss", "actor_loss", "q_mean"):
            assert math.isfinite(line[f"heldout/{name}"]), name
    assert not any(key.startswith("heldout/") for line in _lines(runs[0]) for key in line)
    # the training columns are the same numbers with and without
    for have, want in zip(lines, _lines(runs[0]), strict=True):
        assert {k: v for k, v in have.items() if not k.startswith("heldout/")
                and k != "updates_per_s"} == {k: v for k, v in want.items()
                                              if k != "updates_per_s"}
    with_losses = read_checkpoint(runs[20] / "checkpoint.pt")["state"]
    assert_same_state(with_losses, read_checkpoint(runs[0] / "checkpoint.pt")["state"])

    client = MlflowClient(tracking_uri=mlflow_store)
    (run,) = client.search_runs([client.get_experiment_by_name("t-heldout-20").experiment_id])
    history = client.get_metric_history(run.info.run_id, "heldout/critic_loss")
    assert [point.step for point in history] == [20, 30]
    assert [point.value for point in history] == [line["heldout/critic_loss"]
                                                 for line in lines[1:]]


def test_a_dataset_without_validation_episodes_says_so_once(
    driving_dataset: Path, tmp_path: Path
) -> None:
    config = TrainConfig(algo="td3_bc", data=str(driving_dataset), out=str(tmp_path / "run"),
                         steps=20, log_every=10, validation_fraction=0.0, progress=False)
    with pytest.warns(UserWarning, match="no validation episodes") as caught:
        train(config, make_config("td3_bc", {"batch_size": 32}))
    assert len([w for w in caught if "validation" in str(w.message)]) == 1
    assert not any(key.startswith("heldout/") for line in _lines(tmp_path / "run")
                   for key in line)


def test_validation_batches_hold_validation_transitions_only(driving_dataset: Path) -> None:
    """The held-out minibatches come from the validation episodes: none of their states is a
    training row's state."""
    from didrive.data.loader import load_dataset
    from didrive.platform.train import heldout_batches, split_transitions

    dataset = load_dataset(driving_dataset, 0.1, 0, next_observations=False)
    validation = split_transitions(dataset, "validation", 1.0)
    assert 0 < validation.size < dataset.size
    batches = heldout_batches(validation, samples=70, batch_size=32, seed=0)
    assert [batch.size for batch in batches] == [32, 32, 32]
    train_states = torch.as_tensor(dataset.observations[dataset.rows("train")])
    for batch in batches:
        assert isinstance(batch, Batch)
        matches = (batch.observations[:, None, :] == train_states[None]).all(-1).any(-1)
        assert not bool(matches.any())


def test_a_delayed_loss_is_averaged_over_the_updates_that_report_it(
    driving_dataset: Path, tmp_path: Path
) -> None:
    """TD3-BC reports actor_loss every other update: a window of two holds one, and its line
    shows that one value (not half of it), as the held-out actor_loss beside it is read."""
    lines = {}
    for log_every in (1, 2):
        out = tmp_path / f"log{log_every}"
        train(TrainConfig(algo="td3_bc", data=str(driving_dataset), out=str(out), steps=4,
                          log_every=log_every, eval_loss_every=0, progress=False),
              make_config("td3_bc", {"batch_size": 32}))
        lines[log_every] = {line["step"]: line for line in _lines(out)}
    assert "actor_loss" not in lines[1][1]
    for step in (2, 4):
        assert lines[2][step]["actor_loss"] == lines[1][step]["actor_loss"]
        critic = (lines[1][step - 1]["critic_loss"] + lines[1][step]["critic_loss"]) / 2
        assert lines[2][step]["critic_loss"] == pytest.approx(critic, rel=1e-12)
