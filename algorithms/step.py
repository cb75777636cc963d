"""One training step of an agent, eager or as one compiled graph.

A step is one or more stages (`Stage`), run in order. A stage is: the losses of one minibatch
(a pure function of tensors: the noise it needs is drawn before), one backward pass of their
sum, one Adam step of each of its optimisers (after clipping that optimiser's gradient norm,
where the stage says so), then the Polyak averaging of its target networks (a rate each);
a later stage sees the parameters the earlier ones stepped (TD3-BC's actor stage reads the
critic its critic stage has just updated). Eager, that is autograd, `torch.optim.Adam` and
`ema_update`. Compiled (`AgentBase.set_compile`), all the stages of a step are one
torch.compile graph: the gradients come from `torch.func.grad_and_value` over each stage's
optimised parameters, the Adam update and the averaging are written out in torch ops, so
Inductor fuses them into a few loops, with no autograd engine, optimiser `step` or per-tensor
Python in between, and one call's fixed cost (mostly dynamo's guard check) per step. What
that buys against d3rlpy and against eager is measured by `didrive bench train`
(docs/notes/baselines-q.md, "Round 4" and "Round 5").

The compiled step keeps its Adam state in the `torch.optim.Adam` objects' own state tensors
(`exp_avg`, `exp_avg_sq`, `step`), updated in place: checkpoints have one format whichever way
an agent trained, and a compiled agent resumes an eager one's checkpoint and vice versa. Its
update is torch's Adam formula (tested: the same weights and moments as `torch.optim.Adam`).
A stage whose losses (or an earlier stage's) are not all finite changes nothing (no weight,
moment or counter) and the caller raises, as eager does before stepping that stage.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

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
) -> Losses:
    """The stages through autograd and torch.optim; `check` raises before a stage steps."""
    losses: dict[str, torch.Tensor] = {}
    extra: dict[str, torch.Tensor] = {}
    for stage in stages:
        stage_losses, stage_extra = stage.loss_function(*stage.inputs)
        check(stage_losses)
        chosen = [optimizers[name] for name in stage.optimizers]
        for optimizer in chosen:
            optimizer.zero_grad(set_to_none=True)
        sum(stage_losses.values()).backward()  # type: ignore[union-attr]
        for optimizer in chosen:
            clip_grad(optimizer.param_groups[0]["params"], stage.max_grad_norm)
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


def adam_hyperparameters(optimizer: torch.optim.Optimizer) -> tuple[float, float, float]:
    """(β1, β2, ε) of a plain Adam (one parameter group; no weight decay, AMSGrad or maximise),
    the only kind the compiled step writes out; ValueError for anything else."""
    if not isinstance(optimizer, torch.optim.Adam) or len(optimizer.param_groups) != 1:
        raise ValueError("compile: the compiled step supports torch.optim.Adam with one "
                         "parameter group")
    group = optimizer.param_groups[0]
    if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
        raise ValueError("compile: the compiled step supports Adam without weight decay, "
                         "AMSGrad or maximize")
    beta1, beta2 = group["betas"]
    return float(beta1), float(beta2), float(group["eps"])


def adam_state(optimizer: torch.optim.Optimizer) -> list[dict[str, torch.Tensor]]:
    """The optimiser's state per parameter, created as `torch.optim.Adam` (fused) creates it on
    its first step when it has none yet: a float32 0-d `step`, zero moments."""
    states = []
    for param in optimizer.param_groups[0]["params"]:
        state = optimizer.state[param]
        if not state:
            state["step"] = torch.zeros((), dtype=torch.float32, device=param.device)
            state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
        states.append(state)
    return states


def adam_update(
    param: torch.Tensor,
    grad: torch.Tensor,
    state: Mapping[str, torch.Tensor],
    lr: torch.Tensor,
    hyper: tuple[float, float, float],
    apply: torch.Tensor,
) -> None:
    """torch's Adam step for one parameter, in place, where `apply` (a 0-d bool) is true:
    m ← β1 m + (1-β1) g, v ← β2 v + (1-β2) g², p ← p - lr/(1-β1^t) · m / (√v/√(1-β2^t) + ε).

    The bias corrections are computed as torch.optim.Adam computes them, in float64, as
    exp(t·log β): Inductor inlines 0-d work into the loop over the parameter's elements, where
    `β ** t` with a tensor t is a scalar libm `powf` per element and per correction, while the
    float64 scalars are computed once and exp is vectorised anyway (IQL's update 11.2 -> 10.4
    ms, TD3-BC's 8.8 -> 8.2, interleaved; docs/notes/baselines-q.md, "Round 5").
    """
    beta1, beta2, eps = hyper
    step = state["step"] + 1.0
    exp_avg = torch.lerp(state["exp_avg"], grad, 1.0 - beta1)
    exp_avg_sq = state["exp_avg_sq"] * beta2 + (1.0 - beta2) * grad * grad
    steps = step.double()
    step_size = (lr / bias_correction(beta1, steps)).float()
    correction_sqrt = bias_correction(beta2, steps).sqrt().float()
    updated = param - step_size * (exp_avg / (exp_avg_sq.sqrt() / correction_sqrt + eps))
    param.copy_(torch.where(apply, updated, param))
    state["exp_avg"].copy_(torch.where(apply, exp_avg, state["exp_avg"]))
    state["exp_avg_sq"].copy_(torch.where(apply, exp_avg_sq, state["exp_avg_sq"]))
    state["step"].copy_(torch.where(apply, step, state["step"]))


def bias_correction(beta: float, steps: torch.Tensor) -> torch.Tensor:
    """1 - β^t for a float64 step count t, as exp(t·log β) (β = 0 gives 1, as 0^t does)."""
    log_beta = math.log(beta) if beta > 0.0 else -math.inf
    return 1.0 - torch.exp(steps * log_beta)


class CompiledStep:
    """The stages of one kind of step as a compiled graph (`run`).

    Everything the graph reads or writes is passed to it on every call (the networks as a
    module, the parameters, the optimisers' current state tensors): nothing is captured, so
    one graph serves every agent of a configuration, and a checkpoint loaded into the
    optimisers (which replaces their state tensors) is what the next step updates.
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
        self.names = [[[names[param] for param in opt.param_groups[0]["params"]]
                       for opt in chosen] for chosen in self.optimizers]
        self.hyper = [[adam_hyperparameters(opt) for opt in chosen] for chosen in self.optimizers]
        self.graph = _shared_graph()

    def run(self, stages: Sequence[Stage]) -> tuple[Losses, torch.Tensor]:
        """(losses, diagnostics) of all stages and whether all losses were finite (a stage
        after a non-finite one changed nothing); the learning rates are read from the
        optimisers' `param_groups` (schedules); inputs, targets and τ from this call's
        `stages` (the same loss functions and optimisers as the ones it was built from)."""
        arguments = [
            (names, [list(opt.param_groups[0]["params"]) for opt in chosen],
             [adam_state(opt) for opt in chosen], hyper, learning_rates(chosen),
             list(stage.targets), stage.rates(), stage.max_grad_norm, stage.inputs)
            for names, chosen, hyper, stage in zip(
                self.names, self.optimizers, self.hyper, stages, strict=True)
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
    parameters, Adam per parameter where its and every earlier stage's losses are finite, then
    its targets' averaging."""
    losses: dict[str, torch.Tensor] = {}
    extra: dict[str, torch.Tensor] = {}
    finite = torch.ones((), dtype=torch.bool)
    for index, stage in enumerate(stages):
        names, params, states, hyper, lrs, targets, rates, max_grad_norm, inputs = stage
        trained = {name: param for group_names, group in zip(names, params, strict=True)
                   for name, param in zip(group_names, group, strict=True)}
        grads, (stage_losses, stage_extra) = _gradients(module, index, trained, inputs)
        finite = finite & torch.stack([torch.isfinite(loss)
                                       for loss in stage_losses.values()]).all()
        for group, (group_names, group_params, group_states) in enumerate(
            zip(names, params, states, strict=True)
        ):
            group_grads = [grads[name] for name in group_names]
            if max_grad_norm is not None:
                group_grads = _clipped(group_grads, max_grad_norm)
            for param, grad, state in zip(group_params, group_grads, group_states, strict=True):
                adam_update(param, grad, state, lrs[group], hyper[group], finite)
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


def _clipped(grads: list[torch.Tensor], max_norm: float) -> list[torch.Tensor]:
    """`torch.nn.utils.clip_grad_norm_`'s arithmetic: scale by min(1, max_norm / (‖g‖ + 1e-6))
    with ‖g‖ the 2-norm of all the gradients together."""
    total = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    scale = torch.clamp(max_norm / (total + 1e-6), max=1.0)
    return [g * scale for g in grads]


def _average(target: nn.Module, online: nn.Module, tau: float, apply: torch.Tensor) -> None:
    """target <- target + τ (online - target) where `apply`; buffers are copied."""
    for target_param, online_param in zip(target.parameters(), online.parameters(), strict=True):
        target_param.copy_(torch.where(
            apply, torch.lerp(target_param, online_param, tau), target_param))
    for target_buffer, online_buffer in zip(target.buffers(), online.buffers(), strict=True):
        target_buffer.copy_(online_buffer)


def learning_rates(optimizers: Sequence[torch.optim.Optimizer]) -> torch.Tensor:
    """The optimisers' current learning rates as one float64 tensor, as exact as the Python
    floats torch.optim uses (schedules set `param_groups`)."""
    return torch.tensor([float(opt.param_groups[0]["lr"]) for opt in optimizers],
                        dtype=torch.float64)
