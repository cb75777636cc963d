"""`didrive bench train`: our IQL, CQL and TD3-BC against d3rlpy 2.8.1's, and steps/s of all seven.

On one dataset from our world (`--data`, else a small one collected in-process into a temporary
directory) with rewards scaled by 0.05 (the training loop's default), both implementations get
the same networks (CQL 3×256, the others 2×256), batch, learning rates, observation
standardisation (d3rlpy's StandardObservationScaler given our mean/std, eps 0) and one CPU
thread; where our default follows another reference, the cross-check uses d3rlpy's choice
(LIKE_D3RLPY). Each trains `steps` updates, timed in interleaved chunks of CHUNK_STEPS updates
(ours, theirs, ours, ...) so that load from other processes hits both alike; each side's loop is
what its own training loop does per step: sample a minibatch from its replay structure, one
`update`. Both wall-clock and this thread's CPU time are summed per side: `ratio` (what
`ratio_vs_d3rlpy` reports) is the wall-clock one, `cpu_ratio` the CPU-time one, which time
the process spends descheduled by other jobs does not enter. The 1-minute load average is
recorded before and after each cross-check. Then, on 2,048
training rows, the agreement figures: mean Q(s, a) on dataset actions (ensemble mean) and the
MSE of the deterministic action to the dataset action, for both.

What float32 allows at all: each side's matmul FLOPs per update (`matmul_flops`, counted by
torch over two updates) and the GFLOP/s it reaches, against the rate of the dominant matmul
shape on this thread (`gemm_rate`, the ceiling). `ceiling_ratio` is the ratio ours would reach
if all its matmul FLOPs ran at that rate and nothing else took time.

Ours runs three interleaved sides on the same minibatches (VARIANTS): float32 with each
training step one compiled graph (`AgentBase.set_compile`; the headline `ratio_vs_d3rlpy`, same
arithmetic as d3rlpy's, compile time reported as `compile_s` and kept off the clock), float32
eager (the default training loop: `ratio_vs_d3rlpy_eager`), and bf16 mixed precision
(`AgentBase.autocast`: `ratio_vs_d3rlpy_bf16`, not like-for-like since d3rlpy trains in
float32, so reported beside the headline, never in its place; timed by default only on CPUs
with AMX, elsewhere it runs at a tenth of float32's rate). The all-algorithm table
(steps/s of all seven at each batch size, with `speed_steps` > 0; it takes most of a full
run's time, so the default is the cross-check alone) has `steps_per_s_bf16` and, for the
algorithms with a compiled update, `steps_per_s_compiled` twins.

d3rlpy is imported only here (a benchmark-only dependency).
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from didrive.algorithms.reducer import GroupReducer
from didrive.algorithms.registry import (
    ALGORITHM_NAMES,
    algorithm_module,
    make_algorithm,
    make_config,
)
from didrive.algorithms.replay import Transitions
from didrive.data.export import to_d3rlpy
from didrive.data.loader import load_dataset
from didrive.platform.compute import matmul_flops
from didrive.platform.provenance import cpu_has_amx, machine
from didrive.platform.train import training_data

# Lazy (docs/notes/architecture-imports.md): d3rlpy (optional), collect (Ray, highway-env).

REWARD_SCALE = 0.05
CPU = torch.device("cpu")
CROSS_CHECKED = ("iql", "cql", "td3_bc")
LIKE_D3RLPY = {"cql": {"deterministic_backup": True}}
"""Where our default follows another reference than d3rlpy, the cross-check takes d3rlpy's
choice: CQL's TD target at tanh(μ(s')) (d3rlpy) rather than a sampled a' (CORL). With CORL's
backup, 1,000 updates end at mean Q(s, a) -5.43 (ours) vs -0.54 (d3rlpy); with d3rlpy's,
-0.72 vs -0.54. The speed is the same either way (one target-critic pass on B rows)."""
CHUNK_STEPS = 10
"""Updates per interleaved timing chunk (fewer when `steps` is small: at least 4 chunks)."""
AGREEMENT_ROWS = 2048
VARIANTS: dict[str, tuple[str, bool]] = {
    "compiled": ("float32", True),
    "eager": ("float32", False),
    "bf16": ("bfloat16", False),
}
"""Our sides of the cross-check, (precision, compile) each. `compiled` is float32 with each
training step one compiled graph (`AgentBase.set_compile`): d3rlpy's arithmetic with no
per-step Python, so its ratio is the like-for-like headline (`ratio_vs_d3rlpy`). `eager` is
the default training loop's float32, `bf16` mixed precision (not like-for-like: reported
beside, never instead)."""
KEY_SUFFIX = {"compiled": "", "eager": "_eager", "bf16": "_bf16"}
"""Report keys per variant of ours: `ratio` (compiled float32), `ratio_eager`, `ratio_bf16`."""


@contextlib.contextmanager
def dataset_path(data: Path | None) -> Iterator[Path]:
    """`data`, or a small dataset collected in-process (no Ray) into a temporary directory."""
    if data is not None:
        yield Path(data)
        return
    from didrive.platform.collect import CollectConfig, collect_in_process

    with tempfile.TemporaryDirectory(prefix="didrive-bench-train-") as tmp:
        config = CollectConfig(episodes=12, densities=(20,), shard_episodes=6, max_steps=200)
        out = collect_in_process(config, Path(tmp) / "ds")
        yield out


def d3rlpy_algorithm(name: str, batch_size: int, spec: Any,
                     reward_scale: float = REWARD_SCALE) -> Any:
    """d3rlpy 2.8.1's counterpart of our default config for `name`, its rewards multiplied by
    `reward_scale`."""
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.preprocessing import MultiplyRewardScaler, StandardObservationScaler

    common = {
        "batch_size": batch_size,
        "gamma": 0.99,
        "tau": 0.005,
        "observation_scaler": StandardObservationScaler(
            mean=np.asarray(spec.obs_mean, np.float32), std=np.asarray(spec.obs_std, np.float32),
            eps=0.0,
        ),
        "reward_scaler": MultiplyRewardScaler(reward_scale),
    }
    if name == "iql":
        config = d3rlpy.algos.IQLConfig(
            actor_learning_rate=3e-4, critic_learning_rate=3e-4, expectile=0.7, weight_temp=3.0,
            max_weight=100.0, n_critics=2, **common,
        )
    elif name == "td3_bc":
        config = d3rlpy.algos.TD3PlusBCConfig(
            actor_learning_rate=3e-4, critic_learning_rate=3e-4, alpha=2.5,
            update_actor_interval=2, target_smoothing_sigma=0.2, target_smoothing_clip=0.5,
            n_critics=2, **common,
        )
    else:
        deep = VectorEncoderFactory(hidden_units=[256, 256, 256])
        config = d3rlpy.algos.CQLConfig(
            actor_learning_rate=3e-5, critic_learning_rate=3e-4, temp_learning_rate=3e-5,
            alpha_learning_rate=0.0, conservative_weight=5.0, n_action_samples=10, n_critics=2,
            actor_encoder_factory=deep, critic_encoder_factory=deep, **common,
        )
    return config.create(device="cpu:0")


def timed_chunks(
    steps_of: dict[str, Callable[[], None]], steps: int
) -> tuple[dict[str, float], dict[str, float]]:
    """(wall seconds, thread CPU seconds) each side spends on `steps` steps, interleaved."""
    chunks = max(4, -(-steps // CHUNK_STEPS)) if steps >= 4 else 1
    per_chunk = [steps // chunks + (i < steps % chunks) for i in range(chunks)]
    wall = dict.fromkeys(steps_of, 0.0)
    cpu = dict.fromkeys(steps_of, 0.0)
    for count in per_chunk:
        for side, step in steps_of.items():
            started, started_cpu = time.perf_counter(), time.thread_time()
            for _ in range(count):
                step()
            cpu[side] += time.thread_time() - started_cpu
            wall[side] += time.perf_counter() - started
    return wall, cpu


def cross_check(
    name: str, transitions: Transitions, spec: Any, d3_dataset: Any, steps: int, batch_size: int,
    seed: int, bf16: bool = True,
) -> dict[str, Any]:
    """Our VARIANTS (without `bf16` when it is False) against d3rlpy (float32), interleaved;
    all of ours draw the same minibatches (one generator of the same seed each)."""
    config = make_config(name, overrides={"batch_size": batch_size, **LIKE_D3RLPY.get(name, {})})
    variants = {k: v for k, v in VARIANTS.items() if bf16 or k != "bf16"}
    ours = {variant: make_algorithm(name, spec, config, seed=seed, precision=precision,
                                    compile=compile_steps)
            for variant, (precision, compile_steps) in variants.items()}
    generators = {variant: torch.Generator().manual_seed(seed) for variant in variants}
    theirs = d3rlpy_algorithm(name, batch_size, spec)
    theirs.build_with_dataset(d3_dataset)

    def our_step(variant: str) -> Callable[[], None]:
        algo, generator = ours[variant], generators[variant]

        def step() -> None:
            algo.update(transitions.sample(batch_size, generator))

        return step

    steps_of = {variant: our_step(variant) for variant in variants}
    steps_of["d3rlpy"] = lambda: theirs.update(d3_dataset.sample_transition_batch(batch_size))
    started = time.perf_counter()
    steps_of["compiled"]()  # compiles the step graphs (TD3-BC's actor step on its 2nd update)
    steps_of["compiled"]()
    compile_seconds = time.perf_counter() - started
    for step in steps_of.values():  # warm-up (allocator, first-call costs), not timed
        step()
    # The matmuls are counted on the eager side (the compiled graphs do the same ones, but
    # torch's counter does not see inside them); the eager side then takes the two extra
    # updates the compiled one took, so that all of ours stay on the same minibatches.
    flops = {side: matmul_flops(steps_of[side]) for side in ("eager", "d3rlpy")}
    for _ in range(2 if bf16 else 0):
        steps_of["bf16"]()
    load_before = os.getloadavg()[0]
    seconds, cpu_seconds = timed_chunks(steps_of, steps)
    rows = torch.randperm(transitions.size, generator=torch.Generator().manual_seed(seed))
    rows = rows[:AGREEMENT_ROWS]
    obs, actions = transitions.observations_at(rows), transitions.actions[rows]
    load_after = os.getloadavg()[0]
    theirs_rate = steps / seconds["d3rlpy"]
    result: dict[str, Any] = {}
    for variant, algo in ours.items():
        suffix = KEY_SUFFIX[variant]
        with torch.no_grad():
            our_q = algo.critic(algo.normalizer(obs), actions).mean(0)  # type: ignore[attr-defined]
            our_actions = algo.act(obs)
        rate = steps / seconds[variant]
        result |= {
            f"steps_per_s{suffix}": round(rate, 2),
            f"ratio{suffix}": round(rate / theirs_rate, 3),
            f"cpu_ratio{suffix}": round(cpu_seconds["d3rlpy"] / cpu_seconds[variant], 3),
            f"mean_q_data{suffix}": round(float(our_q.mean()), 4),
            f"action_mse{suffix}": round(float((our_actions - actions).pow(2).mean()), 4),
        }
    their_q = theirs.predict_value(obs.numpy(), actions.numpy())
    their_actions = torch.as_tensor(theirs.predict(obs.numpy()))
    our_rate = steps / seconds["compiled"]
    return {
        **result,
        "compile_s": round(compile_seconds, 1),
        "gflop_per_update": round(flops["eager"] / 1e9, 4),
        "d3rlpy_gflop_per_update": round(flops["d3rlpy"] / 1e9, 4),
        "gflop_per_s": round(flops["eager"] * our_rate / 1e9, 1),
        "d3rlpy_gflop_per_s": round(flops["d3rlpy"] * theirs_rate / 1e9, 1),
        "d3rlpy_steps_per_s": round(theirs_rate, 2),
        "load_average": [round(load_before, 2), round(load_after, 2)],
        "d3rlpy_mean_q_data": round(float(np.mean(their_q)), 4),
        "d3rlpy_action_mse": round(float((their_actions - actions).pow(2).mean()), 4),
    }


def gemm_rate(rows: int, width: int = 256, calls: int = 200, rounds: int = 5) -> float:
    """GFLOP/s of the dominant matmul shape, (rows, width) @ (width, width) + bias, on this
    thread: the best of `rounds` runs of `calls` (the ceiling any implementation's matmuls meet
    here, whatever its overhead)."""
    generator = torch.Generator().manual_seed(0)
    x, w, b = (torch.randn(shape, generator=generator)
               for shape in ((rows, width), (width, width), (width,)))
    for _ in range(10):
        torch.addmm(b, x, w)
    best = math.inf
    for _ in range(rounds):
        started = time.perf_counter()
        for _ in range(calls):
            torch.addmm(b, x, w)
        best = min(best, time.perf_counter() - started)
    return 2.0 * rows * width * width * calls / best / 1e9


QGPO_STAGED = {"behavior_updates": 0, "critic_start": 0}
"""The `qgpo_staged` row: QGPO's critic stage with a frozen behaviour model and every row's
support drawn beforehand (`prefill_support`), the schedule of the paper preset. Default QGPO
trains its behaviour model throughout and so re-samples support for every minibatch."""


def speed(
    name: str, transitions: Transitions, spec: Any, batch_size: int, steps: int,
    overrides: dict[str, Any] | None = None, prefill_support: bool = False,
    precision: str = "float32", compile_steps: bool = False,
    device: torch.device = CPU,
) -> float:
    """Updates per second on `device` after two warm-up updates (which compile, with
    `compile_steps`); `prefill_support` first draws QGPO's support for every row (its cached
    critic stage). A GPU is synchronised before the clock is read."""
    algo = make_algorithm(name, spec, make_config(
        name, overrides={"batch_size": batch_size, **(overrides or {})}), precision=precision,
        compile=compile_steps)
    algo.to(device)
    transitions = transitions.placed(device)
    if prefill_support:
        algo.prefill_support(transitions)  # type: ignore[attr-defined]
    generator = torch.Generator().manual_seed(0)
    for _ in range(2):
        algo.update(transitions.sample(batch_size, generator))
    _synchronise(device)
    started = time.perf_counter()
    for _ in range(steps):
        algo.update(transitions.sample(batch_size, generator))
    _synchronise(device)
    return steps / (time.perf_counter() - started)


def _synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_train_bench(
    data: Path | None,
    steps: int,
    batch_sizes: tuple[int, ...],
    speed_steps: int,
    seed: int = 0,
    bf16: bool | None = None,
) -> dict[str, Any]:
    """Lines for people and the figures for --json (see the module docstring). `bf16`: time
    bf16 mixed precision too; None: where the CPU has AMX (`cpu_has_amx`), since elsewhere it
    runs at about a tenth of float32's rate and would take most of the bench's time."""
    if bf16 is None:
        bf16 = cpu_has_amx()

    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    with dataset_path(data) as path:
        dataset = load_dataset(path)
        transitions, spec = training_data(dataset, REWARD_SCALE)
        d3_dataset = to_d3rlpy(dataset, split="train")
    lines = [
        f"dataset {data or 'collected in-process (12 episodes)'}: {transitions.size:,} training "
        f"transitions; rewards x{REWARD_SCALE}; 1 thread; load average before {load:.2f}",
    ]
    if not bf16:
        lines.append("bf16 mixed precision not timed (the default where the CPU has no AMX "
                     "bf16: there it runs at about a tenth of float32's rate; --bf16 times it)")
    cross: dict[str, Any] = {}
    ceiling = round(gemm_rate(batch_sizes[0]), 1)
    lines.append(f"matmul ceiling: ({batch_sizes[0]}, 256) @ (256, 256) runs at {ceiling:.0f} "
                 "GFLOP/s on this thread (best of 5)")
    for name in CROSS_CHECKED:
        cross[name] = result = cross_check(
            name, transitions, spec, d3_dataset, steps, batch_sizes[0], seed, bf16
        )
        # The ratio ours would reach if every matmul FLOP it does ran at the ceiling and
        # nothing else took any time (a bound for the 256-row shapes; CQL's 2,048-row chunks
        # may run faster than this shape does).
        result["ceiling_ratio"] = round(
            ceiling / result["d3rlpy_gflop_per_s"]
            * result["d3rlpy_gflop_per_update"] / result["gflop_per_update"], 2)
        mixed = (f", {result['steps_per_s_bf16']:7.1f} bf16 mixed" if bf16 else "",
                 f", bf16 x{result['ratio_bf16']:.2f}" if bf16 else "",
                 f", bf16 {result['mean_q_data_bf16']:.3f}" if bf16 else "",
                 f", {result['action_mse_bf16']:.4f}" if bf16 else "")
        lines.append(
            f"{name:7s} batch {batch_sizes[0]}: ours {result['steps_per_s']:7.1f} steps/s "
            f"compiled ({result['steps_per_s_eager']:7.1f} eager{mixed[0]}), d3rlpy "
            f"{result['d3rlpy_steps_per_s']:7.1f} -> x{result['ratio']:.2f} (eager "
            f"x{result['ratio_eager']:.2f}{mixed[1]}; CPU time "
            f"x{result['cpu_ratio']:.2f}; compile {result['compile_s']:.0f} s; load "
            f"{result['load_average'][0]:.1f} -> {result['load_average'][1]:.1f})"
        )
        lines.append(
            f"{'':7s} after {steps} steps mean Q(s,a) {result['mean_q_data']:.3f} (eager "
            f"{result['mean_q_data_eager']:.3f}{mixed[2]}) vs "
            f"{result['d3rlpy_mean_q_data']:.3f}, action MSE {result['action_mse']:.4f} "
            f"({result['action_mse_eager']:.4f}{mixed[3]}) vs "
            f"{result['d3rlpy_action_mse']:.4f}"
        )
        lines.append(
            f"{'':7s} matmul GFLOP per update {result['gflop_per_update']:.3f} vs "
            f"{result['d3rlpy_gflop_per_update']:.3f}, GFLOP/s {result['gflop_per_s']:.0f} vs "
            f"{result['d3rlpy_gflop_per_s']:.0f}; x{result['ceiling_ratio']:.2f} if all of ours "
            "ran at the ceiling"
        )
    table: dict[str, Any] = {}
    table_bf16: dict[str, Any] = {}
    table_compiled: dict[str, Any] = {}
    for name in ALGORITHM_NAMES if speed_steps > 0 else ():
        try:
            importlib.import_module(f"didrive.algorithms.{name}")
        except ImportError as error:
            table[name] = {"skipped": f"not importable: {error}"}
            lines.append(f"{name:13s} skipped (not importable: {error})")
            continue
        rates = {
            str(size): round(speed(name, transitions, spec, size, speed_steps), 2)
            for size in batch_sizes
        }
        table[name] = rates
        if bf16:
            table_bf16[name] = {
                str(size): round(speed(name, transitions, spec, size, speed_steps,
                                       precision="bfloat16"), 2)
                for size in batch_sizes
            }
        lines.append(f"{name:13s} " + ", ".join(
            f"batch {k}: {v:7.2f} steps/s"
            + (f" (bf16 {table_bf16[name][k]:7.2f})" if bf16 else "") for k, v in rates.items()))
        if algorithm_module(name).ALGORITHM.compilable:
            table_compiled[name] = fused = {
                str(size): round(speed(name, transitions, spec, size, speed_steps,
                                       compile_steps=True), 2)
                for size in batch_sizes
            }
            lines.append(f"{name + ' compiled':13s} " + ", ".join(
                f"batch {k}: {v:7.2f} steps/s" for k, v in fused.items()))
        if name == "qgpo":
            staged = {
                str(size): round(speed(name, transitions, spec, size, speed_steps,
                                       QGPO_STAGED, prefill_support=True), 2)
                for size in batch_sizes
            }
            table["qgpo_staged"] = staged
            lines.append("qgpo_staged   " + ", ".join(
                f"batch {k}: {v:7.2f} steps/s" for k, v in staged.items())
                + " (behaviour frozen, support cached)")
    return {
        "lines": lines,
        "transitions": transitions.size,
        "steps": steps,
        "batch_size": batch_sizes[0],
        "reward_scale": REWARD_SCALE,
        "load_average_before": round(load, 2),
        "cross_check": cross,
        "ratio_vs_d3rlpy": {name: cross[name]["ratio"] for name in CROSS_CHECKED},
        "ratio_vs_d3rlpy_eager": {name: cross[name]["ratio_eager"] for name in CROSS_CHECKED},
        "cpu_ratio_vs_d3rlpy": {name: cross[name]["cpu_ratio"] for name in CROSS_CHECKED},
        "matmul_ceiling_gflop_per_s": ceiling,
        "ceiling_ratio_vs_d3rlpy": {name: cross[name]["ceiling_ratio"] for name in CROSS_CHECKED},
        "ratio_vs_d3rlpy_bf16": ({name: cross[name]["ratio_bf16"] for name in CROSS_CHECKED}
                                 if bf16 else {}),
        "bf16": bf16,
        "steps_per_s": table,
        "steps_per_s_bf16": table_bf16,
        "steps_per_s_compiled": table_compiled,
    }


# -- data-parallel training (TrainConfig.data_parallel) -----------------------------------------

DATA_PARALLEL_SIDES: tuple[tuple[int, int], ...] = ((1, 1), (1, 2), (2, 1))
"""(workers, threads each) of `data_parallel_bench`: one process on one and on two threads,
two data-parallel workers of one thread each."""


class TimedReducer(GroupReducer):
    """A `GroupReducer` that adds the wall time of its collectives (the all-reduces, waiting
    for the other worker included) to `seconds`."""

    def __init__(self, rank: int, world: int) -> None:
        super().__init__(rank, world)
        self.seconds = 0.0

    def _average(self, value: torch.Tensor) -> torch.Tensor:
        started = time.perf_counter()
        try:
            return super()._average(value)
        finally:
            self.seconds += time.perf_counter() - started

    def all_reduce_grads(self, params: Sequence[torch.Tensor]) -> None:
        started = time.perf_counter()
        try:
            super().all_reduce_grads(params)
        finally:
            self.seconds += time.perf_counter() - started


def _timed_updates(payload: dict[str, Any]) -> None:
    """One side's worker: DiDrive from the seed, straight into stage 2, `warmup` updates, then
    `steps` timed; rank 0 writes {updates_per_s, all_reduce_share} to payload["out"]."""
    import json

    rank, world = 0, 1
    if payload["workers"] > 1:
        import ray.train

        context = ray.train.get_context()
        rank, world = context.get_world_rank(), context.get_world_size()
    torch.set_num_threads(payload["threads"])
    dataset = load_dataset(Path(payload["data"]), 0.1, 0, next_observations=False)
    transitions, spec = training_data(dataset, REWARD_SCALE)
    config = make_config("didrive", {"batch_size": payload["batch_size"], "pretrain_steps": 0})
    agent = make_algorithm("didrive", spec, config, seed=0)
    timed = TimedReducer(rank, world) if world > 1 else None
    if timed is not None:
        agent.set_reducer(timed)  # type: ignore[attr-defined]
    generator = torch.Generator().manual_seed(1)
    for _ in range(payload["warmup"]):
        agent.update(transitions.sample(payload["batch_size"], generator))
    if timed is not None:
        timed.seconds = 0.0
    started = time.perf_counter()
    for _ in range(payload["steps"]):
        agent.update(transitions.sample(payload["batch_size"], generator))
    seconds = time.perf_counter() - started
    if rank == 0:
        reduced = timed.seconds if timed is not None else 0.0
        Path(payload["out"]).write_text(json.dumps(
            {"updates_per_s": payload["steps"] / seconds, "all_reduce_share": reduced / seconds}))


def data_parallel_bench(data: Path | None, batch_size: int = 1024, steps: int = 10,
                        warmup: int = 2,
                        sides: Sequence[tuple[int, int]] = DATA_PARALLEL_SIDES,
                        ) -> list[dict[str, Any]]:
    """Updates/s of DiDrive stage 2 (default networks) at `batch_size` for each of `sides`
    ((workers, threads each)), in this one process (one worker) or on Ray Train workers (a
    local Ray is started only for those), with the share of each update's wall time spent in
    all-reduces; the 1-minute load average before and after each side. Figures in
    docs/notes/data-parallel.md."""
    import json

    from didrive.platform.distributed import run_workers
    from didrive.platform.raycluster import init_ray

    if steps < 1 or warmup < 0 or batch_size < 1:
        raise ValueError(f"--steps, --warmup, --batch-size: need steps >= 1, warmup >= 0 and "
                         f"a batch >= 1, got {steps}, {warmup}, {batch_size}")
    uneven = [w for w, _ in sides if w > 1 and batch_size % w]
    if uneven:
        raise ValueError(f"--batch-size {batch_size} does not divide into {uneven[0]} workers")
    rows = []
    with dataset_path(data) as path, tempfile.TemporaryDirectory() as tmp:
        if any(workers > 1 for workers, _ in sides):
            init_ray(None, os.cpu_count() or 1)
        for workers, threads in sides:
            out = Path(tmp) / f"{workers}x{threads}.json"
            payload = {"data": str(path), "batch_size": batch_size, "steps": steps,
                       "warmup": warmup, "workers": workers, "threads": threads,
                       "out": str(out)}
            load_before = os.getloadavg()[0]
            if workers == 1:
                previous = torch.get_num_threads()
                try:
                    _timed_updates(payload)
                finally:
                    torch.set_num_threads(previous)
            else:
                run_workers(_timed_updates, payload, workers, threads, Path(tmp) / "ray")
            rows.append({"workers": workers, "threads": threads, **json.loads(out.read_text()),
                         "load_before": load_before, "load_after": os.getloadavg()[0]})
    return rows


def data_parallel_report(rows: Sequence[dict[str, Any]], batch_size: int, steps: int
                         ) -> dict[str, Any]:
    """`didrive bench data-parallel`'s report: each side's rate and its ratio to the first
    side's (one worker on one thread), measured side by side in one run."""
    base = rows[0]["updates_per_s"]
    sides = [{**row, "ratio": row["updates_per_s"] / base} for row in rows]
    lines = [f"bench data-parallel: DiDrive stage 2, batch {batch_size}, {steps} timed updates "
             f"per side; {machine()}"]
    for side in sides:
        reduce_share = (f"{100 * side['all_reduce_share']:.0f} % in all-reduces"
                        if side["workers"] > 1 else "no all-reduce")
        lines.append(f"  {side['workers']} worker(s) x {side['threads']} thread(s): "
                     f"{side['updates_per_s']:.2f} updates/s ({side['ratio']:.2f}x), "
                     f"{reduce_share}; load {side['load_before']:.1f} -> "
                     f"{side['load_after']:.1f}")
    return {"lines": lines, "batch_size": batch_size, "steps": steps, "sides": sides}
