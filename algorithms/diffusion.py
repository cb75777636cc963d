"""The action diffusion model shared by DiDrive, QGPO and Diffusion-QL: schedule, loss, samplers.

Built from plugs (as CleanDiffuser does): a *denoiser* predicts the noise ε(a_t, t, context), a
state *context* is computed once per state by `denoiser.encode(obs)` and reused by every
denoising step and candidate, and an optional *guidance* function g(a_t, t) adds
scale · ∇_a g to the score (classifier guidance: ε̂ = ε − scale · sqrt(1 − ᾱ_t) · ∇_a g).

Discrete VP schedule with K steps (Diffusion-QL's discretisation of the linear VP-SDE,
β(t) from beta_min to beta_max). Samplers: DDPM ancestral over all K steps (the paper's K = 15),
or DDIM (deterministic, η = 0) over a strided subset of the same steps, as a fast option.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import torch
import torch.nn.functional as F
from torch import nn

from didrive.algorithms.nets import MLPConfig, SinusoidalEmbedding, mlp

Guidance = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""g(a_t, t) -> (N,) guidance energy of noisy actions at step indices t (N,)."""
GuidanceGrad = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(a_t, t) -> (N, act) ∇_a g given directly (no autograd: works under torch.inference_mode)."""


@dataclass(frozen=True)
class DiffusionConfig:
    """Noise schedule and sampler."""

    steps: int = 15
    """K, the denoising steps (the paper's 15; QGPO and Diffusion-QL use the same K)."""
    beta_min: float = 0.1
    beta_max: float = 10.0
    sampler: Literal["ddpm", "ddim"] = "ddpm"
    """ddpm: ancestral sampling over all K steps; ddim: deterministic over `sample_steps`."""
    sample_steps: int | None = None
    """Steps the DDIM sampler takes (≤ K, strided); None means K."""
    clip_denoised: bool = True
    """Clip the predicted a_0 to the action box at every step (Diffusion-QL does)."""

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"diffusion.steps must be >= 1, got {self.steps}")
        if not 0 < self.beta_min < self.beta_max:
            raise ValueError("diffusion: need 0 < beta_min < beta_max")
        if self.sample_steps is not None and not 1 <= self.sample_steps <= self.steps:
            raise ValueError(f"diffusion.sample_steps must be in [1, {self.steps}]")


class Denoiser(Protocol):
    """ε-prediction network with a per-state context computed once."""

    def encode(self, observations: torch.Tensor) -> torch.Tensor:
        """Raw observations (B, obs) -> context (B, ...) reused by every step."""
        ...

    def __call__(self, noisy: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """(N, act), (N,) step indices, (N, ...) context -> predicted noise (N, act)."""
        ...


class Diffusion(nn.Module):
    """Schedule buffers plus the training loss and the samplers (no learnable weights)."""

    sqrt_alpha_bars: torch.Tensor
    sqrt_one_minus_alpha_bars: torch.Tensor

    def __init__(self, config: DiffusionConfig, act_dim: int) -> None:
        super().__init__()
        self.config = config
        self.act_dim = act_dim
        k = config.steps
        t = torch.arange(1, k + 1, dtype=torch.float64)
        alphas = torch.exp(
            -config.beta_min / k - 0.5 * (config.beta_max - config.beta_min) * (2 * t - 1) / k**2
        )
        betas = 1.0 - alphas
        alpha_bars = torch.cumprod(alphas, 0)
        self.register_buffer("sqrt_alpha_bars", alpha_bars.sqrt().float())
        self.register_buffer("sqrt_one_minus_alpha_bars", (1 - alpha_bars).sqrt().float())
        # Python floats for the sampler: indexing buffers per step costs more than the maths.
        self._alphas = alphas.tolist()
        self._betas = betas.tolist()
        self._alpha_bars = alpha_bars.tolist()
        # The steps the sampler visits, a Python list (no tensor op inside a compiled chain).
        self._visits: list[int] = (
            torch.linspace(k - 1, 0, config.sample_steps or k).round().long().tolist()
            if config.sampler == "ddim" else list(range(k - 1, -1, -1)))

    @property
    def steps(self) -> int:
        return self.config.steps

    def visits(self) -> list[int]:
        """The step indices the sampler visits, K−1 down to 0: all K for DDPM, `sample_steps`
        of them (strided) for DDIM."""
        return list(self._visits)

    def perturb(
        self, actions: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Forward process at uniform random steps: (a_t, t, ε) with a_t ~ q(a_t | a_0)."""
        t, noise = self.draw(actions, generator)
        return self.perturb_with(actions, t, noise), t, noise

    def draw(
        self, actions: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The random part of `perturb`: a uniform step t and ε ~ N(0, I) per action row."""
        t = torch.randint(0, self.steps, (actions.shape[0],), generator=generator)
        noise = torch.randn(actions.shape, generator=generator, dtype=actions.dtype)
        return t.to(actions.device), noise.to(actions.device)

    def perturb_with(
        self, actions: torch.Tensor, t: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """a_t = √ᾱ_t a_0 + √(1 - ᾱ_t) ε for given (t, ε) (`draw`), for pure loss functions."""
        return (
            self.sqrt_alpha_bars[t, None] * actions
            + self.sqrt_one_minus_alpha_bars[t, None] * noise
        )

    def loss(
        self,
        denoiser: Denoiser,
        actions: torch.Tensor,
        context: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The behaviour-cloning ε-matching loss, per sample (B,)."""
        t, noise = self.draw(actions, generator)
        return self.loss_with(denoiser, actions, context, t, noise)

    def loss_with(
        self,
        denoiser: Denoiser,
        actions: torch.Tensor,
        context: torch.Tensor,
        t: torch.Tensor,
        noise: torch.Tensor,
    ) -> torch.Tensor:
        """`loss` for given (t, ε) (`draw`), per sample (B,)."""
        noisy = self.perturb_with(actions, t, noise)
        return F.mse_loss(denoiser(noisy, t, context), noise, reduction="none").mean(-1)

    def sample(
        self,
        denoiser: Denoiser,
        context: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        guidance: Guidance | None = None,
        guidance_scale: float = 0.0,
        guidance_grad: GuidanceGrad | None = None,
    ) -> torch.Tensor:
        """Actions (N, act) for contexts (N, ...); differentiable when called with grad enabled.

        With guidance, ∇_a g is taken per step under `torch.enable_grad()` and detached, so
        guided sampling also works inside `torch.no_grad()`. `guidance_grad`, when given, is
        used instead of autograd on `guidance` (an analytic gradient; also fine under
        `torch.inference_mode()`).
        """
        steering: Guidance | _GradientOnly | None = (
            _GradientOnly(guidance_grad) if guidance_grad is not None else guidance)
        n, device = context.shape[0], context.device
        noise = [z.to(device) for z in self.sampling_noise(n, generator)]

        def eps(x: torch.Tensor, step: int) -> torch.Tensor:
            t = torch.full((n,), step, dtype=torch.long, device=device)
            return self._guided_eps(denoiser, x, t, context, steering, guidance_scale, step)

        return self.denoise(noise, eps)

    def sampling_noise(
        self, rows: int, generator: torch.Generator | None = None
    ) -> list[torch.Tensor]:
        """Every draw of one reverse chain, in order: x_K ~ N(0, I), then (DDPM) the noise of
        each step above 0. Drawn up front, so a chain is a pure function of them (`denoise`)."""
        draws = self.steps if self.config.sampler != "ddim" else 1
        return [torch.randn((rows, self.act_dim), generator=generator, dtype=torch.float32)
                for _ in range(draws)]

    def denoise(
        self, noise: Sequence[torch.Tensor], eps: Callable[[torch.Tensor, int], torch.Tensor]
    ) -> torch.Tensor:
        """The reverse chain from `sampling_noise`'s draws: at each visited step, ε̂ =
        eps(a_t, step) (the denoiser, guided or not) and `reverse_step`; clipped to the box."""
        x = noise[0]
        visits = self.visits()
        for i, step in enumerate(visits):
            to = visits[i + 1] if i + 1 < len(visits) else -1
            z = noise[i + 1] if self.config.sampler != "ddim" and step > 0 else None
            x = self.reverse_step(x, eps(x, step), step, to, z)
        return x.clamp(-1.0, 1.0)

    def reverse_step(
        self, x: torch.Tensor, eps: torch.Tensor, step: int, to: int,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """a_t at `step` -> a at step `to` (−1: a_0) given the predicted noise ε̂.

        â_0 = (a_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t, clipped with `clip_denoised`. DDPM: the posterior
        mean β_t √ᾱ_{t−1} / (1 − ᾱ_t) â_0 + (1 − ᾱ_{t−1}) √α_t / (1 − ᾱ_t) a_t, plus
        √(β_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t)) z where `noise` z is given (every step above 0).
        DDIM (η = 0): √ᾱ_to â_0 + √(1 − ᾱ_to) ε, ε re-derived from â_0. The in-place ops act on
        fresh tensors whose values no backward needs, so the step stays differentiable.
        """
        ab = self._alpha_bars[step]
        ab_prev = self._alpha_bars[to] if to >= 0 else 1.0
        x0 = torch.sub(x, eps, alpha=math.sqrt(1.0 - ab)).mul_(1.0 / math.sqrt(ab))
        if self.config.clip_denoised:
            x0 = x0.clamp(-1.0, 1.0)
        if self.config.sampler == "ddim":
            eps = torch.sub(x, x0, alpha=math.sqrt(ab)).mul_(1.0 / math.sqrt(1.0 - ab))
            return x0.mul_(math.sqrt(ab_prev)).add_(eps, alpha=math.sqrt(1.0 - ab_prev))
        beta = self._betas[step]
        mean = x0.mul_(beta * math.sqrt(ab_prev) / (1.0 - ab)).add_(
            x, alpha=(1.0 - ab_prev) * math.sqrt(self._alphas[step]) / (1.0 - ab))
        if noise is None:
            return mean
        return mean.add_(noise, alpha=math.sqrt(beta * (1.0 - ab_prev) / (1.0 - ab)))

    def guide(
        self, eps: torch.Tensor, grad: torch.Tensor, step: int, scale: float
    ) -> torch.Tensor:
        """Classifier guidance: ε̂ = ε − scale · √(1 − ᾱ_t) · ∇_a g."""
        return torch.sub(eps, grad, alpha=scale * math.sqrt(1.0 - self._alpha_bars[step]))

    def _guided_eps(
        self,
        denoiser: Denoiser,
        x: torch.Tensor,
        t: torch.Tensor,
        context: torch.Tensor,
        guidance: Guidance | _GradientOnly | None,
        scale: float,
        step: int,
    ) -> torch.Tensor:
        eps = denoiser(x, t, context)
        if guidance is None or scale == 0.0:
            return eps
        if isinstance(guidance, _GradientOnly):
            return self.guide(eps, guidance.grad(x, t), step, scale)
        with torch.inference_mode(False), torch.enable_grad():  # also when acting in it
            probe = x.detach().clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(guidance(probe, t.clone()).sum(), probe)
        return self.guide(eps, grad, step, scale)


@dataclass(frozen=True)
class _GradientOnly:
    """Wraps a GuidanceGrad so the samplers can tell it from an energy Guidance."""

    grad: GuidanceGrad


def repeat_rows(x: torch.Tensor, times: int) -> torch.Tensor:
    """(B, ...) -> (B * times, ...) with each row repeated `times` times in a block."""
    return x.repeat_interleave(times, dim=0)


@dataclass(frozen=True)
class MLPDenoiserConfig:
    """Diffusion-QL's noise network: concat(a_t, time embedding, state) -> MLP."""

    time_dim: int = 16
    net: MLPConfig = field(
        default_factory=lambda: MLPConfig(hidden=(256, 256, 256), activation="mish")
    )


class MLPDenoiser(nn.Module):
    """ε(a_t, t, s) as one MLP; the context is the normalised state."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: MLPDenoiserConfig,
        normalize: Callable[[torch.Tensor], torch.Tensor],
    ) -> None:
        super().__init__()
        self.normalize = normalize
        self.time = SinusoidalEmbedding(config.time_dim)
        self.net = mlp(act_dim + config.time_dim + obs_dim, act_dim, config.net)

    def encode(self, observations: torch.Tensor) -> torch.Tensor:
        return self.normalize(observations)

    def forward(self, noisy: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([noisy, self.time(t), context], dim=-1)).float()


@dataclass(frozen=True)
class GuidanceNetConfig:
    """g(s, a_t, t) (DiDrive's in-sample guidance, QGPO's energy): Diffusion-DICE's 4×256 SiLU."""

    time_dim: int = 32
    net: MLPConfig = field(
        default_factory=lambda: MLPConfig(hidden=(256, 256, 256, 256), activation="silu")
    )
    action_repeat: int = 1
    """The noisy action enters as this many copies side by side (1: the references' plain
    [s, a_t, t]). The critics' `critic_action_repeat` reason applies: next to a 307-dim state
    the 2 action inputs get a small share of Adam's step, and a net can fit its target through
    the state alone; r copies give the action r times the step (docs/notes/didrive.md)."""

    def __post_init__(self) -> None:
        if self.action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {self.action_repeat}")


class GuidanceNet(nn.Module):
    """Scalar energy of a noisy action: (N, obs) normalised states, (N, act), (N,) -> (N,).

    Input [s, a_t × action_repeat, emb(t)]."""

    def __init__(self, obs_dim: int, act_dim: int, config: GuidanceNetConfig) -> None:
        super().__init__()
        self.action_repeat = config.action_repeat
        self.time = SinusoidalEmbedding(config.time_dim)
        self.net = mlp(obs_dim + act_dim * config.action_repeat + config.time_dim, 1, config.net)

    def forward(self, states: torch.Tensor, noisy: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        actions = noisy.repeat(1, self.action_repeat) if self.action_repeat > 1 else noisy
        return self.net(torch.cat([states, actions, self.time(t)], dim=-1)).float().squeeze(-1)
