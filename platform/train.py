"""The training loop: one plain function for all seven algorithms (the Tune trainable wraps it).

`train(TrainConfig, algorithm_config)` loads a dataset into RAM, builds the algorithm on the
training split's normalisation statistics, runs `update(batch)` for the requested number of
gradient steps and writes, under `out/`:

- `config.yaml`: the resolved training and algorithm configs, the seed, git revision, dataset
  fingerprint and package versions;
- `metrics.jsonl`: one JSON line per `log_every` updates (the window's mean of every scalar the
  algorithm returns, over the updates that returned it, plus `step` and `updates_per_s`, and
  every `eval_loss_every` updates the same losses on validation transitions as
  `heldout/<name>`);
- `checkpoints/step_<N>.pt` every `checkpoint_every` updates and `checkpoint.pt` at the end.

A NaN/inf loss stops training with `NonFiniteLossError`; the checkpoints already written (the
last good state) are kept, nothing newer is written.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch
import yaml
from tqdm import tqdm

from didrive.algorithms.base import (
    Algorithm,
    Batch,
    NonFiniteLossError,
    Spec,
    check_optimizer,
    check_precision,
)
from didrive.algorithms.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from didrive.algorithms.config import flatten, to_dict
from didrive.algorithms.devices import check_device_name, resolve_device
from didrive.algorithms.reducer import Reducer
from didrive.algorithms.registry import (
    ALGORITHM_NAMES,
    COMPILABLE,
    algorithm_module,
    make_algorithm,
)
from didrive.algorithms.replay import Transitions
from didrive.data.atomic import write_text_atomic
from didrive.data.layout import layout_table
from didrive.data.loader import OfflineDataset, Split, load_dataset
from didrive.data.schema import EPISODE_START
from didrive.platform.provenance import dataset_fingerprint, git_revision, package_versions
from didrive.platform.runfolder import RunFolderError, check_existing, check_same_plan, claim

# Lazy (docs/notes/architecture-imports.md): the evaluation and world modules of periodic
# evaluation (+1.3 to 2.7 s: highway-env, Ray), which a run with eval_every 0 does not load.

CHECKPOINT_NAME = "checkpoint.pt"
METRICS_NAME = "metrics.jsonl"
RESUME_FREE = ("progress", "existing", "out", "data", "keep_checkpoints", "keep_steps", "device",
               "eval_loss_every", "eval_loss_samples")
"""TrainConfig fields a resume may change: they change nothing that is computed (the data
itself is compared by its fingerprint; another device changes floating-point rounding only;
held-out losses are measured beside training and change no weight)."""


RunDirError = RunFolderError
"""A run directory that this training may not start in or resume from (runfolder.py)."""
CONFIG_NAME = "config.yaml"

Hook = Callable[[int, Algorithm, dict[str, float]], dict[str, float] | None]
"""Called after every `log_every` updates with (step, algorithm, window metrics); may return
extra metrics (periodic evaluation, issue 6) that are logged in the same line."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run (the algorithm's own hyperparameters live in its `Config`)."""

    algo: str
    """One of didrive.algorithms.registry.ALGORITHM_NAMES."""
    data: str
    """Dataset directory (with manifest.json) or one shard file."""
    out: str
    """Run directory for config.yaml, metrics.jsonl and checkpoints."""
    steps: int = 100_000
    """Gradient updates in total (DiDrive: stage 1 and stage 2 together)."""
    seed: int = 0
    reward_scale: float | str = 0.05
    """Rewards are multiplied by this before training: a clean step earns ≤ 0.25, a crash −5,
    which keeps Q ≈ r / (1 − γ) ≈ 20 in the range the networks' defaults suit. Or
    "return_range": CORL's IQL preprocessing, resolved from the training episodes
    (`resolve_reward_scale`), for settings that a reference wrote in Q units."""
    validation_fraction: float = 0.1
    """Episodes held out (by the loader's stratified episode split) from training."""
    log_every: int = 100
    checkpoint_every: int = 10_000
    keep_checkpoints: int = 0
    """Step checkpoints kept on disk, the newest ones (0: every one). A resume needs only the
    newest; jobs that checkpoint often keep 2 (a kill while writing leaves the one before)."""
    keep_steps: tuple[int, ...] = ()
    """Updates at which a step checkpoint is also written and kept whatever `checkpoint_every`
    and `keep_checkpoints` say: a run evaluated at an intermediate point as well as at its end
    (the study's baseline at equal CPU seconds, `pipeline.Method.checkpoint_step`)."""
    threads: int = 1
    """torch intra-op threads, and the CPUs the run holds (the pipeline's and a sweep's Ray
    requests follow it). Large batches gain from two (DiDrive's stage 2 at batch 1024:
    docs/notes/data-parallel.md); `didrive bench throughput` measures 1 and 2 for a plan. With
    data_parallel > 1: each worker's threads."""
    data_parallel: int = 1
    """Workers one run trains on (Ray Train, `didrive.platform.distributed`): each computes
    the gradient of its equal slice of every minibatch, averaged before each optimiser step,
    so N workers train as one process on the whole batch up to float rounding. The same run
    directory, metrics.jsonl, MLflow run and checkpoints as one process; CPUs, eager steps."""
    precision: str = "float32"
    """"float32", or "bfloat16" mixed precision (`AgentBase.autocast`: matmuls in bf16, weights,
    optimiser state and losses float32). On a CPU with bf16 matrix units (AMX) it trains
    faster (`didrive bench train`, `bench policy`; figures in docs/notes), at the cost of bf16
    rounding in every forward pass; without them it can be slower."""
    compile: bool = False
    """Run each training step as one torch.compile graph (`AgentBase.set_compile`; every
    algorithm in `registry.COMPILABLE`): the same losses, gradients and Adam update, faster
    per update (figures in docs/notes), after up to a minute or two of compiling at the first
    update of each stage. Needs a C++ compiler."""
    optimizer: str = "adam"
    """The optimiser of every network (`algorithms.base.OPTIMIZERS`): "adam", what each
    algorithm's reference uses, or "adamw" (decoupled weight decay); compiled steps run both."""
    weight_decay: float = 0.0
    """The optimisers' weight decay: L2 added to the gradient under "adam", decoupled under
    "adamw" (torch.optim's meanings)."""
    device: str = "auto"
    """auto (the first CUDA device where there is one, else the CPU), cpu, cuda or cuda:N: the
    networks, optimiser state and minibatches live there (the dataset too where it fits,
    `Transitions.placed`). Checked against the machine when training starts."""
    progress: bool = True
    eval_every: int = 0
    """Closed-loop evaluation every N updates (0: never); a multiple of log_every. Its
    `eval/*` metrics go into the same metrics line: the learning curves of the paper's figures."""
    eval_episodes: int = 2
    eval_map: str = "town03"
    eval_vehicles: int = 40
    eval_suite: str | None = None
    """A scenario suite (world/scenarios.py SUITES, e.g. "safety-v2") scored at every periodic
    evaluation besides the random episodes: `eval_suite_instances` instances of each of its
    cells, logged as `suite/*` (the pass rate with its binomial standard error), the metric
    sweeps rank on (random episodes barely rank: docs/notes/evaluation-power.md)."""
    eval_suite_instances: int = 5
    eval_max_steps: int = 1000
    eval_seed: int = 0
    eval_loss_every: int = 100
    """Held-out losses every N updates (0: never): the losses and diagnostics the algorithm
    trains (`Algorithm.heldout_losses`), on validation transitions it never trains on, as
    `heldout/<name>` in the metrics line (and so in MLflow) at or after each multiple of N, and
    in the last line. Without gradients or steps, with a generator of their own: training is
    the same bit for bit with them on or off."""
    eval_loss_samples: int = 1024
    """Validation transitions the held-out losses are computed on, drawn once (the same ones,
    and the same noise, at every evaluation), in minibatches of the algorithm's batch size
    (rounded up to whole minibatches)."""
    existing: str = "refuse"
    """When `out` already holds a run: "refuse" (one line, nothing touched), "resume" (continue
    from its latest step checkpoint exactly as if never stopped) or "overwrite" (its files
    deleted first, so none of them is taken for this run's)."""

    def __post_init__(self) -> None:
        if self.keep_checkpoints < 0:
            raise ValueError(f"keep_checkpoints: must be >= 0, got {self.keep_checkpoints}")
        check_existing(self.existing)
        if self.algo not in ALGORITHM_NAMES:
            names = ", ".join(ALGORITHM_NAMES)
            raise ValueError(f"--algo: unknown algorithm {self.algo!r}; choose one of {names}")
        for name in ("steps", "log_every", "checkpoint_every", "threads", "eval_loss_samples",
                     "data_parallel"):
            value = getattr(self, name)
            if value < 1:
                raise ValueError(f"{name.replace('_', '-')}: must be >= 1, got {value}")
        if any(not 0 < step < self.steps for step in self.keep_steps):
            raise ValueError(f"keep-steps: every step must be between 0 and steps ({self.steps}), "
                             f"exclusive; got {list(self.keep_steps)}")
        check_precision(self.precision)
        check_optimizer(self.optimizer, self.weight_decay)
        check_device_name(self.device)
        if self.compile and not algorithm_module(self.algo).ALGORITHM.compilable:
            raise ValueError(f"compile: {self.algo}'s update has no compiled form (these have "
                             f"one: {', '.join(COMPILABLE)}); train it without --compile")
        check_reward_scale(self.reward_scale)
        if self.eval_loss_every < 0:
            raise ValueError(f"eval-loss-every: must be >= 0 (0: no held-out losses), got "
                             f"{self.eval_loss_every}")
        if self.eval_suite_instances < 1:
            raise ValueError(f"eval-suite-instances: must be >= 1, got "
                             f"{self.eval_suite_instances}")
        if self.eval_every < 0 or self.eval_every % self.log_every:
            raise ValueError(
                f"eval-every: must be 0 or a multiple of log-every ({self.log_every}), "
                f"got {self.eval_every}"
            )


@dataclass
class TrainResult:
    out: Path
    steps: int
    checkpoint: Path | None
    final_metrics: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    error: str | None = None
    """The NonFiniteLossError message when training stopped early."""
    run_id: str | None = None
    """The MLflow run, when tracked."""


RETURN_RANGE = "return_range"
"""The named reward scale: horizon / (max − min episode return) of the training episodes."""


def check_reward_scale(setting: float | str) -> None:
    if isinstance(setting, str):
        if setting != RETURN_RANGE:
            raise ValueError(f"reward_scale: a number > 0 or {RETURN_RANGE!r}, got {setting!r}")
    elif not setting > 0:
        raise ValueError(f"reward_scale: must be > 0, got {setting}")


def resolve_reward_scale(setting: float | str, dataset: OfflineDataset) -> float:
    """The factor rewards are multiplied by. "return_range" is horizon / (max − min episode
    return) over the training episodes, horizon the longest of them: CORL's IQL (and
    Diffusion-DICE's loader) multiply MuJoCo rewards by 1000 / return range, which puts a
    typical step near 1, the scale that IQL's β = 3 was chosen at."""
    check_reward_scale(setting)
    if not isinstance(setting, str):
        return float(setting)
    in_train = dataset.episodes_in("train")
    returns = dataset.episodes["episode_return"][in_train]
    spread = float(returns.max() - returns.min()) if len(returns) else 0.0
    if not spread > 0:
        raise ValueError(f"reward_scale {RETURN_RANGE!r}: the training episodes of "
                         f"{dataset.source} have no return range (all returns equal)")
    return float(dataset.episodes["length"][in_train].max()) / spread


def next_state_rows(dataset: OfflineDataset, rows: np.ndarray) -> np.ndarray:
    """`Transitions.next_rows` of the given dataset rows: the next row within an episode, or
    -1 - the episode's index (its final observation) at its last step."""
    rows = np.asarray(rows, dtype=np.int64)
    last = (dataset.terminals[rows] > 0) | (dataset.timeouts[rows] > 0)
    episode = np.searchsorted(dataset.episodes[EPISODE_START], rows, side="right") - 1
    return np.where(last, -1 - episode, rows + 1)


def split_transitions(dataset: OfflineDataset, split: Split, reward_scale: float) -> Transitions:
    """Transitions of one split (non-empty), its episode starts as initial states, rewards
    times `reward_scale`."""
    rows = dataset.rows(split)
    starts = dataset.episodes[EPISODE_START][dataset.episodes_in(split)]
    return Transitions.from_state_table(
        dataset.observations,  # in place: the only copy of the observations in the process
        dataset.final_observations,
        rows,
        next_state_rows(dataset, rows),
        dataset.actions[rows],
        dataset.rewards[rows],
        dataset.terminals[rows].astype(np.float32),
        initial_rows=starts,
        reward_scale=reward_scale,
    )


def training_data(dataset: OfflineDataset, reward_scale: float) -> tuple[Transitions, Spec]:
    """Transitions of the training split and the Spec with its normalisation statistics."""
    if len(dataset.rows("train")) == 0:
        raise ValueError(f"{dataset.source}: the training split is empty")
    transitions = split_transitions(dataset, "train", reward_scale)
    norm = dataset.normalization
    spec = Spec(
        obs_dim=dataset.observations.shape[1],
        act_dim=dataset.actions.shape[1],
        obs_mean=tuple(float(x) for x in norm.obs_mean),
        obs_std=tuple(float(x) for x in norm.obs_std),
        layout={name: (start, stop) for name, (start, stop) in layout_table().items()},
    )
    return transitions, spec


def run_facts(config: TrainConfig, algorithm_config: Any) -> dict[str, Any]:
    """Everything config.yaml and the checkpoints record about a run."""
    return {
        "train": {**config.__dict__},
        "algorithm": to_dict(algorithm_config),
        "git_revision": git_revision(),
        "dataset_fingerprint": dataset_fingerprint(Path(config.data)),
        "package_versions": package_versions(),
    }


def train(
    config: TrainConfig,
    algorithm_config: Any,
    *,
    hooks: Sequence[Hook] = (),
    dataset: OfflineDataset | None = None,
    on_start: Callable[[int], None] | None = None,
    reducer: Reducer | None = None,
) -> TrainResult:
    """Train one algorithm in this process; raises NonFiniteLossError (after keeping the
    checkpoints so far). `on_start(step)` is told the update it continues after (0: a fresh
    run) before the first.

    A run with `config.data_parallel` > 1 is started by `launch.train_tracked` (or
    `distributed.train_data_parallel`), whose Ray Train workers call this with their group's
    `reducer`: rank 0 writes the run's files and runs the hooks, the others write nothing."""
    if reducer is None and config.data_parallel > 1:
        raise ValueError(f"data-parallel: {config.data_parallel} workers train through "
                         "launch.train_tracked (Ray Train); train() runs one process or one "
                         "worker of the group")
    lead = reducer is None or reducer.rank == 0
    torch.set_num_threads(config.threads)
    out = Path(config.out)
    device = resolve_device(config.device)
    if lead:
        check_run_dir(config)  # before the dataset is loaded: a refusal costs nothing
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    if dataset is None:
        dataset = load_dataset(
            Path(config.data), config.validation_fraction, config.seed, next_observations=False
        )
    reward_scale = resolve_reward_scale(config.reward_scale, dataset)
    transitions, spec = training_data(dataset, reward_scale)
    algorithm = make_algorithm(config.algo, spec, algorithm_config, seed=config.seed,
                               precision=config.precision, compile=config.compile,
                               optimizer=config.optimizer, weight_decay=config.weight_decay)
    if reducer is not None:
        algorithm.set_reducer(reducer)  # type: ignore[attr-defined]
    facts = run_facts(config, algorithm_config)
    facts["reward_scale_applied"] = reward_scale
    batch_size = int(algorithm_config.batch_size)
    sampler = torch.Generator().manual_seed(config.seed + 1)
    start = prepare_run_dir(config, facts, algorithm, sampler, lead)  # loads on the CPU
    algorithm.to(device)
    transitions = transitions.placed(device)
    if on_start is not None:
        on_start(start)
    if start == config.steps:  # a resume of a finished run: nothing left to do
        return TrainResult(out=out, steps=start, checkpoint=out / CHECKPOINT_NAME)
    if lead:
        write_text_atomic(out / CONFIG_NAME, yaml.safe_dump(facts, sort_keys=False))
    else:
        hooks = []  # rank 0 runs them (the metrics they log are the group's)
    result = TrainResult(out=out, steps=start, checkpoint=None)
    started = time.perf_counter()
    window: dict[str, float] = {}
    reported: dict[str, int] = {}  # updates in the window that returned each metric
    window_start = started
    progress = _progress(config, start)
    if config.eval_every and lead:  # first, so that later hooks (MLflow, Tune) see eval/*
        hooks = [periodic_evaluation(config), *hooks]
    if hasattr(algorithm, "training_diagnostics") and lead:
        hooks = [probe_diagnostics(transitions, config.seed), *hooks]
    if config.eval_loss_every and lead:
        hooks = [*heldout_hooks(config, dataset, reward_scale, batch_size, device), *hooks]
    with open(out / METRICS_NAME if lead else os.devnull, "a" if start else "w") as metrics_file:
        try:
            for step in range(start + 1, config.steps + 1):
                metrics = algorithm.update(transitions.sample(batch_size, sampler))
                for name, value in metrics.items():
                    window[name] = window.get(name, 0.0) + value
                    reported[name] = reported.get(name, 0) + 1
                if step % config.log_every == 0 or step == config.steps:
                    count = step - max(start, (step - 1) // config.log_every * config.log_every)
                    now = time.perf_counter()
                    # each over the updates that reported it (TD3-BC's delayed actor_loss: every
                    # other one; a stage's losses: its updates in a window across the change)
                    line = {name: total / reported[name] for name, total in window.items()}
                    line["updates_per_s"] = count / max(now - window_start, 1e-9)
                    for hook in hooks:
                        line.update(hook(step, algorithm, line) or {})
                    metrics_file.write(json.dumps({"step": step, **_finite(line)}) + "\n")
                    metrics_file.flush()
                    result.final_metrics = line
                    window, reported = {}, {}
                    window_start = time.perf_counter()  # evaluation time excluded
                due = step % config.checkpoint_every == 0 or step in config.keep_steps
                if due and step != config.steps and lead:
                    require_finite_weights(algorithm, step)
                    save_checkpoint(out / "checkpoints" / f"step_{step}.pt", algorithm, step,
                                    facts, trainer=trainer_state(algorithm, sampler))
                    prune_checkpoints(out, config.keep_checkpoints, config.keep_steps)
                result.steps = step
                if progress is not None:
                    progress.update(1)
        except NonFiniteLossError as error:
            result.error = str(error)
            metrics_file.write(json.dumps({"step": result.steps + 1, "error": str(error)}) + "\n")
            raise
        finally:
            if progress is not None:
                progress.close()
            result.seconds = time.perf_counter() - started
    require_finite_weights(algorithm, result.steps)
    if lead:
        result.checkpoint = save_checkpoint(out / CHECKPOINT_NAME, algorithm, result.steps, facts)
    return result


EVAL_METRICS: dict[str, str] = {
    "eval/return": "return",
    "eval/success_rate": "success",
    "eval/distance": "distance",
    "eval/collision_rate": "collision",
    "eval/offroad_rate": "offroad",
    "eval/lateral_deviation": "mean_lateral_deviation",
}
"""Metric name in metrics.jsonl (and MLflow) -> column of the evaluation rows (episode mean);
`eval/success_rate_se` beside them is its binomial standard error."""
SUITE_METRICS: dict[str, str] = {
    "suite/pass_rate": "success",
    "suite/cleared_rate": "cleared",
    "suite/collision_rate": "collision",
    "suite/offroad_rate": "offroad",
    "suite/return": "return",
}
"""The same for the scenario suite's instances (`TrainConfig.eval_suite`): `suite/pass_rate`
is the share of instances passed, `suite/pass_rate_se` its binomial standard error, and
`suite/time_to_failure` the mean seconds to the failure of the instances that failed."""


PROBE_STATES = 64
"""Dataset states on which `training_diagnostics` are computed at every log step."""


def probe_diagnostics(transitions: Transitions, seed: int) -> Hook:
    """A hook logging the algorithm's `training_diagnostics` (DiDrive: whether 3DICE steers)
    on two fixed sets of PROBE_STATES training states, so the logged values form curves:
    states drawn once from a generator of its own (the minibatch sampler's stream is
    unchanged), and, as `risky/<name>`, the states of the lowest-reward rows (penalty events
    and the steps before them), where the paper expects guidance to act."""
    typical = transitions.sample(PROBE_STATES, torch.Generator().manual_seed(seed + 2))
    lowest = torch.argsort(transitions.rewards, stable=True)[:PROBE_STATES]
    risky = transitions.observations_at(lowest)

    def hook(step: int, algorithm: Algorithm, line: dict[str, float]) -> dict[str, float] | None:
        del step, line
        diagnose = algorithm.training_diagnostics  # type: ignore[attr-defined]
        out = dict(diagnose(typical.observations))
        out.update({f"risky/{name}": value for name, value in diagnose(risky).items()})
        return out

    return hook


HELDOUT_PREFIX = "heldout/"


def heldout_batches(
    validation: Transitions, samples: int, batch_size: int, seed: int
) -> list[Batch]:
    """The validation minibatches of the held-out losses: ceil(samples / batch_size) of
    `batch_size` transitions, drawn once from a generator of their own (the training
    sampler's stream is unchanged)."""
    generator = torch.Generator().manual_seed(seed + 3)
    return [validation.sample(batch_size, generator) for _ in range(-(-samples // batch_size))]


def heldout_due(step: int, config: TrainConfig) -> bool:
    """Whether the metrics line of `step` carries held-out losses: a multiple of
    `eval_loss_every` falls among the updates since the log step before it, or it is the last
    line. A function of the step alone, so a resumed run evaluates where an uninterrupted one
    does."""
    every = config.eval_loss_every
    previous = (step - 1) // config.log_every * config.log_every
    return bool(every) and (step // every > previous // every or step == config.steps)


def heldout_hooks(
    config: TrainConfig, dataset: OfflineDataset, reward_scale: float, batch_size: int,
    device: torch.device,
) -> list[Hook]:
    """The hook logging `heldout/<name>`: the mean over `heldout_batches` of the algorithm's
    `heldout_losses`, their noise from a generator seeded afresh at every evaluation (the
    same draws each time, so a curve moves with the weights only). No hook, and one warning,
    where the dataset has no validation episodes (`validation_fraction`)."""
    if len(dataset.rows("validation")) == 0:
        warnings.warn(
            f"eval-loss-every: no held-out losses: {dataset.source} has no validation episodes "
            f"at validation_fraction={config.validation_fraction} (too few episodes per "
            "behaviour policy); raise it, or pass --eval-loss-every 0", stacklevel=2)
        return []
    validation = split_transitions(dataset, "validation", reward_scale)
    batches = [batch.to(device) for batch in heldout_batches(
        validation, config.eval_loss_samples, batch_size, config.seed)]

    def hook(step: int, algorithm: Algorithm, line: dict[str, float]) -> dict[str, float] | None:
        del line
        if not heldout_due(step, config):
            return None
        generator = torch.Generator().manual_seed(config.seed + 4)
        totals: dict[str, float] = {}
        for batch in batches:
            for name, value in algorithm.heldout_losses(batch, generator).items():
                totals[name] = totals.get(name, 0.0) + value
        return {HELDOUT_PREFIX + name: total / len(batches) for name, total in totals.items()}

    return [hook]


PERIODIC_EVAL_LOCKSTEP = 4
"""Episodes a periodic evaluation decides for at once (in-process, one batched policy call)."""


def periodic_evaluation(config: TrainConfig) -> Hook:
    """A hook running `eval_episodes` closed-loop episodes in-process every `eval_every` steps,
    and the `eval_suite`'s instances where one is set.

    The same seeds and instances at every evaluation (paired over training time), so a curve's
    changes come from the policy, not from the episodes drawn.
    """
    from didrive.platform.evaluate.episode import LearnedPolicy, evaluate_in_process
    from didrive.platform.evaluate.suite import evaluate_suite_in_process
    from didrive.platform.world.config import MAP_NAMES
    from didrive.platform.world.scenarios import suite_cells

    if config.eval_map not in MAP_NAMES:
        raise ValueError(f"eval-map: unknown map {config.eval_map!r}; choose one of {MAP_NAMES}")
    if config.eval_suite is not None:
        suite_cells(config.eval_suite)  # ValueError naming the suites

    @dataclass(frozen=True)
    class _Plan:
        maps: tuple[str, ...] = (config.eval_map,)
        densities: tuple[int, ...] = (config.eval_vehicles,)
        episodes: int = config.eval_episodes
        seed: int = config.eval_seed
        max_steps: int = config.eval_max_steps
        lockstep: int = PERIODIC_EVAL_LOCKSTEP
        traffic: str = "v2"

    def hook(step: int, algorithm: Algorithm, line: dict[str, float]) -> dict[str, float] | None:
        del line
        if step % config.eval_every:
            return None
        generator = getattr(algorithm, "generator", None)
        saved = generator.get_state() if generator is not None else None
        policy = LearnedPolicy(algorithm)
        rows = evaluate_in_process(policy, config.algo, _Plan())
        metrics = {**means(rows, EVAL_METRICS),
                   "eval/success_rate_se": binomial_se(rows["success"])}
        if config.eval_suite is not None:
            suite = evaluate_suite_in_process(policy, config.algo, config.eval_suite,
                                              config.eval_suite_instances,
                                              PERIODIC_EVAL_LOCKSTEP)
            failed = suite.filter(~pl.col("success"))["time_to_failure"]
            metrics.update(means(suite, SUITE_METRICS),
                           **{"suite/pass_rate_se": binomial_se(suite["success"]),
                              "suite/time_to_failure": series_mean(failed)})
        if generator is not None:  # evaluation reseeds the sampler; training must not notice
            generator.set_state(saved)
        return metrics

    return hook


def series_mean(values: pl.Series) -> float:
    """The mean as a float; NaN where there is nothing to average."""
    mean = values.cast(pl.Float64).mean()
    return float(mean) if isinstance(mean, int | float) else math.nan


def means(rows: pl.DataFrame, metrics: dict[str, str]) -> dict[str, float]:
    """Metric name -> the mean of its column over `rows`."""
    return {name: series_mean(rows[column]) for name, column in metrics.items()}


def binomial_se(outcomes: pl.Series) -> float:
    """sqrt(p (1 - p) / n) of a boolean column: the standard error of its rate."""
    n, p = len(outcomes), series_mean(outcomes)
    return math.sqrt(p * (1 - p) / n) if n else math.nan


def require_finite_weights(algorithm: Algorithm, step: int) -> None:
    """Refuse to checkpoint a state with NaN/inf weights (a bad gradient with a finite loss)."""
    nets = algorithm.state_dict().get("nets", {})
    bad = [name for name, tensor in nets.items() if tensor.is_floating_point()
           and not bool(torch.isfinite(tensor).all())]
    if bad:
        raise NonFiniteLossError(f"non-finite weights after update {step}: {', '.join(bad[:5])}")


def _finite(line: dict[str, float]) -> dict[str, float | None]:
    """JSON has no NaN: non-finite diagnostics are written as null."""
    return {name: (value if math.isfinite(value) else None) for name, value in line.items()}


def _progress(config: TrainConfig, start: int) -> Any:
    if not config.progress:
        return None
    return tqdm(total=config.steps, initial=start, desc=f"train {config.algo}", unit="step",
                mininterval=1.0)


# -- run directories: refuse, overwrite, resume -------------------------------------------------


def step_checkpoints(out: Path) -> list[tuple[int, Path]]:
    """The run's `checkpoints/step_<N>.pt`, by N."""
    found = []
    for path in (out / "checkpoints").glob("step_*.pt"):
        suffix = path.stem.removeprefix("step_")
        if suffix.isdigit():
            found.append((int(suffix), path))
    return sorted(found)


def prune_checkpoints(out: Path, keep: int, keep_steps: tuple[int, ...] = ()) -> None:
    """Delete all but the newest `keep` step checkpoints (0: keep every one) and those of
    `keep_steps`."""
    if keep:
        for step, path in step_checkpoints(out)[:-keep]:
            if step not in keep_steps:
                path.unlink()


def run_files(out: Path) -> list[Path]:
    """The files of an earlier run in `out` (empty: no run there)."""
    named = [out / name for name in (CONFIG_NAME, METRICS_NAME, CHECKPOINT_NAME)]
    return [p for p in named if p.exists()] + [p for _, p in step_checkpoints(out)]


def clear_run(out: Path) -> None:
    """`--overwrite`: delete an earlier run's files from `out` (nothing else there)."""
    for path in run_files(out):
        path.unlink()


def resumable(out: Path) -> bool:
    """Whether `out` holds a step checkpoint a resume can continue from (or a finished run)."""
    return (out / CHECKPOINT_NAME).is_file() or bool(step_checkpoints(out))


def continuing(out: Path) -> str:
    """`existing` for a job that may find its own earlier attempt in `out` (a retried Ray task
    or Tune trial): resume it from its latest checkpoint, or start over where it wrote none."""
    return "resume" if resumable(out) else "overwrite"


def trainer_state(algorithm: Algorithm, sampler: torch.Generator) -> dict[str, Any]:
    """What a resume needs beyond the algorithm's state dict: the minibatch sampler's position,
    the global torch and numpy generators, and the algorithm's training-only state."""
    state = np.random.get_state(legacy=True)
    assert isinstance(state, tuple)  # ("MT19937", keys, position, has_gauss, cached)
    _, keys, position, has_gauss, cached = state
    return {
        "sampler": sampler.get_state(),
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                  "position": int(position), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached)},
        "algorithm": algorithm.training_state(),
    }


def restore_trainer_state(state: dict[str, Any], algorithm: Algorithm,
                          sampler: torch.Generator) -> None:
    sampler.set_state(state["sampler"])
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    np.random.set_state(("MT19937", numpy["keys"].numpy().astype(np.uint32), numpy["position"],
                         numpy["has_gauss"], numpy["cached_gaussian"]))
    algorithm.load_training_state(state["algorithm"])


def _comparable(facts: dict[str, Any]) -> dict[str, Any]:
    """The facts a resume must share with the run it continues, flattened to dotted keys."""
    train = {k: v for k, v in facts["train"].items() if k not in RESUME_FREE}
    kept = {"train": train, "algorithm": facts["algorithm"],
            "dataset_fingerprint": facts["dataset_fingerprint"]}
    return flatten(json.loads(json.dumps(kept, default=str)))


def check_same_run(stored: dict[str, Any], facts: dict[str, Any], path: Path) -> None:
    """Refuse to continue a run under other settings, naming the fields that differ."""
    # A field added to TrainConfig after the stored run was trained: that run had its default.
    defaults = {f.name: f.default for f in fields(TrainConfig) if f.default is not MISSING}
    stored = {**stored, "train": {**defaults, **stored["train"]}}
    check_same_plan(path, "a run", _comparable(stored), _comparable(facts))


def check_run_dir(config: TrainConfig) -> None:
    """The refusals that need no dataset: a run in the way of a fresh one, nothing to resume."""
    out = Path(config.out)
    earlier = run_files(out)
    claim(out, config.existing, earlier[0].name if earlier else None, "train", "a run")
    if config.existing == "resume" and not resumable(out):
        raise RunDirError(f"resume: no checkpoint to resume in {out / 'checkpoints'} (a run "
                          "writes one every --checkpoint-every updates)")


def prepare_run_dir(config: TrainConfig, facts: dict[str, Any], algorithm: Algorithm,
                    sampler: torch.Generator, lead: bool = True) -> int:
    """Apply `config.existing` to the run directory; returns the update to continue after (0:
    a fresh run). A resume loads the latest readable step checkpoint (weights, optimisers,
    targets, step, RNGs, sampler) and cuts metrics.jsonl back to the lines it had written.
    A data-parallel worker other than rank 0 (`lead` False) reads and never writes."""
    out = Path(config.out)
    if lead:
        check_run_dir(config)
    if config.existing == "refuse" or (config.existing == "overwrite" and not lead):
        return 0
    if config.existing == "overwrite":
        clear_run(out)
        return 0
    final = out / CHECKPOINT_NAME
    if final.is_file():
        try:
            payload = read_checkpoint(final)
        except CheckpointError:
            if lead:
                final.unlink()  # damaged: the resume writes it again from the step checkpoints
        else:
            check_same_run(payload.get("meta", {}), facts, final)
            if int(payload["step"]) == config.steps:
                return config.steps
    for step, path in reversed(step_checkpoints(out)):
        try:
            payload = read_checkpoint(path)
        except CheckpointError:
            continue  # cut short by the kill: the one before it is whole
        if "trainer" not in payload:
            raise RunDirError(f"resume: {path} has no trainer state (written before resumable "
                              "checkpoints); start over with --overwrite")
        if payload["algorithm"] != config.algo:
            raise RunDirError(f"resume: {path} is a {payload['algorithm']} checkpoint, this "
                              f"run trains {config.algo}")
        check_same_run(payload.get("meta", {}), facts, path)
        try:
            algorithm.load_state_dict(payload["state"])
        except (RuntimeError, KeyError, ValueError) as error:
            raise RunDirError(f"resume: {path} does not fit {config.algo} with these "
                              f"settings: {str(error).splitlines()[0]}") from None
        restore_trainer_state(payload["trainer"], algorithm, sampler)
        if lead:
            keep_metrics_until(out / METRICS_NAME, step)
        return step
    raise RunDirError(f"resume: no checkpoint to resume in {out / 'checkpoints'} (a run "
                      "writes one every --checkpoint-every updates)")


def keep_metrics_until(path: Path, step: int) -> None:
    """Drop the lines of updates after `step` (written before the kill, redone now)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if int(json.loads(line)["step"]) <= step:
                kept.append(line)
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by the kill
    write_text_atomic(path, "".join(f"{line}\n" for line in kept))
