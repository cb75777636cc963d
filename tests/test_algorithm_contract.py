"""The contract all seven algorithms meet, checked the same way for each.

Finite losses; every trainable parameter changes; `act` shape and range; save -> load gives
identical actions; same seed => identical losses and actions (and another seed does not);
poisoned weights stop `update` with NonFiniteLossError; the config round-trips through a dict.
The behaviour checks run on every available device (the CPU always, CUDA where there is one),
and a checkpoint saved on one device acts the same on another.
bf16 mixed-precision training keeps every weight, gradient and optimiser state float32, replays
a seed, and stays near the float32 run.
Small networks keep this fast; the algorithms' own tests show learning at realistic settings.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import torch
from toy_tasks import multimodal_bandit

from didrive.algorithms.base import AgentBase, NonFiniteLossError
from didrive.algorithms.checkpoint import load_checkpoint, save_checkpoint
from didrive.algorithms.config import from_dict, to_dict
from didrive.algorithms.registry import ALGORITHM_NAMES, make_algorithm, make_config

SMALL: dict[str, dict[str, Any]] = {
    "didrive": {
        "pretrain_steps": 2,
        "rhdif.width": 16,
        "rhdif.hidden": 32,
        "rhdif.blocks": 1,
        "rhdif.time_dim": 8,
        "rgse.risk_hidden": 8,
        "cmcm.heads": 2,
        "critic.hidden": [32, 32],
        "value.hidden": [32, 32],
        "guidance.net.hidden": [32, 32],
        "guidance.time_dim": 8,
        "critics": 2,
        "candidates": 4,
    },
    "iql": {},
    "cql": {},
    "optidice": {},
    "td3_bc": {},
    "qgpo": {},
    "diffusion_ql": {},
}
"""Per algorithm: dotted overrides that shrink networks and pass every stage within UPDATES."""
UPDATES = 4
"""Updates per check: enough for TD3-BC's delayed actor and DiDrive's second stage."""
BATCH = 16


def test_every_algorithm_is_covered() -> None:
    assert set(SMALL) == set(ALGORITHM_NAMES)


@pytest.fixture(scope="module")
def task():  # type: ignore[no-untyped-def]
    return multimodal_bandit(n=256, seed=0)


NO_CUDA = pytest.mark.skipif(not torch.cuda.is_available(),
                             reason="no CUDA device on this machine")
DEVICES = ["cpu", pytest.param("cuda", marks=NO_CUDA)]


def build(name: str, task, seed: int = 0, precision: str = "float32",  # type: ignore[no-untyped-def]
          device: str = "cpu") -> AgentBase:
    config = make_config(name, {"batch_size": BATCH}, SMALL[name])
    algorithm = make_algorithm(name, task.spec, config, seed=seed, precision=precision)
    assert isinstance(algorithm, AgentBase)
    algorithm.to(device)
    return algorithm


def run_updates(algorithm: AgentBase, task, seed: int = 0) -> list[dict[str, float]]:  # type: ignore[no-untyped-def]
    generator = torch.Generator().manual_seed(seed)
    transitions = task.transitions.placed(algorithm.device)
    return [algorithm.update(transitions.sample(BATCH, generator)) for _ in range(UPDATES)]


def states(task, n: int = 8, device: str | torch.device = "cpu") -> torch.Tensor:  # type: ignore[no-untyped-def]
    return torch.as_tensor(task.observations[:n]).to(device)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_finite_losses_and_every_parameter_changes(name: str, task, device: str) -> None:
    algorithm = build(name, task, device=device)
    named = algorithm.nets.named_parameters()
    before = {n: p.detach().clone() for n, p in named if p.requires_grad}
    logs = run_updates(algorithm, task)
    assert all(logs), "update returns its diagnostics"
    for log in logs:
        for key, value in log.items():
            assert isinstance(value, float), key
            assert torch.isfinite(torch.tensor(value)), f"{key}={value}"
    unchanged = [
        n for n, p in algorithm.nets.named_parameters()
        if p.requires_grad and torch.equal(p.detach(), before[n])
    ]
    assert not unchanged, f"parameters that never changed: {unchanged}"
    assert algorithm.updates == UPDATES


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_act_shape_and_range(name: str, task, device: str) -> None:
    algorithm = build(name, task, device=device)
    run_updates(algorithm, task)
    for deterministic in (True, False):
        actions = algorithm.act(states(task, 5, algorithm.device), deterministic=deterministic)
        assert actions.device == algorithm.device
        assert actions.shape == (5, 2)
        assert actions.dtype == torch.float32
        assert bool(((actions >= -1) & (actions <= 1)).all())
        assert not actions.requires_grad


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_save_load_gives_identical_actions(name: str, task, tmp_path: Path) -> None:
    algorithm = build(name, task)
    run_updates(algorithm, task)
    path = save_checkpoint(tmp_path / "c.pt", algorithm, step=UPDATES)
    expected = algorithm.act(states(task), deterministic=False)
    loaded = load_checkpoint(path, expect_algorithm=name)
    assert loaded.step == UPDATES
    torch.testing.assert_close(loaded.algorithm.act(states(task), deterministic=False), expected,
                               rtol=0, atol=0)
    # Training continues identically too (optimiser state and generator were restored).
    generator = torch.Generator().manual_seed(5)
    batch = task.transitions.sample(BATCH, generator)
    assert loaded.algorithm.update(batch) == algorithm.update(batch)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_same_seed_same_run_other_seed_other_run(name: str, task, device: str) -> None:
    first, second, other = (build(name, task, seed, device=device) for seed in (1, 1, 2))
    assert run_updates(first, task) == run_updates(second, task)
    obs = states(task, device=device)
    torch.testing.assert_close(first.act(obs), second.act(obs), rtol=0, atol=0)
    run_updates(other, task)
    assert not torch.equal(first.act(obs), other.act(obs))


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_to_moves_every_tensor_of_the_state(name: str, task) -> None:
    """After `to(device)` every network tensor and optimiser state is there (checked with
    PyTorch's data-less meta device, which any machine has); the generator stays a CPU one."""
    algorithm = build(name, task)
    run_updates(algorithm, task)  # the optimisers hold state now
    algorithm.to("meta")
    state = algorithm.state_dict()
    tensors = [*state["nets"].values(),
               *_float_tensors([opt["state"] for opt in state["optimizers"].values()])]
    assert tensors and {t.device.type for t in tensors} == {"meta"}
    assert algorithm.device == torch.device("meta")
    assert algorithm.generator.device == torch.device("cpu")


CROSSINGS = [pytest.param("cpu", "cuda", marks=NO_CUDA), pytest.param("cuda", "cpu", marks=NO_CUDA)]


@pytest.mark.parametrize(("saved_on", "loaded_on"), CROSSINGS)
@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_checkpoint_saved_on_one_device_acts_the_same_on_another(
    name: str, task, tmp_path: Path, saved_on: str, loaded_on: str
) -> None:
    """The same noise on both (CPU generators), so the actions differ by rounding only."""
    algorithm = build(name, task, device=saved_on)
    run_updates(algorithm, task)
    path = save_checkpoint(tmp_path / "c.pt", algorithm, step=UPDATES)
    expected = algorithm.act(states(task, device=saved_on), deterministic=False).cpu()
    loaded = load_checkpoint(path, expect_algorithm=name).algorithm
    loaded.to(loaded_on)
    acted = loaded.act(states(task, device=loaded_on), deterministic=False).cpu()
    torch.testing.assert_close(acted, expected, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_poisoned_weights_stop_the_update(name: str, task) -> None:
    algorithm = build(name, task)
    run_updates(algorithm, task)
    with torch.no_grad():
        for parameter in algorithm.trainable_parameters():
            parameter.fill_(float("nan"))
    generator = torch.Generator().manual_seed(0)
    with pytest.raises(NonFiniteLossError, match="non-finite loss"):
        algorithm.update(task.transitions.sample(BATCH, generator))


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_config_round_trips(name: str) -> None:
    config = make_config(name, {}, SMALL[name])
    assert from_dict(type(config), copy.deepcopy(to_dict(config))) == config
    assert config.batch_size > 0


def _float_tensors(value: Any) -> list[torch.Tensor]:
    if isinstance(value, torch.Tensor):
        return [value] if value.is_floating_point() else []
    if isinstance(value, dict):
        return [t for item in value.values() for t in _float_tensors(item)]
    if isinstance(value, list | tuple):
        return [t for item in value for t in _float_tensors(item)]
    return []


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_bfloat16_mixed_precision_contract(name: str, task) -> None:
    """Every stage runs under autocast: finite float losses, float32 weights, gradients and
    optimiser state, every parameter changes, a seed replays; the first update's losses are
    those of float32 to bf16 accuracy but not identical (autocast really ran)."""
    mixed, exact = build(name, task, precision="bfloat16"), build(name, task)
    before = {n: p.detach().clone() for n, p in mixed.nets.named_parameters() if p.requires_grad}
    logs = run_updates(mixed, task)
    exact_logs = run_updates(exact, task)
    for log in logs:
        assert all(isinstance(v, float) and torch.isfinite(torch.tensor(v)) for v in log.values())
    first, exact_first = logs[0], exact_logs[0]
    losses = [key for key in first if key.endswith("_loss")]
    assert losses and any(first[key] != exact_first[key] for key in losses)
    for key in losses:
        assert abs(first[key] - exact_first[key]) <= 0.05 * abs(exact_first[key]) + 0.02, key
    unchanged = [n for n, p in mixed.nets.named_parameters()
                 if p.requires_grad and torch.equal(p.detach(), before[n])]
    assert not unchanged, f"parameters that never changed: {unchanged}"
    tensors = [*mixed.nets.parameters(), *mixed.nets.buffers(),
               *(p.grad for p in mixed.nets.parameters() if p.grad is not None),
               *_float_tensors([opt.state_dict()["state"] for opt in mixed.optimizers.values()])]
    assert {t.dtype for t in tensors} == {torch.float32}
    assert run_updates(build(name, task, precision="bfloat16"), task) == logs
    assert mixed.act(states(task)).dtype == torch.float32


def test_unknown_precision_is_refused(task) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="precision: must be one of float32, bfloat16"):
        build("td3_bc", task, precision="float16")
