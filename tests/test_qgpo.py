"""QGPO: the contrastive energy loss and the in-support target by hand, the staged schedule,
determinism, and learning on the multimodal bandit (see docs/notes/baselines-diffusion-dice.md)."""

from __future__ import annotations

import math

import torch
from toy_tasks import multimodal_bandit

from didrive.algorithms.config import with_overrides
from didrive.algorithms.qgpo import QGPO, Config, contrastive_energy_loss, support_value

TINY = {
    "diffusion.steps": 5, "behavior.net.hidden": [32, 32], "critic.hidden": [32, 32],
    "energy.net.hidden": [32, 32], "support_actions": 4, "candidates": 4, "batch_size": 32,
}


def test_contrastive_loss_by_hand() -> None:
    """f = (0, ln 2), Q = (0, ln 3), β = 1: labels (1/4, 3/4), loss ln 3 − ¾ ln 2."""
    energies = torch.tensor([[0.0, math.log(2.0)]])
    q = torch.tensor([[0.0, math.log(3.0)]])
    loss = contrastive_energy_loss(energies, q, beta=1.0)
    torch.testing.assert_close(loss, torch.tensor(math.log(3.0) - 0.75 * math.log(2.0)))


def test_contrastive_loss_is_minimal_at_beta_q_plus_a_constant() -> None:
    """The gradient vanishes at f = βQ + c (c per state), and only there."""
    q = torch.tensor([[0.1, -0.4, 0.9], [1.0, 0.0, 0.5]])
    at_optimum = (3.0 * q + torch.tensor([[2.0], [-1.0]])).requires_grad_(True)
    contrastive_energy_loss(at_optimum, q, beta=3.0).backward()
    torch.testing.assert_close(at_optimum.grad, torch.zeros_like(q), atol=1e-6, rtol=0)
    elsewhere = (1.0 * q).requires_grad_(True)
    contrastive_energy_loss(elsewhere, q, beta=3.0).backward()
    assert elsewhere.grad.abs().max() > 0.05


def test_support_value_by_hand() -> None:
    """Q' = (1, 2) with β_Q = ln 3: weights (1/4, 3/4), value 1.75; β_Q → ∞ is the max."""
    q = torch.tensor([[1.0, 2.0]])
    torch.testing.assert_close(support_value(q, math.log(3.0)), torch.tensor([1.75]))
    torch.testing.assert_close(support_value(q, 1e4), torch.tensor([2.0]))


def test_staged_schedule_trains_the_parts_in_order() -> None:
    """behavior_updates=2, critic_start=2, q_updates=1: behaviour, then Q + f, then f alone."""
    task = multimodal_bandit(n=256)
    config = with_overrides(Config(), {**TINY, "behavior_updates": 2, "critic_start": 2,
                                       "q_updates": 1})
    agent = QGPO(config, task.spec, seed=0)
    keys = [set(agent.update(task.transitions.sample(32, agent.generator))) for _ in range(4)]
    assert keys[0] == keys[1] == {"behavior_loss"}
    assert keys[2] == {"critic_loss", "q_mean", "energy_loss", "support_q_std"}
    assert keys[3] == {"energy_loss", "support_q_std"}


def test_same_seed_same_losses_and_actions() -> None:
    task = multimodal_bandit(n=256)
    runs = []
    for _ in range(2):
        agent = QGPO(with_overrides(Config(), TINY), task.spec, seed=5)
        losses = [agent.update(task.transitions.sample(32, agent.generator)) for _ in range(2)]
        runs.append((losses, agent.act(torch.as_tensor(task.observations[:8]))))
    assert runs[0][0] == runs[1][0]
    torch.testing.assert_close(runs[0][1], runs[1][1], rtol=0, atol=0)
    assert runs[0][1].shape == (8, 2) and runs[0][1].abs().max() <= 1.0
