"""`didrive bench throughput`: every rate a plan prices its work at, measured on this machine.

A plan (`platform/plan.py`) prices each piece of work at a figure keyed by what costs the time
(`Work.wants`): training updates by algorithm, stage, batch size, precision and eager or
compiled; closed-loop decisions by algorithm and lockstep, with 1 and 2 evaluator actors;
collection with 1 and 2 collector actors and the bare simulator. This bench measures the keys
one plan asks for with the benches' own code (`bench train`'s `speed`, `bench collect`, `bench
eval`), each algorithm at its default config (the paper's sizes) as the built-in figures were,
and writes a figures file that `--plan --figures FILE` prices with: a user measures the node
type they would rent, then plans on it. Training figures are measured at one torch thread and,
with `--threads 1,2` (the default), at two as well (the `/2-threads` keys): the planner fits
its thread-scaling model (`plan.ThreadScaling`) to the pairs. Evaluation and collection run one
thread per actor.
"""

from __future__ import annotations

import datetime
import multiprocessing
import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray

from didrive.data.layout import OBS_DIM
from didrive.data.loader import load_dataset
from didrive.platform.allocator import keep_freed_memory
from didrive.platform.bench.collect import run_collect_bench
from didrive.platform.figures import (
    ALLREDUCE_KEY,
    COLLECT_KEY,
    COLLECT_PAIR_KEY,
    SIMULATOR_KEY,
    Throughput,
    figures_payload,
)
from didrive.platform.plan import (
    TRAIN_PAIR_KEYS,
    Plan,
    evaluate_key,
    stage_gradient_bytes,
    train_efficiency,
)
from didrive.platform.provenance import machine
from didrive.platform.raycluster import init_ray

# Lazy (docs/notes/architecture-imports.md): torch (bench.train, bench.eval, bench.allreduce,
# algorithms.*, +1.4 s) for the training, all-reduce and evaluation cells only; ray is loaded
# already (through plan).

TRAIN_KEY = re.compile(r"train/(?P<algo>[a-z_0-9]+)(?:/(?P<stage>[a-z0-9]+))?/b(?P<batch>\d+)/"
                       r"(?P<precision>float32|bfloat16)/(?P<mode>eager|compiled)"
                       r"(?:/(?P<threads>\d+)-threads)?")
EVALUATE_KEY = re.compile(r"evaluate/(?P<algo>[a-z_0-9]+)/lockstep(?P<lockstep>\d+)/float32/"
                          r"(?P<workers>1-worker|2-workers)")
COLLECT_KEYS = (COLLECT_KEY, COLLECT_PAIR_KEY, SIMULATOR_KEY)

SOURCE = "didrive bench throughput"


class Failures(dict[str, str]):
    """Figures that could not be measured, by key: the error in one line. The others are
    still measured and written; the command then exits non-zero."""

    def record(self, keys: Sequence[str], error: Exception, log: Callable[[str], None]) -> None:
        message = f"{type(error).__name__}: {error}".splitlines()[0]
        for key in keys:
            self[key] = message
        log(f"FAILED {', '.join(keys)}: {message}")


@dataclass(frozen=True)
class TrainingCell:
    """One training figure's measurement: `bench train`'s `speed` with these settings."""

    algo: str
    batch: int
    precision: str
    compiled: bool
    overrides: dict[str, Any]
    prefill_support: bool = False
    note: str = ""
    threads: int = 1


def training_inputs(path: Path) -> tuple[Any, Any]:
    """(transitions, spec) of the dataset at `path`, as `bench train` trains on it."""
    from didrive.platform.bench.train import REWARD_SCALE
    from didrive.platform.train import training_data

    return training_data(load_dataset(path), REWARD_SCALE)


def cell_rate(cell: TrainingCell, transitions: Any, spec: Any, steps: int) -> float:
    """Updates/s of `cell` (`bench train`'s `speed`), in this process."""
    from didrive.platform.bench.train import speed

    return speed(cell.algo, transitions, spec, cell.batch, steps, cell.overrides,
                 prefill_support=cell.prefill_support, precision=cell.precision,
                 compile_steps=cell.compiled)


def training_cell(key: str) -> TrainingCell:
    """How to measure the training figure `key` (plan.train_key): a stage is reached through
    the schedule settings that put every timed update in it (`speed` warms up with 2 updates,
    so a DiDrive stage-2 cell pretrains for 1 and times stage 2 after a warm one)."""
    from didrive.platform.bench.train import QGPO_STAGED

    match = TRAIN_KEY.fullmatch(key)
    if match is None:
        raise ValueError(f"throughput: no measurement for the figure {key!r}")
    algo, stage = match["algo"], match["stage"] or ""
    stages: dict[tuple[str, str], tuple[dict[str, Any], bool, str]] = {
        ("didrive", "stage1"): ({"pretrain_steps": 10**9}, False, "behaviour pretraining"),
        ("didrive", "stage2"): ({"pretrain_steps": 1}, False, "3DICE, behaviour frozen"),
        ("qgpo", "behaviour"): ({"critic_start": 10**9}, False, "behaviour model alone"),
        ("qgpo", "joint"): ({}, False, "behaviour, Q and energy together"),
        ("qgpo", "critic"): (dict(QGPO_STAGED), True, "behaviour frozen, support cached"),
        (algo, ""): ({}, False, ""),
    }
    if (algo, stage) not in stages:
        raise ValueError(f"throughput: {algo} has no training stage {stage!r} ({key})")
    overrides, prefill, note = stages[(algo, stage)]
    return TrainingCell(algo, int(match["batch"]), match["precision"],
                        match["mode"] == "compiled", overrides, prefill, note,
                        int(match["threads"] or 1))


def with_threads(key: str, threads: int) -> str:
    """The training key `key` at `threads` torch threads (plan.train_key's suffix)."""
    base = re.sub(r"/\d+-threads$", "", key)
    return f"{base}/{threads}-threads" if threads > 1 else base


def wanted_keys(plans: Sequence[Plan], threads: Sequence[int] = (1, 2)) -> list[str]:
    """The figures these plans want, training first (each at every count of `threads`, and at
    the plans' own), then evaluation, then collection."""
    wanted = {item.wants for plan in plans for item in plan.work if item.wants}
    for key in [k for k in wanted if TRAIN_KEY.fullmatch(k)]:
        wanted |= {with_threads(key, count) for count in threads}
    for key in list(wanted):
        match = EVALUATE_KEY.fullmatch(key)
        if match is not None:  # both worker counts: the pair gives the parallel efficiency
            wanted |= {evaluate_key(match["algo"], int(match["lockstep"]), n) for n in (1, 2)}
    if wanted & set(COLLECT_KEYS):
        wanted |= set(COLLECT_KEYS)
    if any(plan.train.runs > 1 for plan in plans):
        wanted |= set(TRAIN_PAIR_KEYS)
    if any(TRAIN_KEY.fullmatch(key) for key in wanted):  # what a data-parallel plan states
        wanted.add(ALLREDUCE_KEY)
    order = {"train": 0, "evaluate": 1}
    return sorted(wanted, key=lambda key: (order.get(key.split("/")[0], 2), key))


def costliest_training(plans: Sequence[Plan], figures: dict[str, Throughput]) -> str | None:
    """The measured training figure the plans spend the most CPU time at."""
    seconds: dict[str, float] = {}
    for plan in plans:
        for item in plan.train.work:
            if item.wants in figures and item.amount:
                seconds[item.wants] = (seconds.get(item.wants, 0.0)
                                       + item.amount / figures[item.wants].per_second)
    return max(seconds, key=lambda key: seconds[key], default=None)


def _side_by_side(cell: TrainingCell, path: str, steps: int, start: Any, rates: Any) -> None:
    """One training process of `measure_side_by_side`: set up, wait for the others, time."""
    import torch

    keep_freed_memory()  # as the didrive command runs
    torch.set_num_threads(1)
    transitions, spec = training_inputs(Path(path))
    start.wait()
    rates.put(cell_rate(cell, transitions, spec, steps))


def measure_side_by_side(key: str, path: Path, steps: int, log: Callable[[str], None]
                         ) -> dict[str, Throughput]:
    """`key`'s cell in one fresh process, then in two at once (started together), on this
    machine's cores: TRAIN_PAIR_KEYS (the second is the two processes' summed rate)."""
    context = multiprocessing.get_context("spawn")
    cell = training_cell(key)
    figures = {}
    for processes, pair_key in zip((1, 2), TRAIN_PAIR_KEYS, strict=True):
        start, rates = context.Barrier(processes), context.Queue()
        workers = [context.Process(target=_side_by_side,
                                   args=(cell, str(path), steps, start, rates))
                   for _ in range(processes)]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        if any(worker.exitcode for worker in workers):
            raise RuntimeError(f"a side-by-side training process of {key} exited with "
                               f"{[worker.exitcode for worker in workers]}")
        total = sum(rates.get() for _ in workers)
        figures[pair_key] = Throughput(
            round(total, 3), "updates", SOURCE, "", "",
            f"{key} in {processes} process{'es' if processes > 1 else ''} at once (summed), "
            f"{steps} timed updates each: the plan's costliest training cell")
    log(f"side by side: {key} keeps {train_efficiency(figures):.2f} of its rate per process "
        "with 2 at once (at most 1)")
    return figures


def measure_training(keys: Sequence[str], data: Path | None, steps: int,
                     log: Callable[[str], None], failures: Failures,
                     plans: Sequence[Plan] = ()) -> dict[str, Throughput]:
    """Each training key alone in this process; then, where the plans want it, their costliest
    cell side by side with itself (`measure_side_by_side`)."""
    from didrive.platform.bench.train import dataset_path

    cells = [key for key in keys if key not in TRAIN_PAIR_KEYS]
    if not cells:
        return {}
    with dataset_path(data) as path:
        figures = _alone(cells, path, steps, log, failures)
        costliest = costliest_training(plans, figures)
        if set(TRAIN_PAIR_KEYS) <= set(keys) and costliest is not None:
            try:
                figures |= measure_side_by_side(costliest, path, steps, log)
            except Exception as error:
                failures.record(TRAIN_PAIR_KEYS, error, log)
    return figures


def _alone(keys: Sequence[str], path: Path, steps: int, log: Callable[[str], None],
           failures: Failures) -> dict[str, Throughput]:
    """Each training key's updates/s in this process, one after another."""
    import torch

    figures = {}
    transitions, spec = training_inputs(path)
    for key in keys:
        cell = training_cell(key)
        torch.set_num_threads(cell.threads)
        try:
            rate = cell_rate(cell, transitions, spec, steps)
        except Exception as error:
            failures.record([key], error, log)
            continue
        finally:
            torch.set_num_threads(1)
        threads = f"{cell.threads} torch threads" if cell.threads > 1 else ""
        note = "; ".join(n for n in (cell.note, threads, f"{steps} timed updates after 2 "
                                     "warm-up updates, default config") if n)
        figures[key] = Throughput(round(rate, 3), "updates", SOURCE, "", "", note)
        log(f"{key}: {rate:.3g} updates/s")
    return figures


def untrained_checkpoint(algo: str, directory: Path) -> Path:
    """`algo` at its default config with fresh weights (weights do not change timing)."""
    from didrive.algorithms.base import Spec
    from didrive.algorithms.checkpoint import save_checkpoint
    from didrive.algorithms.registry import make_algorithm
    from didrive.platform.bench.eval import default_checkpoint

    if algo == "didrive":
        return default_checkpoint(directory)
    return save_checkpoint(directory / f"{algo}-untrained.pt",
                           make_algorithm(algo, Spec(OBS_DIM, 2)), step=0)


SHORT_EPISODES = ("; its episodes end early, so resets weigh more than in full-length "
                  "episodes: a slow bound")


def measure_evaluation(keys: Sequence[str], max_steps: int, log: Callable[[str], None],
                       failures: Failures) -> dict[str, Throughput]:
    """Each (algorithm, lockstep): `bench eval` with 2 groups of `lockstep` episodes."""
    from didrive.platform.bench.eval import run_eval_bench

    cells = sorted({(m["algo"], int(m["lockstep"])) for m in map(EVALUATE_KEY.fullmatch, keys)
                    if m is not None})
    figures = {}
    with tempfile.TemporaryDirectory(prefix="didrive-bench-throughput-") as tmp:
        for algo, lockstep in cells:
            try:
                report = run_eval_bench(untrained_checkpoint(algo, Path(tmp)),
                                        episodes=2 * lockstep, max_steps=max_steps,
                                        lockstep=lockstep)
            except Exception as error:
                failures.record([evaluate_key(algo, lockstep, n) for n in (1, 2)], error, log)
                continue
            for workers in (1, 2):
                per_min = report[f"episodes_per_min_{workers}"]
                rate = report[f"decisions_per_s_{workers}"]  # the steps the episodes ran
                figures[evaluate_key(algo, lockstep, workers)] = Throughput(
                    round(rate, 3), "decisions", SOURCE, "", "",
                    f"{2 * lockstep} episodes of <= {max_steps} steps, "
                    f"{report['mean_episode_steps']:.0f} on average ({per_min:.3g}/min), "
                    f"town03 at 40 vehicles, {workers} worker{'s' if workers > 1 else ''}, "
                    "untrained default config" + SHORT_EPISODES * (
                        report["mean_episode_steps"] < 0.5 * max_steps))
            rate_1 = figures[evaluate_key(algo, lockstep)].per_second
            log(f"evaluate/{algo}/lockstep{lockstep}: {rate_1:.4g} decisions/s (1 worker)")
    return figures


def measure_collection(max_steps: int, log: Callable[[str], None],
                       failures: Failures) -> dict[str, Throughput]:
    """`bench collect`: 12 episodes at 40 vehicles, 6 per shard, once."""
    try:
        report = run_collect_bench(episodes=12, max_steps=max_steps, densities=(40,),
                                   shard_episodes=6, repeats=1)
    except Exception as error:
        failures.record(COLLECT_KEYS, error, log)
        return {}
    note = f"12 episodes of <= {max_steps} steps at 40 vehicles, 6 per shard"
    figures = {
        COLLECT_KEY: Throughput(report["steps_per_s_1"], "env steps", SOURCE, "", "",
                                f"recorded episodes written to shards, 1 collector; {note}"),
        COLLECT_PAIR_KEY: Throughput(report["steps_per_s_2"], "env steps", SOURCE, "", "",
                                     f"both collectors together; {note}"),
        SIMULATOR_KEY: Throughput(report["bare_steps_per_s"], "env steps", SOURCE, "", "",
                                  f"the bare env and expert/random policy, no recording; {note}"),
    }
    log(f"collect: {report['steps_per_s_1']:.4g} env steps/s with 1 worker, "
        f"{report['steps_per_s_2']:.4g} with 2")
    return figures


def measure_allreduce_figure(log: Callable[[str], None],
                             failures: Failures) -> dict[str, Throughput]:
    """The loopback all-reduce (`bench/allreduce.py`) of DiDrive's stage-2 gradients at its
    default (paper) size, the largest a plan all-reduces: 2 gloo processes, 20 timed."""
    from didrive.algorithms.registry import make_config
    from didrive.platform.bench.allreduce import measure_allreduce

    tensor_bytes = stage_gradient_bytes("didrive", make_config("didrive", {}), "stage2")
    try:
        figure = measure_allreduce(tensor_bytes, workers=2, repeats=20)
    except Exception as error:
        failures.record((ALLREDUCE_KEY,), error, log)
        return {}
    if not figure.checked:
        failures.record((ALLREDUCE_KEY,), RuntimeError("the all-reduce's sum was wrong"), log)
        return {}
    log(f"all-reduce: {figure.tensor_bytes / 1e6:.1f} MB in {figure.seconds * 1e3:.1f} ms on "
        f"2 gloo processes, {figure.bus_gbit:.2f} Gbit/s bus bandwidth on loopback")
    note = (f"median of 20 all-reduces of {figure.tensor_bytes / 1e6:.1f} MB (DiDrive's "
            f"stage-2 gradients, float32) between 2 gloo processes on loopback, one thread each: "
            f"{figure.seconds * 1e3:.1f} ms, {figure.bus_gbit:.2f} Gbit/s")
    return {ALLREDUCE_KEY: Throughput(figure.bus_bytes_per_second, "bytes", SOURCE, "", "", note)}


def run_throughput_bench(plans: Sequence[Plan], command: str, data: Path | None = None,
                         steps: int = 10, eval_steps: int = 200,
                         collect_steps: int = 200,
                         log: Callable[[str], None] = print,
                         threads: Sequence[int] = (1, 2)) -> dict[str, Any]:
    """The figures file's contents for `plans` (see the module docstring), with `failed`: the
    figures that could not be measured and why."""
    import torch

    for name, value in (("--steps", steps), ("--eval-steps", eval_steps),
                        ("--collect-steps", collect_steps)):
        if value < 1:
            raise ValueError(f"{name}: must be >= 1, got {value}")
    if not threads or any(count < 1 for count in threads):
        raise ValueError(f"--threads: counts must be >= 1, got {list(threads)}")
    torch.set_num_threads(1)
    keys = wanted_keys(plans, threads)
    log(f"measuring {len(keys)} figures on {machine()}: {', '.join(keys)}")
    failures = Failures()
    figures = measure_training([k for k in keys if k.startswith("train/")], data, steps, log,
                               failures, plans)
    if ALLREDUCE_KEY in keys:
        figures |= measure_allreduce_figure(log, failures)
    acting = [k for k in keys if k.startswith("evaluate/")]
    collecting = any(key in COLLECT_KEYS for key in keys)
    if acting or collecting:
        # one local Ray of 2 CPUs for every 1- and 2-worker measurement, its workers started
        # as the pipeline's are (raycluster.WORKER_ENV)
        started_ray = init_ray(None, 2)
        try:
            figures |= measure_evaluation(acting, eval_steps, log, failures)
            if collecting:
                figures |= measure_collection(collect_steps, log, failures)
        finally:
            if started_ray:
                ray.shutdown()
    stamped = {key: Throughput(value.per_second, value.unit, value.source, command, machine(),
                               value.note) for key, value in figures.items()}
    measured_at = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return {**figures_payload(stamped, machine(), command, measured_at),
            "failed": dict(failures)}
