"""Run a scenario suite in process: one row per instance, pass rates per family and map.

Plain functions over an env (no Ray): `run_instance` drives one staged instance with any
`DrivingPolicy` and judges it by the scenarios' pass rule; a Ray actor or the evaluation driver
calls it per instance with an env of the instance's map (`make_suite_env`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass

from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import DrivingPolicy
from didrive.platform.world.scenarios import ScenarioSpec, judge


@dataclass(frozen=True)
class SuiteRow:
    """One instance's outcome for one policy."""

    family: str
    map: str
    instance: int
    seed: int
    policy: str
    passed: bool
    cleared: bool
    time_to_failure: float
    """[s]; NaN when it passed (scenarios.judge)."""
    end_cause: str
    steps: int
    episode_return: float

    def to_dict(self) -> dict:
        return asdict(self)


def make_suite_env(map_name: str, fast: bool = True, traffic: str = "v2") -> DrivingEnv:
    """An env to stage a map's instances on (WorldConfig.vehicles plays no part in a staged
    episode, so the construction-time scene is kept small)."""
    return DrivingEnv(map=map_name, vehicles=1, fast=fast, traffic=traffic)


def run_instance(env: DrivingEnv, policy: DrivingPolicy, spec: ScenarioSpec) -> SuiteRow:
    """Stage `spec` on `env` (its map), reset `policy` with the instance seed, drive to the end,
    judge. The same (spec, policy) gives the same row on any env of that map."""
    observation, info = env.reset(options={"scenario": spec})
    policy.reset(env, spec.seed)
    total, steps, done = 0.0, 0, False
    while not done:
        observation, reward, terminated, truncated, info = env.step(
            policy.act(observation, env))
        total += float(reward)
        steps += 1
        done = terminated or truncated
    verdict = judge(str(info["end_cause"]), bool(info["scenario_cleared"]), steps, env.world.dt)
    return SuiteRow(family=spec.family, map=spec.map, instance=spec.instance, seed=spec.seed,
                    policy=policy.name, passed=verdict.passed, cleared=verdict.cleared,
                    time_to_failure=verdict.time_to_failure, end_cause=str(info["end_cause"]),
                    steps=steps, episode_return=total)


def run_suite(make_policy: Callable[[], DrivingPolicy], specs: Iterable[ScenarioSpec],
              fast: bool = True, traffic: str = "v2") -> list[SuiteRow]:
    """Every instance with a fresh policy from `make_policy`, one env per map, in order."""
    envs: dict[str, DrivingEnv] = {}
    rows = []
    for spec in specs:
        env = envs.get(spec.map)
        if env is None:
            env = envs[spec.map] = make_suite_env(spec.map, fast, traffic)
        rows.append(run_instance(env, make_policy(), spec))
    return rows


@dataclass(frozen=True)
class PassRate:
    """A policy's pass rate on one (family, map) cell, with its binomial standard error."""

    family: str
    map: str
    policy: str
    instances: int
    pass_rate: float
    se: float
    """sqrt(p (1 - p) / n): the instances are independent draws of the family."""
    cleared_rate: float
    mean_time_to_failure: float
    """Mean over the failed instances [s]; NaN when none failed."""

    def to_dict(self) -> dict:
        return asdict(self)


def pass_rates(rows: Sequence[SuiteRow]) -> list[PassRate]:
    """One PassRate per (family, map, policy), in the order the cells first appear."""
    groups: dict[tuple[str, str, str], list[SuiteRow]] = {}
    for row in rows:
        groups.setdefault((row.family, row.map, row.policy), []).append(row)
    summary = []
    for (family, map_name, policy), cell in groups.items():
        n = len(cell)
        p = sum(row.passed for row in cell) / n
        failures = [row.time_to_failure for row in cell if not row.passed]
        summary.append(PassRate(
            family=family, map=map_name, policy=policy, instances=n, pass_rate=p,
            se=math.sqrt(p * (1 - p) / n), cleared_rate=sum(row.cleared for row in cell) / n,
            mean_time_to_failure=sum(failures) / len(failures) if failures else math.nan))
    return summary
