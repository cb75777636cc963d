"""One training step of an agent, eager or as one compiled graph.

A step is one or more stages (`Stage`), run in order. A stage is: the losses of one minibatch
(a pure function of tensors: the noise it needs is drawn before), one backward pass of their
sum, one Adam step of each of its optimisers (after clipping that optimiser's gradient norm,
where the stage says so), then the Polyak averaging of its target networks (a rate each);
a later stage sees the parameters the earlier ones stepped (TD3-BC's actor stage reads the
critic its critic stage has just updated). Eager, that is autograd, `torch.optim.Adam` and
`ema_update`. Compiled (`AgentBase.set_compile`), all the stages of a step are one
torch.compile graph: the gradients come from `torch.func.grad_and_value` over each stage's
optimised parameters, each optimiser steps with torch's own Adam (`torch.optim.adam.adam`, the
single-tensor form, which Inductor fuses into the loops around it), and the averaging follows,
with no autograd engine, optimiser `step` or per-tensor Python in between. What that buys
against d3rlpy and against eager is measured by `didrive bench train` (docs/notes/devices.md).

The compiled step runs torch.optim.Adam and AdamW, any parameter groups and any of their
settings (weight decay, decoupled or not, AMSGrad, maximize), reading each group's settings
and learning rate at every call; other optimisers train eager. It keeps the optimisers' own
state tensors (`exp_avg`, `exp_avg_sq`, `step`) and updates them in place: checkpoints have one
format whichever way an agent trained, and a compiled agent resumes an eager one's checkpoint
and vice versa. A stage whose losses (or an earlier stage's) are not all finite changes nothing
(no weight, moment or counter) and the caller raises, as eager does before stepping that stage.
A parameter that a stage's losses do not reach gets a zero gradient here, where torch.optim
would skip it (its `.grad` stays None): under weight decay the two would differ, so every
parameter of a stage's optimisers must take part in its losses (true of every algorithm here;
the compiled-equals-eager tests under AdamW would show otherwise).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.optim.adam import adam as torch_adam

from didrive.algorithms.compiling import compile_graph
from didrive.algorithms.nets import clip_grad, ema_update

Losses = tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]
"""(losses, diagnostics) of one minibatch, 0-d tensors each; the step minimises the losses' sum."""
Targets = Sequence[tuple[nn.Module, nn.Module]]
"""(target, online) pairs averaged after the step: target <- target + τ (online - target)."""


@dataclass(frozen=True)
class Stage:
    """One stage of a training step: minimise the sum of `loss_function(*inputs)` (losses,
    diagnostics; every stage of a step names its own) with the named optimisers, then average
    each (target, online) pair with rate `tau` (one rate, or one per pair).

    `max_grad_norm` clips each optimiser's gradients to that total norm before it steps, as
    `torch.nn.utils.clip_grad_norm_` over the optimiser's parameters does.
    """

    loss_function: Callable[..., Losses]
    inputs: tuple[Any, ...]
    optimizers: tuple[str, ...]
    targets: Targets = ()
    tau: float | tuple[float, ...] = 0.0
    max_grad_norm: float | None = None

    def rates(self) -> tuple[float, ...]:
        """τ of each (target, online) pair."""
        if isinstance(self.tau, tuple):
            if len(self.tau) != len(self.targets):
                raise ValueError(f"{len(self.tau)} rates for {len(self.targets)} targets")
            return self.tau
        return (self.tau,) * len(self.targets)


def eager_step(
    stages: Sequence[Stage],
    optimizers: Mapping[str, torch.optim.Optimizer],
    check: Callable[[Mapping[str, torch.Tensor]], None],
    average_grads: Callable[[Sequence[torch.Tensor]], None] | None = None,
) -> Losses:
    """The stages through autograd and torch.optim; `check` raises before a stage steps.
    `average_grads` (data-parallel training, `reducer.Reducer.all_reduce_grads`) averages each
    stage's gradients over the workers after its backward pass, before clipping and stepping."""
    losses: dict[str, torch.Tensor] = {}
    extra: dict[str, torch.Tensor] = {}
    for stage in stages:
        stage_losses, stage_extra = stage.loss_function(*stage.inputs)
        check(stage_losses)
        chosen = [optimizers[name] for name in stage.optimizers]
        for optimizer in chosen:
            optimizer.zero_grad(set_to_none=True)
        sum(stage_losses.values()).backward()  # type: ignore[union-attr]
        if average_grads is not None:
            average_grads([param for optimizer in chosen
                           for param in optimized_parameters(optimizer)])
        for optimizer in chosen:
            clip_grad(optimized_parameters(optimizer), stage.max_grad_norm)
            optimizer.step()
        for (target, online), tau in zip(stage.targets, stage.rates(), strict=True):
            ema_update(target, online, 1.0 - tau)
        losses |= stage_losses
        extra |= stage_extra
    return losses, extra


class _Call(nn.Module):
    """`nets` as a module whose forward is the `index`-th loss function, for
    `torch.func.functional_call`, which swaps the given parameters into `nets` (the networks the
    loss functions read) for one call."""

    def __init__(self, nets: nn.Module, functions: Sequence[Callable[..., Losses]]) -> None:
        super().__init__()
        self.nets = nets
        self.functions = tuple(functions)

    def forward(self, index: int, *inputs: Any) -> Losses:
        return self.functions[index](*inputs)


def optimized_parameters(optimizer: torch.optim.Optimizer) -> list[torch.Tensor]:
    """Every parameter the optimiser steps, over all its groups."""
    return [param for group in optimizer.param_groups for param in group["params"]]


@dataclass(frozen=True)
class AdamSettings:
    """One parameter group's Adam settings but its learning rate (a graph constant each)."""

    beta1: float
    beta2: float
    eps: float
    weight_decay: float
    amsgrad: bool
    maximize: bool
    decoupled_weight_decay: bool
    """AdamW's weight decay, p <- p (1 - lr·λ), instead of Adam's λ p added to the gradient."""

    @classmethod
    def of(cls, group: Mapping[str, Any]) -> AdamSettings:
        if group.get("differentiable"):
            raise ValueError("compile: the compiled step does not run a differentiable Adam")
        beta1, beta2 = group["betas"]
        return cls(float(beta1), float(beta2), float(group["eps"]),
                   float(group["weight_decay"]), bool(group["amsgrad"]),
                   bool(group["maximize"]), bool(group.get("decoupled_weight_decay", False)))


def adam_settings(optimizer: torch.optim.Optimizer) -> list[AdamSettings]:
    """The settings of each of the optimiser's groups; ValueError for an optimiser that is not
    torch.optim.Adam or AdamW (AdamW is an Adam with decoupled weight decay)."""
    if not isinstance(optimizer, torch.optim.Adam):
        raise ValueError(f"compile: the compiled step runs torch.optim.Adam and AdamW, not "
                         f"{type(optimizer).__name__}; train it with compile off")
    return [AdamSettings.of(group) for group in optimizer.param_groups]


def adam_state(optimizer: torch.optim.Optimizer) -> list[list[dict[str, torch.Tensor]]]:
    """The optimiser's state per group and parameter, created where it has none yet as
    torch.optim.Adam (fused) creates it on its first step: a float32 0-d `step` on the
    parameter's device, zero moments (and the AMSGrad maximum where the group uses it)."""
    groups = []
    for group in optimizer.param_groups:
        states = []
        for param in group["params"]:
            state = optimizer.state[param]
            if not state:
                state["step"] = torch.zeros((), dtype=torch.float32, device=param.device)
                state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                if group["amsgrad"]:
                    state["max_exp_avg_sq"] = torch.zeros_like(
                        param, memory_format=torch.preserve_format)
            states.append(state)
        groups.append(states)
    return groups


def adam_where(
    params: Sequence[torch.Tensor],
    grads: list[torch.Tensor],
    states: Sequence[Mapping[str, torch.Tensor]],
    lr: torch.Tensor,
    settings: AdamSettings,
    apply: torch.Tensor,
) -> None:
    """torch's Adam step of one parameter group where `apply` (a 0-d bool) is true.

    `torch.optim.adam.adam` updates in place and unconditionally, so it steps copies of the
    parameters and state, and each original takes its copy's value where `apply` (Inductor
    fuses the copies and the selects into the update's loop)."""
    moments = ("exp_avg", "exp_avg_sq", *(("max_exp_avg_sq",) if settings.amsgrad else ()))
    held = {"param": list(params)} | {key: [state[key] for state in states]
                                      for key in (*moments, "step")}
    stepped = {key: [tensor.clone() for tensor in tensors] for key, tensors in held.items()}
    torch_adam(
        stepped["param"], grads, stepped["exp_avg"], stepped["exp_avg_sq"],
        stepped.get("max_exp_avg_sq", []), stepped["step"],
        foreach=False, capturable=False, lr=lr, beta1=settings.beta1, beta2=settings.beta2,
        eps=settings.eps, weight_decay=settings.weight_decay, amsgrad=settings.amsgrad,
        maximize=settings.maximize, decoupled_weight_decay=settings.decoupled_weight_decay,
    )
    for key, originals in held.items():
        for original, new in zip(originals, stepped[key], strict=True):
            original.copy_(torch.where(apply, new, original))


class CompiledStep:
    """The stages of one kind of step as a compiled graph (`run`).

    Everything the graph reads or writes is passed to it on every call (the networks as a
    module, the parameters, the optimisers' settings, learning rates and current state
    tensors): nothing is captured, so one graph serves every agent of a configuration, and a
    checkpoint loaded into the optimisers (which replaces their state tensors) is what the next
    step updates.
    """

    def __init__(
        self,
        nets: nn.Module,
        stages: Sequence[Stage],
        optimizers: Mapping[str, torch.optim.Optimizer],
    ) -> None:
        self.module = _Call(nets, [stage.loss_function for stage in stages])
        names = {param: name for name, param in self.module.named_parameters()}
        self.optimizers = [[optimizers[name] for name in stage.optimizers] for stage in stages]
        self.names = [[[[names[param] for param in group["params"]] for group in opt.param_groups]
                       for opt in chosen] for chosen in self.optimizers]
        self.graph = _shared_graph()

    def run(self, stages: Sequence[Stage]) -> tuple[Losses, torch.Tensor]:
        """(losses, diagnostics) of all stages and whether all losses were finite (a stage
        after a non-finite one changed nothing); the optimisers' settings and learning rates
        are read from their `param_groups` (schedules); inputs, targets and τ from this call's
        `stages` (the same loss functions and optimisers as the ones it was built from)."""
        arguments = [
            (names, [[list(group["params"]) for group in opt.param_groups] for opt in chosen],
             [adam_state(opt) for opt in chosen], [adam_settings(opt) for opt in chosen],
             [learning_rates(opt) for opt in chosen], list(stage.targets), stage.rates(),
             stage.max_grad_norm, stage.inputs)
            for names, chosen, stage in zip(self.names, self.optimizers, stages, strict=True)
        ]
        with torch.no_grad(), torch._dynamo.config.patch(recompile_limit=GRAPHS):
            losses, extra, finite = self.graph(self.module, arguments)
        return (losses, extra), finite


GRAPHS = 64
"""Graphs torch.compile may keep of `_step`: one per algorithm, loss function, configuration,
batch size and precision met in one process (the bench meets a dozen; dynamo's default limit
of 8 is meant for accidental recompiles)."""


@functools.cache
def _shared_graph() -> Callable[..., Any]:
    """The one compiled `_step` (torch.compile keeps one graph per configuration of it)."""
    return compile_graph(_step, "compile=true")


def _step(module: _Call, stages: list[tuple[Any, ...]]) -> Any:
    """The traced step: per stage, the gradients of its losses' sum w.r.t. its optimised
    parameters, each optimiser's Adam per group where its and every earlier stage's losses are
    finite, then its targets' averaging."""
    losses: dict[str, torch.Tensor] = {}
    extra: dict[str, torch.Tensor] = {}
    finite = torch.ones((), dtype=torch.bool)
    for index, stage in enumerate(stages):
        names, params, states, settings, lrs, targets, rates, max_grad_norm, inputs = stage
        trained = {name: param
                   for optimizer_names, optimizer_params in zip(names, params, strict=True)
                   for group_names, group in zip(optimizer_names, optimizer_params, strict=True)
                   for name, param in zip(group_names, group, strict=True)}
        grads, (stage_losses, stage_extra) = _gradients(module, index, trained, inputs)
        finite = finite & torch.stack([torch.isfinite(loss)
                                       for loss in stage_losses.values()]).all()
        for optimizer_names, *optimizer in zip(names, params, states, settings, lrs, strict=True):
            optimizer_grads = [[grads[name] for name in group] for group in optimizer_names]
            if max_grad_norm is not None:
                optimizer_grads = _clipped(optimizer_grads, max_grad_norm)
            for group_params, group_states, group_settings, lr, group_grads in zip(
                *optimizer, optimizer_grads, strict=True
            ):
                adam_where(group_params, group_grads, group_states, lr, group_settings, finite)
        for (target, online), tau in zip(targets, rates, strict=True):
            _average(target, online, tau, finite)
        losses |= stage_losses
        extra |= stage_extra
    return losses, extra, finite


def _gradients(
    module: _Call, index: int, trained: dict[str, torch.Tensor], inputs: tuple[Any, ...]
) -> tuple[dict[str, torch.Tensor], Losses]:
    """d(sum of the index-th loss function's losses)/d(trained), and its (losses, extra)."""

    def total(trainable: dict[str, torch.Tensor]) -> Any:
        losses, extra = torch.func.functional_call(module, trainable, (index, *inputs))
        return sum(losses.values()), (losses, extra)

    grads, (_, aux) = torch.func.grad_and_value(total, has_aux=True)(trained)
    return grads, aux


def _clipped(grads: list[list[torch.Tensor]], max_norm: float) -> list[list[torch.Tensor]]:
    """`torch.nn.utils.clip_grad_norm_`'s arithmetic over all of an optimiser's groups: scale
    by min(1, max_norm / (‖g‖ + 1e-6)) with ‖g‖ the 2-norm of all the gradients together."""
    total = torch.linalg.vector_norm(torch.stack(
        [torch.linalg.vector_norm(grad) for group in grads for grad in group]))
    scale = torch.clamp(max_norm / (total + 1e-6), max=1.0)
    return [[grad * scale for grad in group] for group in grads]


def _average(target: nn.Module, online: nn.Module, tau: float, apply: torch.Tensor) -> None:
    """target <- target + τ (online - target) where `apply`; buffers are copied."""
    for target_param, online_param in zip(target.parameters(), online.parameters(), strict=True):
        target_param.copy_(torch.where(
            apply, torch.lerp(target_param, online_param, tau), target_param))
    for target_buffer, online_buffer in zip(target.buffers(), online.buffers(), strict=True):
        target_buffer.copy_(online_buffer)


def learning_rates(optimizer: torch.optim.Optimizer) -> torch.Tensor:
    """The optimiser's current learning rate per group as one float64 tensor, as exact as the
    Python floats torch.optim uses (schedules set `param_groups`)."""
    return torch.tensor([float(group["lr"]) for group in optimizer.param_groups],
                        dtype=torch.float64)
