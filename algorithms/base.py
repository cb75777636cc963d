"""What every algorithm shares: the problem spec, the minibatch, the protocol, numerical health.

An algorithm is built from `(config, spec)` and sees raw observations: it owns an
`ObservationNormalizer` (buffers in its state dict) so that `act(raw_obs)` works the same in
training, evaluation and after a checkpoint round trip, and models that need physical units
(RGSE's geometric gate in metres) can read the raw values.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from didrive.algorithms.compiling import check_compiler
from didrive.algorithms.reducer import Reducer
from didrive.algorithms.step import CompiledStep, Losses, Stage, adam_settings, eager_step
from didrive.data.layout import layout_table


@dataclass(frozen=True)
class Spec:
    """The problem an algorithm is built for: sizes, layout, normalisation statistics."""

    obs_dim: int
    act_dim: int
    obs_mean: tuple[float, ...] | None = None
    """Per-dimension mean of the training observations (None: no normalisation)."""
    obs_std: tuple[float, ...] | None = None
    layout: Mapping[str, tuple[int, int]] = field(default_factory=lambda: _default_layout())
    """Observation blocks {name: (start, stop)}; the 307-dim driving layout by default."""
    action_low: float = -1.0
    action_high: float = 1.0

    def __post_init__(self) -> None:
        if self.obs_dim <= 0 or self.act_dim <= 0:
            raise ValueError(f"spec: obs_dim and act_dim must be > 0, got {self.obs_dim}, "
                             f"{self.act_dim}")
        for name, stats in (("obs_mean", self.obs_mean), ("obs_std", self.obs_std)):
            if stats is not None and len(stats) != self.obs_dim:
                raise ValueError(
                    f"spec: {name} has {len(stats)} entries, obs_dim is {self.obs_dim}"
                )
        if (self.obs_mean is None) != (self.obs_std is None):
            raise ValueError("spec: give both obs_mean and obs_std, or neither")

    @classmethod
    def from_arrays(
        cls, observations: np.ndarray, actions: np.ndarray, std_floor: float = 1e-3, **kwargs: Any
    ) -> Spec:
        """Spec with normalisation statistics of the given (training) arrays."""
        mean = observations.mean(axis=0, dtype=np.float64)
        std = np.maximum(observations.std(axis=0, dtype=np.float64), std_floor)
        return cls(
            obs_dim=observations.shape[1],
            act_dim=actions.shape[1],
            obs_mean=tuple(float(x) for x in mean),
            obs_std=tuple(float(x) for x in std),
            **kwargs,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "obs_mean": None if self.obs_mean is None else list(self.obs_mean),
            "obs_std": None if self.obs_std is None else list(self.obs_std),
            "layout": {name: list(span) for name, span in self.layout.items()},
            "action_low": self.action_low,
            "action_high": self.action_high,
        }

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any]) -> Spec:
        return cls(
            obs_dim=int(raw["obs_dim"]),
            act_dim=int(raw["act_dim"]),
            obs_mean=None if raw.get("obs_mean") is None else tuple(raw["obs_mean"]),
            obs_std=None if raw.get("obs_std") is None else tuple(raw["obs_std"]),
            layout={name: (int(a), int(b)) for name, (a, b) in raw["layout"].items()},
            action_low=float(raw.get("action_low", -1.0)),
            action_high=float(raw.get("action_high", 1.0)),
        )


def _default_layout() -> dict[str, tuple[int, int]]:
    return {name: (start, stop) for name, (start, stop) in layout_table().items()}


Precision = Literal["float32", "bfloat16"]
PRECISIONS: tuple[str, ...] = ("float32", "bfloat16")
"""Training arithmetic: "float32", or "bfloat16" mixed precision (`AgentBase.autocast`)."""


def check_precision(precision: str) -> Precision:
    if precision not in PRECISIONS:
        raise ValueError(f"precision: must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision  # type: ignore[return-value]


@dataclass(frozen=True)
class Batch:
    """One minibatch of transitions (raw observations; rewards already scaled by the loop)."""

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    """(B,) float32."""
    next_observations: torch.Tensor
    dones: torch.Tensor
    """(B,) float32, 1 where the episode terminated (not on time-outs: those bootstrap)."""
    initial_observations: torch.Tensor
    """(B, obs_dim) states drawn from episode starts, for DICE's (1 - γ) E_{s0}[V(s0)] term."""
    rows: torch.Tensor | None = None
    """(B,) int64 row of each transition in the arrays it was drawn from (`Transitions.sample`),
    for per-row caches such as QGPO's support actions; None when a batch has no source rows."""

    def __post_init__(self) -> None:
        size = self.observations.shape[0]
        for name in ("actions", "rewards", "next_observations", "dones", "rows"):
            if getattr(self, name) is not None and getattr(self, name).shape[0] != size:
                raise ValueError(f"batch: {name} has {getattr(self, name).shape[0]} rows, "
                                 f"observations {size}")

    @property
    def size(self) -> int:
        return int(self.observations.shape[0])

    def to(self, device: torch.device) -> Batch:
        """This minibatch on `device` (asynchronous copies from pinned memory); `rows` stay
        where they are: they index host-side tables (QGPO's support cache)."""
        moved = {name: getattr(self, name).to(device, non_blocking=True)
                 for name in ("observations", "actions", "rewards", "next_observations", "dones",
                              "initial_observations")}
        return Batch(**moved, rows=self.rows)


@runtime_checkable
class Algorithm(Protocol):
    """The contract all seven algorithms meet (and the training loop relies on)."""

    name: str
    config: Any
    spec: Spec
    device: torch.device
    """Where its networks live; `act` and `update` take tensors there (`Batch.to`)."""

    def to(self, device: torch.device | str) -> None:
        """Networks and optimiser state onto `device`."""
        ...

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step; returns scalar diagnostics (losses first)."""
        ...

    def heldout_losses(self, batch: Batch, generator: torch.Generator) -> dict[str, float]:
        """The losses and diagnostics `update` would compute on `batch` now, its noise drawn
        from `generator`; no gradient, no step, no other state touched (`AgentBase`)."""
        ...

    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """(B, obs_dim) raw observations -> (B, act_dim) actions in [action_low, action_high]."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...

    def training_state(self) -> dict[str, Any]:
        """State that continuing training needs beyond `state_dict` and acting does not (kept
        in the resumable step checkpoints only)."""
        ...

    def load_training_state(self, state: Mapping[str, Any]) -> None: ...

    def set_precision(self, precision: str) -> None:
        """"float32" or "bfloat16" mixed-precision training (`AgentBase.autocast`)."""
        ...

    def set_compile(self, enabled: bool) -> None:
        """Training steps as compiled graphs (`AgentBase.optimise`); ValueError where an
        algorithm's update has no compiled form."""
        ...

    def set_optimizer(self, kind: str, weight_decay: float = 0.0) -> None:
        """Every optimiser as `kind` (OPTIMIZERS), before the first update."""
        ...


class ObservationNormalizer(nn.Module):
    """(obs - mean) / std with the statistics as buffers (saved and loaded with the weights)."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, spec: Spec) -> None:
        super().__init__()
        mean = torch.zeros(spec.obs_dim) if spec.obs_mean is None else torch.tensor(spec.obs_mean)
        std = torch.ones(spec.obs_dim) if spec.obs_std is None else torch.tensor(spec.obs_std)
        self.register_buffer("mean", mean.float())
        self.register_buffer("std", std.float())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return (observations - self.mean) / self.std


class NonFiniteLossError(FloatingPointError):
    """A loss became NaN or inf; training stops (the loop keeps the last good checkpoint)."""


def check_finite(losses: Mapping[str, torch.Tensor | float], step: int) -> None:
    """Raise NonFiniteLossError naming every non-finite loss, before any optimiser step.

    `step` is the number of updates completed before this one (`self.updates`); the message
    counts from 1 like the training loop's steps.
    """
    values = {
        name: float(value.detach()) if isinstance(value, torch.Tensor) else float(value)
        for name, value in losses.items()
    }
    bad = [f"{name}={value}" for name, value in values.items() if not math.isfinite(value)]
    if bad:
        raise NonFiniteLossError(f"non-finite loss at update {step + 1}: {', '.join(bad)}")


def seed_everything(seed: int) -> torch.Generator:
    """Seed torch and numpy globally; returns a CPU generator for the algorithm's own sampling."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    return torch.Generator().manual_seed(seed)


OPTIMIZERS: dict[str, type[torch.optim.Adam]] = {
    "adam": torch.optim.Adam,
    "adamw": torch.optim.AdamW,
}
"""The optimisers a training run can name (`TrainConfig.optimizer`, `AgentBase.set_optimizer`).
Every algorithm's reference trains with Adam; AdamW is Adam with decoupled weight decay."""


def check_optimizer(kind: str, weight_decay: float) -> None:
    """A one-line ValueError for an optimiser name or weight decay torch.optim would refuse."""
    if kind not in OPTIMIZERS:
        raise ValueError(f"optimizer: must be one of {', '.join(OPTIMIZERS)}, got {kind!r}")
    if not math.isfinite(weight_decay) or weight_decay < 0.0:
        raise ValueError(f"weight_decay: must be a finite number >= 0, got {weight_decay}")


def make_optimizer(
    kind: str, parameters: Iterable[Any], lr: float, weight_decay: float = 0.0
) -> torch.optim.Optimizer:
    """`kind` (OPTIMIZERS) over `parameters` (tensors, or parameter groups as dicts with their
    own settings), with torch's fused kernel: one call per step for all tensors."""
    check_optimizer(kind, weight_decay)
    return OPTIMIZERS[kind](parameters, lr=lr, weight_decay=weight_decay, fused=True)


def adam(parameters: Iterable[torch.Tensor], lr: float) -> torch.optim.Optimizer:
    """The optimiser each algorithm builds: its reference's Adam (`set_optimizer` swaps it)."""
    return make_optimizer("adam", parameters, lr)


def scalars(values: Mapping[str, torch.Tensor | float]) -> dict[str, float]:
    """Detach a dict of 0-d tensors to Python floats (one sync point per update)."""
    return {
        name: float(value.detach()) if isinstance(value, torch.Tensor) else float(value)
        for name, value in values.items()
    }


class AgentBase:
    """State handling every algorithm shares (the one level of inheritance we allow).

    Subclasses put every network (targets and EMA copies included) in `self.nets` and every
    optimiser in `self.optimizers`; the state dict is then complete by construction, which is
    what makes save -> load -> identical actions hold for all seven.
    """

    name: str = ""
    data_parallel: bool = False
    """Whether every whole-batch statistic of the update goes through `self.reducer`, so that
    N data-parallel workers train as one process on the whole minibatch (`set_reducer`)."""
    compilable: bool = False
    """Whether `update` trains through `self.optimise`, so that `set_compile(True)` can make
    each of its steps one compiled graph."""
    diagnostics: tuple[str, ...] = ()
    """Names of the per-state scalars its `diagnose(observations)` returns besides the risk
    gate and modality weights: the evaluator averages each into a row column of that name and
    summarises it (DiDrive: whether 3DICE steers). None for an algorithm without `diagnose`."""

    def __init__(self, config: Any, spec: Spec, seed: int = 0) -> None:
        self.config = config
        self.spec = spec
        self.seed = seed
        self.generator = seed_everything(seed)
        self.normalizer = ObservationNormalizer(spec)
        self.nets = nn.ModuleDict({"normalizer": self.normalizer})
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self.updates = 0
        self.precision: Precision = "float32"
        self.compile = False
        self._steps: dict[str, CompiledStep] = {}
        self.reducer = Reducer()
        """Whole-batch statistics and the gradient average (`didrive.algorithms.reducer`): the
        identity in one process; the platform sets a group's for data-parallel training."""
        self.device = torch.device("cpu")
        """Where the networks, optimiser state and minibatches live (`to`); the generator
        stays on the CPU (`didrive.algorithms.devices`)."""

    def to(self, device: torch.device | str) -> None:
        """Every network (targets, EMA copies, the normaliser) and every optimiser's state on
        `device`, from the next update or action on. Checkpoints load on the CPU, then move."""
        device = torch.device(device)
        self.nets.to(device)
        for optimizer in self.optimizers.values():
            for state in optimizer.state.values():
                for key, value in state.items():
                    if isinstance(value, torch.Tensor):
                        state[key] = value.to(device)
        self._steps.clear()  # compiled graphs are per device
        self.device = device

    def set_compile(self, enabled: bool) -> None:
        """Run each training step as one compiled graph (`didrive.algorithms.step`) from the
        next update on: the same losses, gradients and Adam update as eager, fused, with no
        per-step Python between the kernels. The first step of each kind compiles it (seconds
        to a minute; cached by Inductor across processes)."""
        if enabled and not self.compilable:
            raise ValueError(f"compile: {self.name}'s update has no compiled form; "
                             "train it with compile off")
        if enabled:
            check_compiler("compile=true")  # before any update, not at the first one
            self._check_compilable_optimizers()
        self._steps.clear()
        self.compile = enabled

    def set_optimizer(self, kind: str, weight_decay: float = 0.0) -> None:
        """Every optimiser rebuilt as `kind` (OPTIMIZERS) with `weight_decay`, keeping its
        parameter groups and their learning rates; before the first update (a checkpoint's
        optimiser state loads into the rebuilt optimisers)."""
        if any(optimizer.state for optimizer in self.optimizers.values()):
            raise ValueError("optimizer: set it before the first update")
        for name, optimizer in self.optimizers.items():
            groups = [{"params": group["params"], "lr": group["lr"]}
                      for group in optimizer.param_groups]
            self.optimizers[name] = make_optimizer(kind, groups, groups[0]["lr"], weight_decay)
        self._steps.clear()
        if self.compile:
            self._check_compilable_optimizers()

    def _check_compilable_optimizers(self) -> None:
        """ValueError now, not at the first update, for an optimiser the compiled step cannot
        run (`step.adam_settings`)."""
        for optimizer in self.optimizers.values():
            adam_settings(optimizer)

    def stage_optimizers(self, stage: str) -> tuple[str, ...]:
        """The optimisers whose gradients an update of training stage `stage` (a key of its
        config's `stage_updates`, "" for one stage) steps: what a data-parallel update
        all-reduces. Every optimiser, unless an algorithm with stages says otherwise."""
        del stage
        return tuple(self.optimizers)

    def set_reducer(self, reducer: Reducer) -> None:
        """Train as one of `reducer.world` data-parallel workers from the next update on (the
        platform's launcher, `didrive.platform.distributed`). Eager steps only, and only for
        algorithms whose whole-batch statistics all go through `self.reducer`."""
        if reducer.world > 1 and not self.data_parallel:
            raise ValueError(f"data-parallel: {self.name}'s whole-batch statistics are not yet "
                             f"routed through the reducer; train it with data_parallel=1")
        if reducer.world > 1 and self.compile:
            raise ValueError("data-parallel: compiled steps have no gradient all-reduce; "
                             "train with compile off")
        self.reducer = reducer

    def optimise(self, *stages: Stage) -> Losses:
        """One training step, its stages in order. A stage: `loss_function(*inputs)` (a pure
        function of its minibatch and tensors: random draws happen before), one backward pass
        of the losses' sum, one step of each of its optimisers, then target <- target +
        τ (online - target) for each of its (target, online) pairs. Returns all stages'
        losses and diagnostics.

        Raises NonFiniteLossError when a loss is not finite, with nothing changed by that stage
        or any after it. Eager by default; with `set_compile(True)` all the stages are one
        compiled graph per sequence of loss functions.
        """
        if self.reducer.world > 1:
            return self._optimise_sharded(stages)
        if not self.compile:
            return eager_step(stages, self.optimizers,
                              lambda losses: check_finite(losses, self.updates))
        key = "+".join(stage.loss_function.__name__ for stage in stages)
        if key not in self._steps:
            self._steps[key] = CompiledStep(self.nets, stages, self.optimizers)
        (losses, extra), finite = self._steps[key].run(stages)
        if not bool(finite):
            check_finite(losses, self.updates)
        return losses, extra

    def _optimise_sharded(self, stages: Sequence[Stage]) -> Losses:
        """`optimise` as one of the reducer's workers: each stage on this worker's slice of
        the full-batch inputs, its gradients averaged before each step; the losses checked and
        returned, like the diagnostics, as their mean over the workers (for means, the
        whole-batch value; for a shard's std, max or min, the workers' average of it)."""
        reducer = self.reducer
        shards = [dataclasses.replace(stage,
                                      inputs=reducer.shard_stage_inputs(stage.inputs, Batch))
                  for stage in stages]
        with reducer.sharded():
            losses, extra = eager_step(
                shards, self.optimizers,
                lambda losses: check_finite(reducer.mean_values(losses), self.updates),
                reducer.all_reduce_grads)
            return reducer.mean_values(losses), reducer.mean_values(extra)

    def set_precision(self, precision: str) -> None:
        """Train in "float32" or "bfloat16" mixed precision from the next update on."""
        self.precision = check_precision(precision)

    def autocast(self) -> torch.autocast:
        """The context of an update's forward passes and losses (never its backward or steps).

        Under "bfloat16", torch.autocast runs the matmuls (linear, bmm, baddbmm, attention) in
        bf16 with float32 accumulation, on bf16 copies of the weights made once per context.
        The weights, their gradients and the optimiser state stay float32, and every network
        casts its output back to float32, so losses and targets are float32 arithmetic.
        Backward ops run in their forward op's dtype without the context (autocast's rule);
        acting never uses it. Under "float32" the context is disabled and changes nothing.
        """
        return torch.autocast(self.device.type, dtype=torch.bfloat16,
                              enabled=self.precision == "bfloat16")

    def state_dict(self) -> dict[str, Any]:
        return {
            "nets": self.nets.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
            "updates": self.updates,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        missing = {"nets", "optimizers", "updates", "generator"} - set(state)
        if missing:
            raise KeyError(f"state lacks {sorted(missing)}")
        self.nets.load_state_dict(state["nets"])
        if set(state["optimizers"]) != set(self.optimizers):
            raise KeyError(
                f"optimizers {sorted(state['optimizers'])} != expected {sorted(self.optimizers)}"
            )
        for name, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """The stages of the training step on `batch` at this point of the schedule (every
        loss term the algorithm trains now, a delayed one included), with their random inputs
        drawn from `generator`: what `update` optimises (with the agent's own generator) and
        `heldout_losses` evaluates."""
        raise NotImplementedError(f"{self.name}: no training_stages")

    def update(self, batch: Batch) -> dict[str, float]:
        """One training step: every stage of `training_stages` with the agent's generator, its
        losses and diagnostics as floats. An algorithm with a schedule inside the step (a
        delayed actor, a learning-rate schedule, a stage switch) overrides it."""
        losses, extra = self.optimise(*self.training_stages(batch, self.generator))
        self.updates += 1
        return scalars({**losses, **extra})

    def heldout_losses(self, batch: Batch, generator: torch.Generator) -> dict[str, float]:
        """Each stage of `training_stages(batch, generator)` evaluated at the current weights,
        under `torch.no_grad()` and without a step: the same loss functions `update` trains,
        on (validation) data it does not train on. The agent's generator, weights, optimisers
        and caches are left as they were, so training with and without this call is the same
        bit for bit. The batch's `rows` are dropped: per-row caches (QGPO's support actions)
        index the training rows."""
        batch = dataclasses.replace(batch, rows=None)
        values: dict[str, torch.Tensor] = {}
        with torch.no_grad():
            for stage in self.training_stages(batch, generator):
                losses, extra = stage.loss_function(*stage.inputs)
                values |= losses | extra
        return scalars(values)

    def training_state(self) -> dict[str, Any]:
        """None beyond the state dict for most algorithms."""
        return {}

    def load_training_state(self, state: Mapping[str, Any]) -> None:
        del state

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.nets.parameters() if p.requires_grad]
