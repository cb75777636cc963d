"""The main job: collect → train (DiDrive and baselines) → evaluate on both maps → report.

Every stage is an MLflow run, a child of one `pipeline` parent run, and every stage writes its
files under `out/`: `dataset/`, `train/<method>/`, `eval/<method>/`, `report/`. Training jobs
run as Ray tasks (one CPU each, or `--threads`; a data-parallel one as Ray Train workers,
`job_cpus`) so that a cluster trains methods in parallel; evaluation uses the evaluator actors.
A stage whose output is already complete is kept, so rerunning the same command after an
interruption continues where it stopped (`collect --resume` semantics for the dataset, finished
checkpoints and evaluations are not redone).

Presets: `small` runs a few thousand updates per method and a few evaluation episodes per cell
in minutes: enough for every table and figure to hold measured numbers, not for paper-quality
policies. `study` is one training seed of the comparison this machine can afford (within 150
minutes on 2 cores; seeds run separately with `--seed` and merge in `didrive report`). `paper`
is the full study (the paper's dataset, default training lengths, 100 evaluation episodes per
cell, 3 densities, 2 maps, 7 methods and the ablation rows), meant for a cluster (`--address`).
Their measured wall times are in docs/notes/study.md.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import ray

from didrive.algorithms.config import flatten
from didrive.platform.ablation import ROW_A_ACTING, ROWS
from didrive.platform.ablation import overrides as ablation_overrides
from didrive.platform.faults import planned
from didrive.platform.jobs import STALL_SECONDS, Job, JobWatch, TrainFault, mark_started
from didrive.platform.provenance import dataset_fingerprint
from didrive.platform.raycluster import check_cpus_fit, gpu_share, init_ray, worker_device
from didrive.platform.tracking import (
    TrackingConfig,
    end_running_children,
    run_status,
    summary_metrics,
    tracked_run,
)
from didrive.platform.world.scenarios import SUITES

# Lazy so that `--plan` and sweep/plan imports stay light (docs/notes/architecture-imports.md):
# torch (train, launch, distributed, registry, checkpoint), polars (evaluate.driver, report),
# collect (+0.1 s: the collectors and the world env).


@dataclass(frozen=True)
class Method:
    """One policy of the study: a label, an algorithm and its config overrides; trained, or
    read off another method's checkpoint with acting overrides (`checkpoint_of`)."""

    label: str
    algo: str
    overrides: dict[str, Any] = field(default_factory=dict)
    steps: int = 2_000
    reward_scale: float | str | None = None
    """TrainConfig.reward_scale of this method's training (None: TrainConfig's default)."""
    checkpoint_of: str | None = None
    """Evaluate this method's checkpoint (a label earlier in the preset) instead of training."""
    checkpoint_step: int | None = None
    """With `checkpoint_of`: that run's step checkpoint at this many updates instead of its
    final one (a baseline at equal CPU seconds, read off its equal-updates run); the run keeps
    it (TrainConfig.keep_steps)."""
    acting: tuple[str, ...] = ()
    """Dotted acting overrides of the checkpoint's config at evaluation (`checkpoint_of`)."""
    ablation_row: str | None = None
    """The Table 3 row these evaluations are (set where acting overrides make the row)."""
    threads: int | None = None
    """Torch threads of this method's training, and the CPUs its Ray task asks for (None: the
    preset's `threads`)."""
    data_parallel: int | None = None
    """Data-parallel workers of this method's training run (TrainConfig.data_parallel; None:
    the preset's): one run on that many Ray Train workers of `threads` CPUs each, eager
    (`job_cpus`)."""

    @property
    def trained(self) -> bool:
        return self.checkpoint_of is None


@dataclass(frozen=True)
class PipelinePreset:
    name: str
    collect: Any
    """A didrive.platform.collect.CollectConfig."""
    methods: tuple[Method, ...]
    eval_maps: tuple[str, ...] = ("town03", "town05")
    eval_densities: tuple[int, ...] = (20, 40, 60)
    eval_episodes: int = 2
    """Random episodes per cell; 0 with `eval_suite`: the suite alone, its rows in `eval/` and
    its report the pipeline's `report/`."""
    eval_max_steps: int = 300
    eval_seed: int = 0
    """Evaluation seed: the same episodes for every method and training seed (paired)."""
    eval_lockstep: int = 4
    """EvalConfig.lockstep of the final evaluations."""
    eval_suite: str | None = None
    """A scenario suite (world/scenarios.py SUITES) every method is also evaluated on after
    the random episodes, `eval_suite_instances` instances per cell, into `eval-suite/<label>`
    and its own report, `report-suite/` (None: random episodes only)."""
    eval_suite_instances: int = 20
    eval_suite_first: int = 0
    """The suite's first instance of every cell (`SuiteRows.first`): a study tested on
    instances that no earlier run chose anything on (v2: 1000 on)."""
    log_every: int = 100
    eval_every: int = 0
    curve_episodes: int = 1
    """Episodes of each periodic evaluation during training (the learning curves)."""
    seed: int = 0
    """Training seed of every method (`didrive pipeline --seed`); the dataset keeps its own."""
    precision: str = "float32"
    """Training arithmetic of every method (TrainConfig.precision)."""
    compile: bool = False
    """Compiled training steps (TrainConfig.compile) for the methods that have them
    (`registry.COMPILABLE`); the others train eager. Worth its compile time on long runs (the
    paper preset)."""
    threads: int = 1
    """Torch threads of every method's training (TrainConfig.threads) where the method sets
    none; each training task asks Ray for that many CPUs."""
    data_parallel: int = 1
    """Data-parallel workers of every method's training where the method sets none."""

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ValueError(f"preset {self.name}: threads must be >= 1, got {self.threads}")
        if self.data_parallel < 1:
            raise ValueError(f"preset {self.name}: data_parallel must be >= 1, got "
                             f"{self.data_parallel}")
        if self.eval_episodes < 0 or (self.eval_episodes == 0 and self.eval_suite is None):
            raise ValueError(f"preset {self.name}: eval_episodes must be >= 1, or 0 with an "
                             f"eval_suite (the suite alone), got {self.eval_episodes}")
        if self.eval_suite is not None and self.eval_suite not in SUITES:
            raise ValueError(f"preset {self.name}: eval_suite {self.eval_suite!r} is not one of "
                             f"{', '.join(SUITES)}")
        for method in self.methods:
            if method.threads is not None and method.threads < 1:
                raise ValueError(f"preset {self.name}: {method.label}'s threads must be >= 1, "
                                 f"got {method.threads}")
        labels = [m.label for m in self.methods]
        if len(set(labels)) != len(labels):
            raise ValueError(f"preset {self.name}: method labels repeat: {labels}")
        trained = {m.label: m.algo for m in self.methods if m.trained}
        for method in self.methods:
            source = method.checkpoint_of
            if source is not None and trained.get(source) != method.algo:
                raise ValueError(f"preset {self.name}: {method.label} reads the checkpoint of "
                                 f"{source!r}, which is not a trained {method.algo} method here")
            step = method.checkpoint_step
            if step is not None:
                total = next((m.steps for m in self.methods if m.label == source), None)
                if total is None or not 0 < step < total:
                    raise ValueError(f"preset {self.name}: {method.label}'s checkpoint_step "
                                     f"{step} needs checkpoint_of a trained method with more "
                                     f"updates than that")


def _small() -> PipelinePreset:
    from didrive.platform.collect import CollectConfig

    # 4,000 behaviour updates before 3DICE: with 1,000 the behaviour model left the road in
    # half the episodes (docs/notes/didrive.md, "Closed-loop").
    small_didrive = {
        "batch_size": 256,
        "pretrain_steps": 4_000,
        "critics": 16,
        "candidates": 32,
    }
    return PipelinePreset(
        name="small",
        collect=CollectConfig(map="town03", densities=(20, 40, 60), episodes=60,
                              shard_episodes=10, max_steps=200, seed=0),
        methods=(
            Method("didrive", "didrive", small_didrive, steps=5_000),
            Method("td3_bc", "td3_bc", {}, steps=3_000),
            Method("iql", "iql", {}, steps=3_000),
        ),
        eval_episodes=2,
        eval_max_steps=300,
        log_every=100,
        eval_every=1_000,
    )


PAPER_OVERRIDES: dict[str, dict[str, Any]] = {
    "qgpo": {"behavior_updates": 500_000, "critic_start": 500_000, "q_updates": 250_000},
    "didrive": {"selection": "mean"},
}
"""Per-baseline settings of the paper preset (of 1M updates). QGPO follows the original's
staged order (behaviour model alone, then Q for the first half of the critic stage and the
energy throughout; the even split is ours), which also freezes the behaviour model so that
each row's support actions are drawn once (`qgpo.SupportCache`) instead of every minibatch.
DiDrive and its ablation rows select candidates by the paper's rule, the ensemble-mean argmax,
whatever `didrive.Config.selection`'s default is."""


def _paper() -> PipelinePreset:
    from didrive.platform.collect import PRESETS

    steps = 1_000_000
    baselines = tuple(Method(a, a, PAPER_OVERRIDES.get(a, {}), steps=steps) for a in
                      ("iql", "cql", "optidice", "td3_bc", "qgpo", "diffusion_ql"))
    didrive = PAPER_OVERRIDES["didrive"]
    ablations = tuple(
        Method(f"didrive-{row}", "didrive", {**didrive, **ablation_overrides(row)}, steps=steps)
        for row in ROWS if row != "E"
    )
    return PipelinePreset(
        name="paper",
        collect=PRESETS["paper"],
        methods=(Method("didrive", "didrive", didrive, steps=steps), *baselines, *ablations),
        eval_episodes=100,
        eval_max_steps=1000,
        log_every=1_000,
        eval_every=50_000,
        compile=True,
    )


STUDY_UPDATES = 12_000
"""Updates of every trained method of the study preset (DiDrive: 4,000 behaviour + 8,000
3DICE, so row A, read off the same checkpoint, has had 4,000)."""
STUDY_REWARD_SCALES: dict[str, float | str] = {"iql": "return_range", "cql": 1.0}
"""Reward preprocessing of the study's baselines whose settings are in Q units, as their
references train (docs/notes/study.md, "Settings against the references"): CORL's IQL
multiplies rewards by horizon / return range (β = 3 assumes a step near 1); CORL's CQL trains
on raw rewards (α = 5 and the entropy bonus assume raw MuJoCo-scale rewards). TD3-BC,
Diffusion-QL and DiDrive (`dice_units="relative"`) divide by the Q scale and keep the platform's
0.05."""


def study_methods(behaviour: int, updates: int, cql_updates: int) -> list[Method]:
    """The studies' trained methods, longest first (Ray starts them in this order on the free
    CPUs): DiDrive (batch 256, 16 critics, 32 candidates) with `behaviour` of its `updates` in
    stage 1, the baselines at `updates` but CQL at `cql_updates`, the reward scales of
    STUDY_REWARD_SCALES."""
    didrive = {"batch_size": 256, "pretrain_steps": behaviour, "critics": 16, "candidates": 32}
    return [
        Method("diffusion_ql", "diffusion_ql", {}, updates),
        Method("cql", "cql", {}, cql_updates, STUDY_REWARD_SCALES["cql"]),
        Method("didrive", "didrive", didrive, updates),
        Method("iql", "iql", {}, updates, STUDY_REWARD_SCALES["iql"]),
        Method("td3_bc", "td3_bc", {}, updates),
    ]


def _study() -> PipelinePreset:
    """One training seed in at most 150 minutes on 2 cores (docs/notes/study.md): the paper's
    protocol at this machine's scale. Equal updates for every trained method; row A read off
    DiDrive's checkpoint; 30 paired episodes per cell, 1,000 steps, both maps at 60 vehicles;
    evaluation seed 1000, unseen by the issue-18 runs that chose DiDrive's defaults."""
    from didrive.platform.collect import CollectConfig

    trained = study_methods(4_000, STUDY_UPDATES, STUDY_UPDATES)
    row_a = Method("didrive-A", "didrive", checkpoint_of="didrive", acting=ROW_A_ACTING,
                   ablation_row="A")
    return PipelinePreset(
        name="study",
        collect=CollectConfig(map="town03", densities=(20, 40, 60), episodes=300,
                              shard_episodes=50, max_steps=400, seed=0),
        methods=(*trained, row_a),
        eval_maps=("town03", "town05"),
        eval_densities=(60,),
        eval_episodes=30,
        eval_max_steps=1000,
        eval_seed=1000,
        eval_lockstep=16,
        log_every=500,
        eval_every=2_000,
        curve_episodes=3,
    )


STUDY_V2_BEHAVIOUR_UPDATES = 16_000
"""DiDrive's stage 1 in study v2: the best of row A's convergence curve at 4k / 16k / 64k on
the suite, beside the held-out loss's lowest window (docs/results/study-v2/convergence)."""
STUDY_V2_UPDATES = 24_000
"""Updates of DiDrive (16,000 behaviour + 8,000 3DICE, v1's stage 2) and of the baselines
trained at equal updates (docs/results/study-v2/PLAN.md)."""
STUDY_V2_CQL_UPDATES = 12_000
"""CQL at v1's length: at 24,000 (≈ 94 CPU-min) it does not fit the seed's 150 minutes beside
Diffusion-QL's (PLAN.md, "Sizes")."""
STUDY_V2_INSTANCES = 28
"""Suite instances per cell of study v2 (PLAN.md, "Sizes")."""
STUDY_V2_FIRST_INSTANCE = 1_000
"""v2 is tested on instances 1000-1027 of every cell: the convergence curve (which sized stage
1) and the evidence run (which measured the SDs and named H2's comparator) used 0-99."""
STUDY_V2_EQUAL_CPU_STEP = 6_500
"""Diffusion-QL's update at which its training CPU seconds equal DiDrive's 24,000 updates, from
the planner's figures as registered (sweeps/figures/amd-epyc.json of 2026-12-22, kept as
docs/results/study-v2/figures-2026-12-22.json: 16,000 / 20.8 + 8,000 / 9.05 = 1,653 s of
DiDrive; × 4.04 Diffusion-QL updates/s ≈ 6,680, rounded down to 500)."""


def _study_v2() -> PipelinePreset:
    """Study v2 (issue 28), one training seed within 150 minutes on 2 cores: the pre-registered
    plan (docs/results/study-v2/PLAN.md). DiDrive's stage 1 from the convergence curve; the
    baselines at DiDrive's updates, and H2's comparator (Diffusion-QL) also at DiDrive's CPU
    seconds; evaluated on the scenario suite alone (the primary metric; random episodes of
    1,000 steps would cost ~8 CPU-min per DiDrive row at 10 per cell, and need ~350 per cell
    to see 10 points)."""
    v1 = _study()
    trained = study_methods(STUDY_V2_BEHAVIOUR_UPDATES, STUDY_V2_UPDATES, STUDY_V2_CQL_UPDATES)
    read_off = [
        Method("didrive-A", "didrive", checkpoint_of="didrive", acting=ROW_A_ACTING,
               ablation_row="A"),
        Method("diffusion_ql-cpu", "diffusion_ql", checkpoint_of="diffusion_ql",
               checkpoint_step=STUDY_V2_EQUAL_CPU_STEP),
    ]
    return replace(v1, name="study-v2", methods=(*trained, *read_off), eval_episodes=0,
                   eval_suite="safety-v2", eval_suite_instances=STUDY_V2_INSTANCES,
                   eval_suite_first=STUDY_V2_FIRST_INSTANCE, eval_every=4_000)


def _smoke() -> PipelinePreset:
    """Seconds, for tests: every stage runs for real on a handful of steps, row A read off
    DiDrive's checkpoint included."""
    from didrive.platform.collect import CollectConfig

    return PipelinePreset(
        name="smoke",
        collect=CollectConfig(map="town03", densities=(20,), episodes=6, shard_episodes=3,
                              max_steps=40, seed=0),
        methods=(
            Method("didrive", "didrive", {"batch_size": 32, "pretrain_steps": 10}, steps=20),
            Method("td3_bc", "td3_bc", {"batch_size": 32}, steps=20),
            Method("didrive-A", "didrive", checkpoint_of="didrive", acting=ROW_A_ACTING,
                   ablation_row="A"),
        ),
        eval_densities=(20,),
        eval_episodes=1,
        eval_max_steps=25,
        eval_suite="safety-v2",
        eval_suite_instances=1,
        log_every=10,
        eval_every=0,
    )


PRESETS: dict[str, Callable[[], PipelinePreset]] = {
    "smoke": _smoke,
    "small": _small,
    "study": _study,
    "study-v2": _study_v2,
    "paper": _paper,
}


def preset(name: str) -> PipelinePreset:
    if name not in PRESETS:
        raise ValueError(f"--preset: unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]()


@dataclass
class PipelineResult:
    out: Path
    tables: Path
    run_id: str
    seconds: float
    stage_seconds: dict[str, float] = field(default_factory=dict)


Say = Callable[[str], None]
LOG_NAME = "pipeline.log"
SUITE_EVAL_DIR = "eval-suite"
SUITE_REPORT_DIR = "report-suite"
"""Every line the pipeline says, time-stamped, appended under `out/` (progress included)."""
PROGRESS_SECONDS = 60.0
"""How often a long stage says how far it is."""


def logged(say: Say, path: Path) -> Say:
    """`say`, and each line appended to `path` with the wall-clock time."""

    def both(line: str) -> None:
        say(line)
        with open(path, "a") as log:
            log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")

    return both


def format_eta(seconds: float) -> str:
    from didrive.platform.collect.plan import format_seconds

    return format_seconds(seconds) if math.isfinite(seconds) else "unknown"


@dataclass
class Progress:
    """Work done over time for one job, and the ETA its observed rate gives."""

    total: int
    first: tuple[float, int] | None = None
    last: tuple[float, int] | None = None

    def observe(self, done: int, now: float) -> None:
        """`done` as seen at `now`. A poll that sees no new work leaves `last` where it was:
        work is logged in steps (a metrics line every `log_every` updates), so the time a
        count was first seen is the one to rate it by; a later poll's time would shrink the
        rate until the next line, so the ETA grew between lines."""
        if self.first is None:
            self.first = (now, done)
        if self.last is None or done != self.last[1]:
            self.last = (now, done)

    def eta(self, fallback_rate: float = math.nan, now: float | None = None) -> float:
        """Seconds left: the rate between the first observation and the last one that saw new
        work, else `fallback_rate` (per second); less the time since that last one where `now`
        is given (at least 0)."""
        if self.last is None:
            return math.nan
        (t0, d0), (t1, d1) = self.first or self.last, self.last
        rate = (d1 - d0) / (t1 - t0) if t1 > t0 and d1 > d0 else fallback_rate
        if not rate > 0:
            return math.nan
        left = (self.total - d1) / rate
        return left if now is None else max(0.0, left - (now - t1))


def last_metrics(run_dir: Path) -> dict[str, Any] | None:
    """The last complete line of a running training's metrics.jsonl (None before the first)."""
    from didrive.platform.train import METRICS_NAME

    path = run_dir / METRICS_NAME
    if not path.is_file():
        return None
    lines = path.read_text().splitlines()
    for line in reversed(lines):
        try:
            return json.loads(line)
        except ValueError:
            continue  # a line being written
    return None


def run_pipeline(
    config: PipelinePreset,
    out: Path,
    tracking: TrackingConfig,
    *,
    workers: int = 2,
    address: str | None = None,
    say: Say = print,
    stall_seconds: float = STALL_SECONDS,
    device: str = "cpu",
) -> PipelineResult:
    """Run (or continue) the whole study; returns where the tables are. A training job silent
    for `stall_seconds` is cancelled and resumed (`jobs`). `device`
    (`raycluster.worker_device`): where training jobs and evaluator actors run; on a GPU each
    training job asks Ray for a whole one and the evaluator actors share one."""
    device = worker_device(device, address)  # one line before anything starts
    check_training_settings(config, Path(out) / "dataset", Path(out) / "train", device)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tracking = tracking.resolved()  # the same store for the tasks, whatever their directory
    say = logged(say, out / LOG_NAME)
    say(f"[0/4] pipeline {config.name}, training seed {config.seed}, into {out}")
    started = time.perf_counter()
    stages: dict[str, float] = {}
    params = {"preset": config.name, "methods": ",".join(m.label for m in config.methods),
              "eval.episodes": config.eval_episodes, "collect.episodes": config.collect.episodes,
              "train.precision": config.precision, "train.compile": config.compile,
              "train.threads": config.threads}
    with tracked_run(tracking, "pipeline", f"pipeline-{config.name}", params,
                     {"out": str(out)}) as parent:
        child = replace(tracking, parent_run_id=parent.run_id)
        widest = max((method_cpus(m, config) for m in config.methods if m.trained), default=1)
        # a local Ray gets the CPUs the widest training job holds (a cluster has its own)
        started_ray = init_ray(address, max(workers, widest))
        try:
            check_training_fits(config)
            t0 = time.perf_counter()
            dataset = _collect(config, out / "dataset", child, workers, address, say)
            stages["collect"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            checkpoints = _train_all(config, dataset, out / "train", child, say, stall_seconds,
                                     device)
            stages["train"] = time.perf_counter() - t0
            from didrive.platform.evaluate.driver import EvaluatorPool

            evaluations, suite_evaluations = [], []
            with EvaluatorPool() as pool:  # every method's evaluations on the same actors
                if config.eval_episodes:
                    t0 = time.perf_counter()
                    evaluations = _evaluate_all(config, checkpoints, out / "eval", child,
                                                workers, address, say, device, pool=pool)
                    stages["evaluate"] = time.perf_counter() - t0
                if config.eval_suite is not None:
                    # without random episodes the suite's rows are the evaluation (eval/,
                    # report/)
                    where = out / (SUITE_EVAL_DIR if config.eval_episodes else "eval")
                    t0 = time.perf_counter()
                    suite_evaluations = _evaluate_all(config, checkpoints, where, child,
                                                      workers, address, say, device,
                                                      suite=config.eval_suite, pool=pool)
                    stages["evaluate_suite"] = time.perf_counter() - t0
            if not config.eval_episodes:
                evaluations, suite_evaluations = suite_evaluations, []
        except BaseException as error:  # the stages' runs in Ray tasks cannot end their own
            end_running_children(child, parent.run_id, run_status(error), "interrupted",
                                 f"the pipeline stopped: {type(error).__name__}")
            raise
        finally:
            if started_ray:
                ray.shutdown()
        t0 = time.perf_counter()
        tables = _report(evaluations, [out / "train" / m.label for m in config.methods
                                       if m.trained],
                         out / "report", child, say)
        stages["report"] = time.perf_counter() - t0
        if suite_evaluations:
            _report(suite_evaluations, [], out / SUITE_REPORT_DIR, child, say)
        parent.log_metrics({f"seconds/{k}": v for k, v in stages.items()}, step=0)
        parent.log_artifact(tables)
    return PipelineResult(out, tables, parent.run_id, time.perf_counter() - started, stages)


def _collect(
    config: PipelinePreset, out: Path, tracking: TrackingConfig, workers: int,
    address: str | None, say: Say,
) -> Path:
    from didrive.platform.collect import RunOptions, collect

    resume = (out / "manifest.json").exists()
    say(f"[1/4] collect {config.collect.episodes} episodes into {out}"
        + (" (resuming)" if resume else ""))
    options = RunOptions(workers=workers, address=address,
                         existing="resume" if resume else "refuse", progress=False,
                         on_shard=episode_progress("[1/4] collect", say))
    with tracked_run(tracking, "collect", "collect", flatten({"collect": config.collect.to_dict()}),
                     {"map": config.collect.map, "dataset": str(out)}) as run:
        result = collect(config.collect, out, options)
        run.set_tags({"dataset_fingerprint": dataset_fingerprint(out)})
        run.log_metrics({"episodes": result.manifest.total_episodes,
                         "steps": result.manifest.total_steps}, step=0)
        run.log_artifact(out / "manifest.json")
    return out


CHECKPOINTS_PER_RUN = 10
"""Step checkpoints per training job: a preempted or killed job resumes from the latest, losing
at most a tenth of its updates. The newest 2 stay on disk (and go to MLflow)."""


def method_train_config(
    method: Method, dataset: str, out: str, preset: PipelinePreset, device: str = "cpu"
) -> Any:
    """The TrainConfig of one method's job: the preset's seed, logging, evaluation, precision,
    and compiled steps where the method has them and trains in one process (a data-parallel
    run is eager, as `--plan` prices it). A job that finds its directory from an
    earlier attempt (a retried task, a rerun pipeline) resumes it from its latest checkpoint,
    or starts it over where it had none."""
    from didrive.algorithms.registry import algorithm_module
    from didrive.platform.train import TrainConfig, continuing

    eval_every = preset.eval_every if preset.eval_every <= method.steps else 0
    workers = method_data_parallel(method, preset)
    compiled = preset.compile and algorithm_module(method.algo).ALGORITHM.compilable
    scale = {} if method.reward_scale is None else {"reward_scale": method.reward_scale}
    return TrainConfig(
        algo=method.algo, data=dataset, out=out, steps=method.steps, seed=preset.seed,
        log_every=preset.log_every, progress=False,
        checkpoint_every=max(method.steps // CHECKPOINTS_PER_RUN, 1), keep_checkpoints=2,
        keep_steps=kept_steps(method, preset),
        existing=continuing(Path(out)),
        eval_every=eval_every, eval_episodes=preset.curve_episodes, eval_vehicles=40,
        eval_max_steps=200, precision=preset.precision,
        compile=compiled and workers == 1, device=device, threads=method_threads(method, preset),
        data_parallel=workers,
        **scale,
    )


def kept_steps(method: Method, preset: PipelinePreset) -> tuple[int, ...]:
    """The step checkpoints of `method`'s run that other methods of `preset` are evaluated at."""
    return tuple(sorted({m.checkpoint_step for m in preset.methods
                         if m.checkpoint_of == method.label and m.checkpoint_step is not None}))


def method_threads(method: Method, preset: PipelinePreset) -> int:
    """The torch threads (and Ray CPUs) of `method`'s training job."""
    return preset.threads if method.threads is None else method.threads


def method_data_parallel(method: Method, preset: PipelinePreset) -> int:
    """The data-parallel workers of `method`'s training run: its own, else the preset's where
    its algorithm trains data-parallel (`ALGORITHM.data_parallel`), else 1."""
    from didrive.algorithms.registry import algorithm_module

    if method.data_parallel is not None:
        return method.data_parallel
    return preset.data_parallel if algorithm_module(method.algo).ALGORITHM.data_parallel else 1


def job_cpus(method: Method, preset: PipelinePreset) -> int:
    """The CPUs `method`'s Ray task asks for: its threads, or 0 for a data-parallel run.

    A data-parallel job's task is only the driver of its run: it opens the MLflow run and
    waits on Ray Train, whose N workers each ask for `threads` CPUs in one placement group
    (reserved all at once or not at all). Were the driver to hold CPUs too, a cluster with
    just N x threads free would hand them to the driver and leave the group waiting forever
    for CPUs the driver will not give back; with a driver of 0 CPUs a job waits only for its
    workers' CPUs, which running jobs return as they finish. The stall watch therefore times
    such a job from its workers' start (rank 0 writes `task.json`), not from the driver's."""
    return 0 if method_data_parallel(method, preset) > 1 else method_threads(method, preset)


def method_cpus(method: Method, preset: PipelinePreset) -> int:
    """All the CPUs `method`'s training holds at once: threads x data-parallel workers."""
    return method_threads(method, preset) * method_data_parallel(method, preset)


def check_training_settings(preset: PipelinePreset, dataset: Path, out: Path,
                            device: str) -> None:
    """Each data-parallel method's refusals (`distributed.check_data_parallel`: its batch
    divides into its workers, its algorithm reduces its statistics, it trains on CPUs), one
    line each, before Ray or any file is touched."""
    from didrive.algorithms.registry import make_config
    from didrive.platform.distributed import check_data_parallel

    for method in preset.methods:
        if method.trained and method_data_parallel(method, preset) > 1:
            train_config = method_train_config(method, str(dataset), str(out / method.label),
                                               preset, device)
            try:
                check_data_parallel(train_config, make_config(method.algo, {}, method.overrides))
            except ValueError as error:
                raise ValueError(f"{method.label}: {error}") from None


def check_training_fits(preset: PipelinePreset) -> None:
    """ValueError in one line when the Ray cluster cannot hold a method's training job: a
    task of its threads on one node, or its data-parallel workers (`check_workers_fit`)."""
    from didrive.platform.distributed import check_workers_fit

    for method in preset.methods:
        if not method.trained:
            continue
        threads, workers = method_threads(method, preset), method_data_parallel(method, preset)
        try:
            if workers > 1:
                check_workers_fit(workers, threads)
            else:
                check_cpus_fit(threads, "--threads")
        except ValueError as error:
            raise ValueError(f"{method.label}: {error}") from None


def with_behaviour_updates(preset: PipelinePreset, updates: int) -> PipelinePreset:
    """`preset` with every trained DiDrive method's stage 1 at `updates` behaviour updates: a
    row with 3DICE keeps its stage-2 length (its steps move with stage 1), row A (no 3DICE,
    every update a behaviour update) trains `updates` in all."""
    from didrive.algorithms.registry import make_config

    def changed(method: Method) -> Method:
        if method.algo != "didrive" or not method.trained:
            return method
        config = make_config("didrive", {}, method.overrides)
        stage2 = (method.steps - min(config.pretrain_steps, method.steps)
                  if config.dice_enabled else 0)
        return replace(method, steps=updates + stage2,
                       overrides={**method.overrides, "pretrain_steps": updates})

    return replace(preset, methods=tuple(changed(m) for m in preset.methods))


def with_threads(preset: PipelinePreset, spec: str) -> PipelinePreset:
    """`preset` with `--threads SPEC`: "N" for every method, "LABEL=N" for one, or both
    comma-separated ("1,didrive=4"); ValueError naming --threads otherwise."""
    return with_per_method(preset, spec, "threads", "--threads")


def with_data_parallel(preset: PipelinePreset, spec: str) -> PipelinePreset:
    """`preset` with `--data-parallel SPEC` (as `with_threads`: "N", "LABEL=N" or both; a bare
    N for the methods whose algorithm trains data-parallel); ValueError for a LABEL=N whose
    algorithm does not."""
    from didrive.algorithms.registry import algorithm_module

    changed = with_per_method(preset, spec, "data_parallel", "--data-parallel")
    refused = [m.label for m in changed.methods if (m.data_parallel or 1) > 1
               and not algorithm_module(m.algo).ALGORITHM.data_parallel]
    if refused:
        raise ValueError(f"--data-parallel: {', '.join(refused)} cannot train data-parallel "
                         "(its whole-batch statistics are not routed through the reducer yet)")
    return changed


def with_per_method(preset: PipelinePreset, spec: str, field: str, flag: str
                    ) -> PipelinePreset:
    """`preset` with the per-method setting `field` (a PipelinePreset default and a Method
    override of the same name) from `flag SPEC`; ValueError naming `flag` otherwise."""
    labels = {m.label for m in preset.methods if m.trained}
    default: Any = getattr(preset, field)
    per_label: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        label, _, count = part.rpartition("=")
        try:
            value = int(count)
        except ValueError:
            raise ValueError(f"{flag}: expected N or LABEL=N, got {part!r}") from None
        if value < 1:
            raise ValueError(f"{flag}: must be >= 1, got {part!r}")
        if not label:
            default = value
        elif label not in labels:
            raise ValueError(f"{flag}: {label!r} is not a trained method of preset "
                             f"{preset.name} ({', '.join(sorted(labels))})")
        else:
            per_label[label] = value
    methods = tuple(replace(m, **{field: per_label[m.label]}) if m.label in per_label
                    else m for m in preset.methods)
    return replace(preset, **{field: default}, methods=methods)


def _train_one(
    method: Method, dataset: str, out: str, preset: PipelinePreset, tracking: TrackingConfig,
    attempt: int, fault: TrainFault | None, device: str = "cpu",
) -> str:
    """One training job (a Ray task; a data-parallel run's driver, `job_cpus`): returns the
    final checkpoint's path. The attempt is marked started as training starts (`jobs`)."""
    from didrive.algorithms.registry import make_config
    from didrive.platform.launch import train_tracked

    train_config = method_train_config(method, dataset, out, preset, device)
    algorithm = make_config(method.algo, {}, method.overrides)
    hooks = [fault.hook()] if fault is not None and fault.label == method.label else []
    result = train_tracked(train_config, algorithm, tracking, hooks=hooks,
                           tags={"method": method.label, "attempt": attempt},
                           started=partial(mark_started, Path(out), attempt))
    assert result.checkpoint is not None
    return str(result.checkpoint)


def _train_all(
    config: PipelinePreset, dataset: Path, out: Path, tracking: TrackingConfig, say: Say,
    stall_seconds: float = STALL_SECONDS, device: str = "cpu",
) -> dict[str, Path]:
    """Each trained method's final checkpoint: kept where finished, else trained by a Ray task
    under a bounded wait (`jobs.JobWatch`, on the supervisor). Ray retries no task
    (`max_retries=0`): a job whose worker dies is the watch's to rerun, as a stalled one is."""
    from didrive.platform.train import CHECKPOINT_NAME

    task = ray.remote(num_gpus=gpu_share(device, 1), max_retries=0)(_train_one)
    fault = planned(TrainFault)  # tests only: platform/faults.py
    done: dict[str, Path] = {}
    jobs: list[Job] = []
    progress: dict[str, Progress] = {}
    for method in config.methods:
        if not method.trained:
            continue
        final = out / method.label / CHECKPOINT_NAME
        if finished_training(final, method.steps):
            say(f"[2/4] train {method.label}: kept {final}")
            done[method.label] = final
            continue
        if final.is_file():
            say(f"[2/4] train {method.label}: {final} is damaged or short; resuming the run")
        say(f"[2/4] train {method.label} ({method.algo}, {method.steps} updates)")

        def submit(attempt: int, method: Method = method) -> Any:
            return task.options(num_cpus=job_cpus(method, config)).remote(
                method, str(dataset), str(out / method.label), config, tracking, attempt, fault,
                device)

        jobs.append(Job(method.label, out / method.label, submit))
        progress[method.label] = Progress(method.steps)

    def end_stalled(job: Job, attempt: int, why: str) -> None:
        assert tracking.parent_run_id is not None
        end_running_children(tracking, tracking.parent_run_id, "FAILED", "stalled",
                             f"attempt {attempt}: {why}; cancelled", {"method": job.label})

    watch = JobWatch(stall_seconds=stall_seconds, report_seconds=PROGRESS_SECONDS,
                     say=lambda line: say(f"[2/4] {line}"), on_stall=end_stalled,
                     report=lambda labels: say("[2/4] " + training_progress(out, labels,
                                                                            progress)))
    done.update({label: Path(path) for label, path in watch.run(jobs).items()})
    for method in config.methods:
        if method.checkpoint_step is not None:
            assert method.checkpoint_of is not None
            done[method.label] = step_checkpoint(out / method.checkpoint_of, method.checkpoint_step)
        elif method.checkpoint_of is not None:
            done[method.label] = done[method.checkpoint_of]
    return done


def step_checkpoint(run: Path, step: int) -> Path:
    """A training run's kept step checkpoint, or one line saying that it is not there."""
    path = run / "checkpoints" / f"step_{step}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no step checkpoint {step} in the finished run {run} "
                                "(trained before the preset kept it?); train it again")
    return path


def finished_training(final: Path, steps: int) -> bool:
    """Whether a method's final checkpoint is there, readable and of all its updates (the file
    is checked, not trusted for being there)."""
    from didrive.algorithms.checkpoint import CheckpointError, read_checkpoint

    if not final.is_file():
        return False
    try:
        return int(read_checkpoint(final)["step"]) == steps
    except CheckpointError:
        return False


def training_progress(out: Path, running: list[str], progress: dict[str, Progress]) -> str:
    """One line: each unfinished method's updates so far and its ETA (or that it has started
    and not logged yet, or waits for a CPU)."""
    from didrive.platform.train import CONFIG_NAME

    now = time.monotonic()
    parts = []
    for label in running:
        line = last_metrics(out / label)
        if line is None or "step" not in line:
            started = (out / label / CONFIG_NAME).is_file()  # written as training starts
            parts.append(f"{label} {'started' if started else 'queued'}")
            continue
        job = progress[label]
        job.observe(int(line["step"]), now)
        eta = job.eta(float(line.get("updates_per_s", math.nan)), now)
        parts.append(f"{label} {line['step']}/{job.total} ETA {format_eta(eta)}")
    return "training: " + ", ".join(parts)


def _evaluate_all(
    config: PipelinePreset, checkpoints: dict[str, Path], out: Path, tracking: TrackingConfig,
    workers: int, address: str | None, say: Say, device: str = "cpu", suite: str | None = None,
    pool: Any = None,
) -> list[Path]:
    """Every method on the preset's random episodes, or on the scenario suite `suite`, on the
    actors of `pool` (an `EvaluatorPool`) where one is given."""
    from didrive.platform.evaluate.driver import (
        EPISODES,
        SUMMARY_NAME,
        EvalConfig,
        PolicySource,
        RowKind,
        evaluate,
    )
    from didrive.platform.evaluate.suite import SUITE_ENV_VEHICLES, SuiteRows

    kind: RowKind = EPISODES
    what = "episodes"
    densities, episodes = config.eval_densities, config.eval_episodes
    if suite is not None:
        kind, what = SuiteRows(suite, config.eval_suite_first), f"{suite} instances"
        densities, episodes = (SUITE_ENV_VEHICLES,), config.eval_suite_instances
    plan = EvalConfig(maps=config.eval_maps, densities=densities, episodes=episodes,
                      seed=config.eval_seed, max_steps=config.eval_max_steps,
                      lockstep=config.eval_lockstep)
    directories = []
    for method in config.methods:
        label, checkpoint = method.label, checkpoints[method.label]
        target = out / label
        directories.append(target)
        if finished_evaluation(target):
            say(f"[3/4] evaluate {label}: kept {target}")
            continue
        damaged = (target / SUMMARY_NAME).exists()  # finished once, unreadable now
        if damaged:
            say(f"[3/4] evaluate {label}: {target} is damaged; evaluating it again")
        cells = {(e.map, e.vehicles, e.scenario.family if e.scenario else None)
                 for group in kind.groups(plan) for e in group}
        say(f"[3/4] evaluate {label}: {len(cells)} cells x {plan.episodes} {what}")
        source = PolicySource.from_checkpoint(checkpoint, label, method.acting)
        if method.ablation_row is not None:
            source = replace(source, meta={**source.meta, "ablation_row": method.ablation_row})
        tags = {"method": label, **{k: v for k, v in source.meta.items() if k != "checkpoint"}}
        with tracked_run(tracking, "evaluate", f"evaluate-{label}",
                         {"eval.episodes": plan.episodes, "eval.max_steps": plan.max_steps,
                          "eval.seed": plan.seed, "eval.lockstep": plan.lockstep,
                          **{f"eval.{k}": v for k, v in kind.plan().items()}},
                         {**tags, "rows": kind.name}) as run:  # report --rows
            result = evaluate(source, plan, workers=workers, address=address, out=target,
                              progress=episode_progress(f"[3/4] evaluate {label}", say),
                              existing="overwrite" if damaged else "resume", device=device,
                              kind=kind, pool=pool)
            run.log_metrics(summary_metrics(result.summary), step=0)
            run.log_artifacts(target, "evaluation")
    return directories


def finished_evaluation(target: Path) -> bool:
    """Whether an evaluation directory holds a readable summary and as many readable episode
    rows as the summary counts (checked, not trusted for being there). Anything less is
    evaluated again: `evaluate` resumes its kept groups and refuses another plan."""
    import polars as pl

    from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME

    try:
        summary = json.loads((target / SUMMARY_NAME).read_text())
        rows = pl.read_parquet(target / EPISODES_NAME).height
    except (OSError, ValueError, pl.exceptions.PolarsError):
        return False
    return isinstance(summary, dict) and summary.get("episodes") == rows


def episode_progress(prefix: str, say: Say) -> Callable[[int, int], None]:
    """A progress callback (collection's shards, evaluation's episodes) that says episodes
    done and the ETA at most once per PROGRESS_SECONDS (and at the end)."""
    started = time.monotonic()
    last_said = [started]

    def report(done: int, total: int) -> None:
        now = time.monotonic()
        if now - last_said[0] < PROGRESS_SECONDS and done < total:
            return
        last_said[0] = now
        rate = done / (now - started) if now > started else 0.0
        eta = (total - done) / rate if rate > 0 else math.nan
        say(f"{prefix}: {done}/{total} episodes, ETA {format_eta(eta)}")

    return report


def _report(
    evaluations: list[Path], runs: list[Path], out: Path, tracking: TrackingConfig, say: Say
) -> Path:
    from didrive.platform.report import write_report

    say(f"[4/4] report into {out}")
    with tracked_run(tracking, "report", "report") as run:
        written = write_report(evaluations, out, runs)
        for path in written:
            run.log_artifact(path, "report")
    say(f"[4/4] report: {len(written)} files")
    return out / "tables.md"
