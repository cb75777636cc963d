"""RHDif's denoising step as plain tensor maths, for sampling (`FastDenoiser`)."""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F

from didrive.algorithms.fast.tensors import cast_tensors
from didrive.algorithms.rhdif import CMCM, Dense, ResidualBlock, RHDif


class FastDenoiser:
    """RHDif for sampling: the same function as `RHDif.forward` as plain tensor maths.

    Built once per set of weights (under no_grad or inference_mode; it holds references to the
    weights and a few derived tensors, so it is rebuilt after they change). What it saves per
    denoising step: the time embedding (Y = a_t W_a + T[t], with T the (K, D) table of
    b + W_t emb(t)), every nn.Module call, and the allocation of the elementwise results (the
    activations run in place). `rows(context, count)` repeats the per-state context once per
    decision; `step(noisy, t, rows)` takes an int step index (one row of T, broadcast) or an
    (N,) index tensor. The latent gate's mean pooling is folded into M_channel's first matmul
    (an extra column), so the result equals `RHDif.forward` to float rounding (tested).
    """

    def __init__(self, model: RHDif, steps: int) -> None:
        self.model = model
        weight = model.latent_in.weight  # (act + time_dim, D)
        self.action_weight = weight[: model.act_dim]
        embeddings = model.time(torch.arange(steps, device=weight.device))
        self.table = torch.addmm(model.latent_in.bias, embeddings, weight[model.act_dim :])
        fusion = model.fusion
        self.gated = isinstance(fusion, CMCM)
        if isinstance(fusion, CMCM):
            gate = fusion.latent_gate
            first, second = cast(Dense, gate.channel[0]), cast(Dense, gate.channel[2])
            width = first.weight.shape[0]
            spatial_w, spatial_b = gate.spatial.weight, gate.spatial.bias  # (2, 1), (1,)
            # One matmul gives M_channel's first layer and the mean term of M_spatial:
            # [h | s_mean · mean(Y) + b_spatial] = Y [W_1 | s_mean / D] + [b_1 | b_spatial].
            self.gate_weight = torch.cat(
                [first.weight, spatial_w[:1].expand(width, 1) / width], 1)
            self.gate_bias = torch.cat([first.bias, spatial_b])
            self.hidden_gate = first.weight.shape[1]
            self.spatial_max = spatial_w[1]  # (1,): a tensor, so torch.compile need not
            # specialise on its value (a float from the weights would recompile per agent)
            self.channel = (second.bias, second.weight)
            self.self_weight = (fusion.w_self.bias, fusion.w_self.weight)
        self.trunk_in = (model.trunk_in.bias, model.trunk_in.weight)
        self.blocks = [
            (block.norm.weight, block.norm.bias, block.norm.eps, block.inner.bias,
             block.inner.weight, block.outer.bias, block.outer.weight)
            for block in cast(list[ResidualBlock], list(model.trunk))
        ]
        norm = model.head_norm
        self.head_norm = (norm.weight, norm.bias, norm.eps)
        self.head = (model.head.bias, model.head.weight)
        self.hidden = model.trunk_in.weight.shape[1]

    def encode(self, observations: torch.Tensor) -> torch.Tensor:
        return self.model.encode(observations)

    def to(self, dtype: torch.dtype) -> FastDenoiser:
        """A copy with its gathered weights in `dtype` (`encode` keeps the float32 model)."""
        return cast_tensors(self, dtype, keep=("model",))

    @staticmethod
    def rows(context: torch.Tensor, count: int) -> torch.Tensor:
        """(B, D) contexts -> (B·count, D), each repeated for its candidates."""
        return context.repeat_interleave(count, dim=0)

    def step(self, noisy: torch.Tensor, t: int | torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Predicted noise (N, act) for a_t (N, act) at step t, contexts `rows` (N, D)."""
        latent = torch.addmm(self.table[t], noisy, self.action_weight)
        if self.gated:
            first = torch.addmm(self.gate_bias, latent, self.gate_weight)
            hidden, spatial = first[:, : self.hidden_gate], first[:, self.hidden_gate :]
            spatial = spatial.addcmul_(latent.amax(-1, keepdim=True), self.spatial_max)
            channel = torch.addmm(self.channel[0], F.silu(hidden, inplace=True), self.channel[1])
            gated = torch.mul(latent, channel.sigmoid_()).mul_(spatial.sigmoid_())
            z = torch.addmm(self.self_weight[0], gated, self.self_weight[1])
            z = z.add_(rows).add_(latent)
        else:
            z = rows + latent
        h = torch.addmm(self.trunk_in[0], z, self.trunk_in[1])
        for norm_w, norm_b, eps, inner_b, inner_w, outer_b, outer_w in self.blocks:
            u = F.layer_norm(h, (self.hidden,), norm_w, norm_b, eps)
            u = F.silu(torch.addmm(inner_b, u, inner_w), inplace=True)
            h = torch.addmm(outer_b, u, outer_w).add_(h)
        h = F.silu(F.layer_norm(h, (self.hidden,), *self.head_norm), inplace=True)
        return torch.addmm(self.head[0], h, self.head[1])

    def __call__(self, noisy: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """The Denoiser protocol: context (N, D) already one row per noisy action."""
        return self.step(noisy, t, context)
