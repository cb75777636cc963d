"""Networks shared by every algorithm: MLPs, batched critic ensembles, actors, EMA targets.

Every network returns float32, also when its matmuls ran in bf16 under mixed-precision
training (`AgentBase.autocast`): `.float()` of a float32 tensor is the tensor itself.

The critic ensemble keeps its M members' weights stacked as (M, in, out) tensors and evaluates
them with one `baddbmm` per layer, so 16 critics cost about one wide matmul rather than 16
modules in a Python loop.
"""

from __future__ import annotations

import copy
import functools
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import nn

Activation = Literal["relu", "mish", "silu", "gelu", "tanh"]
_ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    # In place: ReLU's backward needs only its output, and what it overwrites (a linear's or a
    # LayerNorm's fresh output) is needed by no backward, so no extra activation is allocated.
    "relu": functools.partial(nn.ReLU, inplace=True),
    "mish": nn.Mish,
    "silu": nn.SiLU,
    "gelu": nn.GELU,
    "tanh": nn.Tanh,
}


@dataclass(frozen=True)
class MLPConfig:
    """A plain MLP's shape (hidden widths, activation, optional LayerNorm after each linear)."""

    hidden: tuple[int, ...] = (256, 256)
    activation: Activation = "relu"
    layer_norm: bool = False


def mlp(in_dim: int, out_dim: int, config: MLPConfig | None = None) -> nn.Sequential:
    """Linear -> [LayerNorm] -> activation for each hidden width, then a linear head."""
    config = config or MLPConfig()
    layers: list[nn.Module] = []
    width = in_dim
    for hidden in config.hidden:
        layers.append(nn.Linear(width, hidden))
        if config.layer_norm:
            layers.append(nn.LayerNorm(hidden))
        layers.append(_ACTIVATIONS[config.activation]())
        width = hidden
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """M independent linear layers applied at once: (M, B, in) -> (M, B, out)."""

    def __init__(self, members: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim))
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init, per member
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """M MLPs of one shape with stacked weights; input (B, in) or (M, B, in), output (M, B, out)."""

    def __init__(self, members: int, in_dim: int, out_dim: int, config: MLPConfig) -> None:
        super().__init__()
        self.members = members
        widths = [in_dim, *config.hidden]
        self.hidden = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in itertools.pairwise(widths)
        )
        self.norms = nn.ModuleList(
            nn.LayerNorm(width) if config.layer_norm else nn.Identity() for width in config.hidden
        )
        self.activation = _ACTIVATIONS[config.activation]()
        self.head = EnsembleLinear(members, widths[-1], out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        for linear, norm in zip(self.hidden, self.norms, strict=True):
            x = self.activation(norm(linear(x)))
        return self.head(x).float()  # float32 even under autocast (AgentBase.autocast)


class CriticEnsemble(nn.Module):
    """Q_1..Q_M(s, a) from one batched network: forward returns (M, B)."""

    def __init__(self, obs_dim: int, act_dim: int, members: int, config: MLPConfig) -> None:
        super().__init__()
        self.members = members
        self.net = EnsembleMLP(members, obs_dim + act_dim, 1, config)

    def forward(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observations, actions], dim=-1)).squeeze(-1)

    @property
    def dtype(self) -> torch.dtype:
        return cast(EnsembleLinear, self.net.hidden[0]).weight.dtype

    def state_part(self, observations: torch.Tensor) -> torch.Tensor:
        """Layer 1's state columns and bias, W_s s + b, for (B, obs): (M, B, H). Adding an
        action's part a W_a gives layer 1's pre-activation on (s, a)."""
        first = cast(EnsembleLinear, self.net.hidden[0])
        obs_dim = observations.shape[-1]
        return torch.baddbmm(first.bias, observations.expand(self.members, -1, -1),
                             first.weight[:, :obs_dim])

    def action_columns(self, obs_dim: int) -> torch.Tensor:
        """Layer 1's action columns W_a: (M, act, H)."""
        return cast(EnsembleLinear, self.net.hidden[0]).weight[:, obs_dim:]

    def member_q(self, index: int, observations: torch.Tensor, actions: torch.Tensor,
                 detach_weights: bool = False) -> torch.Tensor:
        """Q_index(s, a), (B,); with `detach_weights` its gradient reaches the inputs only
        (an actor's loss through a critic it does not train)."""
        net = self.net
        x = torch.cat([observations, actions], dim=-1)
        for layer, norm in zip(net.hidden, net.norms, strict=True):
            linear = cast(EnsembleLinear, layer)
            weight, bias = _held(linear.weight[index], detach_weights), _held(
                linear.bias[index], detach_weights)
            x = net.activation(_normed(norm, torch.addmm(bias, x, weight), detach_weights))
        head = cast(EnsembleLinear, net.head)
        return torch.addmm(_held(head.bias[index], detach_weights), x,
                           _held(head.weight[index], detach_weights)).float().squeeze(-1)

    def q_of_actions(self, state_part: torch.Tensor, actions: torch.Tensor,
                     detach_weights: bool = False, chunk_rows: int | None = None
                     ) -> torch.Tensor:
        """Q_m(s_b, a_bk) of K actions per state, (M, B, K), from `state_part(s)` (M, B, H)
        and actions (B, K, act): the forward on every (s_b, a_bk) with layer 1's state part
        computed once per state and its action part a W_a added per action. With
        `detach_weights` the gradient reaches the state part and the actions only.
        `chunk_rows` runs the actions through in chunks of about that many rows per member
        (rows are independent: only the order in which weight gradients are summed changes),
        so that each chunk's activations stay in cache (docs/notes/baselines-q.md)."""
        batch, count = actions.shape[:2]
        per_chunk = count if chunk_rows is None else max(1, chunk_rows // batch)
        if per_chunk < count:
            return torch.cat([self.q_of_actions(state_part, actions[:, start:start + per_chunk],
                                                detach_weights)
                              for start in range(0, count, per_chunk)], dim=-1)
        net = self.net
        members, act_dim = self.members, actions.shape[2]
        first = cast(EnsembleLinear, net.hidden[0])
        action_part = torch.matmul(actions.reshape(1, batch * count, act_dim),
                                   _held(first.weight[:, -act_dim:], detach_weights))
        x = (state_part.unsqueeze(2) + action_part.view(members, batch, count, -1)).view(
            members, batch * count, -1)
        for index, norm in enumerate(net.norms):
            if index:
                layer = cast(EnsembleLinear, net.hidden[index])
                x = torch.baddbmm(_held(layer.bias, detach_weights), x,
                                  _held(layer.weight, detach_weights))
            x = net.activation(_normed(norm, x, detach_weights))
        head = cast(EnsembleLinear, net.head)
        q = torch.baddbmm(_held(head.bias, detach_weights), x, _held(head.weight, detach_weights))
        return q.view(members, batch, count).float()

    def forward_repeated(
        self, observations: torch.Tensor, actions: torch.Tensor,
        action_weight: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q of r actions per state: (B, obs) and (B·r, act) grouped by state -> (M, B·r).

        Equals `forward(repeat_rows(observations, r), actions)`, but layer 1's state part
        W_s s + b is computed once per state and the action part added per action, so the
        widest matmul costs B instead of B·r rows. `action_weight` (M, act, H) replaces layer
        1's action columns (DiDrive passes its action copies summed into one); ReLU runs in
        place (its backward needs only its output).
        """
        net = self.net
        obs_dim = observations.shape[1]
        repeats = actions.shape[0] // max(observations.shape[0], 1)
        members = net.members
        state_part = self.state_part(observations)
        weight = self.action_columns(obs_dim) if action_weight is None else action_weight
        x = torch.bmm(actions.unsqueeze(0).expand(members, -1, -1), weight)  # (M, B·r, H)
        # Each state's part added to its r rows by broadcasting (no repeated copy of it).
        x.view(members, observations.shape[0], repeats, x.shape[-1]).add_(state_part.unsqueeze(2))
        relu = isinstance(net.activation, nn.ReLU)
        for index, norm in enumerate(net.norms):
            if index:
                x = net.hidden[index](x)
            x = norm(x)
            x = torch.relu_(x) if relu else net.activation(x)
        return net.head(x).float().squeeze(-1)


def _held(weight: torch.Tensor, detach: bool) -> torch.Tensor:
    """`weight`, detached when a loss goes through a network it does not train."""
    return weight.detach() if detach else weight


def _normed(norm: nn.Module, x: torch.Tensor, detach_weights: bool) -> torch.Tensor:
    """`norm(x)`; a LayerNorm's affine weights detached with `detach_weights`."""
    if detach_weights and isinstance(norm, nn.LayerNorm):
        return F.layer_norm(x, norm.normalized_shape, _held(norm.weight, True),
                            _held(norm.bias, True), norm.eps)
    return norm(x)


class ValueNet(nn.Module):
    """V(s): (B, obs) -> (B,)."""

    def __init__(self, obs_dim: int, config: MLPConfig) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 1, config)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.net(observations).float().squeeze(-1)


class DeterministicActor(nn.Module):
    """a = max_action * tanh(MLP(s)) (TD3-BC)."""

    def __init__(self, obs_dim: int, act_dim: int, config: MLPConfig) -> None:
        super().__init__()
        self.net = mlp(obs_dim, act_dim, config)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(observations).float())


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class GaussianActor(nn.Module):
    """Gaussian policy with a state-dependent std, optionally tanh-squashed (CQL/SAC style).

    `squash=False` with `tanh_mean=True` is IQL's and OptiDICE's actor: N(tanh(μ), σ) whose
    log-likelihood of dataset actions is well defined at the action bounds.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, config: MLPConfig, *, squash: bool, tanh_mean: bool
    ) -> None:
        super().__init__()
        self.squash = squash
        self.tanh_mean = tanh_mean
        self.act_dim = act_dim
        self.net = mlp(obs_dim, 2 * act_dim, config)

    def distribution(self, observations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(observations).float().chunk(2, dim=-1)
        if self.tanh_mean:
            mean = torch.tanh(mean)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def log_prob(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log π(a|s) of given actions, (B,); squashed actors invert the tanh (clipped)."""
        mean, log_std = self.distribution(observations)
        if self.squash:
            clipped = actions.clamp(-1 + 1e-6, 1 - 1e-6)
            pre = torch.atanh(clipped)
            return _normal_log_prob(pre, mean, log_std) - _tanh_log_det(pre)
        return _normal_log_prob(actions, mean, log_std)

    def sample(
        self, observations: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample and its log-probability, (B, act), (B,)."""
        noise = torch.randn((*observations.shape[:-1], self.act_dim), generator=generator)
        noise = noise.to(observations.device)
        return self.sample_from(observations, noise)

    def sample_from(
        self, observations: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`sample` with its standard normal draws given, (B, act), for pure loss functions."""
        mean, log_std = self.distribution(observations)
        pre = mean + noise * log_std.exp()
        log_prob = _normal_log_prob(pre, mean, log_std)
        if not self.squash:
            return pre.clamp(-1.0, 1.0), log_prob
        return torch.tanh(pre), log_prob - _tanh_log_det(pre)

    def mode(self, observations: torch.Tensor) -> torch.Tensor:
        mean, _ = self.distribution(observations)
        return torch.tanh(mean) if self.squash else mean.clamp(-1.0, 1.0)


def _normal_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    z = (x - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def _tanh_log_det(pre: torch.Tensor) -> torch.Tensor:
    """log |d tanh(u)/du| summed over action dims, in the numerically stable form."""
    return (2.0 * (math.log(2.0) - pre - F.softplus(-2.0 * pre))).sum(-1)


def frozen_copy(module: nn.Module) -> nn.Module:
    """A copy for targets / EMA: same weights, no gradients."""
    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, decay: float) -> None:
    """target <- decay * target + (1 - decay) * online, parameter by parameter (and buffers copied).

    Polyak target updates with τ are `ema_update(target, online, 1 - τ)`.
    """
    target_params: list[torch.Tensor] = list(target.parameters())
    online_params: list[torch.Tensor] = list(online.parameters())
    torch._foreach_lerp_(target_params, online_params, 1.0 - decay)
    for target_buffer, online_buffer in zip(target.buffers(), online.buffers(), strict=True):
        target_buffer.copy_(online_buffer)


class SinusoidalEmbedding(nn.Module):
    """Diffusion time t (float, any shape (B,)) -> (B, dim) sin/cos features then a small MLP:
    linear -> activation -> linear through `hidden` units (2·dim and Mish by default, the
    baselines' choice; RHDif uses dim, SiLU and its (in, out) `Dense` layers)."""

    freqs: torch.Tensor

    def __init__(
        self, dim: int, max_period: float = 10000.0, *, hidden: int | None = None,
        activation: Callable[[], nn.Module] = nn.Mish,
        linear: Callable[[int, int], nn.Module] = nn.Linear,
    ) -> None:
        super().__init__()
        half = dim // 2
        hidden = 2 * dim if hidden is None else hidden
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs)
        self.proj = nn.Sequential(linear(2 * half, hidden), activation(), linear(hidden, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t.float().unsqueeze(-1) * self.freqs
        return self.proj(torch.cat([angles.sin(), angles.cos()], dim=-1))


def clip_grad(parameters: Sequence[nn.Parameter] | nn.Module, max_norm: float | None) -> float:
    """Clip the gradient norm when max_norm is set; returns the norm before clipping (or 0)."""
    params = list(parameters.parameters()) if isinstance(parameters, nn.Module) else parameters
    if max_norm is None:
        return 0.0
    return float(torch.nn.utils.clip_grad_norm_(params, max_norm))
