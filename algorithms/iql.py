"""IQL: Implicit Q-Learning (Kostrikov, Nair & Levine 2021, arXiv:2110.06169).

Reference implementation followed: CORL's `algorithms/offline/iql.py` (itself from
gwthomas/IQL-PyTorch). Per minibatch, with every right-hand side evaluated before any step:

    L_V  = E[ |τ - 1(u < 0)| u² ],        u = min_m Q̄_m(s, a) - V(s)      (expectile τ = 0.7)
    L_Q  = 1/M Σ_m E[(Q_m(s, a) - r - γ (1 - d) V(s'))²]
    L_π  = -E[ min(exp(β (min_m Q̄_m(s, a) - V(s))), 100) · log π(a | s) ]

then Polyak averaging of the target critics Q̄ (τ = 0.005). The actor is CORL's
`GaussianPolicy`: N(tanh(MLP(s)), exp(log_std)) with a state-independent log std parameter, its
learning rate on a cosine schedule over `actor_lr_cosine_steps`.

Because CORL computes all three losses from the same pre-update values (V's step does not feed
Q's target or the advantage within a step), the three losses share one backward pass and each
network takes one optimiser step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from didrive.algorithms.base import AgentBase, Batch, Spec, adam, scalars
from didrive.algorithms.nets import (
    CriticEnsemble,
    MLPConfig,
    ValueNet,
    frozen_copy,
    mlp,
)
from didrive.algorithms.step import Stage

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
"""CORL iql.py's clamp of the actor's log std."""
SIGMOID_LOG_STD_MIN, SIGMOID_LOG_STD_MAX = -5.0, 2.0
"""d3rlpy 2.8.1 IQL's range of the actor's log std (`create_normal_policy(min_logstd=-5,
max_logstd=2, use_std_parameter=True)`)."""
LOG_STD_MODES = ("clamp", "sigmoid")


@dataclass(frozen=True)
class Config:
    """IQL hyperparameters; defaults are CORL's `iql.py` TrainConfig / ImplicitQLearning.

    (d3rlpy 2.8.1's IQLConfig has the same expectile, temperature, weight clamp, τ, γ and
    learning rates; it has no actor learning-rate schedule by default.)
    """

    batch_size: int = 256
    """CORL batch_size."""
    discount: float = 0.99
    """γ (CORL discount)."""
    expectile: float = 0.7
    """Expectile τ of the value regression (CORL iql_tau; paper 0.7 on MuJoCo)."""
    temperature: float = 3.0
    """β, inverse temperature of the advantage weights (CORL beta)."""
    max_weight: float = 100.0
    """Clamp of exp(β·A) (CORL EXP_ADV_MAX)."""
    tau: float = 0.005
    """Polyak rate of the target critics (CORL tau)."""
    actor_lr: float = 3e-4
    """CORL actor_lr."""
    critic_lr: float = 3e-4
    """CORL qf_lr."""
    value_lr: float = 3e-4
    """CORL vf_lr."""
    actor_lr_cosine_steps: int = 1_000_000
    """T_max of CORL's CosineAnnealingLR on the actor (CORL max_timesteps); 0 keeps it constant."""
    critics: int = 2
    """Twin critics (CORL TwinQ); the targets take their minimum."""
    log_std: str = "clamp"
    """The actor's state-independent log std: "clamp" (CORL: a parameter from 0, clamped to
    [-20, 2]) or "sigmoid" (d3rlpy 2.8.1's NormalPolicy: -5 + 7 sigmoid(θ), θ from 0, so -1.5,
    a std of 0.22, at the start and never below -5)."""
    critic_first: bool = False
    """d3rlpy 2.8.1's order within an update: Q and V step first and the actor's advantage
    weights then use the stepped V (the target critics are averaged after both). False:
    CORL's, every loss from the same pre-update values."""
    critic: MLPConfig = field(default_factory=MLPConfig)
    """Q networks: 2×256 ReLU (CORL TwinQ hidden_dim 256, n_hidden 2)."""
    value: MLPConfig = field(default_factory=MLPConfig)
    """V network: 2×256 ReLU (CORL ValueFunction)."""
    actor: MLPConfig = field(default_factory=MLPConfig)
    """Actor mean network: 2×256 ReLU then tanh (CORL GaussianPolicy)."""


class IQLActor(nn.Module):
    """N(tanh(MLP(s)), exp(log_std)) with one learned log std per action dimension (CORL)."""

    def __init__(self, obs_dim: int, act_dim: int, config: MLPConfig,
                 log_std: str = "clamp") -> None:
        super().__init__()
        if log_std not in LOG_STD_MODES:
            raise ValueError(f"log_std: one of {', '.join(LOG_STD_MODES)}, got {log_std!r}")
        self.net = mlp(obs_dim, act_dim, config)
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        """The log std itself ("clamp") or the θ of its sigmoid ("sigmoid")."""
        self.log_std_mode = log_std

    def forward(self, observations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = torch.tanh(self.net(observations).float())
        if self.log_std_mode == "sigmoid":
            span = SIGMOID_LOG_STD_MAX - SIGMOID_LOG_STD_MIN
            return mean, SIGMOID_LOG_STD_MIN + span * torch.sigmoid(self.log_std)
        return mean, self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def log_prob(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean, log_std = self(observations)
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * z.shape[-1]


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """E[|τ - 1(u < 0)| u²] (CORL asymmetric_l2_loss)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.pow(2)).mean()


def critic_loss(q: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over the M members of each member's MSE to the shared targets; q is (M, B)."""
    return (q - targets).pow(2).mean()


def advantage_weights(
    advantage: torch.Tensor, temperature: float, max_weight: float
) -> torch.Tensor:
    return torch.exp(temperature * advantage).clamp(max=max_weight)


def actor_loss(log_prob: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Advantage-weighted regression: -E[w · log π(a|s)] with the weights held fixed."""
    return -(weights.detach() * log_prob).mean()


def cosine_lr(base: float, step: int, total: int) -> float:
    """CosineAnnealingLR's value after `step` scheduler steps (eta_min 0), held at 0 after T."""
    if total <= 0:
        return base
    return base * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total))


class IQL(AgentBase):
    name = "iql"
    compilable = True
    data_parallel = True  # every loss a per-sample mean: no whole-batch statistic

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        obs_dim, act_dim = spec.obs_dim, spec.act_dim
        self.critic = CriticEnsemble(obs_dim, act_dim, config.critics, config.critic)
        self.critic_target = frozen_copy(self.critic)
        self.value = ValueNet(obs_dim, config.value)
        self.actor = IQLActor(obs_dim, act_dim, config.actor, config.log_std)
        self.nets.update({
            "critic": self.critic,
            "critic_target": self.critic_target,
            "value": self.value,
            "actor": self.actor,
        })
        self.optimizers = {
            "critic": adam(self.critic.parameters(), config.critic_lr),
            "value": adam(self.value.parameters(), config.value_lr),
            "actor": adam(self.actor.parameters(), config.actor_lr),
        }

    def losses(self, batch: Batch) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The three losses of one minibatch and two diagnostics (a pure function of the
        minibatch's tensors, for `self.optimise`), all from the same pre-update values."""
        critic, extra, obs, advantage = self._critic_terms(batch)
        return {**critic, **self._actor_terms(obs, batch.actions, advantage)}, extra

    def critic_losses(self, batch: Batch
                      ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """L_V and L_Q alone (`critic_first`'s first stage)."""
        critic, extra, _, _ = self._critic_terms(batch)
        return critic, extra

    def actor_losses(self, batch: Batch
                     ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """L_π alone, its advantage from the target critics and V as they are now
        (`critic_first`'s second stage: V has just stepped)."""
        with torch.no_grad(), self.autocast():
            obs = self.normalizer(batch.observations)
            advantage = self.critic_target(obs, batch.actions).min(0).values - self.value(obs)
        return self._actor_terms(obs, batch.actions, advantage), {}

    def _critic_terms(self, batch: Batch) -> tuple[dict[str, torch.Tensor],
                                                   dict[str, torch.Tensor], torch.Tensor,
                                                   torch.Tensor]:
        """L_V, L_Q, the diagnostics, the normalised states and the advantage min Q̄(s, a) -
        V(s), detached."""
        config = self.config
        actions, rewards, dones = batch.actions, batch.rewards, batch.dones
        with self.autocast():
            obs = self.normalizer(batch.observations)
            next_obs = self.normalizer(batch.next_observations)
            with torch.no_grad():
                target_q = self.critic_target(obs, actions).min(0).values
                next_v = self.value(next_obs)
                targets = rewards + config.discount * (1.0 - dones) * next_v
            v = self.value(obs)
            advantage = target_q - v
            losses = {
                "value_loss": expectile_loss(advantage, config.expectile),
                "critic_loss": critic_loss(self.critic(obs, actions), targets),
            }
        extra = {"v_mean": v.detach().mean(), "target_q_mean": target_q.mean()}
        return losses, extra, obs, advantage.detach()

    def _actor_terms(self, obs: torch.Tensor, actions: torch.Tensor, advantage: torch.Tensor
                     ) -> dict[str, torch.Tensor]:
        """L_π on normalised states, its weights from `advantage` (held fixed)."""
        config = self.config
        with self.autocast():
            weights = advantage_weights(advantage, config.temperature, config.max_weight)
            return {"actor_loss": actor_loss(self.actor.log_prob(obs, actions), weights)}

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """One stage of all three losses (CORL), or with `critic_first` the Q and V stage,
        then the actor's (d3rlpy). IQL draws no noise, so `generator` is unused."""
        del generator
        average = {"targets": [(self.critic_target, self.critic)], "tau": self.config.tau}
        if self.config.critic_first:
            return [Stage(self.critic_losses, (batch,), ("critic", "value")),
                    Stage(self.actor_losses, (batch,), ("actor",), **average)]
        return [Stage(self.losses, (batch,), ("critic", "value", "actor"), **average)]

    def update(self, batch: Batch) -> dict[str, float]:
        config = self.config
        self.optimizers["actor"].param_groups[0]["lr"] = cosine_lr(
            config.actor_lr, self.updates, config.actor_lr_cosine_steps
        )
        losses, extra = self.optimise(*self.training_stages(batch, self.generator))
        self.updates += 1
        return scalars({**losses, **extra})

    @torch.no_grad()
    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        mean, log_std = self.actor(self.normalizer(observations))
        if deterministic:
            return mean.clamp(-1.0, 1.0)
        noise = torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype).to(mean.device)
        return (mean + noise * log_std.exp()).clamp(-1.0, 1.0)

    @torch.no_grad()
    def q_values(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min_m Q_m(s, a) of raw observations, (B,) (for offline diagnostics)."""
        return self.critic(self.normalizer(observations), actions).min(0).values


ALGORITHM = IQL
