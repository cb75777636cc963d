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
each evaluation replays the reference to its points (`DrivingEnv.snapshot`): one pass that
snapshots the random points (drawn from the seed, known in advance) and finds the failure, and
where it failed a second pass to the seconds before it. The points are a pure function of
(evaluation seed, episode, BranchConfig, max steps), so two methods evaluated in two separate
runs branch from identical states; each row records the reference's state at its point
(`start_progress`, `start_observation_sha256`) so that this can be checked from the stored rows.

`BranchRows` is the Ray driver's row kind for these rows (`driver.RowKind`, `didrive evaluate
--branches`): a work group is one or more planned episodes with all their points.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import polars as pl

from didrive.platform.evaluate.driver import (
    EvalConfig,
    Group,
    episode_keys,
    every_env,
    plan_groups,
    planned_keys,
)
from didrive.platform.evaluate.episode import (
    EnvPool,
    EpisodeStats,
    EvalEpisode,
    EvalPlan,
    plan_episodes,
)
from didrive.platform.evaluate.metrics import GROUP
from didrive.platform.world.config import WorldConfig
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
            raise ValueError(f"--branch-horizon: must be >= 1, got {self.horizon}")
        if self.random_points < 0:
            raise ValueError(f"--branch-random: must be >= 0, got {self.random_points}")
        if any(not math.isfinite(s) or s <= 0 for s in self.before_failure):
            raise ValueError(f"--branch-before: seconds must be > 0, got "
                             f"{list(self.before_failure)}")
        if not self.before_failure and self.random_points == 0:
            raise ValueError("--branch-before, --branch-random: no branch points (no seconds "
                             "before a failure and 0 random points)")
        if self.reference not in POLICIES:
            raise ValueError(f"--branch-reference: unknown policy {self.reference!r}; choose "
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
    for step in random_steps(episode, config, max_steps):
        if step < length:
            points.setdefault(step, BranchPoint(step, "random"))
    return [points[step] for step in sorted(points)]


def random_steps(episode: EvalEpisode, config: BranchConfig, max_steps: int) -> list[int]:
    """The episode's random branch steps, drawn from its seed alone (known before the reference
    drives; those it does not reach are dropped by `branch_points`)."""
    rng = np.random.default_rng([episode.seed, 0xB4A7C4])
    return [int(s) for s in rng.integers(1, max(max_steps, 2), size=config.random_points)]


def _reference_run(env: DrivingEnv, reference: DrivingPolicy, episode: EvalEpisode,
                   max_steps: int, stops: tuple[int, ...] = ()) -> tuple[int, bool,
                                                                       dict[int, WorldSnapshot]]:
    """Drive the reference from the episode's start for at most `max_steps` steps, or until it
    fails: (steps driven, whether its last step failed, a snapshot after each of `stops`
    steps it reached)."""
    observation, _ = env.reset(seed=episode.seed)
    reference.reset(env, episode.seed)
    snapshots: dict[int, WorldSnapshot] = {}
    failed = False
    steps = 0
    while steps < max_steps:
        observation, _, terminated, _, _ = env.step(reference.act(observation, env))
        steps += 1
        if steps in stops:
            snapshots[steps] = env.snapshot()
        if terminated:
            failed = True
            break
    return steps, failed, snapshots


def run_branched_episode(env: DrivingEnv, policy: DrivingPolicy, episode: EvalEpisode,
                         config: BranchConfig, max_steps: int, method: str,
                         risk_ttc: str = "front") -> list[dict[str, Any]]:
    """One episode's branch rows: the reference finds the points, `policy` drives from each.

    `env` must allow `max_steps + config.horizon` steps (a late branch drives its full
    horizon). A row is the evaluation row of the branch (world/collisions.py's end cause
    included) plus `start_step` and `point`; its `distance` counts from the branch.
    """
    length, failed, snapshots = _reference_run(env, make_policy(config.reference), episode,
                                               max_steps, tuple(random_steps(episode, config,
                                                                             max_steps)))
    points = branch_points(length, failed, episode, config, max_steps, env.world.dt)
    missing = tuple(p.step for p in points if p.step not in snapshots)
    if missing:  # the seconds before its failure: known once it failed, driven to again
        snapshots.update(_reference_run(env, make_policy(config.reference), episode,
                                        max(missing), missing)[2])
    rows = []
    for point in points:
        env.restore(snapshots[point.step])
        start = {"reference_steps": length, "reference_failed": failed,
                 "start_progress": float(env.progress),
                 "start_observation_sha256": observation_digest(env.last_observation)}
        rows.append({**_drive_branch(env, policy, episode, point, config, method, risk_ttc),
                     **start})
    return rows


def observation_digest(observation: np.ndarray) -> str:
    """sha256 of an observation's float64 bytes: the state a branch starts from, comparable
    across separate evaluations."""
    return hashlib.sha256(np.ascontiguousarray(observation, dtype=np.float64).tobytes()
                          ).hexdigest()


def _drive_branch(env: DrivingEnv, policy: DrivingPolicy, episode: EvalEpisode,
                  point: BranchPoint, config: BranchConfig, method: str, risk_ttc: str
                  ) -> dict[str, Any]:
    stats = EpisodeStats(episode, env.world.reward.v_des, env.world.dt, risk_ttc)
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


@dataclass(frozen=True)
class BranchRows:
    """The driver's row kind (`driver.RowKind`) for branched evaluation: every branch point of
    each episode of a group, episode by episode (a learned policy decides one state at a time:
    each branch reseeds it, so rows do not depend on the grouping)."""

    config: BranchConfig
    name: str = "branches"
    summary_by: tuple[str, ...] = GROUP

    def groups(self, config: EvalConfig) -> list[Group]:
        return plan_groups(config)

    def envs(self, config: EvalConfig) -> tuple[tuple[str, int], ...]:
        return every_env(config)

    def plan(self) -> dict[str, Any]:
        return {f"branches.{key}": value for key, value in asdict(self.config).items()}

    def extra_steps(self) -> int:
        return self.config.horizon  # a late branch drives its full horizon

    def slots(self, config: EvalPlan) -> int:
        del config
        return 1

    def group_steps(self, config: EvalPlan) -> int:
        """At most two reference passes and every point's horizon, per episode of a full
        group."""
        points = len(self.config.before_failure) + self.config.random_points
        per_episode = 2 * config.max_steps + points * self.config.horizon
        return min(config.lockstep, config.episodes) * per_episode

    def run(self, pool: EnvPool, policy: DrivingPolicy, group: tuple[EvalEpisode, ...],
            method: str, config: EvalConfig) -> list[dict[str, Any]]:
        return [row for episode in group
                for row in run_branched_episode(pool.get(episode.map, episode.vehicles), policy,
                                                episode, self.config, config.max_steps, method,
                                                config.risk_ttc)]

    def complete(self, rows: list[dict[str, Any]], group: tuple[EvalEpisode, ...],
                 max_steps: int) -> bool:
        """Whether `rows` are every point of the group's episodes, in order: each episode's
        rows carry the reference's length and end, from which its points follow
        (`branch_points`). An episode without rows had no point (a reference that failed
        before its first one); that cannot be told from rows, and is taken as such."""
        by_episode: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
        for row in rows:
            by_episode.setdefault(episode_keys(row), []).append(row)
        planned = [planned_keys(e) for e in group]
        order = [key for key in planned if key in by_episode]
        if list(by_episode) != order:
            return False  # another episode's rows, or out of order
        for episode in group:
            got = by_episode.get(planned_keys(episode), [])
            if got and not self._episode_complete(got, episode, max_steps):
                return False
        return True

    def _episode_complete(self, rows: list[dict[str, Any]], episode: EvalEpisode,
                          max_steps: int) -> bool:
        facts = {(r.get("reference_steps"), r.get("reference_failed"), r.get("reference"))
                 for r in rows}
        if len(facts) != 1:
            return False
        ((length, failed, reference),) = facts
        if reference != self.config.reference or not isinstance(length, int):
            return False
        dt = WorldConfig(map=episode.map, vehicles=episode.vehicles).dt
        points = branch_points(length, bool(failed), episode, self.config, max_steps, dt)
        return ([(r.get("start_step"), r.get("point")) for r in rows]
                == [(p.step, p.kind) for p in points])


def evaluate_branches_in_process(policy: DrivingPolicy, label: str, plan: EvalConfig,
                                 config: BranchConfig) -> pl.DataFrame:
    """Every planned episode's branch rows for one policy, in this process (the Ray
    evaluation's rows, `didrive evaluate --branches`)."""
    kind = BranchRows(config)
    pool = EnvPool(plan.max_steps + kind.extra_steps(), plan.traffic)
    episodes = tuple(plan_episodes(plan.seed, plan.maps, plan.densities, plan.episodes))
    return pl.DataFrame(kind.run(pool, policy, episodes, label, plan))
