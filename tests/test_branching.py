"""Snapshots of the whole world: a state restored mid-episode replays the rest bit for bit."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import ExplorationPolicy

SIMULATORS = {"fast": True, "stock": False}


def _drive(env: DrivingEnv, policy: ExplorationPolicy, observation: np.ndarray, steps: int
           ) -> list[tuple]:
    """(observation, reward, terminated, every vehicle's position) per step, to the end."""
    trace = []
    for _ in range(steps):
        observation, reward, terminated, truncated, info = env.step(
            policy.act(observation, env))
        positions = np.array([v.position for v in env.road.vehicles])
        trace.append((observation, reward, terminated, positions, info["end_cause"]))
        if terminated or truncated:
            break
    return trace


def _same(a: list[tuple], b: list[tuple]) -> bool:
    return len(a) == len(b) and all(
        np.array_equal(x[0], y[0]) and x[1] == y[1] and x[2] == y[2]
        and np.array_equal(x[3], y[3]) and x[4] == y[4] for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_a_restored_snapshot_replays_the_rest_of_the_episode_bit_for_bit(simulator: str) -> None:
    """The exploration policy (random manoeuvres: the world's and the policy's generators both
    matter) at 40 vehicles; the snapshot at step 40 replays steps 41-120, twice, also after the
    env drove elsewhere in between."""
    env = DrivingEnv(map="town05", vehicles=40, max_steps=120, fast=SIMULATORS[simulator])
    policy = ExplorationPolicy()
    observation, _ = env.reset(seed=11)
    policy.reset(env, 11)
    _drive(env, policy, observation, 40)
    snapshot, branch_policy = env.snapshot(), copy.deepcopy(policy)
    env.step([1.0, 0.5])  # a probe step, undone by the restore below
    env.restore(snapshot)
    first = _drive(env, copy.deepcopy(branch_policy), env.last_observation, 200)
    env.reset(seed=12)  # somewhere else entirely
    env.restore(snapshot)
    second = _drive(env, copy.deepcopy(branch_policy), env.last_observation, 200)
    assert len(first) > 20
    assert _same(first, second)


def test_a_snapshot_continues_exactly_as_the_unbroken_episode() -> None:
    """Snapshot at step 30, run on to the end (the unbroken run), restore, run again: equal."""
    env = DrivingEnv(map="town03", vehicles=60, max_steps=90)
    policy = ExplorationPolicy()
    observation, _ = env.reset(seed=5)
    policy.reset(env, 5)
    _drive(env, policy, observation, 30)
    snapshot, branch_policy = env.snapshot(), copy.deepcopy(policy)
    unbroken = _drive(env, policy, env.last_observation, 200)
    env.restore(snapshot)
    branched = _drive(env, branch_policy, env.last_observation, 200)
    assert _same(unbroken, branched)


def test_a_snapshot_of_another_world_is_refused() -> None:
    env = DrivingEnv(map="town03", vehicles=20, max_steps=50)
    env.reset(seed=0)
    snapshot = env.snapshot()
    other = DrivingEnv(dataclasses.replace(env.world, vehicles=21))
    with pytest.raises(ValueError, match="snapshot"):
        other.restore(snapshot)
