"""∇_a g of DiDrive's guidance network for sampling, without building an autograd graph per
step where its shape allows (`GuidanceGradient`), through autograd where it does not."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from didrive.algorithms.diffusion import GuidanceNet, repeat_rows
from didrive.algorithms.fast.tensors import cast_tensors
from didrive.algorithms.nets import MLPConfig


def closed_form_applies(net: MLPConfig) -> bool:
    """Whether `GuidanceGradient` covers a guidance network of this shape (SiLU, no LayerNorm);
    any other acts through `AutogradGuidanceGradient`."""
    return net.activation == "silu" and not net.layer_norm


def guidance_gradient(
    net: GuidanceNet, config: MLPConfig, obs_dim: int, steps: int
) -> GuidanceGradient | AutogradGuidanceGradient:
    """∇_a g for sampling: the closed form where it applies, else autograd (same values).

    The closed form is written for `GuidanceNet` as it is (one MLP on [s, a × r, emb(t)]), so
    it is checked against autograd on a probe, once per network class and layer shapes in a
    process (the closed form is exact for any weights of a structure it covers): a guidance
    network edited into another shape, whose configuration still says SiLU and no LayerNorm,
    then acts through autograd instead of through a gradient that is no longer its own. DiDrive
    checks at construction, so no training step or FLOP count pays for the probe."""
    plain = AutogradGuidanceGradient(net)
    if not closed_form_applies(config):
        return plain
    key = (type(net), tuple((type(m).__name__, tuple(getattr(m, "weight", torch.empty(0)).shape))
                            for m in net.modules()), obs_dim, steps)
    if _VERIFIED.get(key) is False:
        return plain
    try:
        closed = GuidanceGradient(net, obs_dim, steps)
    except (ValueError, RuntimeError, AttributeError, IndexError):
        _VERIFIED[key] = False
        return plain
    if key not in _VERIFIED:
        _VERIFIED[key] = agrees_on_a_probe(closed, plain, obs_dim, steps)
    return closed if _VERIFIED[key] else plain


_VERIFIED: dict[tuple[object, ...], bool] = {}
"""Per (network class, its modules' types and weight shapes, obs_dim, steps): whether the closed
form gave autograd's gradient on the probe."""
PROBE_STATES = 3


def agrees_on_a_probe(closed: GuidanceGradient, plain: AutogradGuidanceGradient, obs_dim: int,
                      steps: int) -> bool:
    """Whether the closed form gives autograd's ∇_a g on a few fixed random inputs, at the
    first and the last step (float32; tolerance of reordered sums)."""
    weight = closed.action_weight
    generator = torch.Generator().manual_seed(0)
    states = torch.randn(PROBE_STATES, obs_dim, generator=generator).to(weight)
    noisy = torch.randn(PROBE_STATES, weight.shape[1], generator=generator).to(weight)
    with torch.no_grad():
        for t in (0, steps - 1):
            try:
                got = closed(noisy, t, closed.state_rows(states, 1))
            except RuntimeError:
                return False
            if not torch.allclose(got, plain(noisy, t, plain.state_rows(states, 1)),
                                  rtol=1e-4, atol=1e-6):
                return False
    return True


class AutogradGuidanceGradient:
    """∇_a g(s, a_t, t) of any GuidanceNet through autograd, with `GuidanceGradient`'s
    interface: the plain form, for the networks the closed form does not cover. It runs in
    float32 whatever the acting dtype and also inside `torch.inference_mode()` (it leaves it
    for the gradient)."""

    def __init__(self, net: GuidanceNet) -> None:
        self.net = net

    def to(self, dtype: torch.dtype) -> AutogradGuidanceGradient:
        del dtype  # the inputs are cast to float32 instead
        return self

    def state_rows(self, states: torch.Tensor, repeats: int) -> torch.Tensor:
        """The normalised states (B, obs), each repeated `repeats` times: (B·r, obs)."""
        return repeat_rows(states, repeats)

    def __call__(
        self, noisy: torch.Tensor, t: int | torch.Tensor, state_rows: torch.Tensor
    ) -> torch.Tensor:
        """∇_a g for a_t (N, act) at step t (an int, or (N,) indices), states (N, obs)."""
        steps = (torch.full((noisy.shape[0],), t, device=noisy.device) if isinstance(t, int)
                 else t)
        with torch.inference_mode(False), torch.enable_grad():
            probe = noisy.float().clone().requires_grad_(True)
            energy = self.net(state_rows.float().clone(), probe, steps.clone()).sum()
            (grad,) = torch.autograd.grad(energy, probe)
        return grad.to(noisy.dtype)


class GuidanceGradient:
    """∇_a g(s, a_t, t) of a GuidanceNet in closed form, no autograd (works in inference_mode).

    g's first layer is W [s; a; emb(t)] + b: `state_rows` computes W_s s + b once per decision
    and the W_t emb(t) rows of all K steps are tabulated once per set of weights. A step then
    costs the action-side matmul, the hidden layers and their transposed products: the forward
    keeps each layer's pre-activation z, and the backward applies δ ⊙ SiLU'(z) with
    `aten.silu_backward` (the kernel autograd uses), one op per layer.
    """

    def __init__(self, net: GuidanceNet, obs_dim: int, steps: int) -> None:
        layers = [m for m in net.net if isinstance(m, nn.Linear)]
        first, *hidden, head = layers
        time_dim = net.time.proj[-1].out_features
        obs, act_in = obs_dim, first.in_features - time_dim - obs_dim
        weight = first.weight
        self.state_weight = weight[:, :obs].t()
        self.first_bias = first.bias
        # (H, act), for the last product; with r action copies W [a, …, a] = (Σ_k W_k) a.
        self.action_weight = weight[:, obs : obs + act_in].unflatten(
            1, (net.action_repeat, -1)).sum(1)
        self.action_weight_t = self.action_weight.t().contiguous()
        self.time_part = F.linear(net.time(torch.arange(steps, device=weight.device)),
                                  weight[:, obs + act_in :])
        self.forward_weights = [(layer.bias, layer.weight.t().contiguous()) for layer in hidden]
        self.backward_weights = [layer.weight for layer in hidden]
        self.head = head.weight  # (1, H) = ∂g / ∂(last hidden activation)

    def to(self, dtype: torch.dtype) -> GuidanceGradient:
        """A copy whose tensors are `dtype` (inputs must then be `dtype` too)."""
        return cast_tensors(self, dtype)

    def state_rows(self, states: torch.Tensor, repeats: int) -> torch.Tensor:
        """W_s s + b for normalised states (B, obs), each repeated `repeats` times: (B·r, H)."""
        return repeat_rows(torch.addmm(self.first_bias, states, self.state_weight), repeats)

    def __call__(
        self, noisy: torch.Tensor, t: int | torch.Tensor, state_rows: torch.Tensor
    ) -> torch.Tensor:
        """∇_a g for a_t (N, act) at step t (an int, or (N,) indices), state rows (N, H)."""
        z = torch.addmm(state_rows + self.time_part[t], noisy, self.action_weight_t)
        pre_activations = [z]
        for bias, weight in self.forward_weights:
            z = torch.addmm(bias, F.silu(z), weight)
            pre_activations.append(z)
        delta = self.head.expand_as(z)
        for index in range(len(pre_activations) - 1, -1, -1):
            delta = torch.ops.aten.silu_backward(delta, pre_activations[index])
            weight = self.backward_weights[index - 1] if index else self.action_weight
            delta = delta @ weight
        return delta
