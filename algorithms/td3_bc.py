"""TD3-BC (Fujimoto & Gu 2021, "A Minimalist Approach to Offline Reinforcement Learning").

Reference implementation followed: the authors' `TD3_BC.py` (github.com/sfujim/TD3_BC), which
CORL's `td3_bc.py` and d3rlpy's `TD3PlusBC` reproduce. Per update:

    ã  = clip(π̄(s') + clip(N(0, σ²), -c, c), -1, 1)                      (σ = 0.2, c = 0.5)
    L_Q = Σ_m E[(Q_m(s, a) - r - γ (1 - d) min_m Q̄_m(s', ã))²]
    every `policy_delay` (2) updates, with the critic just updated:
    L_π = -λ E[Q_1(s, π(s))] + E[(π(s) - a)²],   λ = α / E|Q_1(s, π(s))| (detached, α = 2.5)
    then Polyak averaging of the actor and critic targets (τ = 0.005).

Observations are normalised by the Spec's statistics (the paper's state normalisation). The
actor's Q_1 term runs through detached critic weights: its gradient reaches the actor only,
which is what the reference gets by stepping only the actor's optimiser, without computing
critic weight gradients that would be thrown away.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from didrive.algorithms.base import AgentBase, Batch, Spec, adam, scalars
from didrive.algorithms.nets import (
    CriticEnsemble,
    DeterministicActor,
    MLPConfig,
    frozen_copy,
)
from didrive.algorithms.reducer import IDENTITY, Reducer
from didrive.algorithms.step import Stage


@dataclass(frozen=True)
class Config:
    """TD3-BC hyperparameters; defaults are the authors' TD3_BC.py / main.py (also CORL's)."""

    batch_size: int = 256
    """main.py batch_size."""
    discount: float = 0.99
    """γ."""
    tau: float = 0.005
    """Polyak rate of both targets."""
    alpha: float = 2.5
    """α in λ = α / mean|Q| (the BC trade-off)."""
    policy_noise: float = 0.2
    """σ of the target policy smoothing noise (times max_action = 1)."""
    noise_clip: float = 0.5
    """Clip of the smoothing noise."""
    policy_delay: int = 2
    """Actor and target updates every this many critic updates (policy_freq)."""
    actor_lr: float = 3e-4
    """Adam lr of the actor."""
    critic_lr: float = 3e-4
    """Adam lr of the twin critics."""
    critics: int = 2
    """Twin critics (clipped double Q)."""
    critic: MLPConfig = field(default_factory=MLPConfig)
    """2×256 ReLU critics (TD3_BC.py Critic)."""
    actor: MLPConfig = field(default_factory=MLPConfig)
    """2×256 ReLU actor with a tanh output (TD3_BC.py Actor)."""


def target_actions(
    next_actions: torch.Tensor, noise: torch.Tensor, sigma: float, clip: float
) -> torch.Tensor:
    """Target policy smoothing: clip(π̄(s') + clip(σ·ε, -c, c), -1, 1) for standard normal ε."""
    return (next_actions + (sigma * noise).clamp(-clip, clip)).clamp(-1.0, 1.0)


def critic_loss(q: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Σ_m MSE(Q_m, y) over the ensemble; q is (M, B)."""
    return (q - targets).pow(2).mean(-1).sum()


def actor_loss(
    q_pi: torch.Tensor, policy_actions: torch.Tensor, actions: torch.Tensor, alpha: float,
    reducer: Reducer = IDENTITY,
) -> tuple[torch.Tensor, torch.Tensor]:
    """-λ E[Q] + E[(π(s) - a)²] with λ = α / E|Q| held constant; returns (loss, λ). E|Q| is
    the whole minibatch's (`reducer`: across data-parallel workers)."""
    lmbda = alpha / reducer.mean(q_pi.abs()).detach()
    return -lmbda * q_pi.mean() + (policy_actions - actions).pow(2).mean(), lmbda


class TD3BC(AgentBase):
    name = "td3_bc"
    compilable = True
    data_parallel = True

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        self.critic = CriticEnsemble(spec.obs_dim, spec.act_dim, config.critics, config.critic)
        self.critic_target = frozen_copy(self.critic)
        self.actor = DeterministicActor(spec.obs_dim, spec.act_dim, config.actor)
        self.actor_target = frozen_copy(self.actor)
        self.nets.update({
            "critic": self.critic,
            "critic_target": self.critic_target,
            "actor": self.actor,
            "actor_target": self.actor_target,
        })
        self.optimizers = {
            "critic": adam(self.critic.parameters(), config.critic_lr),
            "actor": adam(self.actor.parameters(), config.actor_lr),
        }

    def critic_losses(
        self, batch: Batch, noise: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The critic loss of one minibatch given the smoothing noise ε (a pure function of
        tensors, for `self.optimise`)."""
        config = self.config
        with self.autocast():
            obs = self.normalizer(batch.observations)
            next_obs = self.normalizer(batch.next_observations)
            with torch.no_grad():
                next_actions = target_actions(
                    self.actor_target(next_obs), noise, config.policy_noise, config.noise_clip
                )
                next_q = self.critic_target(next_obs, next_actions).min(0).values
                targets = batch.rewards + config.discount * (1.0 - batch.dones) * next_q
            q = self.critic(obs, batch.actions)
            losses = {"critic_loss": critic_loss(q, targets)}
        return losses, {"q_mean": q.detach().mean()}

    def actor_losses(
        self, batch: Batch
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The actor loss against the current critic (the one the critic stage of the same
        step has just updated), and λ."""
        with self.autocast():
            obs = self.normalizer(batch.observations)
            policy_actions = self.actor(obs)
            q_pi = self.critic.member_q(0, obs, policy_actions, detach_weights=True)
            loss, lmbda = actor_loss(q_pi, policy_actions, batch.actions, self.config.alpha,
                                     self.reducer)
        return {"actor_loss": loss}, {"lambda": lmbda}

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """The critic stage (its smoothing noise ε from `generator`), then the actor and
        target stage, which `update` runs every `policy_delay` updates only."""
        noise = torch.randn(batch.actions.shape, generator=generator).to(self.device)
        return [
            Stage(self.critic_losses, (batch, noise), ("critic",)),
            Stage(
                self.actor_losses,
                (batch,),
                ("actor",),
                targets=[(self.critic_target, self.critic), (self.actor_target, self.actor)],
                tau=self.config.tau,
            ),
        ]

    def update(self, batch: Batch) -> dict[str, float]:
        critic, actor = self.training_stages(batch, self.generator)
        delayed = (self.updates + 1) % self.config.policy_delay == 0  # actor and targets
        losses, extra = self.optimise(*((critic, actor) if delayed else (critic,)))
        self.updates += 1
        return scalars({**losses, **extra})

    @torch.no_grad()
    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """The deterministic policy π(s) (TD3-BC has no stochastic policy to sample)."""
        return self.actor(self.normalizer(observations))

    @torch.no_grad()
    def q_values(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min_m Q_m(s, a) of raw observations, (B,) (for offline diagnostics)."""
        return self.critic(self.normalizer(observations), actions).min(0).values


ALGORITHM = TD3BC
