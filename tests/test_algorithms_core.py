"""The shared core: config parsing, batched ensembles, EMA, the diffusion schedule and samplers."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch

from didrive.algorithms.config import ConfigError, flatten, from_dict, to_dict, with_overrides
from didrive.algorithms.diffusion import (
    Diffusion,
    DiffusionConfig,
    MLPDenoiser,
    MLPDenoiserConfig,
)
from didrive.algorithms.nets import CriticEnsemble, MLPConfig, ema_update, mlp


@dataclass(frozen=True)
class _Inner:
    enabled: bool = True
    width: int = 8


@dataclass(frozen=True)
class _Outer:
    lr: float = 3e-4
    inner: _Inner = field(default_factory=_Inner)
    mode: str = "a"


def test_config_round_trip_and_overrides() -> None:
    config = with_overrides(_Outer(), ["inner.enabled=false", "lr=1e-3"])
    assert config == _Outer(lr=1e-3, inner=_Inner(enabled=False))
    assert from_dict(_Outer, to_dict(config)) == config
    assert flatten(to_dict(config)) == {"lr": 1e-3, "inner.enabled": False, "inner.width": 8,
                                        "mode": "a"}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("inner.enabeld=false", "no field 'enabeld' in inner"),
        ("lr=fast", "lr: expected a number"),
        ("inner.width=2.5", "inner.width: expected an integer"),
        ("inner=3", "is a section"),
        ("lr", "expected key=value"),
    ],
)
def test_config_errors_name_the_field(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        with_overrides(_Outer(), [override])


def test_ensemble_equals_its_members_one_by_one() -> None:
    torch.manual_seed(0)
    ensemble = CriticEnsemble(5, 2, members=4, config=MLPConfig(hidden=(16, 16)))
    obs, act = torch.randn(7, 5), torch.randn(7, 2)
    batched = ensemble(obs, act)
    assert batched.shape == (4, 7)
    for m in range(4):
        member = mlp(7, 1, MLPConfig(hidden=(16, 16)))
        linears = [*ensemble.net.hidden, ensemble.net.head]
        with torch.no_grad():
            for layer, source in zip(
                [mod for mod in member if isinstance(mod, torch.nn.Linear)], linears, strict=True
            ):
                layer.weight.copy_(source.weight[m].T)
                layer.bias.copy_(source.bias[m, 0])
        expected = member(torch.cat([obs, act], -1)).squeeze(-1)
        torch.testing.assert_close(batched[m], expected)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_ensemble_on_repeated_actions_equals_the_repeated_states(layer_norm: bool) -> None:
    """forward_repeated shares layer 1's state part across a state's actions: same values and
    the same gradients as the full input."""
    torch.manual_seed(0)
    ensemble = CriticEnsemble(5, 2, members=3,
                              config=MLPConfig(hidden=(16, 16, 16), layer_norm=layer_norm))
    obs, act = torch.randn(4, 5), torch.randn(4 * 6, 2)
    shared = ensemble.forward_repeated(obs, act)
    full = ensemble(obs.repeat_interleave(6, dim=0), act)
    torch.testing.assert_close(shared, full)
    grads = [torch.autograd.grad(q.square().sum(), list(ensemble.parameters()))
             for q in (shared, full)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_ensemble_member_and_layer_one_parts(layer_norm: bool) -> None:
    """The public pieces other algorithms use: one member's Q (with detached weights its
    gradient reaches the inputs only) and layer 1 split into its state and action parts."""
    torch.manual_seed(0)
    ensemble = CriticEnsemble(5, 2, members=3,
                              config=MLPConfig(hidden=(16, 16), layer_norm=layer_norm))
    obs, act = torch.randn(4, 5), torch.randn(4, 2, requires_grad=True)
    full = ensemble(obs, act)
    for index in range(3):
        torch.testing.assert_close(ensemble.member_q(index, obs, act), full[index])
    q = ensemble.member_q(1, obs, act, detach_weights=True)
    q.sum().backward()
    assert act.grad is not None and all(p.grad is None for p in ensemble.parameters())
    first = ensemble.net.hidden[0]
    pre = ensemble.state_part(obs) + torch.bmm(act.detach().expand(3, -1, -1),
                                               ensemble.action_columns(5))
    torch.testing.assert_close(pre, first(torch.cat([obs, act.detach()], -1).expand(3, -1, -1)))
    assert ensemble.dtype == torch.float32


def test_ema_update_moves_target_by_one_minus_decay() -> None:
    online, target = torch.nn.Linear(3, 3), torch.nn.Linear(3, 3)
    before = target.weight.detach().clone()
    ema_update(target, online, decay=0.9)
    torch.testing.assert_close(target.weight, 0.9 * before + 0.1 * online.weight.detach())


def test_schedule_ends_near_pure_noise() -> None:
    diffusion = Diffusion(DiffusionConfig(steps=15), act_dim=2)
    assert diffusion.sqrt_alpha_bars[0] > 0.97
    assert diffusion.sqrt_alpha_bars[-1] < 0.1
    assert torch.all(diffusion.sqrt_alpha_bars[1:] < diffusion.sqrt_alpha_bars[:-1])


@pytest.mark.parametrize(("sampler", "share_near"), [("ddpm", 0.8), ("ddim", 0.6)])
def test_diffusion_learns_a_two_mode_distribution(sampler: str, share_near: float) -> None:
    """Behaviour cloning of a ±0.6 mixture: samples land on both modes, not in between.

    DDIM takes 5 of the 15 trained steps, so its samples are blurrier (measured 0.66 vs 0.88).
    """
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    steps = 5 if sampler == "ddim" else None
    config = DiffusionConfig(steps=15, sampler=sampler, sample_steps=steps)
    diffusion = Diffusion(config, act_dim=1)
    net = MLPConfig(hidden=(64, 64), activation="mish")
    denoiser = MLPDenoiser(1, 1, MLPDenoiserConfig(net=net), normalize=lambda x: x)
    optimizer = torch.optim.Adam(denoiser.parameters(), lr=3e-3)
    for _ in range(1600):
        signs = torch.randint(0, 2, (256, 1), generator=generator).float() * 2 - 1
        actions = 0.6 * signs + 0.03 * torch.randn(256, 1, generator=generator)
        context = denoiser.encode(torch.zeros(256, 1))
        loss = diffusion.loss(denoiser, actions, context, generator).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        samples = diffusion.sample(denoiser, torch.zeros(2000, 1), generator=generator).squeeze(-1)
    near = (samples.abs() - 0.6).abs() < 0.15
    assert near.float().mean() > share_near
    assert 0.35 < (samples > 0).float().mean() < 0.65
