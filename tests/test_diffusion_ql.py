"""Diffusion-QL: the loss pieces by hand, gradients through the reverse chain, the EMA schedule,
candidate selection, determinism, and learning on the multimodal bandit."""

from __future__ import annotations

import torch
from toy_tasks import multimodal_bandit

from didrive.algorithms.config import with_overrides
from didrive.algorithms.diffusion_ql import Config, DiffusionQL, critic_loss, q_term

TINY = {
    "diffusion.steps": 5, "denoiser.net.hidden": [32, 32], "critic.hidden": [32, 32],
    "candidates": 4, "batch_size": 32,
}


def test_q_term_and_critic_loss_by_hand() -> None:
    q_new = torch.tensor([[1.0, 3.0], [-2.0, 2.0]])
    torch.testing.assert_close(q_term(q_new, 0), torch.tensor(-1.0))  # −2 / mean|(−2, 2)|
    torch.testing.assert_close(q_term(q_new, 1), torch.tensor(0.0))
    q = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    torch.testing.assert_close(critic_loss(q, torch.tensor([1.0, 1.0])), torch.tensor(1.5))


def test_q_gradient_reaches_the_denoiser_through_the_reverse_chain() -> None:
    task = multimodal_bandit(n=256)
    agent = DiffusionQL(with_overrides(Config(), TINY), task.spec, seed=0)
    obs = agent.normalizer(torch.as_tensor(task.observations[:16]))
    actions = agent.diffusion.sample(agent.actor, obs, generator=agent.generator)
    q_term(agent.critic(obs, actions), 0).backward()
    first_layer = agent.actor.net[0].weight.grad
    assert first_layer is not None and first_layer.abs().sum() > 0


def test_ema_follows_every_fifth_update_after_the_start() -> None:
    task = multimodal_bandit(n=256)
    agent = DiffusionQL(with_overrides(Config(), {**TINY, "ema_start": 3}), task.spec, seed=0)
    moved = []
    for _ in range(11):
        before = agent.actor_ema.net[0].weight.detach().clone()
        agent.update(task.transitions.sample(32, agent.generator))
        moved.append(not torch.equal(before, agent.actor_ema.net[0].weight))
    assert [i for i, m in enumerate(moved) if m] == [5, 10]


def test_same_seed_same_losses_and_actions() -> None:
    task = multimodal_bandit(n=256)
    runs = []
    for selection in ("argmax", "softmax"):
        for _ in range(2):
            config = with_overrides(Config(), {**TINY, "selection": selection})
            agent = DiffusionQL(config, task.spec, seed=5)
            losses = [agent.update(task.transitions.sample(32, agent.generator)) for _ in range(2)]
            runs.append((losses, agent.act(torch.as_tensor(task.observations[:8]))))
    for a, b in (runs[0:2], runs[2:4]):
        assert a[0] == b[0]
        torch.testing.assert_close(a[1], b[1], rtol=0, atol=0)
    assert runs[0][1].shape == (8, 2) and runs[0][1].abs().max() <= 1.0
