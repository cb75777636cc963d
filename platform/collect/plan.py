"""The collection plan: what to collect, fixed before anything runs (no Ray, no I/O), and the
time it takes at the measured figures (the one collection-time model: `estimate` here, `--plan`
through platform/plan.py).

Episode `i` has the seed `episode_seed(dataset_seed, i)`, a density chosen round-robin by id, and
a policy label drawn by a seeded apportionment so that exactly `round(expert_fraction * N)`
episodes are expert (and every density within one of its own share). Shard `k` holds the fixed
episode ids `[k * E, (k + 1) * E)`, so a shard's content depends on the plan alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from didrive.platform.figures import (
    COLLECT_KEY,
    COLLECT_PAIR_KEY,
    Figures,
    figures_table,
    per_worker_efficiency,
)
from didrive.platform.world.config import MAP_NAMES, TRAFFIC_MODELS, WorldConfig
from didrive.platform.world.policies import (
    PREDICTIONS,
    ExpertConfig,
    ExplorationConfig,
)
from didrive.platform.world.scenarios import (
    DEFAULT_SUITE,
    ScenarioSpec,
    build_instance,
    suite_cells,
)

SHARD_SUFFIX = ".h5"
POLICY_STREAM = 1
"""SeedSequence key separating a policy's random stream from the environment's."""
MIX_STREAM = 2
"""SeedSequence key of the permutation that assigns policy labels."""
SCENARIO_STREAM = 3
"""SeedSequence key of the permutation that picks the staged episodes."""
COLLECTION_INSTANCES = 10**9
"""First suite instance a collection stages, so that a dataset never holds the instances an
evaluation runs (0, 1, ... per cell); a dataset of seed s stages COLLECTION_INSTANCES + s * 10^6
+ k for its k-th staged episode of a cell."""

# -- the plan ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CollectConfig:
    """What to collect. Together with the code it fixes every step of every episode."""

    map: str = "town03"
    """Road network of every episode (see MAP_NAMES)."""
    densities: tuple[int, ...] = (20, 40, 60)
    """Background-vehicle counts; episode i runs with densities[i % len(densities)]."""
    episodes: int = 100
    """Episodes in the dataset (ids 0 .. episodes-1)."""
    seed: int = 0
    """Dataset seed: episode seeds and policy labels are pure functions of it and the id."""
    expert_fraction: float = 0.8
    """Share of expert episodes; the rest use the exploration policy ('random')."""
    shard_episodes: int = 50
    """Episodes per shard file (the unit of work, retry and resume)."""
    max_steps: int = 1000
    """Truncation horizon in policy steps (WorldConfig.max_steps); truncation sets `timeouts`."""
    traffic: str = "v2"
    """Background traffic model (WorldConfig.traffic): v1 recollects a dataset of the v1 world,
    where traffic could drive into a slow ego; datasets collected before 2026-12-23 are v1."""
    background_speeds: tuple[float, float] | None = None
    """Range of the background vehicles' target speeds in the random scenes
    (WorldConfig.background_speeds; None: the world's 4-6.5 m/s)."""
    scenario_fraction: float = 0.0
    """Share of episodes staged from `scenario_suite`'s families on `map` instead of a random
    scene (exactly round(fraction * episodes), picked by a seeded permutation; the cells in
    turn). Their instances are never an evaluation's (COLLECTION_INSTANCES)."""
    scenario_suite: str = DEFAULT_SUITE
    expert_prediction: str = "straight"
    """How the expert predicts other vehicles (ExpertConfig.prediction): "straight", every
    dataset's so far, or "route", along their planned lanes (docs/notes/dataset.md)."""

    def __post_init__(self) -> None:
        validate_collect_config(self)

    def expert_config(self) -> ExpertConfig:
        """The expert this dataset's expert episodes drive with."""
        return ExpertConfig(prediction=self.expert_prediction)

    def to_dict(self) -> dict[str, Any]:
        """The fields; the heavy-tail settings only where they are set, so that a dataset of
        before they existed records (and resumes) as it did."""
        values = asdict(self)
        values["densities"] = list(self.densities)
        if self.background_speeds is None:
            del values["background_speeds"]
        else:
            values["background_speeds"] = list(self.background_speeds)
        if not self.scenario_fraction:
            del values["scenario_fraction"], values["scenario_suite"]
        if self.expert_prediction == "straight":
            del values["expert_prediction"]
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> CollectConfig:
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"CollectConfig: unknown field(s) {sorted(unknown)}")
        values = dict(values)
        for name in ("densities", "background_speeds"):
            if values.get(name) is not None:
                values[name] = tuple(values[name])
        return cls(**values)


def is_int(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def validate_collect_config(config: CollectConfig) -> None:
    """ValueError naming the CLI flag of the first bad field."""
    if config.map not in MAP_NAMES:
        raise ValueError(f"--map: unknown map {config.map!r}; choose one of {list(MAP_NAMES)}")
    if not config.densities or not all(is_int(d) and 0 < d <= 120 for d in config.densities):
        raise ValueError(
            f"--vehicles: densities must be integers in 1..120, got {list(config.densities)}"
        )
    if len(set(config.densities)) != len(config.densities):
        raise ValueError(f"--vehicles: densities repeat, got {list(config.densities)}")
    if not is_int(config.episodes) or config.episodes <= 0:
        raise ValueError(f"--episodes: must be an integer > 0, got {config.episodes!r}")
    if not is_int(config.seed) or not 0 <= config.seed < 2**63:
        raise ValueError(f"--seed: must be an integer in [0, 2^63), got {config.seed!r}")
    fraction = config.expert_fraction
    if not (isinstance(fraction, float | int) and math.isfinite(fraction) and 0 <= fraction <= 1):
        raise ValueError(f"--expert-fraction: must be in [0, 1], got {fraction!r}")
    if not is_int(config.shard_episodes) or config.shard_episodes <= 0:
        raise ValueError(f"--shard-episodes: must be an integer > 0, got {config.shard_episodes!r}")
    if not is_int(config.max_steps) or config.max_steps <= 0:
        raise ValueError(f"--max-steps: must be an integer > 0, got {config.max_steps!r}")
    if config.traffic not in TRAFFIC_MODELS:
        raise ValueError(f"--traffic: unknown model {config.traffic!r}; choose one of "
                         f"{list(TRAFFIC_MODELS)}")
    try:
        WorldConfig(map=config.map, background_speeds=config.background_speeds)
    except ValueError as error:  # background_speeds: named as its flag
        raise ValueError(f"--background-speeds: {str(error).split(': ', 1)[1]}") from None
    fraction = config.scenario_fraction
    if not (isinstance(fraction, float | int) and math.isfinite(fraction) and 0 <= fraction <= 1):
        raise ValueError(f"--scenario-fraction: must be in [0, 1], got {fraction!r}")
    if config.expert_prediction not in PREDICTIONS:
        raise ValueError(f"--expert-prediction: one of {list(PREDICTIONS)}, got "
                         f"{config.expert_prediction!r}")
    if fraction:
        cells = scenario_cells(config)
        if not cells:
            raise ValueError(f"--scenario-suite: {config.scenario_suite!r} has no family on "
                             f"{config.map}")
        horizon = max(build_instance(f, config.map, COLLECTION_INSTANCES).horizon
                      for f in cells)
        if config.max_steps < horizon:
            raise ValueError(f"--max-steps: staged episodes run up to {horizon} steps; "
                             f"{config.max_steps} cannot hold them")


def scenario_cells(config: CollectConfig) -> list[str]:
    """The families of `scenario_suite` on the dataset's map (ValueError for an unknown
    suite)."""
    try:
        cells = suite_cells(config.scenario_suite).cells
    except ValueError as error:
        raise ValueError(f"--scenario-suite: {str(error).split(': ', 1)[1]}") from None
    return [family for family, map_name in cells if map_name == config.map]


PRESETS: dict[str, CollectConfig] = {
    "tiny": CollectConfig(
        map="town03",
        densities=(5, 10),
        episodes=6,
        shard_episodes=2,
        max_steps=25,
    ),
    "paper": CollectConfig(
        map="town03",
        densities=(20, 40, 60),
        episodes=7200,
        shard_episodes=50,
        max_steps=175,
    ),
}
"""`--preset`: `tiny` for tests and CI (seconds); `paper` the paper's scale (> 7,000 episodes,
> 1.1 M steps, the paper's ~157 steps per trajectory): 7,200 episodes of at most 175 steps
(17.5 s at 10 Hz), ~1.24 M steps, ~40-60 min with 2 workers on 2 cores. Measured on the first 300
episodes of the preset (`--preset paper --episodes 300`): 51,760 steps; expert 100 % success;
exploration 13.3 % incidents (1.7 % collision, 11.7 % off-road), 8 −100 steps (share 1.6e-4).
With a single exploration intensity, 240 such episodes had no incident at all; `--max-steps 1000`
(7.2 M steps, ~5 h on 2 cores) gives 1 % expert and 31 % exploration failures."""


@dataclass(frozen=True)
class EpisodePlan:
    """One planned episode: everything a collector needs to produce it."""

    episode_id: int
    seed: int
    """Environment seed (EpisodeMeta.seed); the policy gets policy_seed(seed)."""
    policy: str
    vehicles: int
    scenario: ScenarioSpec | None = None
    """The staged instance (`CollectConfig.scenario_fraction`; its seed is `seed`), or None for
    a random scene."""


@dataclass(frozen=True)
class ShardPlan:
    """A fixed list of episode ids written to one file."""

    index: int
    name: str
    episodes: tuple[EpisodePlan, ...]

    @property
    def episode_ids(self) -> tuple[int, ...]:
        return tuple(e.episode_id for e in self.episodes)


@dataclass(frozen=True)
class CollectionPlan:
    """The whole dataset, shard by shard."""

    config: CollectConfig
    shards: tuple[ShardPlan, ...]

    @property
    def episodes(self) -> tuple[EpisodePlan, ...]:
        return tuple(e for shard in self.shards for e in shard.episodes)


def episode_seed(dataset_seed: int, episode_id: int) -> int:
    """The environment seed of an episode: a pure function of (dataset seed, episode id)."""
    return int(np.random.SeedSequence([dataset_seed, episode_id]).generate_state(1)[0])


def policy_seed(env_seed: int) -> int:
    """The policy's seed, derived from the episode's env seed so the two streams differ."""
    return int(np.random.SeedSequence([env_seed, POLICY_STREAM]).generate_state(1)[0])


def shard_name(index: int) -> str:
    return f"shard-{index:05d}{SHARD_SUFFIX}"


def round_half_up(value: float) -> int:
    return math.floor(value + 0.5)


def expert_counts(per_density: Sequence[int], fraction: float) -> list[int]:
    """Experts per density: exactly round(fraction * total) overall, each within 1 of its share.

    Largest-remainder apportionment; ties go to the earlier density.
    """
    total = round_half_up(fraction * sum(per_density))
    quotas = [fraction * n for n in per_density]
    counts = [min(n, math.floor(q)) for n, q in zip(per_density, quotas, strict=True)]
    order = sorted(range(len(quotas)), key=lambda i: (-(quotas[i] - counts[i]), i))
    for i in order[: total - sum(counts)]:
        counts[i] += 1
    return counts


def assign_policies(config: CollectConfig) -> list[str]:
    """Policy label per episode id (see expert_counts); a seeded permutation picks which ids."""
    n_density = len(config.densities)
    ids_by_density = [
        np.arange(d, config.episodes, n_density, dtype=np.int64) for d in range(n_density)
    ]
    counts = expert_counts([len(ids) for ids in ids_by_density], config.expert_fraction)
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, MIX_STREAM]))
    labels = ["random"] * config.episodes
    for ids, count in zip(ids_by_density, counts, strict=True):
        for episode_id in rng.permutation(ids)[:count]:
            labels[int(episode_id)] = "expert"
    return labels


def staged_instances(config: CollectConfig) -> dict[int, ScenarioSpec]:
    """Episode id -> its staged instance: round(scenario_fraction * episodes) ids picked by a
    seeded permutation, in id order the suite's cells on the map in turn."""
    count = round_half_up(config.scenario_fraction * config.episodes)
    if not count:
        return {}
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, SCENARIO_STREAM]))
    ids = sorted(int(i) for i in rng.permutation(config.episodes)[:count])
    families = scenario_cells(config)
    first = COLLECTION_INSTANCES + (config.seed % 10**6) * 10**6
    return {episode_id: build_instance(families[k % len(families)], config.map,
                                       first + k // len(families))
            for k, episode_id in enumerate(ids)}


def make_plan(config: CollectConfig) -> CollectionPlan:
    """The deterministic plan of a dataset (no I/O, no randomness beyond the seeds)."""
    labels = assign_policies(config)
    staged = staged_instances(config)
    episodes = [
        EpisodePlan(
            episode_id=i,
            seed=staged[i].seed if i in staged else episode_seed(config.seed, i),
            policy=labels[i],
            vehicles=config.densities[i % len(config.densities)],
            scenario=staged.get(i),
        )
        for i in range(config.episodes)
    ]
    size = config.shard_episodes
    shards = tuple(
        ShardPlan(index=k, name=shard_name(k), episodes=tuple(episodes[start : start + size]))
        for k, start in enumerate(range(0, config.episodes, size))
    )
    return CollectionPlan(config=config, shards=shards)


def world_config(config: CollectConfig, vehicles: int) -> WorldConfig:
    return WorldConfig(map=config.map, vehicles=vehicles, max_steps=config.max_steps,
                       traffic=config.traffic, background_speeds=config.background_speeds)


def manifest_config(config: CollectConfig) -> dict[str, Any]:
    """What the manifest records as the plan; `resume` refuses a directory whose record differs.

    Besides the collection settings it holds the world's and the policies' configurations, so a
    change of reward constants or expert gains between two runs cannot mix into one dataset.
    """
    world = world_config(config, config.densities[0]).to_dict()
    world["vehicles"] = list(config.densities)
    return jsonable(
        {
            **config.to_dict(),
            "world": world,
            "expert": expert_record(config.expert_config()),
            "exploration": asdict(ExplorationConfig()),
        }
    )


def expert_record(expert: ExpertConfig) -> dict[str, Any]:
    """The expert's settings as the manifest records them: `prediction` only where it is not
    the straight line, so that a dataset of before the setting existed resumes."""
    values = asdict(expert)
    if values["prediction"] == "straight":
        del values["prediction"]
    return values


def jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value))


# -- time estimate -------------------------------------------------------------------------------
# The one model of collection time, for the collect command's estimate and for `--plan`: an
# episode lasts SURVIVAL of the horizon; shards are the unit of work, ceil(shards / workers)
# rounds of one shard's time; one collector actor runs at the measured `collect/1-worker` rate,
# and two or more keep the measured two-worker share each (platform/figures.py).

SURVIVAL = 0.97
"""Share of the horizon an average episode lasts (measured: 1.0 at 175 steps, 0.968 at 1000)."""


@dataclass(frozen=True)
class CollectRate:
    """One collector actor's measured env steps/s and the share of it each of several keeps."""

    steps_per_second: float
    per_worker: float
    """At most 1; measured with 2 workers on 2 cores, assumed for more."""


def collect_rate(figures: Figures) -> CollectRate:
    """The collection figures of a table (platform/figures.py): 1 worker, and 2 for the share."""
    return CollectRate(figures[COLLECT_KEY].per_second,
                       per_worker_efficiency(figures, COLLECT_KEY, COLLECT_PAIR_KEY))


def expected_steps(episodes: int, horizon: int) -> int:
    """Env steps of `episodes` episodes that last SURVIVAL of the `horizon` on average."""
    return round(episodes * horizon * SURVIVAL)


def collect_seconds(shards: int, cpu_seconds: float, workers: int, per_worker: float) -> float:
    """Wall time of `shards` of `cpu_seconds` together on `workers` collector actors: rounds of
    one shard's time, each worker at `per_worker` of one's rate when two or more run."""
    if shards <= 0:
        return 0.0
    used = min(workers, shards)
    efficiency = 1.0 if used <= 1 else per_worker
    return math.ceil(shards / max(1, used)) * (cpu_seconds / shards) / efficiency


@dataclass(frozen=True)
class Estimate:
    steps: int
    """Expected steps (SURVIVAL of the horizon)."""
    max_steps: int
    """Upper bound: every episode runs to the horizon."""
    seconds: float


def estimate(shards: Sequence[ShardPlan], horizon: int, workers: int,
             rate: CollectRate | None = None) -> Estimate:
    """Expected steps and wall time of `shards` on `workers` actors at `rate` (None: read the
    figures files for this machine's CPU model, `figures_table`)."""
    if rate is None:
        from didrive.platform.provenance import machine

        rate = collect_rate(figures_table(None, machine())[0])
    episodes = sum(len(shard.episodes) for shard in shards)
    steps = expected_steps(episodes, horizon)
    return Estimate(steps=steps, max_steps=episodes * horizon,
                    seconds=collect_seconds(len(shards), steps / rate.steps_per_second, workers,
                                            rate.per_worker))


def format_seconds(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# -- recording one episode -----------------------------------------------------------------------
