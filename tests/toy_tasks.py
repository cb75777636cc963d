"""Small offline tasks with known answers, for the algorithms' learning tests.

Observations are 307-dim in the driving layout (the task's real state in a few leading
entries, small noise elsewhere), so every algorithm, RHDif included, runs on them unchanged.

- `multimodal_bandit`: one step; behaviour actions come from 8 modes on a circle, each mode
  paying a different reward. The best action is the best mode's centre; a mean-seeking Gaussian
  actor lands between modes and earns nothing.
- `point_mass`: 20 steps in the plane towards a goal; behaviour is mostly random. The best
  policy heads straight for the goal; it needs bootstrapped values, not just one-step rewards.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from didrive.algorithms.base import Spec
from didrive.algorithms.replay import Transitions
from didrive.data.layout import OBS_DIM

Policy = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True, eq=False)
class ToyTask:
    transitions: Transitions
    spec: Spec
    behaviour_return: float
    """Average return of the behaviour data, per episode."""
    evaluate: Callable[[Policy], float]
    """Average return of a policy (raw obs -> actions) over fixed evaluation episodes."""
    observations: np.ndarray
    actions: np.ndarray


MODE_RADIUS = 0.7
MODE_WIDTH = 0.25
MODE_REWARDS = np.array([0.3, 0.1, 0.6, 0.2, 1.0, 0.4, 0.05, 0.5])
"""Reward at each mode's centre; mode 4 (angle π) is the best."""


def mode_centres() -> np.ndarray:
    angles = np.arange(8) * math.pi / 4
    return MODE_RADIUS * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def bandit_reward(actions: np.ndarray) -> np.ndarray:
    """Σ_k r_k · max(0, 1 − |a − μ_k| / width): a tent around each mode centre."""
    dist = np.linalg.norm(actions[:, None, :] - mode_centres()[None], axis=-1)
    return (MODE_REWARDS * np.clip(1.0 - dist / MODE_WIDTH, 0.0, None)).sum(-1)


def nearest_mode(actions: np.ndarray) -> np.ndarray:
    dist = np.linalg.norm(actions[:, None, :] - mode_centres()[None], axis=-1)
    return dist.argmin(-1)


OBS_NOISE = 0.1
"""Default std of the filler entries; `obs_noise=0.0` gives one constant filler (no noise)."""


def _noise_states(rng: np.random.Generator, n: int, noise: float = OBS_NOISE) -> np.ndarray:
    return (noise * rng.standard_normal((n, OBS_DIM))).astype(np.float32)


def multimodal_bandit(
    n: int = 4096, seed: int = 0, action_noise: float = 0.05, obs_noise: float = OBS_NOISE
) -> ToyTask:
    """`obs_noise` > 0 fills the 307 dims with noise that a network can memorise per state;
    0 makes every state the same (a pure one-state bandit)."""
    rng = np.random.default_rng(seed)
    modes = rng.integers(0, 8, size=n)
    actions = mode_centres()[modes] + action_noise * rng.standard_normal((n, 2))
    actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
    observations = _noise_states(rng, n, obs_noise)
    rewards = bandit_reward(actions).astype(np.float32)
    transitions = Transitions.from_arrays(
        observations, actions, rewards, _noise_states(rng, n, obs_noise),
        np.ones(n, dtype=np.float32),
    )
    eval_states = torch.as_tensor(_noise_states(np.random.default_rng(seed + 1), 256, obs_noise))

    def evaluate(policy: Policy) -> float:
        with torch.no_grad():
            chosen = policy(eval_states).numpy()
        return float(bandit_reward(chosen).mean())

    return ToyTask(
        transitions, Spec.from_arrays(observations, actions), float(rewards.mean()), evaluate,
        observations, actions,
    )


GOAL = np.array([0.8, 0.8])
HORIZON = 20
STEP = 0.1


def _point_obs(positions: np.ndarray, t: np.ndarray, noise: np.ndarray) -> np.ndarray:
    obs = noise.copy()
    obs[:, 0:2] = positions
    obs[:, 2] = t / HORIZON
    return obs


def _point_reward(positions: np.ndarray) -> np.ndarray:
    return -np.linalg.norm(positions - GOAL, axis=-1)


def point_mass(
    episodes: int = 200, seed: int = 0, greedy_share: float = 0.2, obs_noise: float = OBS_NOISE
) -> ToyTask:
    """Start in [-1, 0]², move by 0.1·a per step, reward −|x − goal| after each step.

    Each transition's next observation is the following row's observation (the same filler
    noise), and the last step of an episode is terminal (time is part of the state).
    """
    rng = np.random.default_rng(seed)
    obs, acts, rews, nxt, dones = [], [], [], [], []
    returns = []
    for _ in range(episodes):
        positions = np.empty((HORIZON + 1, 2))
        positions[0] = rng.uniform(-1.0, 0.0, size=2)
        actions = np.empty((HORIZON, 2))
        for t in range(HORIZON):
            x = positions[t]
            if rng.random() < greedy_share:
                direction = GOAL - x
                a = direction / max(np.linalg.norm(direction), 1e-6)
            else:
                a = rng.uniform(-1.0, 1.0, size=2)
            actions[t] = np.clip(a + 0.1 * rng.standard_normal(2), -1.0, 1.0)
            positions[t + 1] = np.clip(x + STEP * actions[t], -1.5, 1.5)
        states = _point_obs(positions, np.arange(HORIZON + 1), _noise_states(rng, HORIZON + 1,
                                                                             obs_noise))
        rewards = _point_reward(positions[1:])
        obs.append(states[:-1])
        nxt.append(states[1:])
        acts.append(actions)
        rews.append(rewards)
        done = np.zeros(HORIZON)
        done[-1] = 1.0
        dones.append(done)
        returns.append(float(rewards.sum()))
    observations = np.concatenate(obs).astype(np.float32)
    actions_all = np.concatenate(acts).astype(np.float32)
    transitions = Transitions.from_arrays(
        observations,
        actions_all,
        np.concatenate(rews),
        np.concatenate(nxt),
        np.concatenate(dones),
        initial_rows=np.arange(episodes) * HORIZON,
    )
    eval_starts = np.random.default_rng(seed + 1).uniform(-1.0, 0.0, size=(64, 2))

    def evaluate(policy: Policy) -> float:
        noise_rng = np.random.default_rng(seed + 2)
        x = eval_starts.copy()
        total = np.zeros(len(x))
        for t in range(HORIZON):
            noise = _noise_states(noise_rng, len(x), obs_noise)
            state = torch.as_tensor(_point_obs(x, np.full(len(x), t), noise))
            with torch.no_grad():
                a = policy(state).numpy()
            x = np.clip(x + STEP * np.clip(a, -1.0, 1.0), -1.5, 1.5)
            total += _point_reward(x)
        return float(total.mean())

    return ToyTask(
        transitions, Spec.from_arrays(observations, actions_all), float(np.mean(returns)),
        evaluate, observations, actions_all,
    )
