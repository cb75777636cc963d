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


def _noise_states(rng: np.random.Generator, n: int) -> np.ndarray:
    return (0.1 * rng.standard_normal((n, OBS_DIM))).astype(np.float32)


def multimodal_bandit(n: int = 4096, seed: int = 0, action_noise: float = 0.05) -> ToyTask:
    rng = np.random.default_rng(seed)
    modes = rng.integers(0, 8, size=n)
    actions = mode_centres()[modes] + action_noise * rng.standard_normal((n, 2))
    actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
    observations = _noise_states(rng, n)
    rewards = bandit_reward(actions).astype(np.float32)
    transitions = Transitions.from_arrays(
        observations, actions, rewards, _noise_states(rng, n), np.ones(n, dtype=np.float32)
    )
    eval_states = torch.as_tensor(_noise_states(np.random.default_rng(seed + 1), 256))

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


def _point_obs(positions: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    obs = _noise_states(rng, len(positions))
    obs[:, 0:2] = positions
    obs[:, 2] = t / HORIZON
    return obs


def _point_reward(positions: np.ndarray) -> np.ndarray:
    return -np.linalg.norm(positions - GOAL, axis=-1)


def point_mass(episodes: int = 200, seed: int = 0, greedy_share: float = 0.2) -> ToyTask:
    """Start in [-1, 0]², move by 0.1·a per step, reward −|x − goal| after each step."""
    rng = np.random.default_rng(seed)
    obs, acts, rews, nxt, dones = [], [], [], [], []
    returns = []
    for _ in range(episodes):
        x = rng.uniform(-1.0, 0.0, size=2)
        total = 0.0
        ep_obs, ep_act, ep_rew, ep_next = [], [], [], []
        for t in range(HORIZON):
            if rng.random() < greedy_share:
                direction = GOAL - x
                a = direction / max(np.linalg.norm(direction), 1e-6)
            else:
                a = rng.uniform(-1.0, 1.0, size=2)
            a = np.clip(a + 0.1 * rng.standard_normal(2), -1.0, 1.0)
            x_next = np.clip(x + STEP * a, -1.5, 1.5)
            r = float(_point_reward(x_next[None])[0])
            ep_obs.append(_point_obs(x[None], np.array([t]), rng)[0])
            ep_act.append(a)
            ep_rew.append(r)
            ep_next.append(_point_obs(x_next[None], np.array([t + 1]), rng)[0])
            total += r
            x = x_next
        obs.append(np.array(ep_obs))
        acts.append(np.array(ep_act))
        rews.append(np.array(ep_rew))
        nxt.append(np.array(ep_next))
        done = np.zeros(HORIZON)
        dones.append(done)  # time-outs bootstrap: no terminal flag
        returns.append(total)
    observations = np.concatenate(obs).astype(np.float32)
    actions = np.concatenate(acts).astype(np.float32)
    transitions = Transitions.from_arrays(
        observations,
        actions,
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
            state = torch.as_tensor(_point_obs(x, np.full(len(x), t), noise_rng))
            with torch.no_grad():
                a = policy(state).numpy()
            x = np.clip(x + STEP * np.clip(a, -1.0, 1.0), -1.5, 1.5)
            total += _point_reward(x)
        return float(total.mean())

    return ToyTask(
        transitions, Spec.from_arrays(observations, actions), float(np.mean(returns)), evaluate,
        observations, actions,
    )
