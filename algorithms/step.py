"""One training step of an agent, eager or as one compiled graph.

A step is: the losses of one minibatch (a pure function of tensors: the noise it needs is drawn
before), one backward pass of their sum, one Adam step of each named optimiser, then the Polyak
averaging of the target networks. Eager, that is autograd, `torch.optim.Adam` and `ema_update`.
Compiled (`AgentBase.set_compile`), the whole of it is one torch.compile graph: the gradients
come from `torch.func.grad_and_value` over the optimised parameters, the Adam update and the
averaging are written out in torch ops, so Inductor fuses them into a few loops, with no
autograd engine, optimiser `step` or per-tensor Python in between (batch 256, interleaved in
one process: IQL 11.6 against 14.3 ms per update eager, TD3-BC 10.7 against 13.2, CQL 145
against 164; docs/notes/baselines-q.md, "Round 4").

The compiled step keeps its Adam state in the `torch.optim.Adam` objects' own state tensors
(`exp_avg`, `exp_avg_sq`, `step`), updated in place: checkpoints have one format whichever way
an agent trained, and a compiled agent resumes an eager one's checkpoint and vice versa. Its
update is torch's Adam formula (tested: the same weights and moments as `torch.optim.Adam`).
A step whose losses are not all finite changes nothing (no weight, moment or counter) and the
caller raises, as eager does before stepping.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from didrive.algorithms.compiling import compile_graph
from didrive.algorithms.nets import ema_update

Losses = tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]
"""(losses, diagnostics) of one minibatch, 0-d tensors each; the step minimises the losses' sum."""
Targets = Sequence[tuple[nn.Module, nn.Module]]
"""(target, online) pairs averaged after the step: target <- target + τ (online - target)."""


def eager_step(
    loss_function: Callable[..., Losses],
    inputs: Sequence[Any],
    optimizers: Sequence[torch.optim.Optimizer],
    targets: Targets,
    tau: float,
    check: Callable[[Mapping[str, torch.Tensor]], None],
) -> Losses:
    """The step through autograd and torch.optim; `check` raises before any optimiser step."""
    losses, extra = loss_function(*inputs)
    check(losses)
    for optimizer in optimizers:
        optimizer.zero_grad(set_to_none=True)
    sum(losses.values()).backward()  # type: ignore[union-attr]
    for optimizer in optimizers:
        optimizer.step()
    for target, online in targets:
        ema_update(target, online, 1.0 - tau)
    return losses, extra


class _Call(nn.Module):
    """`nets` as a module whose forward is `function`, for `torch.func.functional_call`, which
    swaps the given parameters into `nets` (the networks the loss function reads) for one call."""

    def __init__(self, nets: nn.Module, function: Callable[..., Losses]) -> None:
        super().__init__()
        self.nets = nets
        self.function = function

    def forward(self, *inputs: Any) -> Losses:
        return self.function(*inputs)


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
            state["step"] = torch.zeros((), dtype=torch.float32)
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
    """The step of one loss function over named optimisers as a compiled graph (`run`).

    Everything the graph reads or writes is passed to it on every call (the networks as a
    module, the parameters, the optimisers' current state tensors): nothing is captured, so
    one graph serves every agent of a configuration, and a checkpoint loaded into the
    optimisers (which replaces their state tensors) is what the next step updates.
    """

    def __init__(
        self,
        nets: nn.Module,
        loss_function: Callable[..., Losses],
        optimizers: Sequence[torch.optim.Optimizer],
        targets: Targets,
        tau: float,
    ) -> None:
        self.module = _Call(nets, loss_function)
        names = {param: name for name, param in self.module.named_parameters()}
        self.optimizers = list(optimizers)
        self.names = [[names[param] for param in opt.param_groups[0]["params"]]
                      for opt in self.optimizers]
        self.hyper = [adam_hyperparameters(opt) for opt in self.optimizers]
        self.targets = list(targets)
        self.tau = tau
        self.graph = _shared_graph()

    def run(self, *inputs: Any) -> tuple[Losses, torch.Tensor]:
        """(losses, diagnostics) and whether all losses were finite (nothing changed if not);
        the learning rates are read from the optimisers' `param_groups` (schedules)."""
        params = [list(opt.param_groups[0]["params"]) for opt in self.optimizers]
        states = [adam_state(opt) for opt in self.optimizers]
        with torch.no_grad(), torch._dynamo.config.patch(recompile_limit=GRAPHS):
            losses, extra, finite = self.graph(
                self.module, self.names, params, states, self.hyper, learning_rates(
                    self.optimizers), self.targets, self.tau, inputs,
            )
        return (losses, extra), finite


GRAPHS = 64
"""Graphs torch.compile may keep of `_step`: one per algorithm, loss function, configuration,
batch size and precision met in one process (the bench meets a dozen; dynamo's default limit
of 8 is meant for accidental recompiles)."""


@functools.cache
def _shared_graph() -> Callable[..., Any]:
    """The one compiled `_step` (torch.compile keeps one graph per configuration of it)."""
    return compile_graph(_step, "compile=true")


def _step(
    module: _Call,
    names: list[list[str]],
    params: list[list[torch.Tensor]],
    states: list[list[dict[str, torch.Tensor]]],
    hyper: list[tuple[float, float, float]],
    lrs: torch.Tensor,
    targets: list[tuple[nn.Module, nn.Module]],
    tau: float,
    inputs: tuple[Any, ...],
) -> Any:
    """The traced step: gradients of the losses' sum w.r.t. the optimised parameters, Adam per
    parameter where all losses are finite, then the targets' averaging."""
    trained = {name: param for group_names, group in zip(names, params, strict=True)
               for name, param in zip(group_names, group, strict=True)}

    def total(trainable: dict[str, torch.Tensor]) -> Any:
        losses, extra = torch.func.functional_call(module, trainable, inputs)
        return sum(losses.values()), (losses, extra)

    grads, (_, (losses, extra)) = torch.func.grad_and_value(total, has_aux=True)(trained)
    finite = torch.stack([torch.isfinite(loss) for loss in losses.values()]).all()
    for index, (group_names, group, group_states) in enumerate(
        zip(names, params, states, strict=True)
    ):
        for name, param, state in zip(group_names, group, group_states, strict=True):
            adam_update(param, grads[name], state, lrs[index], hyper[index], finite)
    for target, online in targets:
        for target_param, online_param in zip(
            target.parameters(), online.parameters(), strict=True
        ):
            target_param.copy_(torch.where(
                finite, torch.lerp(target_param, online_param, tau), target_param))
        for target_buffer, online_buffer in zip(target.buffers(), online.buffers(), strict=True):
            target_buffer.copy_(online_buffer)
    return losses, extra, finite


def learning_rates(optimizers: Sequence[torch.optim.Optimizer]) -> torch.Tensor:
    """The optimisers' current learning rates as one float64 tensor, as exact as the Python
    floats torch.optim uses (schedules set `param_groups`)."""
    return torch.tensor([float(opt.param_groups[0]["lr"]) for opt in optimizers],
                        dtype=torch.float64)
