"""RHDif: DiDrive's risk-aware hierarchical conditional denoiser ε(a_t, t | s).

Paper section "Risk-Aware Hierarchical Diffusion". Two modules condition the noise network:

- RGSE (risk-gated spatiotemporal encoder) turns the raw 307-dim state into one token per
  modality (ego, lane, LiDAR, vehicles, waypoints; `didrive.data.layout.MODALITIES` order):
  each surrounding vehicle i gets the geometric gate (paper eq. geo_gate)
      M_geo(i) = σ((τ_long − x_i)/κ₁) · σ((τ_lat − |y_i|)/κ₂) · 1(x_i > 0)
  from its RAW ego-frame (dx, dy) in metres, and the vehicle token is Σ_i M_geo(i) φ(o_i); a
  learnable type embedding is added to every token (Z_ctx); the risk vector
  r_risk = [v, |Δd_lat|, d_front, Δv] (layout.RISK_INPUTS) gives the per-modality, per-channel
  gate W_risk = σ(MLP(r_risk)) + c_base (eq. risk_weight) and Z̃_ctx = Z_ctx ⊙ W_risk.
  `rgse.risk_input="conflict_ttc"` appends the urgency u = s / (s + TTC_conflict) of the
  conflict TTC (`didrive.data.layout.conflict_ttc`, which also sees crossing and merging
  traffic; s = `ttc_scale`) to r_risk; the paper's four inputs are the default.
- CMCM (cross-modal contextual modulator): multi-head self-attention over the tokens (C → C'),
  the channel–spatial gate Φ(X) = X ⊙ σ(M_channel(X)) ⊙ σ(M_spatial(Pool(X))) (eq. cmcm_gate)
  on both C' and the noisy-action latent Y, and the fusion (eq. cmcm_fusion)
      Z_out = W_fuse Φ(C') + W_self Φ(Y) + Y.

Everything that depends only on the state (RGSE, the attention, Φ(C'), W_fuse Φ(C')) runs in
`encode()`, once per state: the context is the (B, D) vector W_fuse Φ(C'), and each of the
K × candidates denoising evaluations only embeds (a_t, t), gates Y and runs the small residual
backbone. Sampling goes further (`didrive.algorithms.fast.FastDenoiser`): the time-embedding
contribution of all K steps is tabulated once, so a step is a handful of matmuls.

`rgse.enabled=False` builds `PlainTokens` (per-modality projections, the vehicle block
projected flat: no geometric gate, no per-vehicle encoder, no type embedding, no risk MLP);
`cmcm.enabled=False` builds `PlainFusion` (context = one linear of the flattened tokens,
Z_out = context + Y: no attention, no gates, no W_self). Both stand-ins are shape-compatible,
so the forward code is the same for the paper's ablation rows A–E.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from didrive.algorithms.base import Spec
from didrive.algorithms.nets import SinusoidalEmbedding
from didrive.data.layout import MODALITIES, RISK_INPUTS, conflict_ttc

Normalize = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class RGSEConfig:
    """Risk-gated spatiotemporal encoder (paper eqs. geo_gate, risk_weight)."""

    enabled: bool = True
    """False: PlainTokens stand-in (ablation rows B, D)."""
    tau_long: float = 30.0
    """τ_long [m], longitudinal perception range. Not given in the paper: ~2 s headway at the
    town speeds of our data (≤ 15 m/s); empty vehicle slots sit at 50 m and gate to ≈ 0.02."""
    tau_lat: float = 4.0
    """τ_lat [m], lateral attention range. Not given in the paper: the ego lane plus half of
    each neighbouring lane (lanes are 3.5 m)."""
    kappa1: float = 5.0
    """κ₁ [m], softness of the longitudinal edge (our choice; not in the paper)."""
    kappa2: float = 1.0
    """κ₂ [m], softness of the lateral edge (our choice; not in the paper)."""
    c_base: float = 0.5
    """c_base, the base activation of W_risk (paper: 0.5, also in its risk-gate metric)."""
    risk_hidden: int = 64
    """Hidden width of the risk MLP F_mlp (our choice; not in the paper)."""
    risk_input: Literal["paper", "conflict_ttc"] = "paper"
    """r_risk: "paper" = [v, |Δd_lat|, d_front, Δv]; "conflict_ttc" appends the conflict TTC's
    urgency s / (s + TTC) (our addition, docs/notes/risk.md: d_front and Δv see only the
    leader on the route, not a crossing or merging vehicle). Only F_mlp's input width changes."""
    ttc_scale: float = 2.5
    """s [s] of the urgency s / (s + TTC): 1 at contact, 0.5 at the paper's 2.5 s
    near-collision margin, ~0.02 at the 100 s cap (a bounded input with no dataset statistics)."""

    def __post_init__(self) -> None:
        if self.risk_input not in ("paper", "conflict_ttc"):
            raise ValueError(f"rgse.risk_input: must be 'paper' or 'conflict_ttc', got "
                             f"{self.risk_input!r}")
        if self.ttc_scale <= 0:
            raise ValueError(f"rgse.ttc_scale: must be > 0, got {self.ttc_scale}")


def ttc_urgency(observations: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, obs) raw observations -> (B, 1) urgency s / (s + conflict TTC) in (0, 1]."""
    ttc = conflict_ttc(observations)
    return (scale / (scale + ttc)).unsqueeze(-1)


@dataclass(frozen=True)
class CMCMConfig:
    """Cross-modal contextual modulator (paper eqs. cmcm_gate, cmcm_fusion)."""

    enabled: bool = True
    """False: PlainFusion stand-in (ablation rows B, C)."""
    heads: int = 4
    """Self-attention heads over the condition tokens (our choice; not in the paper)."""
    reduction: int = 4
    """Bottleneck ratio of the channel attention block M_channel (CBAM's r, our choice)."""


@dataclass(frozen=True)
class RHDifConfig:
    """Widths of the denoiser (the paper gives none; chosen for ≤ 10 ms decisions, see notes)."""

    width: int = 128
    """D, the token / latent width."""
    hidden: int = 256
    """Width of the residual backbone after the fusion."""
    blocks: int = 2
    """Residual blocks (LayerNorm → Linear → SiLU → Linear) in the backbone."""
    time_dim: int = 32
    """Sinusoidal time-embedding width."""


class Encoded(NamedTuple):
    """What `RHDif.encode_full` returns: the context and the per-state diagnostics."""

    context: torch.Tensor
    """(B, D) W_fuse Φ(C') (or its stand-in)."""
    risk_gate: torch.Tensor | None
    """(B, modalities, D) W_risk = σ(MLP(r_risk)) + c_base; None without RGSE."""
    spatial_gate: torch.Tensor | None
    """(B, modalities) CMCM's spatial gate on the context tokens; None without CMCM."""


class Dense(nn.Module):
    """A linear layer storing its weight as (in, out), so x @ W is one addmm with no transpose.

    Same initialisation as nn.Linear; why the (in, out) layout: docs/notes/didrive.md.
    """

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            return torch.addmm(self.bias, x, self.weight)
        return torch.matmul(x, self.weight) + self.bias


def _two_layer(in_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(Dense(in_dim, out_dim), nn.SiLU(), Dense(out_dim, out_dim))


def _blocks(spec: Spec) -> dict[str, tuple[int, int]]:
    missing = [name for name in MODALITIES if name not in spec.layout]
    if missing:
        raise ValueError(f"RHDif needs the observation blocks {list(MODALITIES)}; "
                         f"the spec's layout lacks {missing}")
    return {name: tuple(spec.layout[name]) for name in MODALITIES}  # type: ignore[misc]


def geometric_gate(
    dx: torch.Tensor, dy: torch.Tensor, config: RGSEConfig
) -> torch.Tensor:
    """M_geo per vehicle from raw ego-frame offsets in metres (paper eq. geo_gate), in [0, 1)."""
    longitudinal = torch.sigmoid((config.tau_long - dx) / config.kappa1)
    lateral = torch.sigmoid((config.tau_lat - dy.abs()) / config.kappa2)
    return longitudinal * lateral * (dx > 0).to(dx.dtype)


class RGSE(nn.Module):
    """Raw observations -> risk-modulated tokens Z̃_ctx (B, 5, D) and W_risk (B, 5, D)."""

    def __init__(self, spec: Spec, width: int, config: RGSEConfig) -> None:
        super().__init__()
        self.config = config
        self.blocks = _blocks(spec)
        self.plain_names = tuple(name for name in MODALITIES if name != "vehicles")
        self.encoders = nn.ModuleDict(
            {name: _two_layer(b - a, width) for name, (a, b) in self.blocks.items()
             if name != "vehicles"}
        )
        start, stop = self.blocks["vehicles"]
        if (stop - start) % 4:
            raise ValueError("RGSE: the vehicles block must hold (dx, dy, dvx, dvy) per vehicle")
        self.vehicle_encoder = _two_layer(4, width)
        self.type_embedding = nn.Parameter(0.02 * torch.randn(len(MODALITIES), width))
        extra = 1 if config.risk_input == "conflict_ttc" else 0
        self.risk_mlp = nn.Sequential(
            Dense(len(RISK_INPUTS) + extra, config.risk_hidden),
            nn.SiLU(),
            Dense(config.risk_hidden, len(MODALITIES) * width),
        )
        self.risk_index = [index for _, index in RISK_INPUTS]
        self.abs_column = [i for i, (name, _) in enumerate(RISK_INPUTS) if name.startswith("abs")]

    def forward(
        self, raw: torch.Tensor, normed: torch.Tensor, std: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = {name: self.encoders[name](normed[:, a:b])
                  for name, (a, b) in self.blocks.items() if name != "vehicles"}
        start, stop = self.blocks["vehicles"]
        vehicles_raw = raw[:, start:stop].unflatten(-1, (-1, 4))
        gate = geometric_gate(vehicles_raw[..., 0], vehicles_raw[..., 1], self.config)
        features = self.vehicle_encoder(normed[:, start:stop].unflatten(-1, (-1, 4)))
        tokens["vehicles"] = (gate.unsqueeze(-1) * features).sum(1)
        z_ctx = torch.stack([tokens[name] for name in MODALITIES], 1) + self.type_embedding
        # r_risk in normalised units; |Δd_lat| is the raw absolute offset over its std.
        risk = normed[:, self.risk_index].clone()
        for column in self.abs_column:
            index = self.risk_index[column]
            risk[:, column] = raw[:, index].abs() / std[index]
        if self.config.risk_input == "conflict_ttc":
            risk = torch.cat([risk, ttc_urgency(raw, self.config.ttc_scale)], -1)
        risk_gate = torch.sigmoid(self.risk_mlp(risk)).unflatten(-1, z_ctx.shape[1:])
        w_risk = risk_gate + self.config.c_base
        return z_ctx * w_risk, w_risk


class PlainTokens(nn.Module):
    """RGSE stand-in: one projection per modality block, nothing risk- or geometry-aware."""

    def __init__(self, spec: Spec, width: int) -> None:
        super().__init__()
        self.blocks = _blocks(spec)
        self.encoders = nn.ModuleDict(
            {name: _two_layer(b - a, width) for name, (a, b) in self.blocks.items()}
        )

    def forward(
        self, raw: torch.Tensor, normed: torch.Tensor, std: torch.Tensor
    ) -> tuple[torch.Tensor, None]:
        tokens = [self.encoders[name](normed[:, a:b]) for name, (a, b) in self.blocks.items()]
        return torch.stack(tokens, 1), None


class ChannelSpatialGate(nn.Module):
    """Φ(X) = X ⊙ σ(M_channel(X)) ⊙ σ(M_spatial(Pool(X))) for X of shape (N, T, D) (CBAM-style).

    M_channel: an MLP of the token-pooled [mean, max] descriptor (N, 2D) -> (N, 1, D).
    M_spatial: a linear map of the channel-pooled [mean, max] map (N, T, 2) -> (N, T, 1).
    Returns Φ(X) and the spatial gate (N, T).
    """

    def __init__(self, tokens: int, width: int, reduction: int) -> None:
        super().__init__()
        self.channel = nn.Sequential(
            Dense(2 * width, width // reduction), nn.SiLU(), Dense(width // reduction, width)
        )
        self.spatial = Dense(2 * tokens, tokens)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        descriptor = torch.cat([x.mean(1), x.amax(1)], -1)
        channel = torch.sigmoid(self.channel(descriptor)).unsqueeze(1)
        pooled = torch.stack([x.mean(-1), x.amax(-1)], -1).flatten(1)
        spatial = torch.sigmoid(self.spatial(pooled))
        return x * channel * spatial.unsqueeze(-1), spatial


class LatentGate(nn.Module):
    """Φ for the single-token action latent Y (N, D): the same operator with T = 1, fused.

    With one token, mean = max = Y over tokens, so M_channel sees cat(Y, Y); that is folded
    into one Linear of Y (same function class, half the work per denoising step).
    """

    def __init__(self, width: int, reduction: int) -> None:
        super().__init__()
        self.channel = nn.Sequential(
            Dense(width, width // reduction), nn.SiLU(), Dense(width // reduction, width)
        )
        self.spatial = Dense(2, 1)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        pooled = torch.stack([y.mean(-1), y.amax(-1)], -1)
        return y * torch.sigmoid(self.channel(y)) * torch.sigmoid(self.spatial(pooled))


class CMCM(nn.Module):
    """Self-attention over the tokens, Φ on C' and on Y, Z_out = W_fuse Φ(C') + W_self Φ(Y) + Y."""

    def __init__(self, width: int, config: CMCMConfig) -> None:
        super().__init__()
        tokens = len(MODALITIES)
        self.norm = nn.LayerNorm(width)
        self.attention = nn.MultiheadAttention(width, config.heads, batch_first=True)
        self.context_gate = ChannelSpatialGate(tokens, width, config.reduction)
        self.w_fuse = Dense(tokens * width, width)
        self.latent_gate = LatentGate(width, config.reduction)
        self.w_self = Dense(width, width)

    def context(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """C -> (W_fuse Φ(C') (B, D), spatial gate (B, T)); once per state."""
        normed = self.norm(tokens)
        attended = tokens + self.attention(normed, normed, normed, need_weights=False)[0]
        gated, spatial = self.context_gate(attended)
        return self.w_fuse(gated.flatten(1)), spatial

    def fuse(self, latent: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return context + self.w_self(self.latent_gate(latent)) + latent


class PlainFusion(nn.Module):
    """CMCM stand-in: context = Linear(flatten(C)), Z_out = context + Y."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.flat_context = Dense(len(MODALITIES) * width, width)

    def context(self, tokens: torch.Tensor) -> tuple[torch.Tensor, None]:
        return self.flat_context(tokens.flatten(1)), None

    def fuse(self, latent: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return context + latent


class ResidualBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.inner = Dense(width, width)
        self.outer = Dense(width, width)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.outer(F.silu(self.inner(self.norm(h))))


class RHDif(nn.Module):
    """The conditional denoiser (meets `didrive.algorithms.diffusion.Denoiser`)."""

    def __init__(
        self,
        spec: Spec,
        normalize: nn.Module,
        config: RHDifConfig,
        rgse: RGSEConfig,
        cmcm: CMCMConfig,
    ) -> None:
        super().__init__()
        width = config.width
        self.act_dim = spec.act_dim
        # The normaliser is owned by the agent; keep a reference outside the module tree so its
        # buffers are not duplicated in this module's state dict.
        self._normalize = [normalize]
        self.tokens: RGSE | PlainTokens = (
            RGSE(spec, width, rgse) if rgse.enabled else PlainTokens(spec, width)
        )
        self.fusion: CMCM | PlainFusion = CMCM(width, cmcm) if cmcm.enabled else PlainFusion(width)
        self.time = SinusoidalEmbedding(config.time_dim, hidden=config.time_dim,
                                        activation=nn.SiLU, linear=Dense)
        self.latent_in = Dense(spec.act_dim + config.time_dim, width)
        self.trunk_in = Dense(width, config.hidden)
        self.trunk = nn.Sequential(*(ResidualBlock(config.hidden) for _ in range(config.blocks)))
        self.head_norm = nn.LayerNorm(config.hidden)
        self.head = Dense(config.hidden, spec.act_dim)

    # -- the state side, once per state ----------------------------------------------------------

    def encode_full(self, observations: torch.Tensor) -> Encoded:
        normalizer = self._normalize[0]
        normed = normalizer(observations)
        tokens, risk_gate = self.tokens(observations, normed, normalizer.std)
        context, spatial = self.fusion.context(tokens)
        return Encoded(context, risk_gate, spatial)

    def encode(self, observations: torch.Tensor) -> torch.Tensor:
        """Raw observations (B, obs) -> context (B, D)."""
        return self.encode_full(observations).context

    # -- the action side, every denoising step ---------------------------------------------------

    def _backbone(self, latent: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        h = self.trunk(self.trunk_in(self.fusion.fuse(latent, context)))
        return self.head(F.silu(self.head_norm(h))).float()

    def forward(self, noisy: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """(N, act), (N,) step indices, (N, D) context -> predicted noise (N, act)."""
        latent = self.latent_in(torch.cat([noisy, self.time(t)], -1))
        return self._backbone(latent, context)
