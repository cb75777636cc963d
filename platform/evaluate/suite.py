"""A scenario suite: one row per staged instance, pass rates per family and map.

In process (no Ray): `run_instance` drives one instance with any `DrivingPolicy` and judges it
by the scenarios' pass rule (`didrive bench suite` calibrates the families with it). On the
Ray evaluator actors: `SuiteRows`, the driver's row kind (`driver.RowKind`, `didrive evaluate
--suite NAME`), whose work items are the suite's instances as evaluation episodes
(`suite_episodes`) and whose rows are evaluation rows (episode.py) with the instance's verdict:
`success` is its pass. Both drive through episode.py's `run_eval_episode`, one loop.

A suite's instances are a pure function of (suite, instances per cell), so rows of two methods
evaluated in two calls pair on `episode_id` (the instance's place in the whole suite) and
`seed`, whatever maps each call ran.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import polars as pl

from didrive.platform.evaluate.driver import (
    EvalConfig,
    Group,
    Rows,
    episode_keys,
    planned_keys,
)
from didrive.platform.evaluate.episode import EnvPool, EvalEpisode, run_eval_episode, run_group
from didrive.platform.world.config import MAP_NAMES
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import DrivingPolicy
from didrive.platform.world.scenarios import DEFAULT_SUITE, ScenarioSpec, suite_cells, suite_specs

SUITE_ENV_VEHICLES = 1
"""WorldConfig.vehicles of the envs instances are staged on: it plays no part in a staged
episode (the spec places its own background), so the construction-time scene is kept small.
It is the work items' and the rows' `vehicles`; the instance's own count is `background`."""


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
    """An env to stage a map's instances on (see SUITE_ENV_VEHICLES)."""
    return DrivingEnv(map=map_name, vehicles=SUITE_ENV_VEHICLES, fast=fast, traffic=traffic)


def instance_episode(spec: ScenarioSpec, episode_id: int = 0) -> EvalEpisode:
    """A staged instance as an evaluation episode (its seed is the spec's)."""
    return EvalEpisode(spec.map, SUITE_ENV_VEHICLES, episode_id, spec.seed, spec)


def run_instance(env: DrivingEnv, policy: DrivingPolicy, spec: ScenarioSpec) -> SuiteRow:
    """Stage `spec` on `env` (its map), reset `policy` with the instance seed, drive to the end,
    judge. The same (spec, policy) gives the same row on any env of that map."""
    row = run_eval_episode(env, policy, instance_episode(spec), policy.name)
    return SuiteRow(family=spec.family, map=spec.map, instance=spec.instance, seed=spec.seed,
                    policy=policy.name, passed=row["success"], cleared=row["cleared"],
                    time_to_failure=row["time_to_failure"], end_cause=str(row["end_cause"]),
                    steps=row["steps"], episode_return=row["return"])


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


def suite_episodes(suite: str, instances: int, maps: Sequence[str], first: int = 0
                   ) -> list[EvalEpisode]:
    """The suite's instances on `maps` (numbered from `first` in every cell), cell by cell, as
    evaluation episodes: `episode_id` numbers every instance of the whole suite (so ids do not
    depend on `maps`)."""
    specs = suite_specs(suite, instances, first)
    return [instance_episode(spec, i) for i, spec in enumerate(specs) if spec.map in maps]


@dataclass(frozen=True)
class SuiteRows:
    """The driver's row kind (`driver.RowKind`) for a scenario suite: one row per instance.

    The evaluation config's `episodes` is the instances per (family, map) cell and `maps`
    selects the cells; its densities play no part (an instance places its own background).
    A group is up to `lockstep` instances of one cell, which a learned policy drives in
    lockstep as it does random episodes (its generator reseeded from the group's first
    seed, so rows depend on `lockstep`, which the plan records)."""

    suite: str = DEFAULT_SUITE
    first: int = 0
    """The first instance of every cell (`--suite-first`): instances first .. first + episodes
    - 1 (0: the suite's own numbering, the one every report so far used)."""
    name: str = "suite"
    summary_by: tuple[str, ...] = ("method", "family", "map")

    def __post_init__(self) -> None:
        suite_cells(self.suite)  # ValueError naming the suites for an unknown one
        if self.first < 0:
            raise ValueError(f"--suite-first: must be >= 0, got {self.first}")

    def episodes(self, config: EvalConfig) -> list[EvalEpisode]:
        episodes = suite_episodes(self.suite, config.episodes, config.maps, self.first)
        if not episodes:
            cells = suite_cells(self.suite).cells
            raise ValueError(f"--map: suite {self.suite!r} has no cell on {list(config.maps)} "
                             f"(its maps: {sorted({m for _, m in cells})})")
        return episodes

    def groups(self, config: EvalConfig) -> list[Group]:
        groups: list[Group] = []
        current: list[EvalEpisode] = []
        for episode in self.episodes(config):
            if current and (len(current) == config.lockstep
                            or _cell(current[0]) != _cell(episode)):
                groups.append(tuple(current))
                current = []
            current.append(episode)
        return [*groups, tuple(current)]

    def envs(self, config: EvalConfig) -> tuple[tuple[str, int], ...]:
        maps = dict.fromkeys(e.map for e in self.episodes(config))
        return tuple((m, SUITE_ENV_VEHICLES) for m in maps)

    def plan(self) -> dict[str, Any]:
        return {"suite": self.suite, **({"suite.first": self.first} if self.first else {})}

    def extra_steps(self) -> int:
        return 0  # a staged episode ends at its spec's horizon

    def slots(self, config: EvalConfig) -> int:
        return min(config.lockstep, config.episodes)

    def group_steps(self, config: EvalConfig) -> int:
        horizon = max(e.scenario.horizon for e in self.episodes(config) if e.scenario)
        return self.slots(config) * horizon

    def run(self, pool: EnvPool, policy: DrivingPolicy, group: Group, method: str,
            config: EvalConfig) -> Rows:
        return run_group(pool, policy, group, method, config.risk_ttc)  # each its horizon

    def complete(self, rows: Rows, group: Group, max_steps: int) -> bool:
        del max_steps
        return [episode_keys(r) for r in rows] == [planned_keys(e) for e in group]


def _cell(episode: EvalEpisode) -> tuple[str, str]:
    assert episode.scenario is not None
    return episode.scenario.family, episode.map


def evaluate_suite_in_process(policy: DrivingPolicy, label: str, suite: str, instances: int,
                              lockstep: int = 1, traffic: str = "v2") -> pl.DataFrame:
    """Every cell's first `instances` instances of `suite`, in this process (no Ray): the rows
    `didrive evaluate --suite` writes for the same settings (the periodic evaluation's)."""
    kind = SuiteRows(suite)
    maps = tuple(sorted({m for _, m in suite_cells(suite).cells}, key=MAP_NAMES.index))
    config = EvalConfig(maps=maps, densities=(SUITE_ENV_VEHICLES,), episodes=instances,
                        lockstep=lockstep, traffic=traffic)
    pool = EnvPool(config.max_steps, traffic)
    return pl.DataFrame([row for group in kind.groups(config)
                         for row in kind.run(pool, policy, group, label, config)])
