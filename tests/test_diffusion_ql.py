"""Diffusion-QL: the loss pieces by hand, gradients through the reverse chain, the EMA schedule,
candidate selection, determinism, and learning on the multimodal bandit."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from toy_tasks import mode_centres, multimodal_bandit

from didrive.algorithms.config import with_overrides
from didrive.algorithms.diffusion import Diffusion, DiffusionConfig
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


def test_sampler_with_the_exact_score_reaches_the_modes() -> None:
    """The shared VP sampler, given the exact ε of the bandit's 8-Gaussian behaviour: measured
    74.5 % of samples within 0.15 of a centre at K = 15 (its last step denoises from σ = 0.17,
    a third of the mode spacing), 10 % at Diffusion-QL's original K = 5, 98 % at K = 50."""
    centres = torch.tensor(mode_centres(), dtype=torch.float32)
    shares = {}
    for steps in (5, 15, 50):
        diffusion = Diffusion(DiffusionConfig(steps=steps), 2)

        def exact_eps(noisy, t, context, diffusion=diffusion):
            alpha_bar = diffusion.sqrt_alpha_bars[t, None] ** 2
            var = alpha_bar * 0.05**2 + 1 - alpha_bar
            diff = noisy[:, None] - alpha_bar.sqrt()[:, :, None] * centres[None]
            weights = torch.softmax(-(diff**2).sum(-1) / (2 * var), dim=1)
            return (1 - alpha_bar).sqrt() * (weights[..., None] * diff).sum(1) / var

        samples = diffusion.sample(exact_eps, torch.zeros(2000, 1),
                                   generator=torch.Generator().manual_seed(0))
        dist = np.linalg.norm(samples.numpy()[:, None] - mode_centres()[None], axis=-1)
        shares[steps] = float((dist.min(1) < 0.15).mean())
    assert shares[5] < 0.2 and 0.65 < shares[15] < 0.85 and shares[50] > 0.95, shares


LEARN = {
    "diffusion.steps": 15, "denoiser.net.hidden": [256, 256], "denoiser.net.activation": "relu",
    "critic.hidden": [256, 256], "critic.activation": "relu", "batch_size": 128,
    "actor_lr": 3e-3, "critic_lr": 1e-3,
}


@pytest.mark.slow
def test_learns_the_best_mode_of_the_multimodal_bandit() -> None:
    """K = 15, 2×256 ReLU (Mish fits the sharp modes far more slowly), lr 3e-3, 1000 updates of
    batch 128 (batch 64 had not converged at 1000). Measured: return 0.926 against the data's
    0.297, all 256 chosen actions at mode 4 (a Gaussian actor earns 0: test_qgpo)."""
    task = multimodal_bandit(n=4096, obs_noise=0.0)
    agent = DiffusionQL(with_overrides(Config(), LEARN), task.spec, seed=0)
    for _ in range(1000):
        agent.update(task.transitions.sample(128, agent.generator))
    value = task.evaluate(agent.act)
    chosen = agent.act(torch.as_tensor(task.observations[:256])).numpy()
    dist = np.linalg.norm(chosen[:, None] - mode_centres()[None], axis=-1)
    per_mode = np.bincount(dist.argmin(1)[dist.min(1) < 0.15], minlength=8)
    print("diffusion_ql bandit", value, per_mode.tolist())
    assert value > task.behaviour_return + 0.3, value
    assert per_mode.argmax() == 4 and per_mode[4] >= 0.7 * len(chosen), per_mode
