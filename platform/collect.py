"""Offline dataset collection: a pure plan, an episode recorder, Ray collector actors, a driver.

The plan fixes every episode before anything runs: episode `i` has the seed
`episode_seed(dataset_seed, i)`, a density chosen round-robin by id, and a policy label drawn by a
seeded apportionment so that exactly `round(expert_fraction * N)` episodes are expert (and every
density within one of its own share). Shard `k` holds the fixed episode ids
`[k * E, (k + 1) * E)`, so a shard's content depends on the plan alone and rerunning it, on any
actor, any number of times, gives the same data.

Each `CollectorActor` (one CPU, one environment per (map, density), built lazily) runs a whole
shard and writes it itself with `write_shard` (temporary file + `os.replace`): a task that Ray
retries after the actor died, or that the driver resubmits, rewrites the same bytes under the
same name, never a second copy. The driver keeps W actors busy, waits with `ray.wait`, replaces a
dead actor and resubmits its shard, and rewrites the manifest atomically after every completed
shard; a killed driver leaves only complete shards, which `resume=True` keeps.

Ray lives here and in the CLI; `didrive.data` (the format) knows nothing about it.

Measured with Ray 2.61: a driver killed with SIGKILL after starting its own local Ray leaves
`ray::DashboardAgent` and `ray::RuntimeEnvAgent` processes behind (raylet and GCS exit); kill
them by pid. A driver joined to a cluster with `address` leaves nothing: its actors die with it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import ray
from ray.exceptions import RayActorError, RayTaskError

from didrive.data.errors import DatasetError
from didrive.data.layout import OBS_DIM
from didrive.data.manifest import MANIFEST_NAME as MANIFEST_NAME
from didrive.data.manifest import (
    DatasetManifest,
    ShardEntry,
    file_sha256,
    read_manifest,
    write_manifest,
)
from didrive.data.schema import (
    ACTION_DIM,
    INFO_ARRAYS,
    POLICY_NAMES,
    SCHEMA_VERSION,
    EpisodeMeta,
    EpisodeRecord,
)
from didrive.data.shards import is_shard_name, shard_summary, stale_temporaries, write_shard
from didrive.platform.provenance import git_revision, package_versions
from didrive.platform.world.config import MAP_NAMES, WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import (
    DrivingPolicy,
    ExpertConfig,
    ExplorationConfig,
    make_policy,
)

SHARD_SUFFIX = ".h5"
POLICY_STREAM = 1
"""SeedSequence key separating a policy's random stream from the environment's."""
MIX_STREAM = 2
"""SeedSequence key of the permutation that assigns policy labels."""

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

    def __post_init__(self) -> None:
        validate_collect_config(self)

    def to_dict(self) -> dict[str, Any]:
        values = asdict(self)
        values["densities"] = list(self.densities)
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> CollectConfig:
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"CollectConfig: unknown field(s) {sorted(unknown)}")
        values = dict(values)
        if "densities" in values:
            values["densities"] = tuple(values["densities"])
        return cls(**values)


def _is_int(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def validate_collect_config(config: CollectConfig) -> None:
    """ValueError naming the CLI flag of the first bad field."""
    if config.map not in MAP_NAMES:
        raise ValueError(f"--map: unknown map {config.map!r}; choose one of {list(MAP_NAMES)}")
    if not config.densities or not all(_is_int(d) and 0 < d <= 120 for d in config.densities):
        raise ValueError(
            f"--vehicles: densities must be integers in 1..120, got {list(config.densities)}"
        )
    if len(set(config.densities)) != len(config.densities):
        raise ValueError(f"--vehicles: densities repeat, got {list(config.densities)}")
    if not _is_int(config.episodes) or config.episodes <= 0:
        raise ValueError(f"--episodes: must be an integer > 0, got {config.episodes!r}")
    if not _is_int(config.seed) or not 0 <= config.seed < 2**63:
        raise ValueError(f"--seed: must be an integer in [0, 2^63), got {config.seed!r}")
    fraction = config.expert_fraction
    if not (isinstance(fraction, float | int) and math.isfinite(fraction) and 0 <= fraction <= 1):
        raise ValueError(f"--expert-fraction: must be in [0, 1], got {fraction!r}")
    if not _is_int(config.shard_episodes) or config.shard_episodes <= 0:
        raise ValueError(f"--shard-episodes: must be an integer > 0, got {config.shard_episodes!r}")
    if not _is_int(config.max_steps) or config.max_steps <= 0:
        raise ValueError(f"--max-steps: must be an integer > 0, got {config.max_steps!r}")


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
(17.5 s at 10 Hz), ~1.26 M steps, ~40-50 min with 2 workers on 2 cores. Measured on 240 such
episodes: every one ran to the horizon, so the dataset has no -100 collision/off-road steps;
`--max-steps 1000` (7.2 M steps, ~5 h on 2 cores) gives 1 % expert and 31 % exploration
failures (210 episodes measured)."""


@dataclass(frozen=True)
class EpisodePlan:
    """One planned episode: everything a collector needs to produce it."""

    episode_id: int
    seed: int
    """Environment seed (EpisodeMeta.seed); the policy gets policy_seed(seed)."""
    policy: str
    vehicles: int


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


def make_plan(config: CollectConfig) -> CollectionPlan:
    """The deterministic plan of a dataset (no I/O, no randomness beyond the seeds)."""
    labels = assign_policies(config)
    episodes = [
        EpisodePlan(
            episode_id=i,
            seed=episode_seed(config.seed, i),
            policy=labels[i],
            vehicles=config.densities[i % len(config.densities)],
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
    return WorldConfig(map=config.map, vehicles=vehicles, max_steps=config.max_steps)


def manifest_config(config: CollectConfig) -> dict[str, Any]:
    """What the manifest records as the plan; `resume` refuses a directory whose record differs.

    Besides the collection settings it holds the world's and the policies' configurations, so a
    change of reward constants or expert gains between two runs cannot mix into one dataset.
    """
    world = world_config(config, config.densities[0]).to_dict()
    world["vehicles"] = list(config.densities)
    return _jsonable(
        {
            **config.to_dict(),
            "world": world,
            "expert": asdict(ExpertConfig()),
            "exploration": asdict(ExplorationConfig()),
        }
    )


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value))


# -- time estimate -------------------------------------------------------------------------------

STEP_RATES: dict[int, float] = {5: 900.0, 10: 750.0, 20: 500.0, 40: 300.0, 60: 180.0}
"""Policy + env steps per second of one worker by density, measured on the 2-core development
machine (town03, expert and exploration alike, `didrive bench sim` / `bench collect`); densities
in between are interpolated linearly, beyond the table the nearest end is used."""
SURVIVAL = 0.97
"""Share of the horizon an average episode lasts (measured: 1.0 at 175 steps, 0.968 at 1000)."""
SCALING = 0.9
"""Per-worker efficiency assumed with several workers."""


def step_rate(vehicles: int) -> float:
    keys = sorted(STEP_RATES)
    return float(np.interp(vehicles, keys, [STEP_RATES[k] for k in keys]))


@dataclass(frozen=True)
class Estimate:
    steps: int
    """Expected steps (SURVIVAL of the horizon)."""
    max_steps: int
    """Upper bound: every episode runs to the horizon."""
    seconds: float


def estimate(shards: Sequence[ShardPlan], horizon: int, workers: int) -> Estimate:
    """Expected steps and wall time of `shards`, from the constant STEP_RATES table."""
    episodes = [e for shard in shards for e in shard.episodes]
    worker_seconds = sum(horizon * SURVIVAL / step_rate(e.vehicles) for e in episodes)
    parallel = max(1, min(workers, len(shards)))
    efficiency = 1.0 if parallel == 1 else SCALING
    return Estimate(
        steps=round(len(episodes) * horizon * SURVIVAL),
        max_steps=len(episodes) * horizon,
        seconds=worker_seconds / (parallel * efficiency),
    )


def format_seconds(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# -- recording one episode -----------------------------------------------------------------------


class EpisodeBuffers:
    """Preallocated arrays for one episode of at most `horizon` steps, reused episode after episode.

    Observations live in one (horizon + 1, OBS_DIM) array: `observations` is rows [0, T) and
    `next_observations` rows [1, T], both views. `record()` copies them out at the episode's end.
    """

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.obs = np.zeros((horizon + 1, OBS_DIM), dtype=np.float32)
        self.actions = np.zeros((horizon, ACTION_DIM), dtype=np.float32)
        self.rewards = np.zeros(horizon, dtype=np.float32)
        self.terminals = np.zeros(horizon, dtype=bool)
        self.timeouts = np.zeros(horizon, dtype=bool)
        self.infos = {
            name: np.zeros((horizon, *shape), dtype=dtype)
            for name, (dtype, shape) in INFO_ARRAYS.items()
        }
        self.info_items = list(self.infos.items())

    def arrays(self, length: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Copies of the first `length` steps (the buffers are reused)."""
        obs = self.obs[: length + 1].copy()
        arrays = {
            "observations": obs[:length],
            "actions": self.actions[:length].copy(),
            "rewards": self.rewards[:length].copy(),
            "terminals": self.terminals[:length].copy(),
            "timeouts": self.timeouts[:length].copy(),
            "next_observations": obs[1:],
        }
        infos = {name: buffer[:length].copy() for name, buffer in self.info_items}
        return arrays, infos


def record_episode(
    env: DrivingEnv,
    policy: DrivingPolicy,
    episode: EpisodePlan,
    buffers: EpisodeBuffers | None = None,
) -> EpisodeRecord:
    """Run one planned episode to termination or truncation and return it as an EpisodeRecord.

    `terminals` marks a crash or an off-road exit, `timeouts` the truncation at the horizon
    (env.world.max_steps); infos are the env's info values after each step.
    """
    horizon = env.world.max_steps
    if buffers is None or buffers.horizon != horizon:
        buffers = EpisodeBuffers(horizon)
    obs_buf, actions, rewards = buffers.obs, buffers.actions, buffers.rewards
    info_items = buffers.info_items
    obs, info = env.reset(seed=episode.seed)
    policy.reset(env, policy_seed(episode.seed))
    obs_buf[0] = obs
    total = 0.0
    terminated = truncated = False
    t = 0
    while t < horizon:
        action = np.clip(policy.act(obs, env), -1.0, 1.0)
        obs, reward, terminated, truncated, info = env.step(action)
        obs_buf[t + 1] = obs
        actions[t] = action
        rewards[t] = reward
        total += reward
        for name, buffer in info_items:
            buffer[t] = info[name]
        t += 1
        if terminated or truncated:
            break
    buffers.terminals[:t] = False
    buffers.timeouts[:t] = False
    buffers.terminals[t - 1] = terminated
    buffers.timeouts[t - 1] = not terminated
    arrays, infos = buffers.arrays(t)
    meta = EpisodeMeta(
        episode_id=episode.episode_id,
        seed=episode.seed,
        policy=policy.name,
        map=env.world.map,
        vehicles=env.world.vehicles,
        length=t,
        episode_return=float(total),
        success=bool(info["success"]),
        collision=bool(info["crashed"]),
        offroad=bool(info["offroad"]),
        distance=float(info["progress"]),
    )
    return EpisodeRecord(meta=meta, arrays=arrays, infos=infos)


# -- one shard, on whichever process runs it -----------------------------------------------------


@dataclass(frozen=True)
class FaultInjection:
    """Tests only: the collector running shard `shard_index` fails once.

    It fails after the first episode whose end brings the shard to >= `after_steps` steps, before
    the shard is written, and only if `marker` does not exist yet (it creates it first), so the
    retried task succeeds. `hang=False` calls os._exit(1) (a dead actor); `hang=True` sleeps
    for an hour instead (a stuck actor, which only RunOptions.shard_timeout can detect).
    """

    shard_index: int
    after_steps: int
    marker: str
    hang: bool = False


@dataclass(frozen=True)
class ShardTask:
    """What a collector needs to produce and write one shard."""

    shard: ShardPlan
    config: CollectConfig
    out_dir: str
    attrs: dict[str, Any]
    """Shard attributes besides shard_index (env_config, package_versions, git_revision,
    dataset_seed)."""
    fault: FaultInjection | None = None


class ShardCollector:
    """Runs shards; one environment per (map, density, horizon), built on first use.

    Plain Python: `CollectorActor` is this class as a Ray actor, and tests or a single process can
    use it directly.
    """

    def __init__(self, progress_board: str | None = None) -> None:
        self._envs: dict[tuple[str, int, int], DrivingEnv] = {}
        self._policies: dict[str, DrivingPolicy] = {
            name: make_policy(name) for name in POLICY_NAMES
        }
        self._buffers: EpisodeBuffers | None = None
        self._board_name = progress_board
        self._board: Any = None

    def ready(self, config: CollectConfig | None = None) -> int:
        """Build the environments a plan needs (if given); returns this process's pid."""
        if config is not None:
            for vehicles in config.densities:
                self._env(world_config(config, vehicles))
        return os.getpid()

    def _env(self, world: WorldConfig) -> DrivingEnv:
        key = (world.map, world.vehicles, world.max_steps)
        if key not in self._envs:
            self._envs[key] = DrivingEnv(world)
        return self._envs[key]

    def run_shard(self, task: ShardTask) -> list[EpisodeRecord]:
        """Every episode of the shard, in id order (nothing written)."""
        records: list[EpisodeRecord] = []
        steps = 0
        for episode in task.shard.episodes:
            env = self._env(world_config(task.config, episode.vehicles))
            if self._buffers is None or self._buffers.horizon != env.world.max_steps:
                self._buffers = EpisodeBuffers(env.world.max_steps)
            record = record_episode(env, self._policies[episode.policy], episode, self._buffers)
            records.append(record)
            steps += record.meta.length
            self._report(task.shard.index, len(records), steps)
            _maybe_fail(task, steps)
        return records

    def collect_shard(self, task: ShardTask) -> dict[str, Any]:
        """Run the shard and write it atomically; a summary for the driver's manifest."""
        started, started_cpu = time.perf_counter(), time.process_time()
        records = self.run_shard(task)
        collected = time.perf_counter()
        path = Path(task.out_dir) / task.shard.name
        summary = write_shard(path, records, {**task.attrs, "shard_index": task.shard.index})
        sha256 = file_sha256(path)
        return {
            "index": task.shard.index,
            "name": task.shard.name,
            "episode_ids": [int(i) for i in summary.episode_ids],
            "steps": int(summary.steps),
            "sha256": sha256,
            "collect_seconds": collected - started,
            "write_seconds": time.perf_counter() - collected,
            "cpu_seconds": time.process_time() - started_cpu,
            "pid": os.getpid(),
        }

    def _report(self, shard_index: int, episodes: int, steps: int) -> None:
        """Tell the driver's ProgressBoard (a named actor, looked up once); never fails a shard."""
        if self._board_name is None:
            return
        if self._board is None:
            try:
                self._board = ray.get_actor(self._board_name)
            except ValueError:
                self._board_name = None
                return
        self._board.report.remote(shard_index, episodes, steps)


def _maybe_fail(task: ShardTask, steps: int) -> None:
    fault = task.fault
    if fault is None or fault.shard_index != task.shard.index or steps < fault.after_steps:
        return
    marker = Path(fault.marker)
    if marker.exists():
        return
    marker.write_text(f"pid {os.getpid()} failed in shard {task.shard.index} after {steps} steps")
    if fault.hang:
        time.sleep(3600.0)
    os._exit(1)


DEFAULT_MAX_RESTARTS = 2
DEFAULT_MAX_TASK_RETRIES = 2
CollectorActor = ray.remote(
    num_cpus=1, max_restarts=DEFAULT_MAX_RESTARTS, max_task_retries=DEFAULT_MAX_TASK_RETRIES
)(ShardCollector)
"""ShardCollector as a Ray actor: a process that dies mid-shard is restarted and the shard task
retried on it (up to the limits); the driver replaces an actor that is gone for good."""


class ShardProgress:
    """Latest (episodes, steps) per shard in flight, reported by collectors after each episode.

    Reports overwrite (a retried shard starts again from zero), so the driver's totals never
    double-count.
    """

    def __init__(self) -> None:
        self._shards: dict[int, tuple[int, int]] = {}

    def report(self, shard_index: int, episodes: int, steps: int) -> None:
        self._shards[shard_index] = (episodes, steps)

    def forget(self, shard_index: int) -> None:
        self._shards.pop(shard_index, None)

    def snapshot(self) -> dict[int, tuple[int, int]]:
        return dict(self._shards)


ProgressBoard = ray.remote(num_cpus=0)(ShardProgress)
"""ShardProgress as a (named, CPU-less) Ray actor, one per collection run."""


# -- the driver ----------------------------------------------------------------------------------


class CollectError(RuntimeError):
    """Collection could not finish (a shard failed on every attempt)."""


class ShardTimeoutError(RuntimeError):
    """A shard ran longer than RunOptions.shard_timeout (its actor is presumed stuck)."""


class PlanMismatchError(ValueError):
    """The output directory holds a dataset of a different plan."""


@dataclass(frozen=True)
class RunOptions:
    """How to run a plan: where, how wide, and how hard to retry."""

    workers: int = 2
    """Collector actors (one CPU each)."""
    address: str | None = None
    """Ray cluster to join ('auto', 'ray://host:10001', 'host:6379'); None starts a local Ray
    with `workers` CPUs. On several nodes `out` must be storage every node sees (NFS)."""
    resume: bool = False
    """Keep the complete shards already in `out` and collect the rest."""
    progress: bool = True
    """Show a tqdm bar of episodes and steps (stderr)."""
    max_restarts: int = DEFAULT_MAX_RESTARTS
    """Ray restarts of a dead collector actor."""
    max_task_retries: int = DEFAULT_MAX_TASK_RETRIES
    """Ray retries of a shard task whose actor died."""
    max_shard_attempts: int = 3
    """Driver submissions of one shard (each to a live or a fresh actor) before giving up."""
    wait_timeout: float = 0.5
    """Seconds per ray.wait; also the progress bar's refresh period."""
    shard_timeout: float | None = None
    """Seconds a shard may run before its actor is presumed stuck, killed and the shard
    resubmitted to a fresh actor (None: wait forever). Size it well above the slowest shard."""
    fault: FaultInjection | None = None
    """Tests only; see FaultInjection."""

    def __post_init__(self) -> None:
        if not _is_int(self.workers) or self.workers <= 0:
            raise ValueError(f"--workers: must be an integer > 0, got {self.workers!r}")
        if self.max_shard_attempts <= 0:
            raise ValueError("max_shard_attempts: must be > 0")
        if self.shard_timeout is not None and not self.shard_timeout > 0:
            raise ValueError(f"--shard-timeout: must be > 0, got {self.shard_timeout!r}")


@dataclass
class CollectResult:
    """What a collection run did."""

    out: Path
    manifest: DatasetManifest
    shards_written: list[int] = field(default_factory=list)
    shards_kept: list[int] = field(default_factory=list)
    """Complete shards found in `out` by `resume` and not redone."""
    failures: list[str] = field(default_factory=list)
    """Shard attempts that failed and were resubmitted (actor deaths Ray could not absorb)."""
    episodes: int = 0
    steps: int = 0
    """Episodes and steps collected in this run."""
    seconds: float = 0.0
    """Wall time from the first submission to the last result (actors already started)."""
    worker_seconds: float = 0.0
    """Sum of the collectors' time spent running episodes."""
    write_seconds: float = 0.0
    """Sum of the collectors' time spent writing shards (and hashing them)."""
    cpu_seconds: float = 0.0
    """Sum of the collectors' process CPU time for their shards (episodes and writes)."""

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds if self.seconds else 0.0


COLLECT_PACKAGES = ("didrive", "numpy", "gymnasium", "highway-env", "h5py", "ray")
"""Versions stored with every shard (the simulator stack and the writer)."""


def shard_attrs(config: CollectConfig) -> dict[str, Any]:
    world = manifest_config(config)["world"]
    return {
        "env_config": world,
        "package_versions": package_versions(COLLECT_PACKAGES),
        "git_revision": git_revision(),
        "dataset_seed": config.seed,
    }


def new_manifest(config: CollectConfig, entries: Iterable[ShardEntry]) -> DatasetManifest:
    return DatasetManifest(
        schema_version=SCHEMA_VERSION,
        dataset_seed=config.seed,
        requested_episodes=config.episodes,
        config=manifest_config(config),
        shards=sorted(entries, key=lambda entry: entry.name),
    )


def check_plan(manifest: DatasetManifest, config: CollectConfig, out: Path) -> None:
    """PlanMismatchError naming what differs between `out`'s manifest and this plan."""
    expected = manifest_config(config)
    differences = []
    if manifest.dataset_seed != config.seed:
        differences.append(f"seed {manifest.dataset_seed} != {config.seed}")
    if manifest.requested_episodes != config.episodes:
        differences.append(f"episodes {manifest.requested_episodes} != {config.episodes}")
    recorded = _jsonable(manifest.config)
    keys = sorted(set(recorded) | set(expected))
    differences += [
        f"{key} {recorded.get(key)!r} != {expected.get(key)!r}"
        for key in keys
        if key not in ("seed", "episodes") and recorded.get(key) != expected.get(key)
    ]
    if differences:
        raise PlanMismatchError(
            f"--resume: {out} holds a dataset of a different plan ({'; '.join(differences)}); "
            "use the original settings or a new --out"
        )


def prepare_output(plan: CollectionPlan, out: Path, resume: bool) -> dict[int, ShardEntry]:
    """Check `out` against the plan and return the complete shards to keep, by index.

    A directory with a dataset needs `resume`; with it, leftover temporary files are deleted,
    shards listed in the manifest are kept if their file exists, and shard files written after
    the last manifest update are kept if shard_summary reads them with the planned episode ids.
    Anything else under a planned shard name is deleted and redone.
    """
    config = plan.config
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} is a file, not a directory")
    out.mkdir(parents=True, exist_ok=True)
    has_dataset = (out / MANIFEST_NAME).exists() or any(
        p.is_file() and is_shard_name(p.name) for p in out.iterdir()
    )
    if not has_dataset:
        _delete_temporaries(out)
        return {}
    if not resume:
        raise ValueError(
            f"--out: {out} already holds a dataset; pass --resume to finish it or pick a new --out"
        )
    manifest = _read_manifest_for_resume(out)
    check_plan(manifest, config, out)
    _delete_temporaries(out)
    listed = {entry.name: entry for entry in manifest.shards}
    kept: dict[int, ShardEntry] = {}
    for shard in plan.shards:
        path = out / shard.name
        entry = listed.get(shard.name)
        if entry is not None and path.exists() and tuple(entry.episode_ids) == shard.episode_ids:
            kept[shard.index] = entry
        elif path.exists():
            found = _complete_shard(path, shard)
            if found is None:
                path.unlink()
            else:
                kept[shard.index] = found
    return kept


def _read_manifest_for_resume(out: Path) -> DatasetManifest:
    if not (out / MANIFEST_NAME).exists():
        raise ValueError(
            f"--resume: {out} has shard files but no {MANIFEST_NAME}; its plan is unknown, "
            "so it cannot be resumed (pick a new --out)"
        )
    try:
        return read_manifest(out)
    except DatasetError as error:
        raise ValueError(f"--resume: {error}") from None


def _complete_shard(path: Path, shard: ShardPlan) -> ShardEntry | None:
    try:
        summary = shard_summary(path)
    except DatasetError:
        return None
    if tuple(summary.episode_ids) != shard.episode_ids:
        return None
    return ShardEntry(
        name=shard.name,
        episode_ids=list(summary.episode_ids),
        steps=int(summary.steps),
        sha256=file_sha256(path),
    )


def _delete_temporaries(out: Path) -> None:
    """Leftovers of interrupted writes; only the driver runs now, so none is still being written."""
    for path in stale_temporaries(out):
        path.unlink(missing_ok=True)


def _entry(result: dict[str, Any]) -> ShardEntry:
    return ShardEntry(
        name=result["name"],
        episode_ids=list(result["episode_ids"]),
        steps=result["steps"],
        sha256=result["sha256"],
    )


@dataclass
class _Progress:
    """The driver's tqdm bar: completed shards exactly, shards in flight from the board."""

    total: int
    enabled: bool
    initial_episodes: int = 0
    done_episodes: int = 0
    done_steps: int = 0
    started: float = field(default_factory=time.perf_counter)
    bar: Any = None

    def __post_init__(self) -> None:
        if self.enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, initial=self.initial_episodes, unit="ep")

    def update(self, in_flight: dict[int, tuple[int, int]]) -> None:
        if self.bar is None:
            return
        episodes = (
            self.initial_episodes + self.done_episodes + sum(e for e, _ in in_flight.values())
        )
        steps = self.done_steps + sum(s for _, s in in_flight.values())
        self.bar.n = min(episodes, self.total)
        rate = steps / max(time.perf_counter() - self.started, 1e-9)
        self.bar.set_postfix_str(f"{steps:,} steps, {rate:,.0f} steps/s", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def collect(
    config: CollectConfig,
    out: Path,
    options: RunOptions | None = None,
    log: Callable[[str], None] = print,
) -> CollectResult:
    """Collect `config`'s plan into `out` with Ray collector actors; see the module docstring.

    Uses the Ray already initialised in this process if there is one, else starts (and stops) a
    local Ray or joins `options.address`.
    """
    options = options or RunOptions()
    out = Path(out)
    plan = make_plan(config)
    kept = prepare_output(plan, out, options.resume)
    manifest = new_manifest(config, kept.values())
    write_manifest(out, manifest)
    result = CollectResult(out=out, manifest=manifest, shards_kept=sorted(kept))
    todo = [shard for shard in plan.shards if shard.index not in kept]
    left = estimate(todo, config.max_steps, options.workers)
    log(
        f"plan: {config.episodes} episodes ({len(plan.shards)} shards, {len(kept)} complete), "
        f"map {config.map}, densities {list(config.densities)}, horizon {config.max_steps}, "
        f"expert {sum(e.policy == 'expert' for e in plan.episodes)}; left ~{left.steps:,} "
        f"steps (at most {left.max_steps:,}), estimated {format_seconds(left.seconds)} "
        f"with {options.workers} worker(s)"
    )
    if not todo:
        return result
    started_ray = _init_ray(options)
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < min(options.workers, len(todo)):
            log(f"warning: the cluster has {cpus:g} CPUs for {options.workers} workers; some wait")
        _Driver(plan, todo, kept, out, options, result).run()
    finally:
        if started_ray:
            ray.shutdown()
    return result


def _init_ray(options: RunOptions) -> bool:
    if ray.is_initialized():
        return False
    runtime_env = {"env_vars": {"PYGAME_HIDE_SUPPORT_PROMPT": "1", "OMP_NUM_THREADS": "1"}}
    if options.address:
        ray.init(address=options.address, runtime_env=runtime_env, log_to_driver=True)
    else:
        ray.init(
            address="local",
            num_cpus=options.workers,
            include_dashboard=False,
            runtime_env=runtime_env,
            object_store_memory=128 * 1024**2,
        )
    return True


class _Driver:
    """The driver loop: keep every actor busy, record results, resubmit failed shards."""

    def __init__(
        self,
        plan: CollectionPlan,
        todo: list[ShardPlan],
        kept: dict[int, ShardEntry],
        out: Path,
        options: RunOptions,
        result: CollectResult,
    ) -> None:
        self.config, self.out, self.options, self.result = plan.config, out, options, result
        self.attrs = shard_attrs(plan.config)
        self.entries = dict(kept)
        self.queue = list(todo)
        self.attempts: dict[int, int] = {}
        self.pending: dict[Any, tuple[Any, ShardPlan]] = {}
        self.submitted: dict[Any, float] = {}
        """perf_counter() at submission of each pending task, for shard_timeout."""
        self.idle: list[Any] = []
        self.board_name = f"didrive-progress-{uuid.uuid4().hex}"
        self.board: Any = None
        self.progress = _Progress(
            total=plan.config.episodes,
            enabled=options.progress,
            initial_episodes=sum(len(entry.episode_ids) for entry in kept.values()),
        )

    def run(self) -> None:
        """Collect every shard in `todo`, then check that the manifest is complete."""
        try:
            self.start()
            self.loop()
        finally:
            self.stop()
        _check_complete(self.result.manifest, self.config)

    def new_actor(self) -> Any:
        options = self.options
        return CollectorActor.options(
            max_restarts=options.max_restarts, max_task_retries=options.max_task_retries
        ).remote(self.board_name)

    def start(self) -> None:
        """Start the board and the actors; wait until every actor has built its environments."""
        self.board = ProgressBoard.options(name=self.board_name).remote()
        self.idle = [self.new_actor() for _ in range(min(self.options.workers, len(self.queue)))]
        try:
            ray.get([actor.ready.remote(self.config) for actor in self.idle])
        except (RayActorError, RayTaskError) as error:
            raise CollectError(f"a collector failed to start: {_first_line(error)}") from None

    def loop(self) -> None:
        started = time.perf_counter()
        while self.queue or self.pending:
            self.fill()
            timeout = self.options.wait_timeout
            ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=timeout)
            for ref in ready:
                self.finish(ref)
            self.expire()
            if self.progress.bar is not None:
                self.progress.update(ray.get(self.board.snapshot.remote()))
        self.result.seconds = time.perf_counter() - started

    def fill(self) -> None:
        while self.queue and self.idle:
            self.submit(self.queue.pop(0), self.idle.pop())

    def submit(self, shard: ShardPlan, actor: Any) -> None:
        self.attempts[shard.index] = self.attempts.get(shard.index, 0) + 1
        task = ShardTask(shard, self.config, str(self.out), self.attrs, self.options.fault)
        ref = actor.collect_shard.remote(task)
        self.pending[ref] = (actor, shard)
        self.submitted[ref] = time.perf_counter()

    def expire(self) -> None:
        """Kill the actors of shards running longer than shard_timeout and resubmit the shards."""
        limit = self.options.shard_timeout
        if limit is None:
            return
        now = time.perf_counter()
        for ref in [r for r, at in self.submitted.items() if now - at > limit]:
            actor, shard = self.pending.pop(ref)
            del self.submitted[ref]
            self.board.forget.remote(shard.index)
            self.retry(actor, shard, ShardTimeoutError(f"still running after {limit:g} s"))

    def finish(self, ref: Any) -> None:
        actor, shard = self.pending.pop(ref)
        del self.submitted[ref]
        self.board.forget.remote(shard.index)
        try:
            shard_result = ray.get(ref)
        except (RayActorError, RayTaskError) as error:
            self.retry(actor, shard, error)
            return
        self.idle.append(actor)
        self.fill()  # the actor's next shard first, then the manifest (fsync) while it runs
        self.record(shard, shard_result)

    def retry(self, actor: Any, shard: ShardPlan, error: Exception) -> None:
        """Requeue a failed shard (first in line); a dead actor is replaced by a fresh one."""
        attempt = self.attempts[shard.index]
        self.result.failures.append(f"shard {shard.index} attempt {attempt}: {_first_line(error)}")
        if attempt >= self.options.max_shard_attempts:
            raise CollectError(
                f"shard {shard.name} failed {attempt} times; last error: {_first_line(error)}"
            )
        self.queue.insert(0, shard)
        if isinstance(error, RayActorError | ShardTimeoutError):
            ray.kill(actor, no_restart=True)
            actor = self.new_actor()
        self.idle.append(actor)

    def record(self, shard: ShardPlan, shard_result: dict[str, Any]) -> None:
        """Count a written shard and list it in the manifest (rewritten atomically)."""
        _check_result(shard_result, shard)
        result = self.result
        self.entries[shard.index] = _entry(shard_result)
        result.shards_written.append(shard.index)
        result.episodes += len(shard_result["episode_ids"])
        result.steps += shard_result["steps"]
        result.worker_seconds += shard_result["collect_seconds"]
        result.write_seconds += shard_result["write_seconds"]
        result.cpu_seconds += shard_result["cpu_seconds"]
        result.manifest = new_manifest(self.config, self.entries.values())
        write_manifest(self.out, result.manifest)
        self.progress.done_episodes += len(shard_result["episode_ids"])
        self.progress.done_steps += shard_result["steps"]

    def stop(self) -> None:
        """Close the bar and kill every actor of this run (they hold the cluster's CPUs)."""
        self.progress.close()
        for actor in [*self.idle, *(actor for actor, _ in self.pending.values())]:
            ray.kill(actor, no_restart=True)
        if self.board is not None:
            ray.kill(self.board, no_restart=True)


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[-1] if text else type(error).__name__


def _check_result(shard_result: dict[str, Any], shard: ShardPlan) -> None:
    if tuple(shard_result["episode_ids"]) != shard.episode_ids:
        raise CollectError(
            f"shard {shard.name}: collector wrote episodes {shard_result['episode_ids']}, "
            f"planned {list(shard.episode_ids)}"
        )


def _check_complete(manifest: DatasetManifest, config: CollectConfig) -> None:
    """Every requested episode exactly once, or CollectError."""
    ids = [i for entry in manifest.shards for i in entry.episode_ids]
    if sorted(ids) != list(range(config.episodes)):
        raise CollectError(
            f"manifest lists {len(ids)} episodes ({len(set(ids))} distinct), "
            f"expected ids 0..{config.episodes - 1} once each"
        )
