"""Branched evaluation: every method drives on from the same mid-episode states.

A 1,000-step episode at 60 vehicles is chaotic: two policies whose actions differ by a hair end
the same episode differently a third of the time, so whole episodes of two methods barely pair
(docs/notes/evaluation-power.md). Branch points keep the situation shared: a reference policy
drives each planned episode, and the world is snapshotted where it is interesting (the seconds
before each of the reference's failures) and where it is ordinary (random steps drawn from the
episode seed). Each method then drives `horizon` steps from every snapshot, its own generator
reseeded per point, and passes a point when it neither collides nor leaves the road. Rows pair
across methods by (episode, start_step).

The snapshots are not stored: the world and a seeded reference policy are deterministic, so
each evaluation replays the reference to its points (one pass to find its failure, one to take
the snapshots; `DrivingEnv.snapshot`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl

from didrive.platform.evaluate.episode import (
    EnvPool,
    EpisodeStats,
    EvalEpisode,
    EvalPlan,
    plan_episodes,
)
from didrive.platform.world.env import DrivingEnv, WorldSnapshot
from didrive.platform.world.policies import POLICIES, DrivingPolicy, make_policy


@dataclass(frozen=True)
class BranchConfig:
    """Where to branch and for how long."""

    reference: str = "expert"
    """World policy whose episodes give the branch points (see world.policies.POLICIES)."""
    before_failure: tuple[float, ...] = (1.0, 3.0)
    """Seconds before each failure of the reference at which to branch."""
    random_points: int = 2
    """Steps drawn uniformly per episode from its seed; those the reference did not reach are
    dropped."""
    horizon: int = 100
    """Steps each method drives from a point (10 s at the 10 Hz policy rate)."""

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"branches.horizon: must be >= 1, got {self.horizon}")
        if self.random_points < 0:
            raise ValueError(f"branches.random_points: must be >= 0, got {self.random_points}")
        if any(not math.isfinite(s) or s <= 0 for s in self.before_failure):
            raise ValueError(f"branches.before_failure: seconds must be > 0, got "
                             f"{list(self.before_failure)}")
        if self.reference not in POLICIES:
            raise ValueError(f"branches.reference: unknown policy {self.reference!r}; choose "
                             f"one of {sorted(POLICIES)}")


@dataclass(frozen=True)
class BranchPoint:
    step: int
    """Reference steps driven before the branch (the snapshot is taken after them)."""
    kind: str
    """'before_failure_<s>s' or 'random'."""


def branch_points(length: int, failed: bool, episode: EvalEpisode, config: BranchConfig,
                  max_steps: int, dt: float) -> list[BranchPoint]:
    """The points of one reference episode of `length` steps (its last step failed or not)."""
    points: dict[int, BranchPoint] = {}
    if failed:
        for seconds in config.before_failure:
            step = length - round(seconds / dt)
            if step > 0:
                points.setdefault(step, BranchPoint(step, f"before_failure_{seconds:g}s"))
    rng = np.random.default_rng([episode.seed, 0xB4A7C4])
    for step in rng.integers(1, max(max_steps, 2), size=config.random_points).tolist():
        if step < length:
            points.setdefault(int(step), BranchPoint(int(step), "random"))
    return [points[step] for step in sorted(points)]


def _reference_run(env: DrivingEnv, reference: DrivingPolicy, episode: EvalEpisode,
                   max_steps: int, stops: tuple[int, ...] = ()) -> tuple[int, bool,
                                                                       dict[int, WorldSnapshot]]:
    """Drive the reference from the episode's start: (steps driven, whether its last step
    failed, a snapshot after each of `stops` steps)."""
    observation, _ = env.reset(seed=episode.seed)
    reference.reset(env, episode.seed)
    snapshots: dict[int, WorldSnapshot] = {}
    failed = False
    steps = 0
    last = max(stops, default=max_steps)
    while steps < min(max_steps, last):
        observation, _, terminated, _, _ = env.step(reference.act(observation, env))
        steps += 1
        if steps in stops:
            snapshots[steps] = env.snapshot()
        if terminated:
            failed = True
            break
    return steps, failed, snapshots


def run_branched_episode(env: DrivingEnv, policy: DrivingPolicy, episode: EvalEpisode,
                         config: BranchConfig, max_steps: int, method: str
                         ) -> list[dict[str, Any]]:
    """One episode's branch rows: the reference finds the points, `policy` drives from each.

    `env` must allow `max_steps + config.horizon` steps (a late branch drives its full
    horizon). A row is the evaluation row of the branch (world/collisions.py's end cause
    included) plus `start_step` and `point`; its `distance` counts from the branch.
    """
    reference = make_policy(config.reference)
    length, failed, _ = _reference_run(env, reference, episode, max_steps)
    points = branch_points(length, failed, episode, config, max_steps, env.world.dt)
    if not points:
        return []
    _, _, snapshots = _reference_run(env, make_policy(config.reference), episode, max_steps,
                                     tuple(p.step for p in points))
    rows = []
    for point in points:
        env.restore(snapshots[point.step])
        rows.append(_drive_branch(env, policy, episode, point, config, method))
    return rows


def _drive_branch(env: DrivingEnv, policy: DrivingPolicy, episode: EvalEpisode,
                  point: BranchPoint, config: BranchConfig, method: str) -> dict[str, Any]:
    stats = EpisodeStats(episode, env.world.reward.v_des)
    start_progress = env.progress
    observation = env.last_observation
    policy.reset(env, int(np.random.SeedSequence([episode.seed, point.step]).generate_state(1)[0]))
    started = time.perf_counter()
    for _ in range(config.horizon):
        next_observation, reward, terminated, truncated, info = env.step(
            policy.act(observation, env))
        stats.add(observation, reward, info, None)
        observation = next_observation
        if terminated or truncated:
            break
    stats.latencies = list(getattr(policy, "latencies", []))
    row = stats.row(method, getattr(policy, "name", method), time.perf_counter() - started, 1)
    failed = bool(row["collision"] or row["offroad"])
    row.update(success=not failed, distance=float(info["progress"]) - start_progress,
               start_step=point.step, point=point.kind, reference=config.reference,
               time_to_failure=stats.steps * env.world.dt if failed else math.nan)
    return row


def evaluate_branches_in_process(policy: DrivingPolicy, label: str, plan: EvalPlan,
                                 config: BranchConfig) -> pl.DataFrame:
    """Every planned episode's branch rows for one policy, in this process."""
    pool = EnvPool(plan.max_steps + config.horizon, plan.traffic)  # a late branch: full horizon
    rows = []
    for episode in plan_episodes(plan.seed, plan.maps, plan.densities, plan.episodes):
        env = pool.get(episode.map, episode.vehicles)
        rows += run_branched_episode(env, policy, episode, config, plan.max_steps, label)
    return pl.DataFrame(rows)
