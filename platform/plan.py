"""The work of a pipeline preset or a sweep file, and what it costs, before anything runs.

`didrive pipeline --preset P --plan` and `didrive sweep FILE --plan` print, for each stage,
the work it will do (collection: episodes and env steps; training: updates per method or trial
at its batch size; evaluation: episodes × steps per cell), its CPU-hours at the throughputs in
`MEASURED_THROUGHPUT` (or in a file of figures that `didrive bench throughput` measured on the
machine at hand: `--figures FILE`), and its wall time on this machine and on N nodes of each
node type of a Ray cluster file (`sweeps/cluster.yaml`). Nothing starts: no Ray, no MLflow, no
file written.

Every rate is a measured figure with its source (the docs/notes file, the command that measured
it, the machine). Where none was measured for a piece of work, the plan says "no measured
figure" and leaves it out of the sums, which then read "≥". Where a figure of another
configuration stands in (an ablation row's smaller nets, eager steps for compiled ones), the
plan names it. How the stages spread over CPUs:
- collection: shards over `--workers` collector actors (a sweep's own dataset: 2 workers);
- training: one CPU per method (pipeline) or trial (sweep), longest first onto the free CPUs;
- evaluation: the pipeline evaluates its methods one after another, each method's lockstep
  groups over `--workers` evaluator actors.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from didrive.platform.collect.plan import SURVIVAL, CollectConfig, format_seconds

# -- the measured figures ------------------------------------------------------------------------

INTEL_AMX = "Intel Xeon (Sapphire Rapids) 2-core host with AMX, 2026-12-16"
AMD_EPYC = "AMD EPYC 2-core host without AMX"
UNRECORDED = "2-core development host of 2026-12-14 (the note does not name its CPU)"


@dataclass(frozen=True)
class Throughput:
    """A measured rate of one process on one CPU (one torch thread), and where it comes from."""

    per_second: float
    unit: str
    """"env steps", "updates" or "decisions" (one decision: one policy + env step of one
    episode)."""
    source: str
    """The docs/notes file and section."""
    command: str
    """The command that measured it."""
    machine: str
    note: str = ""


_DATASET = "docs/notes/dataset.md, Throughput"
_BENCH_COLLECT = ("didrive bench collect --json (12 episodes of <= 200 steps at 40 vehicles, "
                  "6 per shard; idle, load 1.0-1.2)")
_DD_SPEED = "docs/notes/didrive.md, Compiled training steps"
_DD_SPEED_COMMAND = ("python /tmp/dd_speed.py (not a didrive bench command: eager and compiled "
                     "interleaved in one process, median of 9 chunks of 3 updates)")
_DD_BF16 = "docs/notes/didrive.md, bf16 mixed-precision training"
_RUN6 = "docs/notes/baselines-q.md, Round 5 (run 6's all-algorithm table)"
_RUN6_COMMAND = ("didrive bench train --data /tmp/pipe/run/dataset --steps 300 --speed-steps 5 "
                 "--json (5 timed updates a cell, +-20 %)")
_ROUND7 = "docs/notes/baselines-q.md, Round 7 (the bench at the end of this round)"
_ROUND7_COMMAND = ("didrive bench train --data /tmp/pipe/run/dataset --steps 300 "
                   "--speed-steps 0 --json (cross-check: 300 interleaved updates)")
_OD_SPEED = "docs/notes/baselines-q.md, Round 6"
_OD_SPEED_COMMAND = ("python /tmp/od_speed.py (not a didrive bench command: eager and compiled "
                     "interleaved, 15 chunks of 10 updates)")
_EVAL = "docs/notes/evaluation-pipeline.md, Evaluation (2026-12-16, a fresh machine, idle)"
_BENCH_EVAL = ("didrive bench eval --json (16 episodes of <= 200 steps, town03 at 40 vehicles, "
               "lockstep 4, untrained paper-size DiDrive)")
EVAL_BENCH_STEPS = 200
"""Steps per episode in `didrive bench eval` (its default `--max-steps`; nearly every episode
runs to it): episodes/min × 200 / 60 = decisions/s."""


def _ms(milliseconds: float) -> float:
    return round(1000.0 / milliseconds, 2)


def _per_min(episodes_per_min: float) -> float:
    return round(episodes_per_min * EVAL_BENCH_STEPS / 60.0, 2)


def _run6(value: float, note: str = "") -> Throughput:
    return Throughput(value, "updates", _RUN6, _RUN6_COMMAND, INTEL_AMX, note)


MEASURED_THROUGHPUT: dict[str, Throughput] = {
    # collection and the simulator
    "collect/1-worker": Throughput(456.6, "env steps", _DATASET, _BENCH_COLLECT, UNRECORDED,
                                   "recorded episodes written to shards, 1 collector actor"),
    "collect/2-workers": Throughput(787.5, "env steps", _DATASET, _BENCH_COLLECT, UNRECORDED,
                                    "both actors together: 1.73x one, 86 % per worker"),
    "simulator/40": Throughput(462.0, "env steps", _DATASET, _BENCH_COLLECT, UNRECORDED,
                               "the bare env at 40 vehicles, no policy"),
    # DiDrive (stage 1: behaviour pretraining of RHDif; stage 2: 3DICE, behaviour frozen)
    "train/didrive/stage1/b1024/float32/eager": Throughput(
        _ms(119.9), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX, "119.9 ms per update"),
    "train/didrive/stage1/b1024/float32/compiled": Throughput(
        _ms(107.3), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX, "107.3 ms per update"),
    "train/didrive/stage2/b1024/float32/eager": Throughput(
        _ms(259.4), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX, "259.4 ms per update"),
    "train/didrive/stage2/b1024/float32/compiled": Throughput(
        _ms(248.8), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX, "248.8 ms per update"),
    "train/didrive/stage1/b256/float32/eager": Throughput(
        _ms(38.5), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX,
        "38.5 ms per update (issue 18's AMD EPYC host: 4,000 updates in 170 s, 23.5/s, "
        "with other processes on the cores)"),
    "train/didrive/stage1/b256/float32/compiled": Throughput(
        _ms(31.1), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX, "31.1 ms per update"),
    "train/didrive/stage2/b256/float32/eager": Throughput(
        _ms(74.6), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX, "74.6 ms per update"),
    "train/didrive/stage2/b256/float32/compiled": Throughput(
        _ms(67.7), "updates", _DD_SPEED, _DD_SPEED_COMMAND, INTEL_AMX, "67.7 ms per update"),
    "train/didrive/stage1/b1024/bfloat16/eager": Throughput(
        7.71, "updates", _DD_BF16, "didrive bench policy --json (train_steps_per_s_bf16)",
        INTEL_AMX, "mean of two runs, 7.75 and 7.67"),
    "train/didrive/stage2/b1024/bfloat16/eager": Throughput(
        6.84, "updates", _DD_BF16, "didrive bench policy --json (train_steps_per_s_bf16)",
        INTEL_AMX, "mean of two runs, 7.30 and 6.38"),
    "train/didrive/stage2/b256/bfloat16/eager": Throughput(
        14.35, "updates", "docs/notes/didrive.md, Closed loop, bf16 against fp32",
        "didrive train --algo didrive --precision bfloat16 batch_size=256 pretrain_steps=4000",
        INTEL_AMX, "13.7-15.0 updates/s during the run"),
    # the Q baselines and OptiDICE
    "train/iql/b256/float32/eager": _run6(75.0),
    "train/iql/b1024/float32/eager": _run6(22.6),
    "train/iql/b1024/float32/compiled": _run6(25.6),
    "train/iql/b256/bfloat16/eager": _run6(100.7),
    "train/iql/b1024/bfloat16/eager": _run6(50.3),
    "train/iql/b256/float32/compiled": Throughput(91.3, "updates", _ROUND7, _ROUND7_COMMAND,
                                                  INTEL_AMX),
    "train/cql/b256/float32/eager": _run6(6.76),
    "train/cql/b1024/float32/eager": _run6(1.63),
    "train/cql/b1024/float32/compiled": _run6(1.55),
    "train/cql/b256/bfloat16/eager": _run6(12.1),
    "train/cql/b1024/bfloat16/eager": _run6(3.38),
    "train/cql/b256/float32/compiled": Throughput(7.2, "updates", _ROUND7, _ROUND7_COMMAND,
                                                  INTEL_AMX),
    "train/td3_bc/b256/float32/eager": _run6(75.4),
    "train/td3_bc/b1024/float32/eager": _run6(28.2),
    "train/td3_bc/b1024/float32/compiled": _run6(35.9),
    "train/td3_bc/b256/bfloat16/eager": _run6(129.8),
    "train/td3_bc/b1024/bfloat16/eager": _run6(55.9),
    "train/td3_bc/b256/float32/compiled": Throughput(122.8, "updates", _ROUND7, _ROUND7_COMMAND,
                                                     INTEL_AMX),
    "train/optidice/b256/float32/eager": Throughput(_ms(16.44), "updates", _OD_SPEED,
                                                    _OD_SPEED_COMMAND, INTEL_AMX, "16.44 ms"),
    "train/optidice/b256/float32/compiled": Throughput(_ms(12.05), "updates", _OD_SPEED,
                                                       _OD_SPEED_COMMAND, INTEL_AMX, "12.05 ms"),
    "train/optidice/b512/float32/eager": Throughput(_ms(27.57), "updates", _OD_SPEED,
                                                    _OD_SPEED_COMMAND, INTEL_AMX, "27.57 ms"),
    "train/optidice/b512/float32/compiled": Throughput(_ms(21.94), "updates", _OD_SPEED,
                                                       _OD_SPEED_COMMAND, INTEL_AMX, "21.94 ms"),
    "train/optidice/b1024/float32/eager": _run6(15.0),
    "train/optidice/b256/bfloat16/eager": _run6(71.6),
    "train/optidice/b1024/bfloat16/eager": _run6(33.1),
    # the diffusion baselines (eager only: their losses run the sampler)
    "train/qgpo/joint/b256/float32/eager": _run6(
        0.85, "default schedule: behaviour, Q and energy together, support re-sampled"),
    "train/qgpo/joint/b1024/float32/eager": _run6(0.22),
    "train/qgpo/joint/b256/bfloat16/eager": _run6(1.21),
    "train/qgpo/joint/b1024/bfloat16/eager": _run6(0.32),
    "train/qgpo/critic/b256/float32/eager": _run6(
        7.68, "the qgpo_staged row: behaviour frozen, support actions prefilled"),
    "train/qgpo/critic/b1024/float32/eager": _run6(1.90, "the qgpo_staged row"),
    "train/diffusion_ql/b256/float32/eager": _run6(6.20),
    "train/diffusion_ql/b1024/float32/eager": _run6(1.64),
    "train/diffusion_ql/b256/bfloat16/eager": _run6(7.97),
    "train/diffusion_ql/b1024/bfloat16/eager": _run6(2.79),
    # closed-loop evaluation
    "evaluate/didrive/lockstep4/float32/1-worker": Throughput(
        _per_min(24.8), "decisions", _EVAL, _BENCH_EVAL, INTEL_AMX,
        "24.8 episodes/min with 1 worker (22.8-25.7 in three runs)"),
    "evaluate/didrive/lockstep4/float32/2-workers": Throughput(
        _per_min(47.5), "decisions", _EVAL, _BENCH_EVAL, INTEL_AMX,
        "47.5 episodes/min with 2 workers together (1.91x one)"),
}
"""Rates measured with one torch thread per process, by key: the built-in table, from the
development hosts. Work with no entry here (or in `--figures`) is reported as "no measured
figure", never guessed."""

Figures = Mapping[str, Throughput]
"""A table of measured rates by key (MEASURED_THROUGHPUT, or it overlaid with a file's)."""

COLLECT_KEY = "collect/1-worker"
COLLECT_PAIR_KEY = "collect/2-workers"
SIMULATOR_KEY = "simulator/40"
EVAL_LOCKSTEP = 4
"""The lockstep of the built-in evaluation figure (EVAL_KEY)."""


def evaluate_key(algo: str, lockstep: int, workers: int = 1) -> str:
    """The key of `algo`'s closed-loop decisions/s in groups of `lockstep` episodes on
    `workers` evaluator actors (float32, the algorithm's default config)."""
    plural = "s" if workers > 1 else ""
    return f"evaluate/{algo}/lockstep{lockstep}/float32/{workers}-worker{plural}"


EVAL_KEY = evaluate_key("didrive", EVAL_LOCKSTEP)


def per_worker_efficiency(figures: Figures, one: str, two: str) -> float:
    """Share of one worker's rate each of two workers keeps (measured with 2 on 2 cores), at
    most 1: a measured gain above it is the noise of short timings, not planned on."""
    return min(1.0, figures[two].per_second / (2.0 * figures[one].per_second))


def collect_efficiency(figures: Figures) -> float:
    return per_worker_efficiency(figures, COLLECT_KEY, COLLECT_PAIR_KEY)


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


FIGURES_FORMAT = "didrive-throughput/1"
"""The `format` of a figures file written by `didrive bench throughput --out`."""
UNITS = ("env steps", "updates", "decisions")


def figures_payload(figures: Mapping[str, Throughput], machine: str, command: str,
                    measured_at: str) -> dict[str, Any]:
    """A figures file's contents (`load_figures` reads it back)."""
    return {"format": FIGURES_FORMAT, "machine": machine, "command": command,
            "measured_at": measured_at,
            "figures": {key: dataclasses.asdict(value) for key, value in figures.items()}}


def load_figures(path: Path) -> dict[str, Throughput]:
    """The figures of a `didrive bench throughput --out` file, checked: ValueError in one line
    naming the file (and the key) for anything else."""
    where = f"--figures {path}"
    try:
        raw = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{where}: no such file (write one with didrive bench throughput "
                         "--out)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{where}: not a readable JSON file ({error})") from None
    if not isinstance(raw, dict) or raw.get("format") != FIGURES_FORMAT:
        raise ValueError(f"{where}: not a figures file (format {FIGURES_FORMAT!r}, as didrive "
                         "bench throughput --out writes)")
    entries = raw.get("figures")
    if not isinstance(entries, dict) or not entries:
        raise ValueError(f"{where}: 'figures' must map keys to measured rates")
    table = {}
    names = {f.name for f in dataclasses.fields(Throughput)}
    for key, entry in entries.items():
        if not isinstance(entry, dict) or not {"per_second", "unit"} <= set(entry) \
                or not set(entry) <= names:
            raise ValueError(f"{where}: [{key}] must have per_second and unit (and only "
                             f"{', '.join(sorted(names))})")
        rate = entry["per_second"]
        if isinstance(rate, bool) or not isinstance(rate, int | float) \
                or not math.isfinite(rate) or rate <= 0:
            raise ValueError(f"{where}: [{key}] per_second must be a number > 0, got {rate!r}")
        if entry["unit"] not in UNITS:
            raise ValueError(f"{where}: [{key}] unit must be one of {', '.join(UNITS)}, got "
                             f"{entry['unit']!r}")
        table[key] = Throughput(**{"source": str(path), "command": "", "machine": "",
                                   **entry})
    return table


def committed_figures(machine: str) -> Path | None:
    """The figures file shipped in `didrive.sweeps/figures` that was measured on this CPU
    model (by `didrive bench throughput`), or None."""
    import importlib.resources

    from didrive.platform.provenance import cpu_model

    folder = importlib.resources.files("didrive.sweeps") / "figures"
    if not folder.is_dir():
        return None
    for entry in sorted(folder.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".json"):
            raw = json.loads(entry.read_text())
            if cpu_model(str(raw.get("machine", ""))) == cpu_model(machine):
                return Path(str(entry))
    return None


def figures_table(path: Path | None, machine: str = "") -> tuple[Figures, str]:
    """The built-in table, overlaid with the figures of `path`, or without one of the file
    committed for this machine's CPU model (`committed_figures`) where there is one."""
    if path is None and machine:
        path = committed_figures(machine)
    if path is None:
        return MEASURED_THROUGHPUT, ""
    return {**MEASURED_THROUGHPUT, **load_figures(path)}, str(path)


SWEEP_COLLECT_WORKERS = 2
"""A sweep collects its own dataset on min(2, CPUs) workers (platform/sweep.py `_dataset`)."""


def train_key(algo: str, stage: str, batch: int, precision: str, compiled: bool) -> str:
    stage_part = f"/{stage}" if stage else ""
    return f"train/{algo}{stage_part}/b{batch}/{precision}/{'compiled' if compiled else 'eager'}"


def training_figure(
    figures: Figures, algo: str, stage: str, batch: int, precision: str, compiled: bool
) -> tuple[str | None, str]:
    """The key of the figure for this training work and a note when it is not the exact one:
    compiled work without a compiled figure takes the eager one (slower: an upper bound)."""
    exact = train_key(algo, stage, batch, precision, compiled)
    if exact in figures:
        return exact, ""
    eager = train_key(algo, stage, batch, precision, False)
    if compiled and eager in figures:
        return eager, "no compiled figure: the eager one (compiled steps measured 4-36 % faster)"
    return None, ""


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
    "lower bound" (the figure covers part of the work) or "missing"."""
    note: str = ""
    wants: str = ""
    """The key of this work's own figure, what `didrive bench throughput` measures for it
    ("" where the simulator's rate is all there is to measure)."""


def work(figures: Figures, label: str, amount: int, unit: str, figure: str | None, *,
         wants: str = "", kind: str = "measured", note: str = "") -> Work:
    """A Work with its CPU seconds: amount / rate, or None without a figure."""
    if figure is None or amount == 0:
        return Work(label, amount, unit, None, None, 0.0 if amount == 0 else None,
                    "measured" if amount == 0 else "missing", note, wants)
    rate = figures[figure].per_second
    return Work(label, amount, unit, figure, rate, amount / rate, kind, note, wants)


@dataclass(frozen=True)
class Job:
    """What one CPU runs as one task: a method's or a trial's training, a method's evaluation."""

    label: str
    detail: str
    work: tuple[Work, ...]
    count: int = 1
    """Identical jobs (the sweep's trials of one configuration)."""


def cpu_seconds(items: Sequence[Work]) -> float:
    """The seconds of the work that has a figure."""
    return sum(item.cpu_seconds or 0.0 for item in items)


def complete(items: Sequence[Work]) -> bool:
    """True when every piece has a figure that is not a lower bound."""
    return all(item.kind in ("measured", "stand-in") for item in items)


def job_seconds(job: Job) -> float:
    return cpu_seconds(job.work)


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
    figures: Figures = field(default_factory=lambda: MEASURED_THROUGHPUT)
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
    expected = round(at_most * SURVIVAL)
    return CollectStage(config.to_dict(), shards, at_most, expected,
                        work(figures, "expected", expected, "env steps", COLLECT_KEY,
                             wants=COLLECT_KEY, note=f"at most {at_most:,} steps: "
                             f"{hours(at_most / figures[COLLECT_KEY].per_second)} CPU-h"),
                        workers)


def didrive_split(steps: int, pretrain_steps: int, dice_enabled: bool) -> tuple[int, int]:
    """(stage-1, stage-2) updates: behaviour pretraining first; row A (no 3DICE) never leaves
    stage 1."""
    first = steps if not dice_enabled else min(pretrain_steps, steps)
    return first, steps - first


def qgpo_split(steps: int, behavior_updates: int | None, critic_start: int) -> tuple[int, int, int]:
    """(behaviour alone, all together, critics with the behaviour frozen) updates of QGPO."""
    behaviour_end = steps if behavior_updates is None else min(behavior_updates, steps)
    critics_from = min(critic_start, steps)
    alone = min(behaviour_end, critics_from)
    together = max(0, behaviour_end - critics_from)
    return alone, together, steps - max(behaviour_end, critics_from)


def update_work(figures: Figures, algo: str, config: Any, steps: int, precision: str,
                compiled: bool, stand_in: str = "") -> list[Work]:
    """Each training stage of one run: its updates at the figure for (algo, stage, batch)."""
    batch = int(config.batch_size)
    kind = "stand-in" if stand_in else "measured"

    def piece(stage: str, label: str, amount: int) -> Work:
        key, note = training_figure(figures, algo, stage, batch, precision, compiled)
        return work(figures, label, amount, "updates", key,
                    wants=train_key(algo, stage, batch, precision, compiled),
                    kind=kind if key else "missing",
                    note="; ".join(n for n in (stand_in if key else "", note) if n))

    if algo == "didrive":
        first, second = didrive_split(steps, config.pretrain_steps, config.dice_enabled)
        return [piece("stage1", "stage 1 (behaviour)", first),
                piece("stage2", "stage 2 (3DICE)", second)][: 2 if second else 1]
    if algo == "qgpo":
        alone, together, critics = qgpo_split(steps, config.behavior_updates,
                                              config.critic_start)
        pieces = [piece("behaviour", "behaviour alone", alone),
                  piece("joint", "behaviour, Q, energy", together),
                  piece("critic", "Q and energy, behaviour frozen", critics)]
        return [p for p in pieces if p.amount]
    return [piece("", "updates", steps)]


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


def training_job(figures: Figures, label: str, algo: str, config: Any, train: Any,
                 count: int = 1) -> Job:
    """One training run (a TrainConfig `train` and its algorithm `config`) as work on one CPU:
    its updates per stage and its periodic closed-loop evaluations."""
    from didrive.platform.train import PERIODIC_EVAL_LOCKSTEP

    items = update_work(figures, algo, config, train.steps, train.precision, train.compile,
                        didrive_stand_in(algo, config))
    evaluations = periodic_evaluations(train.steps, train.eval_every)
    if evaluations:
        decisions = evaluations * train.eval_episodes * train.eval_max_steps
        items.append(decision_work(
            figures, f"periodic evaluation ({evaluations} x {train.eval_episodes} episodes x <= "
            f"{train.eval_max_steps} steps)", algo, decisions, PERIODIC_EVAL_LOCKSTEP,
            didrive_stand_in(algo, config, acting=True)))
    detail = (f"{algo}, {train.steps:,} updates, batch {config.batch_size}, {train.precision}"
              f"{', compiled' if train.compile else ''}")
    return Job(label, detail, tuple(items), count)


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
    if acting and (not config.dice_enabled or config.guidance_scale == 0):
        changes.append("no 3DICE guidance")
    if not changes:
        return ""
    return f"stand-in: the full paper-size model's figure (this one: {', '.join(changes)})"


def pipeline_plan(preset: Any, figures: Figures = MEASURED_THROUGHPUT,
                  figures_source: str = "") -> Plan:
    """The plan of a `didrive.platform.pipeline.PipelinePreset` at `figures`."""
    from didrive.algorithms.config import with_overrides
    from didrive.algorithms.registry import make_config
    from didrive.platform.pipeline import method_train_config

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
        evaluations.append(Job(method.label, method.algo, (decision_work(
            figures, f"evaluate {method.label}", method.algo, decisions, preset.eval_lockstep,
            didrive_stand_in(method.algo, acting, acting=True)),)))
    evaluate = EvalStage(tuple(preset.eval_maps), tuple(preset.eval_densities),
                         preset.eval_episodes, preset.eval_max_steps, preset.eval_lockstep,
                         tuple(evaluations))
    return Plan("pipeline", preset.name, collect_stage(figures, preset.collect),
                TrainStage(tuple(jobs)), evaluate, figures=figures, figures_source=figures_source)


def asha_reports(max_t: int, grace_period: int, reduction_factor: float, reports: int) -> float:
    """Expected reports per trial under ASHA: every trial reaches the first rung, 1/rf of them
    each further rung (rungs grace, grace·rf, … below max_t), the rest run to the end; the
    end is the trial's own last report if that comes before max_t."""
    end = min(max_t, reports)
    rungs = []
    rung = grace_period
    while rung < end:
        rungs.append(rung)
        rung = int(rung * reduction_factor)
    milestones = [*rungs, end]
    expected = float(milestones[0])
    for k in range(1, len(milestones)):
        expected += (milestones[k] - milestones[k - 1]) / reduction_factor**k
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


ASHA_DEFAULTS = {"max_t": 100, "grace_period": 1, "reduction_factor": 4}
"""Ray Tune's ASHAScheduler defaults, for the keys a sweep file leaves out."""


def sweep_plan(sweep: Any, figures: Figures = MEASURED_THROUGHPUT,
               figures_source: str = "") -> Plan:
    """The plan of a `didrive.platform.sweep.Sweep` at `figures`: its trials (grid points ×
    num_samples), each one CPU, and the dataset it collects (none when it names one)."""
    from didrive.platform.sweep import algorithm_config
    from didrive.platform.train import TrainConfig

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
    if sweep.scheduler and "asha" in sweep.scheduler:
        options = {**ASHA_DEFAULTS, **(sweep.scheduler["asha"] or {})}
        train = TrainConfig(algo=sweep.algo, data="dataset", out="out", **sweep.train)
        reports = periodic_evaluations(train.steps, train.eval_every)
        expected = asha_reports(int(options["max_t"]), int(options["grace_period"]),
                                float(options["reduction_factor"]), reports)
        early = expected / reports if reports else None
        early_note = (f"ASHA (max_t {options['max_t']}, grace {options['grace_period']}, "
                      f"reduction {options['reduction_factor']}) on {reports} reports per "
                      f"trial: {expected:.1f} expected if each rung keeps 1/"
                      f"{options['reduction_factor']} (asynchronous, so approximate)")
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
    """Shards are the unit: ceil(shards / workers) rounds of one shard's time."""
    used = min(stage.workers or workers, stage.shards)
    shard = (stage.work.cpu_seconds or 0.0) / stage.shards
    return rounds(stage.shards, used) * shard / efficiency(used, per_worker)


def makespan(durations: Sequence[float], slots: int) -> float:
    """Longest job first onto the CPU free earliest (Ray's queue of 1-CPU tasks, near enough)."""
    free = [0.0] * max(1, min(slots, len(durations)))
    for duration in sorted(durations, reverse=True):
        index = free.index(min(free))
        free[index] += duration
    return max(free, default=0.0)


def train_wall(stage: TrainStage, slots: int,
               per_process: float | None = None) -> tuple[float, float | None]:
    """(every run to its end, with early stopping's expected share where there is one); each
    run slowed to `per_process` of its alone rate when two or more run at once."""
    runs = sum(job.count for job in stage.jobs)
    slowdown = per_process if per_process and min(slots, runs) > 1 else 1.0
    durations = [job_seconds(job) / slowdown for job in stage.jobs for _ in range(job.count)]
    full = makespan(durations, slots)
    if stage.early_stopping is None:
        return full, None
    expected = sum(durations) * stage.early_stopping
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
    train, early = train_wall(plan.train, target.cpus, train_efficiency(plan.figures))
    evaluate = (evaluate_wall(plan.evaluate, target.workers,
                              eval_efficiency(plan.figures, plan.evaluate.lockstep))
                if plan.evaluate else 0.0)
    return WallTime(target, collect, train, evaluate, early)


GPU_NOTE = ("its CPUs only: no GPU throughput is measured yet (scripts/gpu-check measures "
            "one on a GPU machine)")


def cluster_targets(types: Sequence[NodeType], nodes: Sequence[int],
                    max_concurrent: int | None = None) -> list[Target]:
    """N nodes of each type, `--workers` = all their CPUs; trials capped at max_concurrent."""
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
                                  min(cpus, max_concurrent or cpus), cpus, note))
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
    return (f"{item.label}: {item.amount:,} {item.unit} / {item.per_second:g} per s "
            f"[{item.figure}] = {bound}{hours(item.cpu_seconds)} CPU-h{note}")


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
    lines = [f"train: {train.runs} {unit}, one CPU each: {cpu_hours(train.work)}"]
    for job in train.jobs:
        times = f"{job.count} x " if per_trial else ""
        lines.append(f"  {times}{job.label}: {job.detail}: {cpu_hours(job.work)}"
                     + (" each" if per_trial else ""))
        lines += [f"    {_work_line(item)}" for item in job.work]
    longest = max(train.jobs, key=job_seconds, default=None)
    if longest is not None:
        lines.append(f"  the longest run ({longest.label}: {hours(job_seconds(longest))} CPU-h) "
                     f"is training's wall-time floor: more than {train.runs} CPUs cannot "
                     "shorten it")
    if train.early_stopping is not None:
        lines.append(f"  early stopping: {train.early_stopping_note}: about "
                     f"{train.early_stopping:.0%} of the above, "
                     f"{hours(cpu_seconds(train.work) * train.early_stopping)} CPU-h")
    return [*lines, ""]


def evaluate_lines(stage: EvalStage) -> list[str]:
    return [f"evaluate: {len(stage.jobs)} methods x {stage.cells} cells "
            f"({len(stage.maps)} maps x {len(stage.densities)} densities) x "
            f"{stage.episodes} episodes x <= {stage.max_steps} steps "
            f"({len(stage.jobs) * stage.cells} cells, lockstep {stage.lockstep}: "
            f"{stage.groups} groups per method): "
            f"{cpu_hours([i for j in stage.jobs for i in j.work])}",
            *[f"  {_work_line(item)}" for job in stage.jobs for item in job.work], ""]


def figures_used(plan: Plan) -> list[str]:
    """The keys of the figures the plan's sums and wall times use."""
    used = {item.figure for item in plan.work if item.figure}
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
                   else "  cluster rows run as many trials at once as CPUs (or --max-concurrent)")
                  + "; a cloud vCPU is often a hyperthread and the figures come from 2-core "
                  "hosts: expect slower",
                  "  sums marked >= leave out work without a measured figure: the wall "
                  "times leave it out too", ""]
    lines += list(plan.notes)
    lines.append("measured throughputs used (one process, one torch thread):")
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


def local_target(workers: int, slots: int | None = None) -> Target:
    """This machine: `workers` actors and `slots` Ray CPUs for training (default: `workers`,
    the pipeline's local Ray)."""
    cores = os.cpu_count() or 1
    if slots is None:
        return Target(f"this machine ({cores} cores, --workers {workers})", workers, workers)
    return Target(f"this machine ({cores} cores, {slots} trials at once)", slots, workers)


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
    from didrive.platform.provenance import machine

    walls = [wall_time(plan, target) for target in targets]
    lines = render(plan, walls, machine())
    return [*lines[:3], *extra, *lines[3:]], payload(plan, walls)
