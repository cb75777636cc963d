"""QGPO: the contrastive energy loss and the in-support target by hand, the staged schedule,
determinism, and learning on the multimodal bandit (see docs/notes/baselines-diffusion-dice.md)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from toy_tasks import mode_centres, multimodal_bandit

from didrive.algorithms.config import with_overrides
from didrive.algorithms.nets import GaussianActor, MLPConfig
from didrive.algorithms.qgpo import (
    QGPO,
    Config,
    SupportCache,
    contrastive_energy_loss,
    support_value,
)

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


def test_support_cache_returns_each_rows_own_actions() -> None:
    """Rows repeat within a batch and arrive out of order; the cache grows past its first size."""
    cache = SupportCache(support_actions=3, act_dim=2)
    rows = torch.tensor([5, 2, 5, 0])
    new, positions = cache.missing(rows)
    assert new.tolist() == [0, 2, 5] and rows[positions].tolist() == [0, 2, 5]

    def actions_of(r: torch.Tensor, which: float) -> torch.Tensor:
        return (r.float()[:, None, None] + which).expand(-1, 3, 2).reshape(-1, 2)

    cache.store(new, actions_of(new, 0.0), actions_of(new, 0.5))
    rows = torch.tensor([9, 5, 2, 9])
    new, positions = cache.missing(rows)
    assert new.tolist() == [9] and rows[positions].tolist() == [9] and len(cache) == 3
    cache.store(new, actions_of(new, 0.0), actions_of(new, 0.5))
    torch.testing.assert_close(cache.lookup(rows, 0), actions_of(rows, 0.0))
    torch.testing.assert_close(cache.lookup(rows[1:3], 1), actions_of(rows[1:3], 0.5))
    assert len(cache) == 4 and cache.missing(rows)[0].numel() == 0


def _counting_support(agent: QGPO) -> list[int]:
    """Wrap `agent.support` to record how many states each call draws for."""
    calls: list[int] = []
    draw = agent.support

    def counted(observations: torch.Tensor, generator: torch.Generator | None = None
                ) -> torch.Tensor:
        calls.append(len(observations))
        return draw(observations, generator)

    agent.support = counted  # type: ignore[method-assign]
    return calls


def test_frozen_behaviour_draws_each_rows_support_once() -> None:
    """After the behaviour stage every dataset row's actions are drawn once, then only reused."""
    task = multimodal_bandit(n=48)
    config = with_overrides(Config(), {**TINY, "behavior_updates": 1, "critic_start": 1})
    agent = QGPO(config, task.spec, seed=0)
    calls = _counting_support(agent)
    agent.update(task.transitions.sample(32, agent.generator))  # behaviour only
    agent.update(task.transitions.sample(32, agent.generator))
    snapshot = agent.support_cache.actions.clone(), agent.support_cache.filled.clone()
    for _ in range(30):
        agent.update(task.transitions.sample(32, agent.generator))
    assert len(agent.support_cache) == 48
    assert sum(calls) == 2 * 48  # each row's s and s' exactly once
    kept = snapshot[1]
    torch.testing.assert_close(agent.support_cache.actions[: len(kept)][kept], snapshot[0][kept])
    calls.clear()
    agent.update(task.transitions.sample(32, agent.generator))
    assert calls == []
    agent.load_state_dict(agent.state_dict())
    assert len(agent.support_cache) == 0


def test_prefill_draws_every_row_in_one_pass() -> None:
    """After `prefill_support` no minibatch draws support any more."""
    task = multimodal_bandit(n=40)
    config = with_overrides(Config(), {**TINY, "behavior_updates": 1, "critic_start": 1})
    agent = QGPO(config, task.spec, seed=0)
    agent.update(task.transitions.sample(32, agent.generator))
    assert agent.prefill_support(task.transitions, chunk=16) == 40
    assert len(agent.support_cache) == 40 and agent.prefill_support(task.transitions) == 0
    calls = _counting_support(agent)
    for _ in range(3):
        agent.update(task.transitions.sample(32, agent.generator))
    assert calls == []


def test_support_is_redrawn_while_the_behaviour_model_trains() -> None:
    """The default schedule trains the behaviour model throughout: no cache, fresh draws."""
    task = multimodal_bandit(n=48)
    agent = QGPO(with_overrides(Config(), TINY), task.spec, seed=0)
    calls = _counting_support(agent)
    for _ in range(3):
        agent.update(task.transitions.sample(32, agent.generator))
    assert len(agent.support_cache) == 0 and len(calls) == 3 and min(calls) >= 32


# --- learning on the one-state multimodal bandit ----------------------------------------------
# Test-sized config (measured, see docs/notes/baselines-diffusion-dice.md): K = 15 as the
# protocol, 2×256 ReLU networks (smooth Mish/SiLU MLPs with the 307-wide input fit the 8 sharp
# modes far more slowly), larger learning rates, τ = 0.05 so the target Q that labels the
# support actions catches up within the short critic stage, 8 support actions.
BEHAVIOUR_UPDATES, CRITIC_UPDATES = 1000, 300
LEARN = {
    "diffusion.steps": 15, "behavior.net.hidden": [256, 256], "behavior.net.activation": "relu",
    "behavior_lr": 3e-3, "critic.hidden": [256, 256], "critic_lr": 1e-3, "tau": 0.05,
    "energy.net.hidden": [256, 256], "energy_lr": 1e-3, "support_actions": 8,
    "behavior_updates": BEHAVIOUR_UPDATES, "critic_start": BEHAVIOUR_UPDATES,
}


def near_mode_share(actions: np.ndarray, radius: float = 0.15) -> tuple[float, np.ndarray]:
    """Share of actions within `radius` of a mode centre, and the count per mode of those."""
    dist = np.linalg.norm(actions[:, None] - mode_centres()[None], axis=-1)
    near = dist.min(1) < radius
    return float(near.mean()), np.bincount(dist.argmin(1)[near], minlength=8)


@pytest.fixture(scope="module")
def bandit() -> tuple[object, QGPO, GaussianActor]:
    """QGPO trained staged on the one-state bandit, and a Gaussian BC actor on the same data."""
    task = multimodal_bandit(n=4096, obs_noise=0.0)
    agent = QGPO(with_overrides(Config(), LEARN), task.spec, seed=0)
    for _ in range(BEHAVIOUR_UPDATES):
        agent.update(task.transitions.sample(512, agent.generator))
    for _ in range(CRITIC_UPDATES):
        out = agent.update(task.transitions.sample(32, agent.generator))
    assert set(out) == {"critic_loss", "q_mean", "energy_loss", "support_q_std"}
    torch.manual_seed(0)
    gaussian = GaussianActor(task.spec.obs_dim, 2, MLPConfig(hidden=(64, 64)), squash=False,
                             tanh_mean=True)
    optimizer = torch.optim.Adam(gaussian.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(300):
        batch = task.transitions.sample(256, generator)
        loss = -gaussian.log_prob(agent.normalizer(batch.observations), batch.actions).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return task, agent, gaussian


@pytest.mark.slow
def test_behaviour_diffusion_captures_every_mode(bandit) -> None:
    """Measured: 41 % of 1024 behaviour samples within 0.15 of a centre, the rarest mode 39.

    The ceiling at K = 15 is 74 % even with the exact score (test_diffusion_ql); a Gaussian fit
    to the same data puts 15 % there.
    """
    task, agent, _ = bandit
    samples = agent.support(torch.as_tensor(task.observations[:128])).numpy()  # 128 × 8
    share, per_mode = near_mode_share(samples)
    print("qgpo behaviour", share, per_mode.tolist())
    assert share >= 0.30, share
    assert per_mode.min() >= 16, per_mode


@pytest.mark.slow
def test_policy_beats_behaviour_and_picks_the_best_mode(bandit) -> None:
    """Measured: return 0.612 against the data's 0.297; 206 of 256 actions at mode 4 (reward 1),
    none at another mode (the rest off the modes)."""
    task, agent, _ = bandit
    actions = agent.act(torch.as_tensor(task.observations[:256])).numpy()
    value = task.evaluate(agent.act)
    print("qgpo act", value, near_mode_share(actions)[1].tolist())
    assert value > task.behaviour_return + 0.2, value
    _, per_mode = near_mode_share(actions)
    assert per_mode.argmax() == 4 and per_mode[4] >= 0.6 * len(actions), per_mode


@pytest.mark.slow
def test_energy_guidance_moves_samples_towards_the_best_mode(bandit) -> None:
    """One guided sample per state (the original QGPO): measured mode 4's share 5.2 % unguided,
    10.3 % with guidance scale 3."""
    task, agent, _ = bandit
    states = torch.as_tensor(np.repeat(task.observations[:1], 1024, axis=0))
    shares = []
    for scale in (0.0, 3.0):
        agent.config = replace(agent.config, candidates=1, guidance_scale=scale)
        _, per_mode = near_mode_share(agent.act(states).numpy())
        shares.append(per_mode[4] / 1024)
    agent.config = replace(agent.config, candidates=32, guidance_scale=1.0)
    print("qgpo guided mode-4 share", shares)
    assert shares[1] > 1.5 * shares[0], shares


def test_the_evaluator_acts_with_energy_guidance_as_act_does(bandit) -> None:
    """Closed-loop evaluation decides under torch.inference_mode (LearnedPolicy); the energy's
    gradient must still be taken there (it once raised "does not require grad" for every
    QGPO episode), and give act's actions under no_grad from the same generator state."""
    from didrive.platform.evaluate.episode import LearnedPolicy

    task, agent, _ = bandit
    states = np.repeat(task.observations[:2], 8, axis=0)
    shared = agent.config  # the module's fixture: restored below
    agent.config = replace(shared, guidance_scale=3.0)
    try:
        agent.generator.manual_seed(5)
        with torch.no_grad():
            expected = agent.act(torch.as_tensor(states)).numpy()
        agent.generator.manual_seed(5)
        acted = LearnedPolicy(agent).act_many(states)
    finally:
        agent.config = shared
    np.testing.assert_allclose(acted, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_a_gaussian_actor_averages_the_modes(bandit) -> None:
    """The contrast: BC with a Gaussian puts its mean between the modes (measured (−0.01, 0.00))
    and earns 0; its samples fall near a mode centre about as often as chance (15 %)."""
    task, agent, gaussian = bandit

    def gaussian_policy(observations: torch.Tensor) -> torch.Tensor:
        return gaussian.mode(agent.normalizer(observations))

    mean_action = gaussian_policy(torch.as_tensor(task.observations[:1]))
    print("gaussian", mean_action, task.evaluate(gaussian_policy))
    assert mean_action.norm() < 0.15
    assert task.evaluate(gaussian_policy) < 0.05 < task.behaviour_return
    samples, _ = gaussian.sample(agent.normalizer(torch.as_tensor(task.observations)[:1024]),
                                 torch.Generator().manual_seed(1))
    assert near_mode_share(samples.detach().numpy())[0] < 0.25


def test_bench_speed_row_of_staged_qgpo_runs() -> None:
    """`didrive bench train`'s qgpo_staged row (frozen behaviour model, prefilled support)
    runs on paper-size networks; its number is for the bench, not asserted here."""
    from didrive.platform.bench.train import QGPO_STAGED, speed

    task = multimodal_bandit(n=64)
    assert speed("qgpo", task.transitions, task.spec, 16, 1, QGPO_STAGED, prefill_support=True) > 0
