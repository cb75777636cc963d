"""Diffusion-QL: diffusion policies as an expressive policy class for offline RL.

Wang, Hunt, Zhou (ICLR 2023; arXiv 2022), following the official code
(Zhendong-Wang/Diffusion-Policies-for-Offline-RL, `agents/ql_diffusion.py`, `main.py`).

The policy is a conditional diffusion model trained with behaviour cloning plus Q maximisation
through the whole reverse chain:

    L_π = E[‖ε − ε_θ(a_t, t, s)‖²] − η · Q_i(s, a⁰_θ(s)) / E|Q_j(s, a⁰_θ(s))|,

with (i, j) a random order of the twin critics and the normaliser detached (E over the whole
minibatch, also across data-parallel workers). Twin critics regress to r + γ (1 − d)
min_j Q'_j(s', a'), a' sampled from the EMA actor (decay 0.995, every 5 updates after 1000);
Polyak targets τ = 0.005; gradient norms clipped. Every draw of an update (t, ε, both reverse
chains' noise, the order of the twins) is made before its losses (`training_stages`).

Protocol: the DiDrive paper runs every diffusion baseline with DiDrive's K = 15 denoising steps
and 32 candidates, so those are the defaults here; the original uses T = 5 steps and draws one of
50 candidates by softmax over Q (`diffusion.steps=5 candidates=50 selection=softmax`).
Not implemented: `max_q_backup` (antmaze only) and the optional cosine lr decay.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F

from didrive.algorithms.base import AgentBase, Batch, Spec, adam, scalars
from didrive.algorithms.diffusion import (
    Diffusion,
    DiffusionConfig,
    MLPDenoiser,
    MLPDenoiserConfig,
    repeat_rows,
)
from didrive.algorithms.nets import CriticEnsemble, MLPConfig, ema_update, frozen_copy
from didrive.algorithms.reducer import IDENTITY, Reducer
from didrive.algorithms.step import Losses, Stage

Selection = Literal["argmax", "softmax"]


@dataclass(frozen=True)
class Config:
    """Diffusion-QL hyperparameters; defaults from the official code (D4RL locomotion)."""

    batch_size: int = 256
    """Minibatch size (official `--batch_size 256`)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the diffusion actor (official `lr` 3e-4 on locomotion)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics (official 3e-4)."""
    gamma: float = 0.99
    """Discount (official `--discount 0.99`)."""
    tau: float = 0.005
    """Polyak rate of the critic targets (official `--tau 0.005`)."""
    eta: float = 1.0
    """Weight η of the Q term in the actor loss (official 1.0 on locomotion, 0.5–4.5 antmaze)."""
    grad_norm: float | None = 1.0
    """Max gradient norm of actor and critic (agent default 1.0; `gn` 1–10 per D4RL task)."""
    ema_decay: float = 0.995
    """Decay of the actor EMA used for the critic's next actions (official `ema_decay`)."""
    ema_every: int = 5
    """EMA update period in gradient steps (official `update_ema_every`)."""
    ema_start: int = 1000
    """Gradient steps before the EMA starts following the actor (official `step_start_ema`)."""
    candidates: int = 32
    """Actions sampled per state in `act` (DiDrive's protocol 32; the original samples 50)."""
    selection: Selection = "argmax"
    """Pick among candidates by the target critics' min-Q: argmax (the protocol, as DiDrive) or
    softmax sampling (the original `sample_action`)."""
    diffusion: DiffusionConfig = field(default_factory=lambda: DiffusionConfig(steps=15))
    """VP schedule (β 0.1→10 as the original); K = 15 steps per the paper (original T = 5)."""
    denoiser: MLPDenoiserConfig = field(default_factory=MLPDenoiserConfig)
    """ε-network: concat(a_t, time embedding 16, s) -> 3×256 Mish (the original `MLP`)."""
    critic: MLPConfig = field(
        default_factory=lambda: MLPConfig(hidden=(256, 256, 256), activation="mish")
    )
    """Twin critics: 3×256 Mish (the original `Critic`)."""


def critic_loss(q_values: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Σ_m MSE(Q_m(s, a), y) over the twin members, (M, B) and (B,) -> scalar."""
    return F.mse_loss(q_values, targets.expand_as(q_values), reduction="none").mean(-1).sum()


def q_term(q_new: torch.Tensor, first: int, reducer: Reducer = IDENTITY) -> torch.Tensor:
    """−mean Q_i / mean |Q_j| (detached) with i = `first`, j the other member; q_new (2, B).
    mean |Q_j| is the whole minibatch's (`reducer`: across data-parallel workers)."""
    return -q_new[first].mean() / reducer.mean(q_new[1 - first].abs()).detach()


def actor_loss(bc_loss: torch.Tensor, q_loss: torch.Tensor, eta: float) -> torch.Tensor:
    """BC diffusion loss + η · normalised Q term."""
    return bc_loss + eta * q_loss


class DiffusionQL(AgentBase):
    name = "diffusion_ql"
    data_parallel = True  # E|Q_j| through the reducer (`q_term`); every other term per sample

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        self.diffusion = Diffusion(config.diffusion, spec.act_dim)
        self.actor = MLPDenoiser(spec.obs_dim, spec.act_dim, config.denoiser, self.normalizer)
        self.actor_ema = frozen_copy(self.actor)
        self.actor_ema.normalize = self.normalizer  # share the one normaliser, not a copy
        self.critic = CriticEnsemble(spec.obs_dim, spec.act_dim, members=2, config=config.critic)
        self.critic_target = frozen_copy(self.critic)
        self.nets.update({
            "actor": self.actor, "actor_ema": self.actor_ema,
            "critic": self.critic, "critic_target": self.critic_target,
        })
        self.optimizers = {
            "actor": adam(self.actor.parameters(), config.actor_lr),
            "critic": adam(self.critic.parameters(), config.critic_lr),
        }

    def critic_losses(self, batch: Batch, next_noise: torch.Tensor) -> Losses:
        """The twin critics' TD loss, a' the EMA actor's reverse chain from `next_noise`."""
        cfg = self.config
        with self.autocast():
            obs = self.normalizer(batch.observations)
            next_obs = self.normalizer(batch.next_observations)
            with torch.no_grad():
                next_actions = self._sample_with(self.actor_ema, next_obs, next_noise)
                next_q = self.critic_target(next_obs, next_actions).min(0).values
                targets = batch.rewards + cfg.gamma * (1.0 - batch.dones) * next_q
            q_data = self.critic(obs, batch.actions)
            loss = critic_loss(q_data, targets)
        return {"critic_loss": loss}, {"q_mean": q_data.detach().mean(),
                                       "target_q_mean": targets.mean()}

    def actor_losses(self, batch: Batch, t: torch.Tensor, noise: torch.Tensor,
                     chain_noise: torch.Tensor, first: int) -> Losses:
        """BC diffusion loss at the drawn (t, ε) plus η times the normalised Q of the reverse
        chain from `chain_noise` (gradients through the whole chain), against the current
        critics, Q_first over the other twin's mean |Q|."""
        with self.autocast():
            obs = self.normalizer(batch.observations)
            bc = self.diffusion.loss_with(self.actor, batch.actions, obs, t, noise).mean()
            new_actions = self._sample_with(self.actor, obs, chain_noise)
            ql = q_term(self.critic(obs, new_actions), first, self.reducer)
            loss = actor_loss(bc, ql, self.config.eta)
        return {"actor_loss": loss}, {"bc_loss": bc.detach(), "q_loss": ql.detach()}

    def _sample_with(self, denoiser: MLPDenoiser, obs: torch.Tensor,
                     noise: torch.Tensor) -> torch.Tensor:
        """`Diffusion.sample` of `denoiser` at normalised states from its drawn noise, (B,
        draws, act): the chain as a function of tensors (differentiable where grad is on)."""
        def eps(x: torch.Tensor, step: int) -> torch.Tensor:
            return denoiser(x, torch.full((x.shape[0],), step, device=x.device), obs)

        return self.diffusion.denoise(noise.unbind(1), eps)

    def _chain_noise(self, rows: int, generator: torch.Generator) -> torch.Tensor:
        """Every draw of one reverse chain per row (`Diffusion.sampling_noise`), (rows, draws,
        act), so that data-parallel workers can shard it like the minibatch."""
        return torch.stack(self.diffusion.sampling_noise(rows, generator), 1).to(self.device)

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """The critic stage, then the actor stage against the stepped critics, their draws
        from `generator` in this order: the critic's chain noise for a', the actor's (t, ε),
        its chain noise and the twin whose Q it maximises. The actor's EMA every `ema_every`
        updates is not part of a stage."""
        cfg = self.config
        next_noise = self._chain_noise(batch.size, generator)
        t, noise = self.diffusion.draw(batch.actions, generator)
        chain_noise = self._chain_noise(batch.size, generator)
        first = int(torch.randint(0, 2, (), generator=generator))
        return [
            Stage(self.critic_losses, (batch, next_noise), ("critic",),
                  targets=[(self.critic_target, self.critic)], tau=cfg.tau,
                  max_grad_norm=cfg.grad_norm),
            Stage(self.actor_losses, (batch, t, noise, chain_noise, first), ("actor",),
                  max_grad_norm=cfg.grad_norm),
        ]

    def update(self, batch: Batch) -> dict[str, float]:
        cfg = self.config
        losses, extra = self.optimise(*self.training_stages(batch, self.generator))
        if self.updates % cfg.ema_every == 0 and self.updates >= cfg.ema_start:
            ema_update(self.actor_ema, self.actor, cfg.ema_decay)
        self.updates += 1
        return scalars({**losses, **extra})

    @torch.no_grad()
    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """Sample `candidates` actions per state and pick one by the target critics' min-Q.

        Diffusion sampling is stochastic in both modes (seeded by the agent's generator);
        `deterministic` does not change the configured selection rule.
        """
        del deterministic
        n, count = observations.shape[0], self.config.candidates
        obs = repeat_rows(self.normalizer(observations), count)
        actions = self.diffusion.sample(self.actor, obs, generator=self.generator)
        if count == 1:
            return actions
        q = self.critic_target(obs, actions).min(0).values.view(n, count)
        if self.config.selection == "argmax":
            index = q.argmax(1)
        else:
            probabilities = F.softmax(q, dim=1).cpu()  # drawn from the CPU generator
            index = torch.multinomial(probabilities, 1, generator=self.generator).squeeze(1)
        rows = torch.arange(n, device=actions.device)
        return actions.view(n, count, -1)[rows, index.to(actions.device)]


ALGORITHM = DiffusionQL
