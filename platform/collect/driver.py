"""The collection driver: Ray collector actors kept busy, faults absorbed, manifest kept current.

The plan fixes every episode before anything runs: episode `i` has the seed
`episode_seed(dataset_seed, i)`, a density chosen round-robin by id, and a policy label drawn by a
seeded apportionment so that exactly `round(expert_fraction * N)` episodes are expert (and every
density within one of its own share). Shard `k` holds the fixed episode ids
`[k * E, (k + 1) * E)`, so a shard's content depends on the plan alone and rerunning it, on any
actor, any number of times, gives the same data.

Each `CollectorActor` (one CPU, one environment per (map, density), built lazily) runs a whole
shard and writes it itself with `write_shard` (temporary file + `os.replace`): a shard rerun
after its actor died or hung rewrites the same bytes under the same name, never a second copy.
The supervisor (`platform/supervisor.py`, whose retry policy is the only one: Ray restarts no
collector) keeps W actors busy, kills and replaces a dead or stuck one and reruns its shard; the
driver here rewrites the manifest atomically after every completed shard, so a killed driver
leaves only complete shards, which `existing="resume"` keeps.

Ray lives here and in the CLI; `didrive.data` (the format) knows nothing about it.

Measured with Ray 2.61: a driver killed with SIGKILL after starting its own local Ray leaves
`ray::DashboardAgent` and `ray::RuntimeEnvAgent` processes behind (raylet and GCS exit); kill
them by pid. A driver joined to a cluster with `address` leaves nothing: its actors die with it.
"""


from __future__ import annotations

import contextlib
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray
from ray.exceptions import GetTimeoutError
from tqdm.auto import tqdm

from didrive.data.errors import DatasetError, ShardChecksumError
from didrive.data.manifest import (
    MANIFEST_NAME,
    DatasetManifest,
    ShardEntry,
    file_sha256,
    read_manifest,
    verify_shard,
    write_manifest,
)
from didrive.data.shards import is_shard_name, shard_summary, stale_temporaries
from didrive.platform.collect.plan import (
    CollectConfig,
    CollectionPlan,
    ShardPlan,
    estimate,
    format_seconds,
    is_int,
    jsonable,
    make_plan,
    manifest_config,
)
from didrive.platform.collect.recorder import (
    FaultInjection,
    ShardCollector,
    ShardTask,
    new_manifest,
    shard_attrs,
)
from didrive.platform.faults import planned
from didrive.platform.raycluster import init_ray
from didrive.platform.runfolder import RunFolderError, check_existing, check_same_plan, claim
from didrive.platform.supervisor import (
    Actors,
    After,
    Failure,
    ProgressBoardActor,
    Retry,
    StartError,
    Supervisor,
)

DEFAULT_RESTARTS = 2
"""RunOptions.restarts' default: a shard whose collector died is rerun as a restart twice before
a death counts as a failed attempt (evaluation's MAX_RESTARTS is the same 2)."""
CollectorActor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(ShardCollector)
"""ShardCollector as a Ray actor. Ray restarts and retries nothing: a collector that dies or hangs
is killed and replaced by the supervisor, and its shard rerun on a fresh one."""


# -- the driver ----------------------------------------------------------------------------------


class CollectError(RuntimeError):
    """Collection could not finish (a shard failed on every attempt)."""


class ShardTimeoutError(RuntimeError):
    """A shard ran longer than RunOptions.shard_timeout (its actor is presumed stuck). Not raised
    by `collect`, which reruns such a shard and lists the attempt in `failures` ("still running
    after N s"); kept for the callers that name it among the stage errors."""


PlanMismatchError = RunFolderError
"""The output directory holds a dataset of a different plan (runfolder.py)."""


def default_shard_timeout(config: CollectConfig) -> float:
    """120 s + 20 ms per step of a full shard: 50 steps/s, against 457 steps/s for one
    collector on an idle 2-core host (docs/notes/dataset.md) and 165 per collector for two on
    the loaded AMD EPYC host (docs/notes/study.md)."""
    return 120.0 + 0.02 * config.shard_episodes * config.max_steps


@dataclass(frozen=True)
class RunOptions:
    """How to run a plan: where, how wide, and how hard to retry."""

    workers: int = 2
    """Collector actors (one CPU each)."""
    address: str | None = None
    """Ray cluster to join ('auto', 'ray://host:10001', 'host:6379'); None starts a local Ray
    with `workers` CPUs. On several nodes `out` must be storage every node sees (NFS)."""
    existing: str = "refuse"
    """When `out` already holds a dataset (runfolder.py): "refuse", "resume" (keep its complete
    shards and collect the rest) or "overwrite" (its manifest and shards deleted first)."""
    progress: bool = True
    """Show a tqdm bar of episodes and steps (stderr)."""
    on_shard: Callable[[int, int], None] | None = None
    """Told (episodes done, episodes planned) each time a shard is written: a caller's own
    progress report (the pipeline's log), beside or instead of the bar."""
    restarts: int = DEFAULT_RESTARTS
    """Deaths of a shard's collector rerun as restarts (`supervisor.Retry.restarts`): the actor
    replaced, the shard rerun, neither a failed attempt nor listed in `failures`. Ray's own
    restarts are off."""
    max_shard_attempts: int = 3
    """Failed attempts of one shard (it hung, raised, or its collector died beyond the restarts),
    each rerun on a live or a fresh actor, before the run stops with CollectError."""
    wait_timeout: float = 0.5
    """Seconds per ray.wait; also the progress bar's refresh period."""
    shard_timeout: float | None = None
    """Seconds a shard may run before its actor is presumed stuck, killed and the shard
    resubmitted to a fresh actor (None: `default_shard_timeout`, 120 s + 20 ms per planned
    step, about 5x the slowest rate measured on a loaded 2-core host)."""
    start_timeout: float = 300.0
    """Seconds the collectors may take to start (import, build their worlds) before the run
    stops with an error instead of waiting on a cluster that cannot place them."""

    def __post_init__(self) -> None:
        check_existing(self.existing)
        if not is_int(self.workers) or self.workers <= 0:
            raise ValueError(f"--workers: must be an integer > 0, got {self.workers!r}")
        if self.max_shard_attempts <= 0:
            raise ValueError("max_shard_attempts: must be > 0")
        if self.restarts < 0:
            raise ValueError(f"restarts: must be >= 0, got {self.restarts}")
        if self.shard_timeout is not None and not self.shard_timeout > 0:
            raise ValueError(f"--shard-timeout: must be > 0, got {self.shard_timeout!r}")
        if not self.start_timeout > 0:
            raise ValueError(f"start_timeout: must be > 0, got {self.start_timeout!r}")


@dataclass
class CollectResult:
    """What a collection run did."""

    out: Path
    manifest: DatasetManifest
    shards_written: list[int] = field(default_factory=list)
    shards_kept: list[int] = field(default_factory=list)
    """Complete shards found in `out` by `resume` and not redone."""
    failures: list[str] = field(default_factory=list)
    """Shard attempts that failed: past the shard timeout, raised, or a collector's death beyond
    the restarts (RunOptions.restarts); restarts are not listed."""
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


def check_plan(manifest: DatasetManifest, config: CollectConfig, out: Path) -> None:
    """PlanMismatchError naming what differs between `out`'s manifest and this plan."""
    recorded = {**jsonable(manifest.config), "seed": manifest.dataset_seed,
                "episodes": manifest.requested_episodes}
    planned = {**manifest_config(config), "seed": config.seed, "episodes": config.episodes}
    check_same_plan(out, "a dataset", recorded, planned)


def prepare_output(
    plan: CollectionPlan, out: Path, existing: str, log: Callable[[str], None] | None = None
) -> dict[int, ShardEntry]:
    """Apply `existing` to `out` (runfolder.py) and return the complete shards to keep, by index.

    A directory with a dataset is refused, or its manifest and shards deleted ("overwrite"), or
    resumed: leftover temporary files are deleted, shards listed in the manifest are kept if
    their bytes match the manifest's sha256, and shard files written after the last manifest
    update are kept if shard_summary reads them with the planned episode ids. Anything else
    under a planned shard name (a shard changed after collection included) is deleted and
    redone; `log` hears about each changed one.
    """
    config = plan.config
    found = _dataset_file(out) if out.is_dir() else None
    decision = claim(out, existing, found, "collect", "a dataset")
    out.mkdir(parents=True, exist_ok=True)
    if decision == "overwrite":
        for path in _dataset_files(out):
            path.unlink()
    if decision != "resume":
        _delete_temporaries(out)
        return {}
    manifest = _read_manifest_for_resume(out)
    check_plan(manifest, config, out)
    _delete_temporaries(out)
    listed = {entry.name: entry for entry in manifest.shards}
    kept: dict[int, ShardEntry] = {}
    for shard in plan.shards:
        path = out / shard.name
        entry = listed.get(shard.name)
        if entry is not None and path.exists() and tuple(entry.episode_ids) == shard.episode_ids:
            if _intact(out, entry, log):
                kept[shard.index] = entry
            else:
                path.unlink()
        elif path.exists():
            found = _complete_shard(path, shard)
            if found is None:
                path.unlink()
            else:
                kept[shard.index] = found
    return kept


def _dataset_files(out: Path) -> list[Path]:
    """The files of a dataset in `out`: its manifest and its shards (nothing else there)."""
    shards = sorted(p for p in out.iterdir() if p.is_file() and is_shard_name(p.name))
    return [p for p in (out / MANIFEST_NAME,) if p.is_file()] + shards


def _dataset_file(out: Path) -> str | None:
    """The name of the first file that shows `out` holds a dataset, or None."""
    files = _dataset_files(out)
    return files[0].name if files else None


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


def _intact(out: Path, entry: ShardEntry, log: Callable[[str], None] | None) -> bool:
    """Whether a listed shard's bytes still match the manifest's sha256."""
    try:
        verify_shard(out, entry)
    except ShardChecksumError:
        if log is not None:
            log(f"resume: {out / entry.name} differs from its sha256 in {MANIFEST_NAME} "
                "(changed after collection); recollecting it")
        return False
    return True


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
    kept = prepare_output(plan, out, options.existing, log)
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
    started_ray = init_ray(options.address, options.workers)
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < min(options.workers, len(todo)):
            log(f"warning: the cluster has {cpus:g} CPUs for {options.workers} workers; some wait")
        _Shards(plan, todo, kept, out, options, result).run()
    finally:
        if started_ray:
            ray.shutdown()
    return result


class _Shards:
    """Collection's part of the supervisor's work (`supervisor.Work`): a shard's task, its
    timeout, recording a written shard, the failures, the progress bar."""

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
        self.fault = planned(FaultInjection)  # tests only: platform/faults.py
        self.entries = dict(kept)
        self.todo = list(todo)
        self.timeout = (default_shard_timeout(plan.config) if options.shard_timeout is None
                        else options.shard_timeout)
        self.board_name = f"didrive-progress-{uuid.uuid4().hex}"
        self.board: Any = None
        self.progress = _Progress(
            total=plan.config.episodes,
            enabled=options.progress,
            initial_episodes=sum(len(entry.episode_ids) for entry in kept.values()),
        )

    def run(self) -> None:
        """Collect every shard in `todo`, then check that the manifest is complete."""
        options = self.options
        retry = Retry(attempts=options.max_shard_attempts, restarts=options.restarts)
        actors = Actors(options.workers, lambda: CollectorActor.remote(self.board_name),
                        lambda actor: actor.ready.remote(self.config), options.start_timeout)
        supervisor = Supervisor(self, retry, actors, wait_s=options.wait_timeout)
        try:
            self.board = ProgressBoardActor.options(name=self.board_name).remote()
            supervisor.run(self.todo)
        except StartError as error:
            if error.failure.cause == "expired":
                raise CollectError(f"the collectors did not start within "
                                   f"{options.start_timeout:g} s (does the cluster have "
                                   f"{min(options.workers, len(self.todo))} free CPUs?)"
                                   ) from None
            raise CollectError(f"a collector failed to start: {error.failure.why}") from None
        finally:
            self.progress.close()
            if self.board is not None:
                ray.kill(self.board, no_restart=True)
        self.result.seconds = supervisor.seconds
        _check_complete(self.result.manifest, self.config)

    def submit(self, actor: Any, shard: ShardPlan, attempt: int) -> Any:
        task = ShardTask(shard, self.config, str(self.out), self.attrs, self.fault)
        return actor.collect_shard.remote(task)

    def deadline(self, shard: ShardPlan, attempt: int, now: float) -> After:
        return After(self.timeout, now, "still running after {:g} s")

    def waited(self, running: list[ShardPlan]) -> None:
        if self.progress.bar is not None:
            with contextlib.suppress(GetTimeoutError):  # the bar waits, the run does not
                self.progress.update(ray.get(self.board.snapshot.remote(), timeout=10))

    def failed(self, failure: Failure[ShardPlan]) -> None:
        """A failed attempt is listed; one past the attempts stops the run."""
        shard = failure.item
        if shard is None:
            return  # an actor's start: StartError says it
        self.board.forget.remote(shard.index)
        if failure.restart:
            return
        self.result.failures.append(f"shard {shard.index} attempt {failure.attempt}: "
                                    f"{failure.why}")
        if failure.final:
            raise CollectError(f"shard {shard.name} failed {failure.attempt} times; last "
                               f"error: {failure.why}")

    def done(self, shard: ShardPlan, shard_result: dict[str, Any]) -> None:
        """Count a written shard and list it in the manifest (rewritten atomically)."""
        self.board.forget.remote(shard.index)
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
        if self.options.on_shard is not None:
            self.options.on_shard(self.progress.initial_episodes + self.progress.done_episodes,
                                  self.progress.total)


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
