"""Recording episodes and writing shards in one process: `ShardCollector` (Ray-free).

`CollectorActor` in `driver.py` is this class as a Ray actor; tests and single-process tools use
it directly.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import ray

from didrive.data.layout import OBS_DIM
from didrive.data.manifest import (
    DatasetManifest,
    ShardEntry,
    file_sha256,
    write_manifest,
)
from didrive.data.schema import (
    ACTION_DIM,
    INFO_ARRAYS,
    SCHEMA_VERSION,
    EpisodeMeta,
    EpisodeRecord,
)
from didrive.data.shards import write_shard
from didrive.platform.collect.plan import (
    CollectConfig,
    EpisodePlan,
    ShardPlan,
    make_plan,
    manifest_config,
    policy_seed,
    world_config,
)
from didrive.platform.provenance import git_revision, package_versions
from didrive.platform.world.collisions import IMPACT_KEYS
from didrive.platform.world.config import WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import (
    DrivingPolicy,
    ExpertPolicy,
    make_policy,
)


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
    obs, info = (env.reset(seed=episode.seed) if episode.scenario is None
                 else env.reset(options={"scenario": episode.scenario}))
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
        **{key: info[key] for key in IMPACT_KEYS},  # what ended it: world/collisions.py
        scenario="" if episode.scenario is None else episode.scenario.family,
    )
    return EpisodeRecord(meta=meta, arrays=arrays, infos=infos)


# -- what every shard and the manifest record ------------------------------------------------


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


# -- one shard, on whichever process runs it -----------------------------------------------------


@dataclass(frozen=True)
class FaultInjection:
    """Tests only (`faults.inject`): the collector running shard `shard_index` fails once.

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
        self._envs: dict[WorldConfig, DrivingEnv] = {}
        self._policies: dict[tuple[str, str], DrivingPolicy] = {}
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
        if world not in self._envs:
            self._envs[world] = DrivingEnv(world)
        return self._envs[world]

    def policy(self, name: str, config: CollectConfig) -> DrivingPolicy:
        """The behaviour policy `name` of this dataset (its expert with the dataset's
        `expert_config`), built once per setting."""
        key = (name, config.expert_prediction)
        if key not in self._policies:
            self._policies[key] = (ExpertPolicy(config.expert_config()) if name == "expert"
                                   else make_policy(name))
        return self._policies[key]

    def run_shard(self, task: ShardTask) -> list[EpisodeRecord]:
        """Every episode of the shard, in id order (nothing written)."""
        records: list[EpisodeRecord] = []
        steps = 0
        for episode in task.shard.episodes:
            env = self._env(world_config(task.config, episode.vehicles))
            if self._buffers is None or self._buffers.horizon != env.world.max_steps:
                self._buffers = EpisodeBuffers(env.world.max_steps)
            record = record_episode(env, self.policy(episode.policy, task.config), episode,
                                    self._buffers)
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
        """Tell the driver's progress board (`supervisor.ProgressBoard`, a named actor, looked up
        once); never fails a shard."""
        if self._board_name is None:
            return
        if self._board is None:
            try:  # a progress board is named only inside a Ray actor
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


def collect_in_process(config: CollectConfig, out: Path) -> Path:
    """A whole (small) dataset in this process, no Ray: shards, then the manifest.

    For tests and benchmarks that need a real dataset quickly; `collect()` is the real thing.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    collector, entries = ShardCollector(), []
    for shard in make_plan(config).shards:
        task = ShardTask(shard, config, str(out), shard_attrs(config))
        summary = collector.collect_shard(task)
        entries.append(ShardEntry(summary["name"], summary["episode_ids"], summary["steps"],
                                  summary["sha256"]))
    write_manifest(out, new_manifest(config, entries))
    return out
