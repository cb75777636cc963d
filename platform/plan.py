"""The work of a pipeline preset or a sweep file, and what it costs, before anything runs.

`didrive pipeline --preset P --plan` and `didrive sweep FILE --plan` print, for each stage,
the work it will do (collection: episodes and env steps; training: updates per method or trial
at its batch size; evaluation: episodes × steps per cell), its CPU-hours at the measured
throughputs (platform/figures.py: the built-in table `sweeps/figures/intel-xeon.json`, overlaid
with the file committed for this CPU model or with `--figures FILE` that `didrive bench
throughput` measured on the machine at hand), and its wall time on this machine and on N nodes
of each node type of a Ray cluster file (`sweeps/cluster.yaml`). Nothing starts: no Ray, no
MLflow, no file written.

This module is the arithmetic only: the figures are files, each algorithm's config declares its
training stages (`Config.stage_updates`), the sweep defines ASHA's rungs (`sweep.AshaConfig`),
collection time is collect/plan.py's model and what an evaluation can detect is power.py's (its
variances in `sweeps/variances.json`).

Every rate is a measured figure with its source (the docs/notes file, the command that measured
it, the machine). Where none was measured for a piece of work, the plan says "no measured
figure" and leaves it out of the sums, which then read "≥". Where a figure of another
configuration stands in (an ablation row's smaller nets, eager steps for compiled ones), the
plan names it. How the stages spread over CPUs:
- collection: shards over `--workers` collector actors (a sweep's own dataset: 2 workers);
- training: `threads` CPUs per method (pipeline) or trial (sweep), the run's torch threads
  (`TrainConfig.threads`, one by default), longest first onto the CPUs free earliest. A run at
  more threads than a figure was measured at is priced by `ThreadScaling` (Amdahl's law fitted to
  the measured 1- and 2-thread figures) and named an extrapolation;
- evaluation: the pipeline evaluates its methods one after another, each method's lockstep
  groups over `--workers` evaluator actors.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from didrive.algorithms.config import stage_updates, with_overrides
from didrive.data.layout import OBS_DIM
from didrive.data.schema import ACTION_DIM
from didrive.platform.collect.plan import (
    SURVIVAL,
    CollectConfig,
    collect_rate,
    collect_seconds,
    expected_steps,
    format_seconds,
)
from didrive.platform.figures import (
    ALLREDUCE_KEY,
    COLLECT_KEY,
    SIMULATOR_KEY,
    Figures,
    built_in_figures,
    per_worker_efficiency,
)
from didrive.platform.pipeline import (
    method_train_config,
    with_behaviour_updates,
    with_data_parallel,
)
from didrive.platform.provenance import machine
from didrive.platform.sweep import algorithm_config, asha_config
from didrive.platform.world.scenarios import suite_specs

if TYPE_CHECKING:
    from didrive.platform.sweep import AshaConfig

# Lazy so that `--plan` stays light (docs/notes/architecture-imports.md): torch (train, registry,
# base, evaluate.suite), polars (evaluate.suite).

# -- the figures' keys and what they say about parallel work ----------------------------------

EVAL_LOCKSTEP = 4
"""The lockstep of the built-in evaluation figure (EVAL_KEY)."""


def evaluate_key(algo: str, lockstep: int, workers: int = 1) -> str:
    """The key of `algo`'s closed-loop decisions/s in groups of `lockstep` episodes on
    `workers` evaluator actors (float32, the algorithm's default config)."""
    plural = "s" if workers > 1 else ""
    return f"evaluate/{algo}/lockstep{lockstep}/float32/{workers}-worker{plural}"


EVAL_KEY = evaluate_key("didrive", EVAL_LOCKSTEP)


def collect_efficiency(figures: Figures) -> float:
    """Share of one collector's rate each of several keeps (collect/plan.py's model)."""
    return collect_rate(figures).per_worker


def eval_efficiency(figures: Figures, lockstep: int) -> float:
    """From DiDrive's pair at `lockstep` where the table has it (the costliest policy: the one
    whose evaluation dominates), else the built-in lockstep-4 pair."""
    one, two = evaluate_key("didrive", lockstep), evaluate_key("didrive", lockstep, 2)
    if one in figures and two in figures:
        return per_worker_efficiency(figures, one, two)
    return per_worker_efficiency(figures, EVAL_KEY, evaluate_key("didrive", EVAL_LOCKSTEP, 2))


TRAIN_PAIR_KEYS = ("train/side-by-side/1-process", "train/side-by-side/2-processes")
"""One training cell's updates/s alone and, summed, with two copies at once on two cores: the
share of its rate each training keeps when the runs share a node (memory and cache)."""


def train_efficiency(figures: Figures) -> float | None:
    """Per-process share of the alone rate with 2 trainings side by side; None: unmeasured."""
    one, two = TRAIN_PAIR_KEYS
    if one in figures and two in figures:
        return per_worker_efficiency(figures, one, two)
    return None


SWEEP_COLLECT_WORKERS = 2
"""A sweep collects its own dataset on min(2, CPUs) workers (platform/sweep.py `_dataset`)."""


def train_key(algo: str, stage: str, batch: int, precision: str, compiled: bool,
              threads: int = 1) -> str:
    """`train/<algo>[/<stage>]/b<batch>/<precision>/<eager|compiled>[/<T>-threads]`: one
    thread has no suffix (every figure measured before threads were has none)."""
    stage_part = f"/{stage}" if stage else ""
    threads_part = f"/{threads}-threads" if threads > 1 else ""
    return (f"train/{algo}{stage_part}/b{batch}/{precision}/"
            f"{'compiled' if compiled else 'eager'}{threads_part}")


@dataclass(frozen=True)
class ThreadScaling:
    """Amdahl's law for one run's torch threads: speedup(T) = 1 / ((1 − p) + p / T), with the
    parallel share p fitted to a measured pair, p = 2 (1 − r₁ / r₂) from the 1- and 2-thread
    rates (clipped to [0, 1]). Beyond 2 threads it is an extrapolation: the matmuls of these
    network sizes split into fewer useful pieces than a node has cores, and memory bandwidth is
    shared, so the real gain is likely lower."""

    parallel: float
    source: str

    def speedup(self, threads: int) -> float:
        return 1.0 / ((1.0 - self.parallel) + self.parallel / threads)


def parallel_share(one: float, two: float) -> float:
    """p of ThreadScaling from a 1-thread and a 2-thread rate."""
    return min(1.0, max(0.0, 2.0 * (1.0 - one / two)))


def thread_scaling(figures: Figures, key: str) -> ThreadScaling:
    """The scaling of the 1-thread figure `key`: fitted to its own 2-thread figure where the
    table has one, else the median p over every training figure measured at 1 and 2 threads,
    else none (p = 0: no gain assumed, and said)."""
    own = f"{key}/2-threads"
    if own in figures:
        return ThreadScaling(parallel_share(figures[key].per_second, figures[own].per_second),
                             f"[{key}] and [{own}]")
    shares = sorted(parallel_share(figures[one].per_second, figures[f"{one}/2-threads"]
                                   .per_second)
                    for one in figures if one.startswith("train/")
                    and not one.endswith("-threads") and f"{one}/2-threads" in figures)
    if not shares:
        return ThreadScaling(0.0, "no training figure measured at 2 threads: no gain assumed")
    middle = len(shares) // 2
    median = shares[middle] if len(shares) % 2 else (shares[middle - 1] + shares[middle]) / 2
    return ThreadScaling(median, f"the median of {len(shares)} figures measured at 1 and 2 "
                         "threads")


@dataclass(frozen=True)
class TrainingFigure:
    """The figure a piece of training work is priced at: `key` (None: none), times `speedup`
    where the run has more threads than the figure was measured at."""

    key: str | None
    note: str = ""
    speedup: float = 1.0
    extrapolated: bool = False
    """A figure at fewer threads than the run's, scaled by `speedup` (which may be 1: no
    measured gain to fit)."""


def training_figure(
    figures: Figures, algo: str, stage: str, batch: int, precision: str, compiled: bool,
    threads: int = 1,
) -> TrainingFigure:
    """The figure for this training work, with a note when it is not the exact one: compiled
    work without a compiled figure takes the eager one (slower: an upper bound); a run at T > 1
    threads without a T-thread figure takes the 1-thread one scaled by `thread_scaling`."""
    exact = train_key(algo, stage, batch, precision, compiled, threads)
    if exact in figures:
        return TrainingFigure(exact)
    if threads > 1:
        one = training_figure(figures, algo, stage, batch, precision, compiled)
        if one.key is None:
            return one
        scaling = thread_scaling(figures, one.key)
        speedup = scaling.speedup(threads)
        note = (f"extrapolation: {threads} threads at {speedup:.2f} x the 1-thread figure "
                f"(Amdahl, parallel share {scaling.parallel:.2f} from {scaling.source})")
        return TrainingFigure(one.key, "; ".join(n for n in (one.note, note) if n), speedup,
                              extrapolated=True)
    eager = train_key(algo, stage, batch, precision, False)
    if compiled and eager in figures:
        return TrainingFigure(eager, "no compiled figure: the eager one (compiled steps "
                              "measured 4-36 % faster)")
    return TrainingFigure(None)


CLUSTER_NETWORK_GBIT = 10.0
"""The network a data-parallel plan assumes between nodes [Gbit/s]: c6i.4xlarge advertises up to
12.5, and cluster networks run 10-25; a slower one makes each update's all-reduce longer."""
GRADIENT_BYTES = 4
"""Bytes per gradient value all-reduced (float32, whatever the training precision)."""


@dataclass(frozen=True)
class DataParallel:
    """The model of one update on N data-parallel workers (docs/notes/data-parallel.md): the
    measured update's compute split N ways (each worker's shard of the minibatch; an upper
    bound on the gain, since a smaller batch uses a core less well) plus a ring all-reduce of
    the stage's gradients, 2 (N - 1) / N of their bytes through each worker's link at
    `gbit`. The other collectives (whole-batch statistics, logged values) are a few floats."""

    workers: int
    gradient_bytes: int
    gbit: float = CLUSTER_NETWORK_GBIT

    def allreduce_seconds(self) -> float:
        share = 2 * (self.workers - 1) / self.workers
        return share * self.gradient_bytes * 8 / (self.gbit * 1e9)

    def speedup(self, per_second: float) -> float:
        """Updates/s on N workers over `per_second` on one."""
        one = 1.0 / per_second
        return one / (one / self.workers + self.allreduce_seconds())


def loopback_line(figures: Figures) -> str:
    """The measured loopback all-reduce (`ALLREDUCE_KEY`) as a clause beside the assumed
    network: what one host's processes reached, not a cluster's link."""
    measured = figures.get(ALLREDUCE_KEY)
    if measured is None:
        return ""
    return (f"; measured on loopback: {measured.per_second * 8 / 1e9:.1f} Gbit/s between 2 "
            f"gloo processes of one host [{ALLREDUCE_KEY}]")


def stage_gradient_bytes(algo: str, config: Any, stage: str) -> int:
    """The bytes one update of `stage` all-reduces: the parameters of the optimisers the
    algorithm says the stage steps (`stage_optimizers`), as float32. Counted once per (algo,
    config, stage): building the algorithm to count them takes 0.1 s (DiDrive's)."""
    key = (algo, repr(config), stage)
    if key not in _GRADIENT_BYTES:
        _GRADIENT_BYTES[key] = _count_gradient_bytes(algo, config, stage)
    return _GRADIENT_BYTES[key]


_GRADIENT_BYTES: dict[tuple[str, str, str], int] = {}


def _count_gradient_bytes(algo: str, config: Any, stage: str) -> int:
    from didrive.algorithms.base import Spec
    from didrive.algorithms.registry import make_algorithm

    algorithm = make_algorithm(algo, Spec(OBS_DIM, ACTION_DIM), config)
    values = sum(p.numel() for name in algorithm.stage_optimizers(stage)  # type: ignore[attr-defined]
                 for group in algorithm.optimizers[name].param_groups  # type: ignore[attr-defined]
                 for p in group["params"])
    return GRADIENT_BYTES * int(values)


# -- the plan ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Work:
    """One piece of work at one rate: `amount` units take `cpu_seconds` on one CPU."""

    label: str
    amount: int
    unit: str
    figure: str | None
    """Key of the figure used (in the plan's `figures`); None: no measured figure."""
    per_second: float | None
    cpu_seconds: float | None
    kind: str
    """"measured" (its own figure), "stand-in" (another configuration's figure, see note),
    "extrapolated" (a figure at fewer threads, scaled: see note), "lower bound" (the figure
    covers part of the work) or "missing"."""
    note: str = ""
    wants: str = ""
    """The key of this work's own figure, what `didrive bench throughput` measures for it
    ("" where the simulator's rate is all there is to measure)."""
    cpus: int = 1
    """CPUs the work holds while it runs (a training run's torch threads): `cpu_seconds` is
    its wall seconds times these."""

    @property
    def seconds(self) -> float | None:
        """Wall seconds of the work on its CPUs."""
        return None if self.cpu_seconds is None else self.cpu_seconds / self.cpus


def work(figures: Figures, label: str, amount: int, unit: str, figure: str | None, *,
         wants: str = "", kind: str = "measured", note: str = "", speedup: float = 1.0,
         cpus: int = 1) -> Work:
    """A Work with its CPU seconds: amount / (rate × speedup) wall seconds on `cpus` CPUs, or
    None without a figure."""
    if figure is None or amount == 0:
        return Work(label, amount, unit, None, None, 0.0 if amount == 0 else None,
                    "measured" if amount == 0 else "missing", note, wants, cpus)
    rate = figures[figure].per_second * speedup
    return Work(label, amount, unit, figure, rate, amount / rate * cpus, kind, note, wants, cpus)


@dataclass(frozen=True)
class Job:
    """What one task runs: a method's or a trial's training, a method's evaluation."""

    label: str
    detail: str
    work: tuple[Work, ...]
    count: int = 1
    """Identical jobs (the sweep's trials of one configuration)."""
    threads: int = 1
    """CPUs the task holds (a training run's torch threads)."""


def cpu_seconds(items: Sequence[Work]) -> float:
    """The seconds of the work that has a figure."""
    return sum(item.cpu_seconds or 0.0 for item in items)


def complete(items: Sequence[Work]) -> bool:
    """True when every piece has a figure that is not a lower bound."""
    return all(item.kind in ("measured", "stand-in", "extrapolated") for item in items)


def job_seconds(job: Job) -> float:
    """The job's wall seconds on its CPUs (the work that has a figure)."""
    return sum(item.seconds or 0.0 for item in job.work)


@dataclass(frozen=True)
class CollectStage:
    config: dict[str, Any]
    shards: int
    steps_at_most: int
    steps_expected: int
    work: Work
    workers: int | None = None
    """Fixed collector count (a sweep's dataset); None: `--workers`."""


@dataclass(frozen=True)
class TrainStage:
    jobs: tuple[Job, ...]
    early_stopping: float | None = None
    """Expected share of the trials' work left after ASHA stops the poor ones (None: none)."""
    early_stopping_note: str = ""

    @property
    def runs(self) -> int:
        return sum(job.count for job in self.jobs)

    @property
    def work(self) -> tuple[Work, ...]:
        return tuple(item for job in self.jobs for item in job.work for _ in range(job.count))


@dataclass(frozen=True)
class EvalStage:
    maps: tuple[str, ...]
    densities: tuple[int, ...]
    episodes: int
    """Per cell."""
    max_steps: int
    lockstep: int
    jobs: tuple[Job, ...]
    """One per method, evaluated one after another."""
    unit: str = "episodes"
    cell_name: str = "maps"
    """What `maps` holds: maps, or a suite's scenario cells (`suite_stage`)."""

    @property
    def cells(self) -> int:
        return len(self.maps) * len(self.densities)

    @property
    def groups(self) -> int:
        """Lockstep groups of one method: each cell's episodes in groups of `lockstep`."""
        return self.cells * math.ceil(self.episodes / self.lockstep)


@dataclass(frozen=True)
class Plan:
    kind: str
    """"pipeline" or "sweep"."""
    name: str
    collect: CollectStage | None
    train: TrainStage
    evaluate: EvalStage | None
    notes: tuple[str, ...] = ()
    figures: Figures = field(default_factory=built_in_figures)
    """The table every Work's figure comes from."""
    figures_source: str = ""
    """The file of `figures` measured by `didrive bench throughput` ("": the built-in table)."""

    @property
    def work(self) -> tuple[Work, ...]:
        items: list[Work] = [self.collect.work] if self.collect else []
        items += self.train.work
        if self.evaluate:
            items += [item for job in self.evaluate.jobs for item in job.work]
        return tuple(items)


# -- stages --------------------------------------------------------------------------------------


def collect_stage(figures: Figures, config: CollectConfig,
                  workers: int | None = None) -> CollectStage:
    """Episodes, shards and env steps of a collection: at most episodes × max_steps, expected
    SURVIVAL of that (collect/plan.py)."""
    shards = math.ceil(config.episodes / config.shard_episodes)
    at_most = config.episodes * config.max_steps
    expected = expected_steps(config.episodes, config.max_steps)
    return CollectStage(config.to_dict(), shards, at_most, expected,
                        work(figures, "expected", expected, "env steps", COLLECT_KEY,
                             wants=COLLECT_KEY, note=f"at most {at_most:,} steps: "
                             f"{hours(at_most / figures[COLLECT_KEY].per_second)} CPU-h"),
                        workers)


def update_work(figures: Figures, algo: str, config: Any, steps: int, precision: str,
                compiled: bool, stand_in: str = "", threads: int = 1,
                data_parallel: int = 1) -> list[Work]:
    """Each training stage of one run: its updates at the figure for (algo, stage, batch,
    threads), on `data_parallel` workers of `threads` CPUs each by the DataParallel model."""
    batch = int(config.batch_size)

    eager = compiled and data_parallel > 1  # a data-parallel run refuses compiled steps

    def piece(stage: str, label: str, amount: int) -> Work:
        figure = training_figure(figures, algo, stage, batch, precision,
                                 compiled and not eager, threads)
        kind = ("missing" if figure.key is None else "extrapolated" if figure.extrapolated
                else "stand-in" if stand_in else "measured")
        speedup, notes = figure.speedup, [stand_in if figure.key else "", figure.note]
        if data_parallel > 1 and figure.key is not None:
            model = DataParallel(data_parallel, stage_gradient_bytes(algo, config, stage))
            gain = model.speedup(figures[figure.key].per_second * figure.speedup)
            speedup, kind = speedup * gain, "extrapolated"
            notes.append(f"data-parallel model{' (eager: compile is refused)' if eager else ''}:"
                         f" {data_parallel} workers, the update split "
                         f"{data_parallel} ways plus a ring all-reduce of "
                         f"{model.gradient_bytes / 1e6:.1f} MB "
                         f"({model.allreduce_seconds() * 1e3:.1f} ms at {model.gbit:g} Gbit/s, "
                         f"the cluster network assumed{loopback_line(figures)}): {gain:.2f} x")
        return work(figures, label, amount, "updates", figure.key,
                    wants=train_key(algo, stage, batch, precision, compiled and not eager,
                                    threads),
                    kind=kind, speedup=speedup, cpus=threads * data_parallel,
                    note="; ".join(n for n in notes if n))

    return [piece(stage, label, amount) for stage, label, amount in stage_updates(config, steps)]


def decision_work(figures: Figures, label: str, algo: str, decisions: int, lockstep: int,
                  stand_in: str = "") -> Work:
    """Closed-loop decisions (policy + env step) at the algorithm's own figure for `lockstep`;
    without one, DiDrive's built-in lockstep-4 figure stands in for DiDrive, and for any other
    policy only the simulator's rate is measured, a lower bound on the time."""
    own = evaluate_key(algo, lockstep)
    if own in figures:
        return work(figures, label, decisions, "decisions", own, wants=own,
                    kind="stand-in" if stand_in else "measured", note=stand_in)
    if algo == "didrive":  # here lockstep != EVAL_LOCKSTEP: EVAL_KEY is always in the table
        note = "; ".join(n for n in (stand_in, f"lockstep {EVAL_LOCKSTEP}'s figure") if n)
        return work(figures, label, decisions, "decisions", EVAL_KEY, wants=own,
                    kind="stand-in", note=note)
    return work(figures, label, decisions, "decisions", SIMULATOR_KEY, wants=own,
                kind="lower bound", note=f"no figure for {algo}'s decisions: the simulator's "
                "alone")


def periodic_evaluations(steps: int, eval_every: int) -> int:
    return steps // eval_every if eval_every else 0


def suite_decisions(suite: str, instances: int) -> int:
    """Decisions of one evaluation on a scenario suite, at most: every cell's `instances`
    instances driven to their horizons (one that fails ends sooner). A family's horizon is
    one number for all its instances, so each cell's first instance tells it (building an
    instance searches its staging line: ~60 ms each, so the horizons are cached per suite)."""
    return instances * sum(cell_horizons(suite))


@functools.cache
def cell_horizons(suite: str) -> tuple[int, ...]:
    """Each cell's horizon in a suite (of its first instance: a family's horizon is fixed)."""
    return tuple(spec.horizon for spec in suite_specs(suite, 1))


def suite_stage(suite: str, instances: int, lockstep: int, jobs: tuple[Job, ...]) -> EvalStage:
    """The evaluation stage of a pipeline that evaluates on the suite alone: one "map" per
    scenario cell (family/map), `instances` per cell, in lockstep groups as the evaluator
    groups them."""
    from didrive.platform.evaluate.suite import SUITE_ENV_VEHICLES

    specs = suite_specs(suite, 1)  # one per cell: its cell and horizon
    cells = tuple(sorted({f"{spec.family}/{spec.map}" for spec in specs}))
    return EvalStage(cells, (SUITE_ENV_VEHICLES,), instances, max(s.horizon for s in specs),
                     lockstep, jobs, unit=f"{suite} instances", cell_name="scenario cells")


def training_job(figures: Figures, label: str, algo: str, config: Any, train: Any,
                 count: int = 1) -> Job:
    """One training run (a TrainConfig `train` and its algorithm `config`) as work on its
    `train.threads` CPUs: its updates per stage and its periodic closed-loop evaluations (at
    the 1-thread decision figure, the run's CPUs held meanwhile)."""
    from didrive.platform.train import PERIODIC_EVAL_LOCKSTEP

    items = update_work(figures, algo, config, train.steps, train.precision, train.compile,
                        didrive_stand_in(algo, config), train.threads,
                        getattr(train, "data_parallel", 1))
    evaluations = periodic_evaluations(train.steps, train.eval_every)
    if evaluations:
        decisions = evaluations * train.eval_episodes * train.eval_max_steps
        periodic = decision_work(
            figures, f"periodic evaluation ({evaluations} x {train.eval_episodes} episodes x <= "
            f"{train.eval_max_steps} steps)", algo, decisions, PERIODIC_EVAL_LOCKSTEP,
            didrive_stand_in(algo, config, acting=True))
        items.append(held_on(periodic, train.threads))
    if evaluations and getattr(train, "eval_suite", None):
        suite = decision_work(
            figures, f"periodic suite evaluation ({evaluations} x {train.eval_suite}, "
            f"{train.eval_suite_instances} per cell, to the horizons)", algo,
            evaluations * suite_decisions(train.eval_suite, train.eval_suite_instances),
            PERIODIC_EVAL_LOCKSTEP, didrive_stand_in(algo, config, acting=True))
        items.append(held_on(suite, train.threads))
    wide = getattr(train, "data_parallel", 1) > 1
    detail = (f"{algo}, {train.steps:,} updates, batch {config.batch_size}, {train.precision}"
              f"{', compiled' if train.compile and not wide else ''}"
              f"{f', {train.threads} threads' if train.threads > 1 else ''}"
              + (f", {train.data_parallel} data-parallel workers"
                 if getattr(train, "data_parallel", 1) > 1 else ""))
    return Job(label, detail, tuple(items), count,
               train.threads * getattr(train, "data_parallel", 1))


def held_on(item: Work, cpus: int) -> Work:
    """`item` run while its task holds `cpus` CPUs: the same wall seconds, `cpus` times the
    CPU seconds."""
    if cpus == item.cpus or item.cpu_seconds is None:
        return dataclasses.replace(item, cpus=cpus)
    return dataclasses.replace(item, cpus=cpus, cpu_seconds=item.cpu_seconds / item.cpus * cpus)


MEASURED_DIDRIVE = {"critics": 16, "candidates": 32, "diffusion steps": 15}
"""The DiDrive every DiDrive figure was measured with (the defaults: paper size, DDPM)."""


def didrive_stand_in(algo: str, config: Any, acting: bool = False) -> str:
    """Why the measured DiDrive's figure stands in for this one, or "" where it is its own.
    Rows without RGSE or CMCM build smaller nets; row A (no 3DICE, or a row-E checkpoint acting
    with guidance scale 0) acts without the guidance gradient; other sizes train and act with
    other costs. Only the paper-size full model was measured."""
    if algo != "didrive":
        return ""
    changes = [f"no {name}" for name, on in (("RGSE", config.rgse.enabled),
                                             ("CMCM", config.cmcm.enabled)) if not on]
    sizes = {"critics": config.critics, "candidates": config.candidates,
             "diffusion steps": config.diffusion.sample_steps or config.diffusion.steps}
    used = ("critics", "candidates", "diffusion steps") if acting else ("critics",)
    changes += [f"{sizes[k]} {k}" for k in used if sizes[k] != MEASURED_DIDRIVE[k]]
    sampled = config.decision_candidates() if acting else config.candidates
    if sampled < config.candidates:  # selection "first", or no 3DICE: one sample per state
        changes.append(f"{sampled} of {config.candidates} candidates sampled per decision "
                       f"(selection {config.selection!r}): its figure is an upper bound")
    if acting and (not config.dice_enabled or config.guidance_scale == 0):
        changes.append("no 3DICE guidance")
    if not changes:
        return ""
    return f"stand-in: the full paper-size model's figure (this one: {', '.join(changes)})"


def pipeline_plan(preset: Any, figures: Figures | None = None,
                  figures_source: str = "") -> Plan:
    """The plan of a `didrive.platform.pipeline.PipelinePreset` at `figures` (None: the
    built-in table)."""
    from didrive.algorithms.registry import make_config

    figures = built_in_figures() if figures is None else figures
    jobs = []
    evaluations = []
    decisions = len(preset.eval_maps) * len(preset.eval_densities) * preset.eval_episodes \
        * preset.eval_max_steps
    trained = {m.label: m for m in preset.methods}
    for method in preset.methods:
        config = make_config(method.algo, {}, trained[method.checkpoint_of or method.label]
                             .overrides)
        acting = with_overrides(config, method.acting)  # a row read off another's checkpoint
        if method.trained:
            train = method_train_config(method, "dataset", "out", preset)
            jobs.append(training_job(figures, method.label, method.algo, config, train))
        stand_in = didrive_stand_in(method.algo, acting, acting=True)
        items = [decision_work(figures, f"evaluate {method.label}", method.algo, decisions,
                               preset.eval_lockstep, stand_in)] if decisions else []
        if preset.eval_suite is not None:
            items.append(decision_work(
                figures, f"evaluate {method.label} on {preset.eval_suite} "
                f"({preset.eval_suite_instances} per cell, to the horizons)", method.algo,
                suite_decisions(preset.eval_suite, preset.eval_suite_instances),
                preset.eval_lockstep, stand_in))
        evaluations.append(Job(method.label, method.algo, tuple(items)))
    if decisions:
        evaluate = EvalStage(tuple(preset.eval_maps), tuple(preset.eval_densities),
                             preset.eval_episodes, preset.eval_max_steps, preset.eval_lockstep,
                             tuple(evaluations))
    else:  # the suite alone: its cells are the stage's
        evaluate = suite_stage(preset.eval_suite, preset.eval_suite_instances,
                               preset.eval_lockstep, tuple(evaluations))
    return Plan("pipeline", preset.name, collect_stage(figures, preset.collect),
                TrainStage(tuple(jobs)), evaluate, figures=figures, figures_source=figures_source)


def asha_reports(asha: AshaConfig, reports: int) -> float:
    """Expected reports per trial under ASHA: every trial reaches the first rung, 1/rf of them
    each further rung (the sweep's `AshaConfig.rungs`, a rung at the first report at or past
    it), the rest run to the end; the end is the trial's own last report if that comes before
    max_t."""
    end = min(asha.max_t, reports)
    rungs = [rung for rung in map(math.ceil, asha.rungs()) if rung < end]
    milestones = [*rungs, end]
    expected = float(milestones[0])
    for k in range(1, len(milestones)):
        expected += (milestones[k] - milestones[k - 1]) / asha.reduction_factor**k
    return expected


def grid_label(points: Sequence[Mapping[str, Any]]) -> str:
    """The grid points of trials that cost the same: `key=value` where they agree, `key xN`
    over N values where they differ ("search" for a sweep without a grid)."""
    if not points or not points[0]:
        return "search"
    parts = []
    for key in points[0]:
        values = list(dict.fromkeys(str(point[key]) for point in points))
        parts.append(f"{key}={values[0]}" if len(values) == 1 else f"{key} x{len(values)}")
    return ", ".join(parts)


def sweep_plan(sweep: Any, figures: Figures | None = None,
               figures_source: str = "") -> Plan:
    """The plan of a `didrive.platform.sweep.Sweep` at `figures` (None: the built-in table):
    its trials (grid points × num_samples), each one CPU, and the dataset it collects (none
    when it names one)."""
    from didrive.platform.train import TrainConfig

    figures = built_in_figures() if figures is None else figures
    sampled = {key: next(iter(spec.values()))[0] for key, spec in sweep.search.items()}
    groups: dict[tuple[str, tuple[Work, ...]], list[dict[str, Any]]] = {}
    for point in sweep.trials():
        algo = str(point.get("algo", sweep.algo))
        config = algorithm_config(sweep, point, sampled)
        train = TrainConfig(algo=algo, data="dataset", out="out", **sweep.train)
        job = training_job(figures, "", algo, config, train)
        groups.setdefault((job.detail, job.work), []).append(point)
    jobs = [Job(grid_label(points), detail, items, len(points) * sweep.num_samples)
            for (detail, items), points in groups.items()]
    early, early_note = None, ""
    asha = asha_config(sweep)
    if asha is not None:
        train = TrainConfig(algo=sweep.algo, data="dataset", out="out", **sweep.train)
        reports = periodic_evaluations(train.steps, train.eval_every)
        expected = asha_reports(asha, reports)
        early = expected / reports if reports else None
        early_note = (f"ASHA (max_t {asha.max_t}, grace {asha.grace_period}, "
                      f"reduction {asha.reduction_factor}) on {reports} reports per "
                      f"trial: {expected:.1f} expected if each rung keeps 1/"
                      f"{asha.reduction_factor} (asynchronous, so approximate)")
    collect = None
    notes: list[str] = []
    if "collect" in sweep.data:
        config = CollectConfig.from_dict(dict(sweep.data["collect"]))
        collect = collect_stage(figures, config, workers=SWEEP_COLLECT_WORKERS)
    else:
        notes.append(f"dataset given ({sweep.data['path']}): nothing to collect")
    if sweep.search:
        notes.append("search values do not change a trial's cost here (none sets a size)")
    return Plan("sweep", sweep.name, collect, TrainStage(tuple(jobs), early, early_note), None,
                tuple(notes), figures, figures_source)


# -- the converged study -------------------------------------------------------------------------


DATA_PARALLEL_WIDTHS: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64)
"""Data-parallel widths the converged study's plan tries on each target (a bare --data-parallel
N: every method whose algorithm trains data-parallel)."""


def converged_lines(preset: Any, base: Plan, curve: Any, targets: Sequence[Target]
                    ) -> tuple[list[str], dict[str, Any]]:
    """The converged study: `preset` (whose plan is `base`) with DiDrive's stage 1 at the
    epochs where row A's convergence curve (`convergence.Curve`) peaked, on this preset's
    dataset, and its wall time on each target at the data-parallel width that ends it
    soonest."""
    from didrive.algorithms.registry import make_config

    didrive = next((m for m in preset.methods if m.algo == "didrive" and m.trained), None)
    if didrive is None:
        return [], {}
    figures, figures_source = base.figures, base.figures_source
    config = make_config("didrive", {}, didrive.overrides)
    fraction = method_train_config(didrive, "dataset", "out", preset).validation_fraction
    transitions = round(base.collect.steps_expected * (1 - fraction)) if base.collect else 0
    updates = curve.updates_at_equal_epochs(transitions, config.batch_size)
    converged = with_behaviour_updates(preset, updates)
    low, high = curve.heldout_window
    rate, ci_low, ci_high = curve.best_pass
    lines = [
        f"the converged study (DiDrive's stage 1 from row A's convergence curve, {curve.source}):",
        f"  the curve: of the checkpoints scored ({', '.join(f'{s:,}' for s in curve.scored)} "
        f"updates at batch {curve.batch}), {curve.best_step:,} passed most of the suite "
        f"({100 * rate:.0f} % [{100 * ci_low:.0f}, {100 * ci_high:.0f}]); the held-out loss is "
        f"lowest over updates {low:,}-{high:,}; {curve.epochs:.1f} epochs of its "
        f"{curve.train_transitions:,} training transitions",
        f"  this preset: {transitions:,} training transitions expected; {curve.epochs:.1f} epochs"
        f" at batch {config.batch_size} = {updates:,} behaviour updates (the preset: "
        f"{min(config.pretrain_steps, didrive.steps):,}). An extrapolation at equal epochs: a "
        "larger dataset may take more epochs to overfit, not fewer",
        "  stage 2 and the baselines: no convergence measured; the preset's updates stand",
    ]
    payload: dict[str, Any] = {"behaviour_updates": updates, "epochs": curve.epochs,
                               "train_transitions": transitions, "walls": []}
    plans = {width: pipeline_plan(converged if width == 1 else
                                  with_data_parallel(converged, str(width)), figures,
                                  figures_source) for width in DATA_PARALLEL_WIDTHS}
    for target in targets:
        best = min((wall_time(variant, target).total, width) for width, variant in plans.items())
        note = f" [{target.note}]" if target.note else ""
        lines.append(f"  {target.label}{note}: {format_seconds(best[0])} at --data-parallel "
                     f"{best[1]}")
        payload["walls"].append({"target": target.label, "seconds": best[0],
                                 "data_parallel": best[1]})
    return [*lines, ""], payload


# -- where it runs -------------------------------------------------------------------------------


@dataclass(frozen=True)
class NodeType:
    name: str
    instance_type: str
    cpus: int
    max_workers: int
    gpus: int = 0


def cluster_node_types(path: Path) -> list[NodeType]:
    """The node types of a Ray cluster launcher file that run work (CPU > 0)."""
    raw = yaml.safe_load(Path(path).read_text())
    types = []
    for name, spec in (raw.get("available_node_types") or {}).items():
        resources = spec.get("resources") or {}
        cpus = int(resources.get("CPU", 0))
        if cpus > 0:
            types.append(NodeType(
                name, str((spec.get("node_config") or {}).get("InstanceType", "?")), cpus,
                int(spec.get("max_workers", raw.get("max_workers", 0))),
                int(resources.get("GPU", 0))))
    return types


@dataclass(frozen=True)
class Target:
    """Where the plan runs: CPUs for training and for collector and evaluator actors."""

    label: str
    cpus: int
    workers: int
    """Collector / evaluator actors (`--workers`)."""
    note: str = ""
    max_runs: int | None = None
    """Training runs at once at most (a sweep's --max-concurrent); None: as many as fit."""


@dataclass(frozen=True)
class WallTime:
    target: Target
    collect: float
    train: float
    evaluate: float
    train_early_stopping: float | None = None

    @property
    def total(self) -> float:
        return self.collect + self.train + self.evaluate


def rounds(tasks: int, slots: int) -> int:
    return math.ceil(tasks / max(1, slots))


def efficiency(workers: int, per_worker: float) -> float:
    """One worker keeps its full rate; two or more keep the measured two-worker share each
    (measured with 2 workers only; assumed for more)."""
    return 1.0 if workers <= 1 else per_worker


def collect_wall(stage: CollectStage, workers: int, per_worker: float) -> float:
    """The collection's wall time on `workers` actors (a sweep's: its fixed count), by
    collect/plan.py's model."""
    return collect_seconds(stage.shards, stage.work.cpu_seconds or 0.0,
                           stage.workers or workers, per_worker)


def makespan(durations: Sequence[float], slots: int, widths: Sequence[int] | None = None,
             max_runs: int | None = None) -> float:
    """Longest job first onto the CPUs free earliest (Ray's queue of tasks, near enough): a job
    of width w (its CPUs, at most `slots`) starts when w CPUs and, under `max_runs`, a run slot
    are free."""
    widths = [1] * len(durations) if widths is None else list(widths)
    free = [0.0] * max(1, slots)
    runs = [0.0] * max(1, min(max_runs or len(durations), len(durations) or 1))
    for duration, width in sorted(zip(durations, widths, strict=True), key=lambda j: -j[0]):
        cpus = sorted(range(len(free)), key=free.__getitem__)[:min(width, len(free))]
        run = runs.index(min(runs))
        end = max(max(free[i] for i in cpus), runs[run]) + duration
        for i in cpus:
            free[i] = end
        runs[run] = end
    return max(free, default=0.0)


def squeezed(cpus: int, slots: int) -> float:
    """How much longer a run of `cpus` CPUs takes on `slots` fewer: its processes share them
    (the pipeline's local Ray is sized to fit a data-parallel run's workers, so a wide run
    still starts on a small machine, at its CPU seconds over the CPUs there)."""
    return max(1.0, cpus / max(1, slots))


def train_wall(stage: TrainStage, slots: int, per_process: float | None = None,
               max_runs: int | None = None) -> tuple[float, float | None]:
    """(every run to its end, with early stopping's expected share where there is one) on
    `slots` CPUs, each run holding its threads' CPUs; each run slowed to `per_process` of its
    alone rate when two or more run at once."""
    runs = sum(job.count for job in stage.jobs)
    widths = [min(job.threads, max(1, slots)) for job in stage.jobs for _ in range(job.count)]
    at_once = min(runs, max_runs or runs, max(1, slots) // max(1, min(widths, default=1)))
    slowdown = per_process if per_process and at_once > 1 else 1.0
    durations = [job_seconds(job) / slowdown * squeezed(job.threads, slots)
                 for job in stage.jobs for _ in range(job.count)]
    full = makespan(durations, slots, widths, max_runs)
    if stage.early_stopping is None:
        return full, None
    expected = sum(d * w for d, w in zip(durations, widths, strict=True)) * stage.early_stopping
    return full, max(expected / max(1, slots), max(durations, default=0.0))


def evaluate_wall(stage: EvalStage, workers: int, per_worker: float) -> float:
    """Methods one after another; a method's lockstep groups over the evaluator actors."""
    used = min(workers, stage.groups)
    total = 0.0
    for job in stage.jobs:
        group = job_seconds(job) / stage.groups
        total += rounds(stage.groups, used) * group / efficiency(used, per_worker)
    return total


def wall_time(plan: Plan, target: Target) -> WallTime:
    collect = (collect_wall(plan.collect, target.workers, collect_efficiency(plan.figures))
               if plan.collect else 0.0)
    train, early = train_wall(plan.train, target.cpus, train_efficiency(plan.figures),
                              target.max_runs)
    evaluate = (evaluate_wall(plan.evaluate, target.workers,
                              eval_efficiency(plan.figures, plan.evaluate.lockstep))
                if plan.evaluate else 0.0)
    return WallTime(target, collect, train, evaluate, early)


GPU_NOTE = ("its CPUs only: no GPU throughput is measured yet (scripts/gpu-check measures "
            "one on a GPU machine)")


def cluster_targets(types: Sequence[NodeType], nodes: Sequence[int],
                    max_concurrent: int | None = None) -> list[Target]:
    """N nodes of each type, `--workers` = all their CPUs; runs capped at max_concurrent."""
    targets = []
    for node_type in types:
        counts = sorted({*nodes, node_type.max_workers} - {0})
        for count in counts:
            cpus = count * node_type.cpus
            notes = [f"above max_workers {node_type.max_workers}"
                     if count > node_type.max_workers else "",
                     GPU_NOTE if node_type.gpus else ""]
            note = "; ".join(n for n in notes if n)
            gpus = f", {node_type.gpus} GPU" if node_type.gpus else ""
            targets.append(Target(f"{count} x {node_type.name} ({node_type.instance_type}, "
                                  f"{node_type.cpus} CPU{gpus})",
                                  cpus, cpus, note, max_concurrent))
    return targets


# -- output --------------------------------------------------------------------------------------


def hours(seconds: float | None) -> str:
    if seconds is None:
        return "?"
    value = seconds / 3600
    return f"{value:.3g}" if value < 10 else f"{value:,.0f}"


def cpu_hours(items: Sequence[Work]) -> str:
    """"12.34 CPU-h", with "≥" where some of the work has no figure or only a lower bound."""
    return f"{'' if complete(items) else '>= '}{hours(cpu_seconds(items))} CPU-h"


def _work_line(item: Work) -> str:
    if item.figure is None:
        return (f"{item.label}: {item.amount:,} {item.unit}: no measured figure"
                + (f" ({item.note})" if item.note else "")
                + (f" (didrive bench throughput measures [{item.wants}])" if item.wants else ""))
    bound = ">= " if item.kind == "lower bound" else ""
    note = f"; {item.note}" if item.note else ""
    held = f" on {item.cpus} CPUs" if item.cpus > 1 else ""
    return (f"{item.label}: {item.amount:,} {item.unit} / {item.per_second:g} per s "
            f"[{item.figure}] = {bound}{hours(item.cpu_seconds)} CPU-h{held}{note}")


def collect_lines(stage: CollectStage) -> list[str]:
    config = stage.config
    who = (f"{stage.workers} workers (fixed for a sweep's dataset)" if stage.workers
           else "--workers collector actors")
    return [f"collect: {config['episodes']:,} episodes on {config['map']} at "
            f"{'/'.join(map(str, config['densities']))} vehicles, {stage.shards} shards "
            f"of {config['shard_episodes']}, on {who}",
            f"  env steps at most {stage.steps_at_most:,} ({config['episodes']:,} x "
            f"{config['max_steps']}); expected {stage.steps_expected:,} (SURVIVAL "
            f"{SURVIVAL} of the horizon, collect/plan.py)",
            f"  {_work_line(stage.work)}", ""]


def train_lines(train: TrainStage, per_trial: bool) -> list[str]:
    unit = "trials" if per_trial else "methods"
    threads = sorted({job.threads for job in train.jobs})
    each = ("one CPU each" if threads in ([], [1]) else
            f"{threads[0]} CPUs each (torch threads)" if len(threads) == 1 else
            "the CPUs of their torch threads each")
    lines = [f"train: {train.runs} {unit}, {each}: {cpu_hours(train.work)}"]
    for job in train.jobs:
        times = f"{job.count} x " if per_trial else ""
        lines.append(f"  {times}{job.label}: {job.detail}: {cpu_hours(job.work)}"
                     + (" each" if per_trial else ""))
        lines += [f"    {_work_line(item)}" for item in job.work]
    longest = max(train.jobs, key=job_seconds, default=None)
    if longest is not None:
        cpus = sum(job.threads * job.count for job in train.jobs)
        lines.append(f"  the longest run ({longest.label}: {hours(job_seconds(longest))} h on "
                     f"{longest.threads} CPU{'s' if longest.threads > 1 else ''}) is training's "
                     f"wall-time floor: more than {cpus} CPUs cannot shorten it (more threads "
                     "per run can: --threads)")
    if train.early_stopping is not None:
        lines.append(f"  early stopping: {train.early_stopping_note}: about "
                     f"{train.early_stopping:.0%} of the above, "
                     f"{hours(cpu_seconds(train.work) * train.early_stopping)} CPU-h")
    return [*lines, ""]


def evaluate_lines(stage: EvalStage) -> list[str]:
    return [f"evaluate: {len(stage.jobs)} methods x {stage.cells} cells "
            f"({len(stage.maps)} {stage.cell_name} x {len(stage.densities)} densities) x "
            f"{stage.episodes} {stage.unit} x <= {stage.max_steps} steps "
            f"({len(stage.jobs) * stage.cells} cells, lockstep {stage.lockstep}: "
            f"{stage.groups} groups per method): "
            f"{cpu_hours([i for j in stage.jobs for i in j.work])}",
            *[f"  {_work_line(item)}" for job in stage.jobs for item in job.work], ""]


def figures_used(plan: Plan) -> list[str]:
    """The keys of the figures the plan's sums and wall times use."""
    used = {item.figure for item in plan.work if item.figure}
    used |= {f"{item.figure}/2-threads" for item in plan.work if item.kind == "extrapolated"
             and f"{item.figure}/2-threads" in plan.figures}
    if train_efficiency(plan.figures) is not None:
        used |= set(TRAIN_PAIR_KEYS)
    return sorted(used)


def render(plan: Plan, walls: Sequence[WallTime], machine: str) -> list[str]:
    """The plan as lines for a reader deciding what to rent."""
    source = (f"{plan.figures_source} (didrive bench throughput), the built-in table for "
              "the rest" if plan.figures_source else "the built-in table (development hosts; "
              "didrive bench throughput --out F measures this machine's, --figures F uses "
              "them)")
    lines = [f"plan of {plan.kind} {plan.name!r}: nothing runs (no Ray, no MLflow, no files)",
             f"this machine: {machine}", f"figures: {source}", ""]
    if plan.collect:
        lines += collect_lines(plan.collect)
    lines += train_lines(plan.train, plan.kind == "sweep")
    if plan.evaluate:
        lines += evaluate_lines(plan.evaluate)
    lines += [f"total: {cpu_hours(plan.work)}", ""]
    if walls:
        lines.append("wall time (collect + train + evaluate = total):")
        for wall in walls:
            early = (f" (early stopping: train ~{format_seconds(wall.train_early_stopping)})"
                     if wall.train_early_stopping is not None else "")
            note = f" [{wall.target.note}]" if wall.target.note else ""
            lines.append(f"  {wall.target.label}{note}: {format_seconds(wall.collect)} + "
                         f"{format_seconds(wall.train)} + {format_seconds(wall.evaluate)} = "
                         f"{format_seconds(wall.total)}{early}")
        evaluation = (f" and evaluation {eval_efficiency(plan.figures, plan.evaluate.lockstep):.2f}"
                      if plan.evaluate else "")
        per_process = train_efficiency(plan.figures)
        training = (f"training {per_process:.2f} per run with 2 side by side (measured on 2 "
                    "cores, assumed for more)" if per_process is not None
                    else "training: no measured figure, none applied")
        lines += [f"  parallel efficiency: collection {collect_efficiency(plan.figures):.2f}"
                  f"{evaluation} per worker (measured with 2 workers on 2 cores, "
                  f"assumed for more); {training}",
                  ("  cluster rows pass --workers = all their CPUs" if plan.kind == "pipeline"
                   else "  cluster rows run as many trials at once as their threads' CPUs "
                   "fit (or --max-concurrent)")
                  + "; a cloud vCPU is often a hyperthread and the figures come from 2-core "
                  "hosts: expect slower",
                  "  sums marked >= leave out work without a measured figure: the wall "
                  "times leave it out too", ""]
    lines += list(plan.notes)
    lines.append("measured throughputs used (one process; one torch thread unless the key "
                 "says -threads):")
    for key in figures_used(plan):
        figure = plan.figures[key]
        note = f"; {figure.note}" if figure.note else ""
        lines += [f"  [{key}] {figure.per_second:g} {figure.unit}/s{note}",
                  f"      {figure.source}; {figure.command}; {figure.machine}"]
    return lines


def payload(plan: Plan, walls: Sequence[WallTime]) -> dict[str, Any]:
    """The plan as JSON-ready data: stages, CPU-hours, wall times, the figures used."""
    used = figures_used(plan)
    stages = dataclasses.asdict(dataclasses.replace(plan, figures={}))
    del stages["figures"]
    return {
        "plan": stages,
        "cpu_hours": {
            "collect": (plan.collect.work.cpu_seconds or 0.0) / 3600 if plan.collect else 0.0,
            "train": cpu_seconds(plan.train.work) / 3600,
            "evaluate": (cpu_seconds([i for j in plan.evaluate.jobs for i in j.work]) / 3600
                         if plan.evaluate else 0.0),
            "total": cpu_seconds(plan.work) / 3600,
            "complete": complete(plan.work),
        },
        "wall_seconds": [{**dataclasses.asdict(w.target), "collect": w.collect, "train": w.train,
                          "evaluate": w.evaluate, "total": w.total,
                          "train_early_stopping": w.train_early_stopping} for w in walls],
        "throughputs": {key: dataclasses.asdict(plan.figures[key]) for key in used},
    }


def local_target(workers: int, slots: int | None = None,
                 max_runs: int | None = None) -> Target:
    """This machine: `workers` actors and `slots` Ray CPUs for training (default: `workers`,
    the pipeline's local Ray), at most `max_runs` runs at once (a sweep's --max-concurrent)."""
    cores = os.cpu_count() or 1
    if slots is None:
        return Target(f"this machine ({cores} cores, --workers {workers})", workers, workers)
    at_once = f", at most {max_runs} trials at once" if max_runs else ""
    return Target(f"this machine ({cores} cores, {slots} CPUs for trials{at_once})", slots,
                  workers, max_runs=max_runs)


def targets_for(cluster: Path | None, nodes: Sequence[int], local: Target,
                max_concurrent: int | None = None) -> tuple[list[Target], list[str]]:
    """This machine and N nodes of each node type in `cluster`, or a line saying why not."""
    targets = [local]
    if cluster is None:
        return targets, []
    if not Path(cluster).is_file():
        return targets, [f"no cluster file {cluster}: wall times on this machine only"]
    return targets + cluster_targets(cluster_node_types(Path(cluster)), nodes,
                                     max_concurrent), []


def parse_nodes(text: str) -> list[int]:
    """'1,4,16' -> [1, 4, 16]; ValueError naming --nodes otherwise."""
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"--nodes: expected comma-separated integers, got {text!r}") from None
    if not values or any(value < 1 for value in values):
        raise ValueError(f"--nodes: every count must be >= 1, got {text!r}")
    return values


def present(plan: Plan, targets: Sequence[Target],
            extra: Sequence[str] = ()) -> tuple[list[str], dict[str, Any]]:
    """The plan's lines (with `extra` lines after the header) and its JSON payload."""
    walls = [wall_time(plan, target) for target in targets]
    lines = render(plan, walls, machine())
    return [*lines[:3], *extra, *lines[3:]], payload(plan, walls)
