"""Closed-loop evaluation on Ray evaluator actors, with fault tolerance and paired seeds.

Every evaluator actor receives the policy's weights once (one object in the Ray object store,
built into an algorithm when the actor starts) and keeps one environment per (map, density).
The driver keeps W actors busy with one episode per task. A task whose actor dies mid-episode
is retried by Ray on the restarted actor (`max_restarts` / `max_task_retries`), and an actor
that is gone for good is replaced and its episode resubmitted: the rerun uses the same seed and
gives the same row, results are keyed by (map, density, episode id), and each key is stored
once, so no episode is lost or counted twice.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import polars as pl
import ray
from ray.exceptions import RayActorError, RayTaskError

from didrive.data.atomic import atomic_path, write_json_atomic
from didrive.platform.evaluate.episode import (
    EnvPool,
    EvalEpisode,
    LearnedPolicy,
    episode_groups,
    plan_episodes,
    run_group,
    warm_up,
)
from didrive.platform.evaluate.metrics import summarize
from didrive.platform.provenance import git_revision, package_versions
from didrive.platform.raycluster import init_ray
from didrive.platform.world.config import MAP_NAMES
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import POLICIES, DrivingPolicy, make_policy

EPISODES_NAME = "episodes.parquet"
SUMMARY_NAME = "summary.json"
MAX_RESTARTS = 2
MAX_TASK_RETRIES = 2
MAX_RESUBMITS = 3
"""Replacement actors one episode may use before the evaluation gives up on it."""


class EvaluateError(RuntimeError):
    """An evaluation that cannot complete (an episode that raises, an actor that keeps dying)."""


def _first_line(error: BaseException) -> str:
    text = str(getattr(error, "cause", None) or error).strip().splitlines()
    return text[-1] if text else type(error).__name__


@dataclass(frozen=True)
class EvalConfig:
    """Which episodes to run: maps × densities × episode ids, all seeds fixed by `seed`."""

    maps: tuple[str, ...] = ("town03",)
    densities: tuple[int, ...] = (20, 40, 60)
    episodes: int = 100
    """Episodes per (map, density): the paper's 100."""
    seed: int = 0
    """Evaluation seed; the same for every method gives paired comparisons."""
    max_steps: int = 1000
    """Episode horizon; success = no collision or off-road within it (the paper's 1000)."""
    lockstep: int = 4
    """Episodes a learned policy drives side by side with batched decisions (1: one by one).
    Rows depend on the grouping, so it is part of the evaluation config like the seed."""

    def __post_init__(self) -> None:
        unknown = [m for m in self.maps if m not in MAP_NAMES]
        if not self.maps or unknown:
            raise ValueError(f"--map: unknown map(s) {unknown}; choose from {list(MAP_NAMES)}")
        if not self.densities or any(v <= 0 for v in self.densities):
            raise ValueError(f"--vehicles: densities must be > 0, got {list(self.densities)}")
        if self.episodes < 1:
            raise ValueError(f"--episodes: must be >= 1, got {self.episodes}")
        if self.max_steps < 1:
            raise ValueError(f"--max-steps: must be >= 1, got {self.max_steps}")
        if self.lockstep < 1:
            raise ValueError(f"--lockstep: must be >= 1, got {self.lockstep}")


@dataclass(frozen=True)
class PolicySource:
    """A checkpoint's bytes (shipped once to every actor) or a world policy by name."""

    label: str
    """The method name used in results and reports (e.g. 'didrive', 'iql', 'expert')."""
    checkpoint: bytes | None = None
    world_policy: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    overrides: tuple[str, ...] = ()
    """Dotted key=value changes of the checkpoint's config for acting (e.g. the sampler)."""

    @classmethod
    def from_checkpoint(
        cls, path: Path, label: str | None = None, overrides: Sequence[str] = ()
    ) -> PolicySource:
        """Validates the file (and the overrides, by loading it once) before anything is
        shipped anywhere."""
        from didrive.algorithms.checkpoint import load_checkpoint, read_checkpoint
        from didrive.platform.ablation import row_of

        payload = read_checkpoint(path)
        name = payload["algorithm"]
        if overrides:
            load_checkpoint(path, overrides=overrides)
        meta = {"checkpoint": str(path), "algorithm": name, "step": int(payload["step"]),
                "ablation_row": row_of(payload["config"]) if name == "didrive" else None,
                **_train_facts(payload.get("meta", {})),
                "overrides": " ".join(overrides) or None}
        return cls(label or payload["algorithm"], Path(path).read_bytes(), None, meta,
                   tuple(overrides))

    @classmethod
    def from_world_policy(cls, name: str) -> PolicySource:
        if name not in POLICIES:
            raise ValueError(f"--policy: unknown policy {name!r}; choose one of {sorted(POLICIES)}")
        return cls(name, None, name, {"policy": name})

    def build(self) -> DrivingPolicy:
        if self.world_policy is not None:
            return make_policy(self.world_policy)
        from didrive.algorithms.checkpoint import load_checkpoint

        assert self.checkpoint is not None
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "checkpoint.pt"
            path.write_bytes(self.checkpoint)
            loaded = load_checkpoint(path, overrides=self.overrides)
        return LearnedPolicy(loaded.algorithm, self.label)


def _train_facts(meta: dict[str, Any]) -> dict[str, Any]:
    train = meta.get("train", {}) if isinstance(meta, dict) else {}
    return {
        "train_seed": train.get("seed"),
        "dataset_fingerprint": meta.get("dataset_fingerprint") if isinstance(meta, dict) else None,
    }


@dataclass(frozen=True)
class EvalFault:
    """Test hook: the actor running `episode_id` exits after `after_steps` decisions, once."""

    episode_id: int
    after_steps: int
    marker: str


class _FaultyPolicy:
    def __init__(self, inner: DrivingPolicy, fault: EvalFault) -> None:
        self.inner, self.fault, self.count = inner, fault, 0
        self.name = inner.name

    def reset(self, env: DrivingEnv, seed: int) -> None:
        self.count = 0
        self.inner.reset(env, seed)

    def _tick(self) -> None:
        self.count += 1
        marker = Path(self.fault.marker)
        if self.count >= self.fault.after_steps and not marker.exists():
            marker.write_text(f"pid {os.getpid()} died in episode {self.fault.episode_id}")
            os._exit(1)

    def act(self, observation: Any, env: DrivingEnv) -> Any:
        self._tick()
        return self.inner.act(observation, env)

    def act_many(self, observations: Any) -> Any:
        self._tick()
        return self.inner.act_many(observations)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class EvalWorker:
    """Runs evaluation episode groups in one process (the Ray actor class, usable without Ray)."""

    def __init__(self, source: PolicySource, max_steps: int) -> None:
        import torch

        torch.set_num_threads(1)
        self.source = source
        self.policy = source.build()
        self.pool = EnvPool(max_steps)

    def run(self, group: Sequence[EvalEpisode], fault: EvalFault | None = None
            ) -> list[dict[str, Any]]:
        policy: Any = self.policy
        if fault is not None and any(e.episode_id == fault.episode_id for e in group):
            policy = _FaultyPolicy(self.policy, fault)
        rows = run_group(self.pool, policy, group, self.source.label)
        for row in rows:
            row["pid"] = os.getpid()
        return rows

    def pid(self) -> int:
        return os.getpid()

    def warm_up(self, maps: Sequence[str], densities: Sequence[int], slots: int) -> int:
        """Build every environment this actor may need and compile a compiled policy for
        groups of `slots` (so timing starts with ready actors)."""
        for map_name in maps:
            for vehicles in densities:
                for slot in range(slots):
                    self.pool.get(map_name, vehicles, slot)
        warm_up(self.policy, slots)
        return os.getpid()


EvaluatorActor = ray.remote(
    num_cpus=1, max_restarts=MAX_RESTARTS, max_task_retries=MAX_TASK_RETRIES
)(EvalWorker)


@dataclass
class EvalResult:
    rows: pl.DataFrame
    summary: list[dict[str, Any]]
    seconds: float
    failures: list[str] = field(default_factory=list)
    """Episodes resubmitted after their actor was gone for good."""
    out: Path | None = None

    @property
    def episodes_per_minute(self) -> float:
        return self.rows.height / self.seconds * 60 if self.seconds else 0.0


Progress = Callable[[int, int], None]


def evaluate(
    source: PolicySource,
    config: EvalConfig,
    *,
    workers: int = 2,
    address: str | None = None,
    out: Path | None = None,
    fault: EvalFault | None = None,
    progress: Progress | None = None,
) -> EvalResult:
    """Run every planned episode on `workers` Ray actors; write Parquet + summary if `out`."""
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    episodes = plan_episodes(config.seed, config.maps, config.densities, config.episodes)
    started_ray = init_ray(address, workers)
    try:
        rows, failures, seconds = _run(source, config, episodes, workers, fault, progress)
    finally:
        if started_ray:
            ray.shutdown()
    return finish(source, config, rows, seconds, failures, out)


def _run(
    source: PolicySource,
    config: EvalConfig,
    episodes: Sequence[EvalEpisode],
    workers: int,
    fault: EvalFault | None,
    progress: Progress | None,
) -> tuple[list[dict[str, Any]], list[str], float]:
    """Rows in plan order, failures, and seconds from all actors ready to the last result."""
    source_ref = ray.put(source)
    # Any: Ray types a handle's methods as the plain functions, without their `.remote`.
    actors: list[Any] = [EvaluatorActor.remote(source_ref, config.max_steps)
                         for _ in range(workers)]
    slots = min(config.lockstep, config.episodes)
    ray.get([actor.warm_up.remote(config.maps, config.densities, slots) for actor in actors])
    started = time.perf_counter()
    todo = list(reversed(episode_groups(episodes, config.lockstep)))
    pending: dict[Any, tuple[Any, tuple[EvalEpisode, ...]]] = {}
    results: dict[tuple[str, int, int], dict[str, Any]] = {}
    failures: list[str] = []
    idle = list(actors)
    try:
        while todo or pending:
            while idle and todo:
                actor, group = idle.pop(), todo.pop()
                pending[actor.run.remote(group, fault)] = (actor, group)
            ready, _ = ray.wait(list(pending), num_returns=1)
            actor, group = pending.pop(ready[0])
            key = (group[0].map, group[0].vehicles, tuple(e.episode_id for e in group))
            try:
                rows = ray.get(ready[0])
            except RayTaskError as error:  # the episode itself raised: rerunning cannot help
                raise EvaluateError(f"episodes {key} failed: {_first_line(error)}") from None
            except RayActorError as error:
                failures.append(f"{key}: {type(error).__name__}")
                if sum(f.startswith(f"{key}:") for f in failures) > MAX_RESUBMITS:
                    raise EvaluateError(f"episodes {key}: their actor died {MAX_RESUBMITS + 1} "
                                        "times; giving up") from None
                ray.kill(actor, no_restart=True)
                actors.remove(actor)
                replacement = EvaluatorActor.remote(source_ref, config.max_steps)
                actors.append(replacement)
                idle.append(replacement)
                todo.append(group)
                continue
            for row in rows:
                row_key = (row["map"], row["vehicles"], row["episode_id"])
                if row_key in results:
                    raise RuntimeError(f"episode {row_key} returned twice")
                results[row_key] = row
            idle.append(actor)
            if progress is not None:
                progress(len(results), len(episodes))
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)
    seconds = time.perf_counter() - started
    return [results[(e.map, e.vehicles, e.episode_id)] for e in episodes], failures, seconds


def finish(
    source: PolicySource,
    config: EvalConfig,
    rows: list[dict[str, Any]],
    seconds: float,
    failures: list[str],
    out: Path | None,
) -> EvalResult:
    frame = pl.DataFrame(rows).with_columns(
        pl.lit(source.meta.get("algorithm", source.label), dtype=pl.String).alias("algorithm"),
        pl.lit(source.meta.get("ablation_row"), dtype=pl.String).alias("ablation_row"),
        pl.lit(source.meta.get("train_seed"), dtype=pl.Int64).alias("train_seed"),
    )
    summary = summarize(frame, seed=config.seed)
    result = EvalResult(frame, summary, seconds, failures, out)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        with atomic_path(out / EPISODES_NAME) as tmp:
            frame.write_parquet(tmp)
        policy_seconds = float(frame["policy_seconds"].sum())
        document = {
            "method": source.label,
            "source": source.meta,
            "config": {**asdict(config), "maps": list(config.maps),
                       "densities": list(config.densities)},
            "episodes": frame.height,
            "seconds": seconds,
            "episodes_per_minute": result.episodes_per_minute,
            "policy_time_share": policy_seconds / max(float(frame["episode_seconds"].sum()), 1e-9),
            "failures": failures,
            "git_revision": git_revision(),
            "package_versions": package_versions(),
            "summary": summary,
        }
        write_json_atomic(out / SUMMARY_NAME, json_safe(document), indent=2)
    return result


def json_safe(value: Any) -> Any:
    """NaN -> None (JSON has no NaN), recursively."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
