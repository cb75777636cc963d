"""What each reported result cost: updates, CPU seconds of training and evaluation, FLOPs.

The report's Compute table (`compute_section`) has one row per evaluated method label, the
mean over its training seeds:

- **updates**: the evaluated checkpoint's step (`summary["source"]["step"]`). A method read
  off another's run (row A acts with DiDrive's checkpoint; a baseline evaluated at an
  intermediate step checkpoint) shows the step it was read at.
- **training CPU seconds** up to that step (`training_cpu_seconds`): from the run's
  metrics.jsonl, each log window's updates divided by its `updates_per_s` (wall seconds of the
  window's updates, the periodic evaluation and held-out losses excluded, since the loop
  restarts the window's clock after them), summed over the windows up to the step (the window
  holding it pro rata), times the CPUs the run held: `train.threads` × `train.data_parallel`.
  A resumed run's lost updates (between its last checkpoint and the kill) are not in it.
- **evaluation CPU seconds** (`evaluation_cpu_seconds`): Σ over episode rows of
  `policy_seconds + sim_seconds` on one-thread evaluator actors, so seconds of one CPU each.
- **GFLOP per update** (`stage_flops`): torch's FlopCounterMode matmul FLOPs (forward and
  backward, `matmul_flops`) of one training update of the run's algorithm config at its batch
  size, on a synthetic minibatch of the dataset's dimensions; for an algorithm with stages
  (`Config.stage_updates`), each stage's, weighted by the stage's updates up to the step, and
  **training GFLOP** = Σ stage updates × that stage's FLOPs.

An evaluation is matched to its run by the checkpoint's run folder name (…/train/<label>/
checkpoint.pt or …/train/<label>/checkpoints/step_N.pt) and its training seed; a cell whose
run was not given or cannot be read shows "—", and the table lists why in one line each.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl
import torch
import yaml
from torch.utils.flop_counter import FlopCounterMode

from didrive.algorithms.base import Algorithm, Batch, Spec
from didrive.algorithms.config import stage_updates
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.data.layout import OBS_DIM
from didrive.data.schema import ACTION_DIM

MISSING = "—"


class ComputeError(ValueError):
    """A run folder or evaluation whose compute cannot be read; its message is one line."""


def matmul_flops(step: Callable[[], None], calls: int = 2) -> float:
    """Matmul FLOPs per call of `step`, forward and backward, averaged over `calls` calls (TD3-BC
    updates its actor every second step): torch's FlopCounterMode counts mm/addmm/bmm/baddbmm,
    2 per multiply-add; elementwise work and optimiser steps are not counted."""
    counter = FlopCounterMode(display=False)
    with counter:
        for _ in range(calls):
            step()
    return counter.get_total_flops() / calls


# -- training CPU seconds ------------------------------------------------------------------------


@dataclass(frozen=True)
class Window:
    """One metrics.jsonl line: the log window ending at `step`, its updates per wall second."""

    step: int
    updates_per_s: float


def metrics_lines(path: Path) -> list[dict[str, Any]]:
    """The JSON lines of a metrics.jsonl. A last line that is not JSON is one being written
    (by a run still going, or killed mid-write) and is left out; any other bad line is a
    ComputeError naming it."""
    if not path.is_file():
        raise ComputeError(f"{path.parent}: no metrics.jsonl")
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    entries = []
    for number, line in enumerate(lines, start=1):
        try:
            entries.append(json.loads(line))
        except ValueError:
            if number < len(lines):
                raise ComputeError(f"{path}: line {number} is not JSON") from None
    return entries


def read_windows(path: Path) -> list[Window]:
    """The log windows of a metrics.jsonl (`metrics_lines`), in order; a line without a step
    and a rate is a ComputeError."""
    windows = []
    for number, entry in enumerate(metrics_lines(path), start=1):
        if "error" in entry:
            continue  # the line a non-finite loss writes: no window
        try:
            windows.append(Window(int(entry["step"]), float(entry["updates_per_s"])))
        except (KeyError, TypeError, ValueError):
            raise ComputeError(f"{path}: line {number} has no step and updates_per_s") from None
    return windows


def training_wall_seconds(windows: Sequence[Window], step: int) -> float:
    """Wall seconds of the first `step` updates: each window's updates (its step minus the
    previous line's) over its rate, the window holding `step` pro rata."""
    seconds, previous = 0.0, 0
    for window in windows:
        if previous >= step:
            break
        updates = min(window.step, step) - previous
        if window.updates_per_s <= 0 or not math.isfinite(window.updates_per_s):
            raise ComputeError(f"window at step {window.step}: updates_per_s "
                               f"{window.updates_per_s}")
        seconds += updates / window.updates_per_s
        previous = window.step
    if previous < step:
        raise ComputeError(f"metrics.jsonl ends at step {previous}, before step {step}")
    return seconds


@dataclass(frozen=True)
class TrainingRun:
    """What the Compute table reads from a training run folder's config.yaml."""

    folder: Path
    algorithm: str
    seed: int | None
    cpus: int
    """train.threads × train.data_parallel (1 where an older config has no data_parallel)."""
    algorithm_config: dict[str, Any]

    def cpu_seconds(self, step: int) -> float:
        """CPU seconds of the run's first `step` updates (`training_wall_seconds` × cpus)."""
        path = self.folder / "metrics.jsonl"
        windows = read_windows(path)  # its errors name the file
        try:
            return training_wall_seconds(windows, step) * self.cpus
        except ComputeError as error:
            raise ComputeError(f"{path}: {error}") from None


def read_run(folder: Path) -> TrainingRun:
    """A training run folder's facts; ComputeError where its config.yaml is missing or bad."""
    path = Path(folder) / "config.yaml"
    try:
        facts = yaml.safe_load(path.read_text())
        train = facts["train"]
        seed = train.get("seed")
        return TrainingRun(Path(folder), str(train["algo"]),
                           None if seed is None else int(seed),
                           int(train.get("threads", 1)) * int(train.get("data_parallel", 1)),
                           dict(facts.get("algorithm") or {}))
    except OSError:
        raise ComputeError(f"{folder}: no config.yaml (not a training run folder)") from None
    except (KeyError, TypeError, ValueError, AttributeError, yaml.YAMLError):
        raise ComputeError(f"{path}: no train.algo / train.threads") from None


def run_folder_name(checkpoint: str) -> str:
    """The run folder a checkpoint lies in: …/<run>/checkpoint.pt or …/<run>/checkpoints/
    step_N.pt (paths from another machine are matched by this name, not opened)."""
    parent = Path(checkpoint).parent
    return parent.parent.name if parent.name == "checkpoints" else parent.name


# -- FLOPs per update ----------------------------------------------------------------------------


def synthetic_batch(size: int, generator: torch.Generator) -> Batch:
    """A minibatch of the dataset's shapes (307-dim observations, 2-dim actions inside the
    box), as `Transitions.sample` delivers it, rows 0..size-1. Matmul FLOPs depend on shapes
    only, so random values count the same as real ones."""
    def observations() -> torch.Tensor:
        return torch.randn((size, OBS_DIM), generator=generator)

    return Batch(observations=observations(),
                 actions=torch.rand((size, ACTION_DIM), generator=generator) * 1.8 - 0.9,
                 rewards=torch.randn(size, generator=generator) * 0.05,
                 next_observations=observations(), dones=torch.zeros(size),
                 initial_observations=observations(), rows=torch.arange(size))


def at_update(algorithm: Algorithm, update: int) -> Algorithm:
    """`algorithm` as if it had done `update` updates, so that its next update is the one of
    that point's stage. The seam is the step counter every agent keeps (`AgentBase.updates`,
    what a resumed run's checkpoint restores and what each algorithm's stage logic reads:
    DiDrive's `stage`, QGPO's `_due`, TD3-BC's actor delay); nothing else changes."""
    algorithm.updates = update  # type: ignore[attr-defined]
    return algorithm


@functools.cache
def _flops_at(algorithm: str, config_json: str, update: int) -> float:
    """Matmul FLOPs of one update at `update` (see `stage_flops`); cached so that a report
    over several seeds of the same config counts once."""
    config = make_config(algorithm, json.loads(config_json))
    agent = make_algorithm(algorithm, Spec(OBS_DIM, ACTION_DIM), config, seed=0)
    batch = synthetic_batch(int(config.batch_size), torch.Generator().manual_seed(0))
    at_update(agent, update).update(batch)  # warm-up: first-call work (QGPO's support draws)
    at_update(agent, update)
    return matmul_flops(lambda: agent.update(batch))


@dataclass(frozen=True)
class StageFlops:
    """One training stage of a run up to a step: its updates and matmul FLOPs per update."""

    key: str
    updates: int
    flops: float


def stage_flops(algorithm: str, config: dict[str, Any], step: int) -> list[StageFlops]:
    """Each stage of `step` updates (`stage_updates`) with the FLOPs of an update at its
    first update (`stage_start`), counted on an agent set to that point (`at_update`). One-off
    work outside the steady update (QGPO's support drawn once per dataset row) is not in
    it."""
    declared = make_config(algorithm, config)
    key = json.dumps(config, sort_keys=True)
    return [StageFlops(name, updates, _flops_at(algorithm, key,
                                                stage_start(declared, name, step)))
            for name, _, updates in stage_updates(declared, step)]


def stage_start(config: Any, stage: str, step: int) -> int:
    """The first update (0-based) of `stage` in a run of `step` updates: the least u whose
    run of u + 1 updates has the stage (a stage keeps its updates once it has one), so an
    idle gap before it (QGPO's updates between `behavior_updates` and `critic_start`) is
    skipped."""
    low, high = 0, step - 1
    while low < high:
        middle = (low + high) // 2
        if any(name == stage for name, _, _ in stage_updates(config, middle + 1)):
            high = middle
        else:
            low = middle + 1
    return low


def mean_flops(stages: Sequence[StageFlops]) -> float:
    """FLOPs per update over the stages, weighted by their updates."""
    updates = sum(stage.updates for stage in stages)
    return total_flops(stages) / updates if updates else math.nan


def total_flops(stages: Sequence[StageFlops]) -> float:
    return sum(stage.updates * stage.flops for stage in stages)


# -- evaluation CPU seconds ----------------------------------------------------------------------


def evaluation_cpu_seconds(rows: pl.DataFrame) -> float:
    """CPU seconds the evaluator actors spent deciding and simulating: Σ over episode rows of
    `policy_seconds + sim_seconds` (one torch thread, one CPU per actor).

    Not Σ `episode_seconds`: in a lockstep group (`EvalConfig.lockstep`, one actor driving
    several episodes at once) each row's `episode_seconds` is the time from the group's start
    to that episode's end, so a group of 16 would count its shared clock up to 16 times. A
    batched decision's time is split among the episodes it decided for (`policy_seconds`) and
    each simulator step is timed on its own env (`sim_seconds`), so their sum counts every
    second once, sequential or lockstep. Resets and per-step bookkeeping are outside both: a
    slight under-count."""
    if rows.is_empty() or not {"policy_seconds", "sim_seconds"} <= set(rows.columns):
        return math.nan
    value = rows.select((pl.col("policy_seconds") + pl.col("sim_seconds")).sum()).item()
    return float(value) if value is not None else math.nan


# -- the table -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SeedCompute:
    """One evaluated (method label, training seed): each figure NaN where not known."""

    label: str
    seed: int | None
    updates: float
    train_cpu_seconds: float
    eval_cpu_seconds: float
    gflop_per_update: float
    train_gflop: float


def seed_compute(summary: dict[str, Any], rows: pl.DataFrame,
                 runs: dict[tuple[str, int | None], TrainingRun],
                 problems: list[str]) -> SeedCompute:
    """One evaluation's compute; where its run is missing or unreadable, NaN for the run's
    figures and a one-line reason appended to `problems`."""
    source = summary.get("source") or {}
    label = str(summary.get("method", source.get("algorithm", "?")))
    seed = source.get("train_seed")
    step = source.get("step")
    train = gflop = total = math.nan
    checkpoint = source.get("checkpoint")
    run = runs.get((run_folder_name(checkpoint), seed)) if checkpoint else None
    if run is not None and step is not None:
        try:
            train = run.cpu_seconds(int(step))
            stages = stage_flops(run.algorithm, run.algorithm_config, int(step))
            gflop, total = mean_flops(stages) / 1e9, total_flops(stages) / 1e9
        except (ValueError, TypeError, ArithmeticError) as error:  # ComputeError is one
            problems.append(f"{label} (seed {seed}): {error}")
    elif checkpoint:
        problems.append(f"{label} (seed {seed}): no run folder {run_folder_name(checkpoint)!r} "
                        "of that training seed given (--runs)")
    return SeedCompute(label, seed, math.nan if step is None else float(step), train,
                       evaluation_cpu_seconds(rows), gflop, total)


def index_runs(folders: Iterable[Path], problems: list[str]) -> dict[tuple[str, int | None],
                                                                      TrainingRun]:
    """(run folder name, training seed) -> run; an unreadable folder is a line in `problems`."""
    out = {}
    for folder in folders:
        try:
            run = read_run(Path(folder))
        except ComputeError as error:
            problems.append(str(error))
            continue
        out[(Path(folder).name, run.seed)] = run
    return out


@dataclass(frozen=True)
class MethodCompute:
    """One Compute table row: the mean over a label's training seeds of each figure."""

    label: str
    seeds: int
    updates: float
    train_cpu_seconds: float
    eval_cpu_seconds: float
    gflop_per_update: float
    train_gflop: float


def _mean(values: Sequence[float]) -> float:
    """The mean, NaN if any seed lacks the figure (a mean over some seeds would mislead)."""
    return math.nan if not values or any(math.isnan(v) for v in values) else (
        sum(values) / len(values))


def merge_seeds(entries: Sequence[SeedCompute]) -> list[MethodCompute]:
    """Per label, in first-seen order: the mean over its seeds."""
    labels = list(dict.fromkeys(entry.label for entry in entries))
    out = []
    for label in labels:
        mine = [e for e in entries if e.label == label]
        out.append(MethodCompute(label, len({e.seed for e in mine}),
                                 *(_mean([getattr(e, name) for e in mine]) for name in (
                                     "updates", "train_cpu_seconds", "eval_cpu_seconds",
                                     "gflop_per_update", "train_gflop"))))
    return out


def _number(value: float, digits: int = 0) -> str:
    return MISSING if math.isnan(value) else f"{value:,.{digits}f}"


def _gflop(value: float) -> str:
    """3 significant digits, whole numbers from 1,000 on."""
    return MISSING if math.isnan(value) else (f"{value:,.0f}" if value >= 1000
                                              else f"{value:.3g}")


def compute_section(table: Sequence[MethodCompute], problems: Sequence[str],
                    name: Callable[[str], str] = str) -> str:
    """The Compute table in Markdown, its note, and a line per cell it could not fill."""
    lines = ["## Compute", "",
             "Per evaluated method, the mean over its training seeds. updates: the evaluated "
             "checkpoint's step (a method read off another's run: the step it was read at). "
             "Training CPU s: Σ over metrics.jsonl log windows up to that step of the window's "
             "updates / updates_per_s (periodic evaluation and held-out losses excluded), × "
             "train.threads × train.data_parallel. Evaluation CPU s: Σ over episodes of "
             "policy + simulator seconds on one-thread actors (not Σ episode_seconds, which "
             "counts a lockstep group's shared clock once per episode). GFLOP / update: torch "
             "FlopCounterMode matmul FLOPs (forward + backward) of one update at the run's "
             "algorithm config and batch, on a synthetic minibatch (307-dim observations, "
             "2-dim actions); with stages, each stage's weighted by its updates up to the "
             "step. Training GFLOP: Σ stage updates × stage FLOPs. A row read off DiDrive's "
             "checkpoint acting without 3DICE (row A) shows the whole run's figures, though "
             "its policy is stage 1's alone (the first pretrain_steps updates). "
             f"{MISSING}: no run folder given, or not readable (below).", "",
             "| Method | seeds | updates | training CPU s | evaluation CPU s | GFLOP / update | "
             "training GFLOP |", "|" + "---|" * 7]
    for row in table:
        lines.append(f"| {name(row.label)} | {row.seeds} | {_number(row.updates)} | "
                     f"{_number(row.train_cpu_seconds)} | {_number(row.eval_cpu_seconds)} | "
                     f"{_gflop(row.gflop_per_update)} | {_gflop(row.train_gflop)} |")
    lines.append("")
    lines += [f"- {MISSING} {problem}" for problem in dict.fromkeys(problems)]
    return "\n".join(lines) + ("\n" if problems else "")


def compute_table(results: Sequence[tuple[dict[str, Any], pl.DataFrame]],
                  run_folders: Sequence[Path]) -> tuple[list[MethodCompute], list[str]]:
    """The Compute table's rows from (summary.json, episode rows) per evaluation, and the
    reasons for its missing cells."""
    problems: list[str] = []
    runs = index_runs(run_folders, problems)
    entries = [seed_compute(summary, rows, runs, problems) for summary, rows in results]
    return merge_seeds(entries), problems
