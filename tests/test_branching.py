"""Snapshots of the whole world (a state restored mid-episode replays the rest bit for bit) and
the branched evaluation built on them."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from didrive.data.schema import END_CAUSES
from didrive.platform.evaluate.branches import (
    BranchConfig,
    branch_points,
    evaluate_branches_in_process,
    run_branched_episode,
)
from didrive.platform.evaluate.driver import EvalConfig
from didrive.platform.evaluate.episode import plan_episodes
from didrive.platform.evaluate.metrics import paired_difference
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import ExpertPolicy, ExplorationPolicy, StoppedPolicy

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


# -- branched evaluation -------------------------------------------------------------------------

PLAN = EvalConfig(maps=("town03",), densities=(20,), episodes=6, seed=3, max_steps=120)
"""Six short episodes; the uniform random policy leaves the road in episodes 4 and 5."""


def test_branch_rows_pair_across_methods_and_replay() -> None:
    """Two policies branch from the same points of the reference's episodes (the seconds before
    its failures and random steps), so their rows pair one to one; a rerun gives the same rows."""
    config = BranchConfig(reference="uniform", random_points=2, horizon=30)
    expert = evaluate_branches_in_process(ExpertPolicy(), "expert", PLAN, config)
    stopped = evaluate_branches_in_process(StoppedPolicy(), "stopped", PLAN, config)
    keys = ["episode_id", "seed", "start_step", "point"]
    assert expert.select(keys).equals(stopped.select(keys))
    assert expert.height >= 2
    assert any(p.startswith("before_failure") for p in expert["point"])  # uniform fails early
    again = evaluate_branches_in_process(ExpertPolicy(), "expert", PLAN, config)
    timing = ["latency_ms_mean", "latency_ms_median", "latency_ms_p95", "policy_seconds",
              "episode_seconds", "sim_seconds"]
    assert expert.drop(timing).equals(again.drop(timing))
    assert (stopped["distance"] < 5.0).all()  # from the branch on, the stopped ego stays put
    assert set(expert["end_cause"]) <= set(END_CAUSES)
    (paired,) = paired_difference(stopped, expert, ("success",))
    assert paired["pairs"] == expert.height  # one pair per branch point, not a cross product


def test_a_branch_starts_from_the_reference_state() -> None:
    """The snapshot a branch restores is the reference's state after `start_step` steps."""
    config = BranchConfig(reference="random", before_failure=(), random_points=1, horizon=5)
    episode = plan_episodes(PLAN.seed, PLAN.maps, PLAN.densities, 1)[0]
    (point,) = branch_points(PLAN.max_steps, False, episode, config, PLAN.max_steps, 0.1)
    env = DrivingEnv(map="town03", vehicles=20, max_steps=PLAN.max_steps + config.horizon)
    reference = ExplorationPolicy()
    observation, _ = env.reset(seed=episode.seed)
    reference.reset(env, episode.seed)
    for _ in range(point.step):
        observation = env.step(reference.act(observation, env))[0]
    expected = np.array([v.position for v in env.road.vehicles])
    rows = run_branched_episode(env, StoppedPolicy(), episode, config, PLAN.max_steps, "stopped")
    assert [r["start_step"] for r in rows] == [point.step]
    env.restore(_snapshot_at(env, episode, config, point.step))
    assert np.array_equal(np.array([v.position for v in env.road.vehicles]), expected)


def _snapshot_at(env: DrivingEnv, episode, config: BranchConfig, step: int):  # type: ignore[no-untyped-def]
    from didrive.platform.evaluate.branches import _reference_run
    from didrive.platform.world.policies import make_policy

    return _reference_run(env, make_policy(config.reference), episode, PLAN.max_steps,
                          (step,))[2][step]


def test_bad_branch_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="--branch-horizon"):
        BranchConfig(horizon=0)
    with pytest.raises(ValueError, match="--branch-reference"):
        BranchConfig(reference="nobody")
    with pytest.raises(ValueError, match="no branch points"):
        BranchConfig(before_failure=(), random_points=0)


def test_a_group_file_is_kept_only_with_every_point_of_its_episodes() -> None:
    """BranchRows.complete (what a resume keeps and what an actor must answer): the runner's
    rows are complete; a dropped point, a moved one, another reference's rows or two episodes
    swapped are not."""
    from didrive.platform.evaluate.branches import BranchRows
    from didrive.platform.evaluate.episode import EnvPool

    config = BranchConfig(reference="uniform", random_points=2, horizon=10)
    kind = BranchRows(config)
    group = tuple(plan_episodes(PLAN.seed, PLAN.maps, PLAN.densities, PLAN.episodes)[3:6])
    pool = EnvPool(PLAN.max_steps + kind.extra_steps())
    rows = kind.run(pool, StoppedPolicy(), group, "stopped", PLAN)
    assert len({r["episode_id"] for r in rows}) >= 2 and kind.complete(rows, group, PLAN.max_steps)
    assert any(r["point"].startswith("before_failure") for r in rows)
    assert not kind.complete(rows[1:], group, PLAN.max_steps)
    moved = [dict(rows[0], start_step=rows[0]["start_step"] + 1), *rows[1:]]
    assert not kind.complete(moved, group, PLAN.max_steps)
    other = [dict(r, reference="random") for r in rows]
    assert not kind.complete(other, group, PLAN.max_steps)
    first = [r for r in rows if r["episode_id"] == rows[0]["episode_id"]]
    assert not kind.complete(rows[len(first):] + first, group, PLAN.max_steps)
    assert not kind.complete(rows, group, PLAN.max_steps + 50)  # another horizon's points
