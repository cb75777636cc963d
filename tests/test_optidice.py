"""OptiDICE: closed forms of the soft-χ² dual, the normaliser, learning on point_mass.

point_mass (toy_tasks) links each s' to the following row's s and ends episodes terminal, as a
DICE objective needs (a state seen only as a next state has a V the flow constraint pushes to
−∞). γ = 0.8: on H-step episodes the discounted flow puts mass 1 − γ^H on the data, so
E_D[w] = 1 is only reachable when γ^H ≈ 0 (γ = 0.99 on the ~1000-step driving episodes;
0.8^20 ≈ 0.01 here). See docs/notes/baselines-diffusion-dice.md.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from toy_tasks import ToyTask, point_mass

from didrive.algorithms.nets import MLPConfig
from didrive.algorithms.optidice import (
    Config,
    OptiDICE,
    dice_loss,
    f_of_w,
    inverse_f_prime,
)

STEPS = 2000


def _config(**overrides: object) -> Config:
    base = Config(batch_size=256, lr=1e-3, gamma=0.8, alpha=0.03, net=MLPConfig(hidden=(64, 64)))
    return dataclasses.replace(base, **overrides)


@pytest.fixture(scope="module")
def trained() -> tuple[ToyTask, OptiDICE]:
    torch.set_num_threads(1)
    task = point_mass()
    agent = OptiDICE(_config(), task.spec, seed=0)
    for _ in range(STEPS):
        agent.update(task.transitions.sample(agent.config.batch_size, agent.generator))
    return task, agent


def test_beats_behaviour_on_point_mass(trained: tuple[ToyTask, OptiDICE]) -> None:
    """Measured: −28.4 after 2000 updates vs behaviour −32.8 (greedy −16.7, standing −37.0)."""
    task, agent = trained
    ret = task.evaluate(lambda obs: agent.act(obs))
    assert ret > task.behaviour_return + 3.0, (ret, task.behaviour_return)


def test_weights_are_a_normalised_correction(trained: tuple[ToyTask, OptiDICE]) -> None:
    """w ≥ 0, E_D[w] ≈ 1, and w favours actions towards the goal (measured 3.3 vs 1.5)."""
    task, agent = trained
    tr = task.transitions
    w = agent.weights(tr.observations, tr.actions)
    assert w.min() >= 0.0
    # Measured E_D[w_e] = 0.81 at 2000 updates (0.59-1.23 between 1500 and 4000; 0.002 at 1000,
    # before λ_e has caught up): the normaliser holds it near one, not exactly.
    assert 0.6 < float(w.mean()) < 1.4, float(w.mean())
    goal = torch.tensor([0.8, 0.8])
    direction = goal - tr.observations[:, :2]
    cosine = torch.nn.functional.cosine_similarity(direction, tr.actions, dim=1)
    early = tr.observations[:, 2] < 0.25  # compare within early steps, where d* has its mass
    towards = w[early & (cosine > 0.9)].mean()
    away = w[early & (cosine < -0.5)].mean()
    assert towards > 1.5 * away, (float(towards), float(away))


@pytest.mark.parametrize("f", ["soft_chi2", "chi2", "kl"])
def test_closed_forms(f: str) -> None:
    """f_of_w(y) = f(w(y)) and w(y) = argmax_w [w y − f(w)] (checked on a grid of w)."""
    y = torch.linspace(-4.0, 4.0, 81, dtype=torch.float64)
    w = inverse_f_prime(y, f)  # type: ignore[arg-type]
    grid = torch.linspace(1e-6, 8.0, 40001, dtype=torch.float64)
    if f == "soft_chi2":
        f_grid = torch.where(grid < 1, grid * torch.log(grid) - grid + 1, 0.5 * (grid - 1) ** 2)
        f_w = torch.where(w < 1, w * torch.log(w) - w + 1, 0.5 * (w - 1) ** 2)
    elif f == "chi2":
        f_grid, f_w = 0.5 * (grid - 1) ** 2, 0.5 * (w - 1) ** 2
    else:
        f_grid, f_w = grid * torch.log(grid), w * torch.log(w)
    torch.testing.assert_close(f_of_w(y, f), f_w)  # type: ignore[arg-type]
    best = grid[(grid[None] * y[:, None] - f_grid[None]).argmax(1)]
    inside = w < 7.9
    torch.testing.assert_close(w[inside], best[inside], atol=1e-3, rtol=0)
    assert torch.all(w >= 0)


def test_normaliser_gradient_is_one_minus_mean_weight() -> None:
    """∂L/∂λ = 1 − E[w]: λ stops moving exactly when the weights average to one."""
    e_v = torch.tensor([-1.0, 0.3, 2.0, -0.2])
    lamb = torch.tensor(0.4, requires_grad=True)
    loss, w = dice_loss(e_v, lamb, alpha=0.5, f="soft_chi2")
    loss.backward()
    torch.testing.assert_close(lamb.grad, 1.0 - w.mean())
    # y = (e_v − λ) / α = (−2.8, −0.2, 3.2, −1.2): e^y below zero, y + 1 above.
    expected = torch.tensor([-2.8, -0.2, 0.0, -1.2]).exp()
    expected[2] = 4.2
    torch.testing.assert_close(w, expected)


def test_same_seed_same_losses_and_actions() -> None:
    task = point_mass()
    runs = []
    for _ in range(2):
        agent = OptiDICE(_config(), task.spec, seed=3)
        losses = [agent.update(task.transitions.sample(64, agent.generator)) for _ in range(3)]
        obs = torch.as_tensor(task.observations[:16])
        runs.append((losses, agent.act(obs), agent.act(obs, deterministic=False)))
    assert runs[0][0] == runs[1][0]
    assert all(torch.isfinite(torch.tensor(list(d.values()))).all() for d in runs[0][0])
    torch.testing.assert_close(runs[0][1], runs[1][1], rtol=0, atol=0)
    torch.testing.assert_close(runs[0][2], runs[1][2], rtol=0, atol=0)
    assert runs[0][1].abs().max() <= 1.0
