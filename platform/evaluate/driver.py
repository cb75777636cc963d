"""Closed-loop evaluation on Ray evaluator actors, with fault tolerance and paired seeds.

Every evaluator actor receives the policy's weights once (one object in the Ray object store,
built into an algorithm when the actor starts) and keeps one environment per (map, density).
The supervisor (`platform/supervisor.py`, whose retry policy is the only one: Ray restarts no
evaluator) keeps W actors busy with one lockstep group of episodes per task. Every wait is
bounded: an actor that does not start, or a group that has no result within the group timeout,
is presumed stuck; the actor is killed (`ray.kill`) and replaced, and the group rerun on a fresh
actor, as for a collection's stuck shard. An actor that dies mid-group is replaced the same way,
the first MAX_RESTARTS times as a restart (not a failed attempt). The rerun uses the same seeds
and gives the same rows; a group that fails MAX_GROUP_ATTEMPTS times is reported by its episode
ids.

With `out`, every finished group is written at once to `out/partial/` (one Parquet file each,
atomically, beside the plan they belong to), so a killed evaluation loses only the groups in
flight: `existing="resume"` checks the plan, reruns only the missing groups and writes
`episodes.parquet` + `summary.json` exactly as an unbroken run would.

What a group's rows are is its `RowKind`: `EPISODES` (one row per planned episode, the default),
branched evaluation's `branches.BranchRows` (one row per branch point of each episode) or a
scenario suite's `suite.SuiteRows` (one row per staged instance). The driver, the out folder,
resume and the summary are the same for every kind.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import polars as pl
import ray
import torch

from didrive.algorithms.checkpoint import load_checkpoint, read_checkpoint
from didrive.algorithms.devices import resolve_device
from didrive.algorithms.registry import declared_diagnostics
from didrive.data.atomic import atomic_path, json_safe, write_json_atomic
from didrive.data.shards import stale_temporaries
from didrive.platform.ablation import acting_row
from didrive.platform.evaluate.episode import (
    EnvPool,
    EvalEpisode,
    EvalPlan,
    LearnedPolicy,
    episode_groups,
    plan_episodes,
    run_group,
    warm_up,
)
from didrive.platform.evaluate.metrics import GROUP, summarize
from didrive.platform.evaluate.risk import RISK_TTCS
from didrive.platform.faults import planned
from didrive.platform.provenance import git_revision, package_versions
from didrive.platform.raycluster import gpu_share, init_ray, worker_device
from didrive.platform.runfolder import RunFolderError, check_same_plan, claim
from didrive.platform.supervisor import Actors, After, Failure, Retry, StartError, Supervisor
from didrive.platform.world.config import MAP_NAMES, TRAFFIC_MODELS
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import POLICIES, DrivingPolicy, make_policy

EPISODES_NAME = "episodes.parquet"
SUMMARY_NAME = "summary.json"
PARTIAL_DIR = "partial"
PLAN_NAME = "plan.json"
MAX_RESTARTS = 2
"""Deaths of a group's actor rerun as restarts (a fresh actor, the same seeds), not counted
among the group's attempts nor listed in the result's failures."""
MAX_GROUP_ATTEMPTS = 3
"""Failed attempts of one episode group (its actor hung, or died beyond MAX_RESTARTS; each
rerun on a fresh actor) before it is reported failed."""
TIMEOUT_FLOOR_S = 120.0
"""Part of every group timeout (a compile when a lockstep group shrinks), and the least time an
actor may take to start (imports, weights, environments, a compiled policy's graphs)."""
SECONDS_PER_EPISODE_STEP = 0.05
"""Per step of each episode of a group. Paper-size DiDrive in float32 measured 11 ms per
episode step at lockstep 4-16 and 22 ms at lockstep 1 (decision + simulator, 2-core machine;
docs/notes/evaluation-pipeline.md): with the floor, a group may run at least 4x slower than
that before it is taken for hung."""
WAIT_S = 1.0
"""Seconds per ray.wait: how often the supervisor looks at the deadlines."""


class EvaluateError(RuntimeError):
    """An evaluation that cannot complete (an episode that raises, an actor that keeps dying)."""


EvalDirError = RunFolderError
"""An output directory this evaluation may not write into or resume (runfolder.py)."""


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
    traffic: str = "v2"
    """The world's background traffic model (WorldConfig.traffic; v1 reproduces the v1 study)."""
    risk_ttc: str = "front"
    """The TTC of the rows' high-risk metrics (risk.RISK_TTCS: the paper's front-vehicle TTC,
    or the conflict TTC that sees crossing and merging traffic); the rows carry both TTCs'
    near-collision and warning shares whichever it is."""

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
        if self.risk_ttc not in RISK_TTCS:
            raise ValueError(f"--risk-ttc: one of {list(RISK_TTCS)}, got {self.risk_ttc!r}")
        if self.traffic not in TRAFFIC_MODELS:
            raise ValueError(f"--traffic: unknown model {self.traffic!r}; choose from "
                             f"{list(TRAFFIC_MODELS)}")


Group = tuple[EvalEpisode, ...]
Rows = list[dict[str, Any]]


class RowKind(Protocol):
    """What one work group's rows are: which groups there are, how an actor makes their rows,
    what a kept group file must hold, what the stored plan records. A new kind is one more
    class with these members; the driver, resume and the out folder need no change."""

    @property
    def name(self) -> str:
        """'episodes', 'branches', 'suite': the summary's `rows`."""
        ...

    @property
    def summary_by(self) -> tuple[str, ...]:
        """The row columns the summary groups by (metrics.summarize)."""
        ...

    def groups(self, config: EvalConfig) -> list[Group]:
        """The evaluation's work groups, in plan order (each group's items have distinct
        `group_name`s)."""
        ...

    def envs(self, config: EvalConfig) -> tuple[tuple[str, int], ...]:
        """The (map, vehicles) environments an actor builds before timing starts."""
        ...

    def plan(self) -> dict[str, Any]:
        """The kind's settings, flat, for the plan a resume must match (nothing for episodes,
        so plans written before kinds existed still resume)."""
        ...

    def extra_steps(self) -> int:
        """Steps an environment must allow beyond `EvalConfig.max_steps`."""
        ...

    def slots(self, config: EvalConfig) -> int:
        """Environments per (map, density) an actor keeps (its lockstep width)."""
        ...

    def group_steps(self, config: EvalConfig) -> int:
        """Environment steps of a full group at worst, for its timeout."""
        ...

    def run(self, pool: EnvPool, policy: DrivingPolicy, group: Group, method: str,
            config: EvalConfig) -> Rows:
        """The group's rows, driven in this process."""
        ...

    def complete(self, rows: Rows, group: Group, max_steps: int) -> bool:
        """Whether `rows` are all of `group`'s rows, in order (a kept file, an actor's answer)."""
        ...


def episode_keys(row: dict[str, Any]) -> tuple[Any, ...]:
    return row.get("map"), row.get("vehicles"), row.get("episode_id"), row.get("seed")


def planned_keys(episode: EvalEpisode) -> tuple[Any, ...]:
    return episode.map, episode.vehicles, episode.episode_id, episode.seed


@dataclass(frozen=True)
class EpisodeRows:
    """One row per planned episode: a learned policy drives a group in lockstep."""

    name: str = "episodes"
    summary_by: tuple[str, ...] = GROUP

    def groups(self, config: EvalConfig) -> list[Group]:
        return plan_groups(config)

    def envs(self, config: EvalConfig) -> tuple[tuple[str, int], ...]:
        return every_env(config)

    def plan(self) -> dict[str, Any]:
        return {}

    def extra_steps(self) -> int:
        return 0

    def slots(self, config: EvalConfig) -> int:
        return min(config.lockstep, config.episodes)

    def group_steps(self, config: EvalConfig) -> int:
        return config.max_steps * self.slots(config)

    def run(self, pool: EnvPool, policy: DrivingPolicy, group: Group, method: str,
            config: EvalConfig) -> Rows:
        return run_group(pool, policy, group, method, config.risk_ttc)

    def complete(self, rows: Rows, group: Group, max_steps: int) -> bool:
        del max_steps
        return [episode_keys(r) for r in rows] == [planned_keys(e) for e in group]


EPISODES = EpisodeRows()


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
        payload = read_checkpoint(path)
        name = payload["algorithm"]
        if overrides:
            load_checkpoint(path, overrides=overrides)
        meta = {"checkpoint": str(path), "algorithm": name, "step": int(payload["step"]),
                "ablation_row": (acting_row(payload["config"], overrides) if name == "didrive"
                                 else None),
                **_train_facts(payload.get("meta", {})),
                "overrides": " ".join(overrides) or None}
        return cls(label or payload["algorithm"], Path(path).read_bytes(), None, meta,
                   tuple(overrides))

    @classmethod
    def from_world_policy(cls, name: str, label: str | None = None) -> PolicySource:
        if name not in POLICIES:
            raise ValueError(f"--policy: unknown policy {name!r}; choose one of {sorted(POLICIES)}")
        return cls(label or name, None, name, {"policy": name})

    def build(self, device: str = "cpu") -> DrivingPolicy:
        """The policy, a learned one with its networks on `device`."""
        if self.world_policy is not None:
            return make_policy(self.world_policy)

        assert self.checkpoint is not None
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "checkpoint.pt"
            path.write_bytes(self.checkpoint)
            loaded = load_checkpoint(path, overrides=self.overrides)
        loaded.algorithm.to(resolve_device(device))
        return LearnedPolicy(loaded.algorithm, self.label)


def source_diagnostics(source: PolicySource) -> tuple[str, ...]:
    """The diagnostics a learned policy's algorithm declares (none for a world policy)."""
    name = source.meta.get("algorithm")
    return declared_diagnostics(name) if source.world_policy is None and name else ()


def _train_facts(meta: dict[str, Any]) -> dict[str, Any]:
    train = meta.get("train", {}) if isinstance(meta, dict) else {}
    return {
        "train_seed": train.get("seed"),
        "dataset_fingerprint": meta.get("dataset_fingerprint") if isinstance(meta, dict) else None,
    }


@dataclass(frozen=True)
class EvalFault:
    """Test hook (`faults.inject`): the actor running `episode_id` fails after `after_steps`
    decisions, the first `times` times (counted as lines appended to `marker` before it fails).
    `hang=False` exits the process (a dead actor); `hang=True` sleeps for an hour instead (a
    stuck actor: only the group timeout sees it)."""

    episode_id: int
    after_steps: int
    marker: str
    hang: bool = False
    times: int = 1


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
        fired = len(marker.read_text().splitlines()) if marker.exists() else 0
        if self.count >= self.fault.after_steps and fired < self.fault.times:
            how = "hung" if self.fault.hang else "died"
            with marker.open("a") as handle:
                handle.write(f"pid {os.getpid()} {how} in episode {self.fault.episode_id}\n")
            if self.fault.hang:
                time.sleep(3600.0)
            os._exit(1)

    def act(self, observation: Any, env: DrivingEnv) -> Any:
        self._tick()
        return self.inner.act(observation, env)

    def __getattr__(self, name: str) -> Any:
        """The inner policy's attributes; `act_many` (ticking) only where it has one, so a world
        policy keeps its episode-by-episode path under the fault."""
        value = getattr(self.inner, name)
        if name != "act_many":
            return value

        def act_many(observations: Any) -> Any:
            self._tick()
            return value(observations)

        return act_many


class EvalWorker:
    """Runs evaluation episode groups in one process (the Ray actor class, usable without Ray).

    One worker may serve several evaluations in turn (an `EvaluatorPool` keeps its actor):
    `prepare` loads the next one's policy, and keeps the environments already built where
    their step budget and traffic model are the same (an instance or episode replays the same
    on a fresh environment and on one that ran others: tests/test_suite.py)."""

    def __init__(self, device: str = "cpu") -> None:
        torch.set_num_threads(1)
        self.device = device
        self.pool: EnvPool | None = None
        self.pool_key: tuple[int, str] | None = None

    def prepare(self, source: PolicySource, config: EvalConfig, kind: RowKind = EPISODES
                ) -> None:
        """The policy and settings of the evaluation this worker serves now."""
        self.source, self.kind, self.config = source, kind, config
        self.policy = source.build(self.device)
        key = (config.max_steps + kind.extra_steps(), config.traffic)
        if key != self.pool_key:
            self.pool, self.pool_key = EnvPool(*key), key

    def run(self, group: Sequence[EvalEpisode], fault: EvalFault | None = None
            ) -> list[dict[str, Any]]:
        assert self.pool is not None, "prepare() first"
        policy: Any = self.policy
        if fault is not None and any(e.episode_id == fault.episode_id for e in group):
            policy = _FaultyPolicy(self.policy, fault)
        rows = self.kind.run(self.pool, policy, tuple(group), self.source.label, self.config)
        for row in rows:
            row["pid"] = os.getpid()
        return rows

    def pid(self) -> int:
        return os.getpid()

    def warm_up(self, envs: Sequence[tuple[str, int]], slots: int) -> int:
        """Build every (map, vehicles) environment this actor may need, `slots` of each, and
        compile a compiled policy for groups of `slots` (so timing starts with ready
        actors)."""
        assert self.pool is not None, "prepare() first"
        for map_name, vehicles in envs:
            for slot in range(slots):
                self.pool.get(map_name, vehicles, slot)
        warm_up(self.policy, slots)
        return os.getpid()

    def start(self, source: PolicySource, config: EvalConfig, kind: RowKind,
              envs: Sequence[tuple[str, int]], slots: int) -> int:
        """`prepare`, then `warm_up`: the supervisor's ready call, for a new actor and for one
        an `EvaluatorPool` kept from an earlier evaluation alike."""
        self.prepare(source, config, kind)
        return self.warm_up(envs, slots)


EvaluatorActor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(EvalWorker)
"""EvalWorker as a Ray actor. Ray restarts and retries nothing: the supervisor replaces an actor
that dies or hangs (and so Ray has no restartable actor to warn about for the policy that comes
from the object store, ray-project/ray#53727)."""


class EvaluatorPool:
    """Evaluator actors kept from one `evaluate` call to the next (`evaluate(pool=…)`), per
    device and GPU share, so that a pipeline's or a bench's evaluations in one Ray session do
    not each start their actors: an actor's start is ~6 s on a 2-core AMD EPYC (imports 3.9 s,
    the policy 1.5 s, 0.4 s per map's environment; docs/notes/test-suite.md), of which a kept
    one pays the policy's load and any new environment. An evaluation takes what it needs, the
    supervisor replaces what dies or hangs as before, and the healthy actors come back at its
    end. `close` (or leaving the `with` block) kills them; so does Ray's shutdown."""

    def __init__(self) -> None:
        self.actors: dict[tuple[str, float], list[Any]] = {}

    def take(self, device: str, share: float) -> tuple[Any, ...]:
        return tuple(self.actors.pop((device, share), []))

    def keep(self, device: str, share: float, actors: Sequence[Any]) -> None:
        self.actors.setdefault((device, share), []).extend(actors)

    def close(self) -> None:
        for actors in self.actors.values():
            for actor in actors:
                ray.kill(actor, no_restart=True)
        self.actors = {}

    def __enter__(self) -> EvaluatorPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class EvalResult:
    rows: pl.DataFrame
    summary: list[dict[str, Any]]
    seconds: float
    failures: list[str] = field(default_factory=list)
    """Group attempts and actor starts that failed (hung, or died beyond MAX_RESTARTS) and were
    redone on a fresh actor; restarts are not listed."""
    out: Path | None = None
    kept: int = 0
    """Rows taken from an earlier, interrupted sitting (`existing="resume"`), not rerun."""

    @property
    def episodes_per_minute(self) -> float:
        """This sitting's rate: the rows (episodes, branch points) it ran over its seconds."""
        ran = self.rows.height - self.kept
        return ran / self.seconds * 60 if self.seconds else 0.0


Progress = Callable[[int, int], None]
"""(planned episodes done, planned episodes), after each finished group."""


def default_group_timeout(config: EvalConfig, kind: RowKind = EPISODES) -> float:
    """Seconds one group may run before its actor is presumed stuck: a floor plus a generous
    per-step cost for every environment step of a full group."""
    return TIMEOUT_FLOOR_S + SECONDS_PER_EPISODE_STEP * kind.group_steps(config)


def plan_groups(config: EvalPlan) -> list[Group]:
    """The evaluation's work groups: `lockstep` consecutive episodes of one (map, density)."""
    return episode_groups(
        plan_episodes(config.seed, config.maps, config.densities, config.episodes),
        config.lockstep)


def every_env(config: EvalPlan) -> tuple[tuple[str, int], ...]:
    """Every (map, density) of the plan."""
    return tuple((m, v) for m in config.maps for v in config.densities)


def evaluate(
    source: PolicySource,
    config: EvalConfig,
    *,
    workers: int = 2,
    address: str | None = None,
    out: Path | None = None,
    progress: Progress | None = None,
    existing: str = "resume",
    group_timeout: float | None = None,
    device: str = "cpu",
    kind: RowKind = EPISODES,
    pool: EvaluatorPool | None = None,
) -> EvalResult:
    """Run every planned episode on `workers` Ray actors; write Parquet + summary if `out`.

    `kind` says what an episode's rows are (`EPISODES`, or `branches.BranchRows`: a row per
    branch point); it is part of the plan.

    `device` (auto, cpu, cuda: `raycluster.worker_device`) is where a learned policy's
    networks run; on a GPU the actors share it (each asks Ray for 1/workers of one). It is
    no part of the plan: a resume may use another.

    `existing` says what to do when `out` already holds this evaluation, finished or partial:
    "resume" (the default, so a retried pipeline stage continues: check the plan, rerun only
    the missing groups; a finished one is returned as stored), "overwrite" (its files deleted
    first) or "refuse" (EvalDirError, the CLI's default). `group_timeout`: seconds a group may
    run before its actor is replaced (default: `default_group_timeout(config)`; an actor's
    start may take at least TIMEOUT_FLOOR_S). `pool`: actors to take and give back (the
    caller's Ray session must be running), instead of starting and killing this call's own."""
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    if pool is not None and not ray.is_initialized():
        raise ValueError("evaluate: a pool's actors live in the caller's Ray; start it first")
    actor_device = "cpu" if source.world_policy is not None else worker_device(device, address)
    timeout = default_group_timeout(config, kind) if group_timeout is None else group_timeout
    if not timeout > 0:
        raise ValueError(f"--group-timeout: must be > 0, got {group_timeout!r}")
    plan = eval_plan(source, config, kind)
    groups = kind.groups(config)
    done: dict[str, Rows] = {}
    if out is not None:
        out = Path(out)
        if check_out(out, existing, plan) == "finished":
            shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)  # killed before it was removed
            return stored_result(out)
        done = prepare_partial(out, existing, plan, groups, kind, config.max_steps)
    kept = sum(len(rows) for rows in done.values())
    todo = [group for group in groups if group_name(group) not in done]
    sink = _Sink(out, progress, done, sum(len(group) for group in groups),
                 sum(len(group) for group in groups if group_name(group) in done))
    fault = planned(EvalFault)  # tests only: platform/faults.py
    driver = _Groups(source, config, timeout, fault, sink, actor_device, kind, pool)
    if todo:
        started_ray = init_ray(address, workers)
        try:
            driver.run(todo, min(workers, len(todo)))
        finally:
            if started_ray:
                ray.shutdown()
    if driver.given_up:
        where = "" if out is None else f"; the finished ones are in {out / PARTIAL_DIR}: --resume"
        raise EvaluateError(f"{len(driver.given_up)} episode group(s) failed: "
                            + "; ".join(f"{k}: {v}" for k, v in driver.given_up.items()) + where)
    rows = [row for group in groups for row in done[group_name(group)]]
    result = finish(source, config, rows, driver.seconds, driver.failures, out, kept=kept,
                    kind=kind)
    if out is not None:
        shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)  # episodes.parquet now holds them
    return result


# -- the output directory: plan, partial groups, refuse / resume / overwrite ---------------------


def eval_plan(source: PolicySource, config: EvalConfig, kind: RowKind = EPISODES
              ) -> dict[str, Any]:
    """What a resume must continue, flat: the policy (the checkpoint's bytes by sha256, or the
    world policy), its label, acting overrides and ablation row, every EvalConfig field, and
    the row kind's settings (`RowKind.plan`). `risk_ttc` is left out at its default, so that
    evaluations recorded before it existed still resume and still count as finished."""
    checkpoint = source.checkpoint
    settings = json.loads(json.dumps(asdict(config)))
    if settings["risk_ttc"] == EvalConfig.risk_ttc:
        del settings["risk_ttc"]
    return {
        "method": source.label,
        "checkpoint_sha256": None if checkpoint is None else hashlib.sha256(checkpoint).hexdigest(),
        "world_policy": source.world_policy,
        "overrides": list(source.overrides),
        "ablation_row": source.meta.get("ablation_row"),
        **settings,
        **json.loads(json.dumps(kind.plan())),
    }


def group_name(group: Group) -> str:
    """A group's file name under partial/: its (map, density) and first episode id."""
    first = group[0]
    return f"{first.map}_{first.vehicles}_{first.episode_id:06d}.parquet"


def describe(group: Group) -> str:
    return f"{group[0].map}/{group[0].vehicles} episodes {[e.episode_id for e in group]}"


def _stored_plan(out: Path) -> tuple[str, dict[str, Any] | None] | None:
    """(what holds it, the recorded plan or None if unreadable) of the evaluation in `out`."""
    for name, path, key in ((SUMMARY_NAME, out / SUMMARY_NAME, "plan"),
                            (f"{PARTIAL_DIR}/{PLAN_NAME}", out / PARTIAL_DIR / PLAN_NAME, None)):
        if path.is_file():
            try:
                document = json.loads(path.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                return name, None
            plan = document.get(key) if key else document
            return name, plan if isinstance(plan, dict) else None
    if (out / EPISODES_NAME).is_file():
        return EPISODES_NAME, None
    return None


def check_out(out: Path, existing: str, plan: dict[str, Any]) -> str:
    """What `out` holds for this evaluation: "empty", "partial" or "finished"; EvalDirError if
    `existing` forbids going on (runfolder.claim: one line, the file or the plan fields that
    differ)."""
    stored = _stored_plan(out) if out.is_dir() else None
    decision = claim(out, existing, None if stored is None else stored[0], "evaluate",
                     "an evaluation")
    if stored is None or decision == "overwrite":
        return "empty"
    name, recorded = stored
    if recorded is None:
        raise EvalDirError(f"--resume: {out / name} records no readable evaluation plan; start "
                           "over with --overwrite")
    check_same_plan(out, "an evaluation", recorded, plan)
    return "finished" if name == SUMMARY_NAME else "partial"


def stored_result(out: Path) -> EvalResult:
    """A finished evaluation as written: this sitting ran nothing (0 s), every row is kept."""
    rows = pl.read_parquet(out / EPISODES_NAME)
    document = json.loads((out / SUMMARY_NAME).read_text())
    return EvalResult(rows, document["summary"], 0.0, list(document.get("failures", [])), out,
                      kept=rows.height)


def prepare_partial(out: Path, existing: str, plan: dict[str, Any], groups: Sequence[Group],
                    kind: RowKind = EPISODES, max_steps: int = 0) -> dict[str, Rows]:
    """Make `out/partial/` ready for this plan and return the finished groups found there.

    Overwrite (or nothing to resume): the evaluation's files are deleted and the plan recorded.
    Resume: temporaries of a killed write are deleted, and a group file is kept only if it
    holds exactly its group's rows (`RowKind.complete`: for episodes, its planned episodes'
    map, density, id and seed in order); any other is redone."""
    partial = out / PARTIAL_DIR
    if existing == "overwrite" or not (partial / PLAN_NAME).is_file():
        for path in (out / EPISODES_NAME, out / SUMMARY_NAME):
            path.unlink(missing_ok=True)
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        write_json_atomic(partial / PLAN_NAME, plan, indent=2)
        return {}
    for path in stale_temporaries(partial):
        path.unlink()
    done = {}
    for group in groups:
        path = partial / group_name(group)
        if not path.is_file():
            continue
        rows = _read_group(path)
        if rows is not None and kind.complete(rows, group, max_steps):
            done[group_name(group)] = rows
        else:
            path.unlink()
    return done


def _read_group(path: Path) -> Rows | None:
    try:
        return pl.read_parquet(path).to_dicts()
    except (OSError, pl.exceptions.PolarsError):
        return None


def save_group(out: Path, group: Group, rows: Rows) -> None:
    """One finished group's rows, atomically: a killed driver leaves whole files or none."""
    with atomic_path(out / PARTIAL_DIR / group_name(group)) as tmp:
        pl.DataFrame(rows).write_parquet(tmp)


# -- the supervisor's work: finished groups and failures -----------------------------------------


@dataclass
class _Sink:
    """Where finished groups go: `done` by group name, `out/partial/`, the progress callback
    (counting planned episodes: a branch group's rows are known only once it ran)."""

    out: Path | None
    progress: Progress | None
    done: dict[str, Rows]
    total: int
    episodes_done: int = 0

    def __post_init__(self) -> None:
        if self.progress is not None and self.done:
            self.progress(self.episodes_done, self.total)

    def add(self, group: Group, rows: Rows) -> None:
        self.done[group_name(group)] = rows
        self.episodes_done += len(group)
        if self.out is not None:
            save_group(self.out, group, rows)
        if self.progress is not None:
            self.progress(self.episodes_done, self.total)


class _Groups:
    """Evaluation's part of the supervisor's work (`supervisor.Work`): an actor for the row
    kind, a group's task and timeout, its rows checked and kept, the failures reported."""

    def __init__(self, source: PolicySource, config: EvalConfig, timeout: float,
                 fault: EvalFault | None, sink: _Sink, device: str = "cpu",
                 kind: RowKind = EPISODES, pool: EvaluatorPool | None = None) -> None:
        self.source, self.config, self.timeout, self.fault = source, config, timeout, fault
        self.sink, self.device, self.kind, self.pool = sink, device, kind, pool
        self.workers = 0
        self.seconds = 0.0
        """From every first actor ready to the last result."""
        self.source_ref: Any = None
        self.start_timeout = max(timeout, TIMEOUT_FLOOR_S)
        """An actor's start does not scale with the group, and a short group timeout (tests)
        must not kill an actor still importing on a loaded node."""
        self.failures: list[str] = []
        self.given_up: dict[str, str] = {}
        """describe(group) -> why, for groups given up (MAX_GROUP_ATTEMPTS, or raised)."""

    def run(self, todo: Sequence[Group], workers: int) -> None:
        """Run `todo` on `workers` actors (replaced as they die or hang)."""
        self.workers = workers
        self.source_ref = ray.put(self.source)
        retry = Retry(attempts=MAX_GROUP_ATTEMPTS, restarts=MAX_RESTARTS, raised=False,
                      starts=MAX_GROUP_ATTEMPTS * workers)
        share = gpu_share(self.device, workers)
        given = self.pool.take(self.device, share) if self.pool is not None else ()
        keep = None if self.pool is None else functools.partial(self.pool.keep, self.device,
                                                                  share)
        actors = Actors(workers, self.new_actor, self.warm_up, self.start_timeout, given, keep)
        supervisor = Supervisor(self, retry, actors, wait_s=WAIT_S)
        try:
            supervisor.run(todo)
        except StartError as error:
            raise EvaluateError(f"evaluator actors failed to start {error.failure.attempt} "
                                f"times; last: {error.failure.why}") from None
        self.seconds = supervisor.seconds

    def new_actor(self) -> Any:
        share = gpu_share(self.device, self.workers)
        return EvaluatorActor.options(num_gpus=share).remote(device=self.device)

    def warm_up(self, actor: Any) -> Any:
        """The ready call: this evaluation's policy and environments, on a new actor or a kept
        one alike."""
        return actor.start.remote(self.source_ref, self.config, self.kind,
                                  self.kind.envs(self.config), self.kind.slots(self.config))

    def submit(self, actor: Any, group: Group, attempt: int) -> Any:
        return actor.run.remote(group, self.fault)

    def deadline(self, group: Group, attempt: int, now: float) -> After:
        return After(self.timeout, now)

    def waited(self, running: list[Group]) -> None:
        pass

    def done(self, group: Group, rows: Rows) -> None:
        if not self.kind.complete(rows, group, self.config.max_steps):
            raise EvaluateError(f"{describe(group)}: the actor returned other {self.kind.name}")
        self.sink.add(group, rows)

    def failed(self, failure: Failure[Group]) -> None:
        group = failure.item
        if group is None:
            self.failures.append(f"actor start {failure.attempt}: {failure.why}")
        elif failure.cause == "raised":  # the episode itself raised: rerunning cannot help
            self.given_up[describe(group)] = f"{failure.why} (raised; not rerun)"
        elif not failure.restart:
            self.failures.append(f"{describe(group)} attempt {failure.attempt}: {failure.why}")
            if failure.final:
                self.given_up[describe(group)] = f"{failure.why}, {failure.attempt} attempts"


def finish(
    source: PolicySource,
    config: EvalConfig,
    rows: list[dict[str, Any]],
    seconds: float,
    failures: list[str],
    out: Path | None,
    kept: int = 0,
    kind: RowKind = EPISODES,
) -> EvalResult:
    frame = pl.DataFrame(rows).with_columns(
        pl.lit(source.meta.get("algorithm", source.label), dtype=pl.String).alias("algorithm"),
        pl.lit(source.meta.get("ablation_row"), dtype=pl.String).alias("ablation_row"),
        pl.lit(source.meta.get("train_seed"), dtype=pl.Int64).alias("train_seed"),
    )
    summary = summarize(frame, by=kind.summary_by, seed=config.seed,
                        diagnostics=source_diagnostics(source))
    result = EvalResult(frame, summary, seconds, failures, out, kept)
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
            "rows": kind.name,
            "episodes": frame.height,
            "seconds": seconds,
            "episodes_per_minute": result.episodes_per_minute,
            "policy_time_share": policy_seconds / max(float(frame["episode_seconds"].sum()), 1e-9),
            "failures": failures,
            "resumed_episodes": kept,
            "plan": eval_plan(source, config, kind),
            "git_revision": git_revision(),
            "package_versions": package_versions(),
            "summary": summary,
        }
        write_json_atomic(out / SUMMARY_NAME, json_safe(document), indent=2)
    return result



