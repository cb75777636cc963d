"""CQL: Conservative Q-Learning (Kumar, Zhou, Tucker & Levine 2020), the CQL(H) SAC variant.

Reference implementation followed: CORL's `algorithms/offline/cql.py` (a port of
young-geng/CQL, the authors' JAX/PyTorch code); d3rlpy 2.8.1's `CQL` computes the same penalty.
Per minibatch, all terms from the pre-update networks:

    a', log π(a'|s') ~ π(·|s');  y = r + γ (1 - d) min_m Q̄_m(s', a')        (no entropy backup)
    L_Q = Σ_m { E[(Q_m(s, a) - y)²] + α · E[ T·logsumexp_j(X_mj / T) - Q_m(s, a) ] }
          with the 3N values X_m = [Q_m(s, u_j) - log(0.5^A), Q_m(s, a_j) - log π(a_j|s),
          Q_m(s, a'_j) - log π(a'_j|s')], u_j ~ U[-1, 1]^A, a_j ~ π(·|s), a'_j ~ π(·|s')
          (N = 10 each, importance-sampled, sampled actions detached)
    L_π = E[ α_ent · log π(ã|s) - min_m Q_m(s, ã) ],  ã ~ π(·|s) reparameterised
    L_ent = -E[ log α_ent · (log π(ã|s) + H_target) ],  H_target = -A     (automatic tuning)
    Lagrange variant (flag): α ← α' · α with log α' trained to *maximise*
    α'·α·(penalty - threshold).

The actor is a tanh-squashed Gaussian with a state-dependent std (core `GaussianActor`).

Speed without changing the maths: the 3N + 1 actions per state share the critic's first layer
on s (`CriticEnsemble.q_of_actions`: W_s·s is computed once per state and the action part
W_a·a added per action, in cache-sized chunks), the policy runs once per state with N samples
drawn from that one distribution (the reference repeats the state N times through the
network), and the actor term evaluates the critic through detached weights so it computes no
critic weight gradients. One backward pass covers all losses; every parameter set takes one
optimiser step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from didrive.algorithms.base import AgentBase, Batch, Spec, adam
from didrive.algorithms.nets import (
    CriticEnsemble,
    GaussianActor,
    MLPConfig,
    _normal_log_prob,
    _tanh_log_det,
    frozen_copy,
)
from didrive.algorithms.step import Stage

DEEP = MLPConfig(hidden=(256, 256, 256))


@dataclass(frozen=True)
class Config:
    """CQL hyperparameters; defaults are CORL `cql.py` (TrainConfig / ContinuousCQL)."""

    batch_size: int = 256
    """CORL batch_size."""
    discount: float = 0.99
    """γ."""
    tau: float = 5e-3
    """Polyak rate of the target critics (CORL soft_target_update_rate, every update)."""
    actor_lr: float = 3e-5
    """CORL policy_lr."""
    critic_lr: float = 3e-4
    """CORL qf_lr."""
    entropy_lr: float = 3e-5
    """Adam lr of log α_ent (CORL uses policy_lr)."""
    automatic_entropy_tuning: bool = True
    """CORL use_automatic_entropy_tuning; False keeps α_ent = initial_entropy_alpha."""
    initial_entropy_alpha: float = 1.0
    """α_ent at the start (CORL log_alpha = Scalar(0.0))."""
    target_entropy: float | None = None
    """H_target; None means -act_dim (CORL target_entropy = -prod(action_shape))."""
    conservative_weight: float = 5.0
    """α, the weight of the conservative penalty (CORL cql_alpha in ContinuousCQL; d3rlpy 5.0;
    CORL's MuJoCo TrainConfig uses 10)."""
    n_actions: int = 10
    """N sampled actions per source (random, π(s), π(s')) (CORL cql_n_actions)."""
    importance_sample: bool = True
    """Subtract the sampling log-densities inside the logsumexp (CORL cql_importance_sample)."""
    cql_temperature: float = 1.0
    """T of the logsumexp (CORL cql_temp)."""
    deterministic_backup: bool = False
    """Back up Q̄(s', tanh(μ(s'))) instead of Q̄(s', a'), a' ~ π(·|s'). False is CORL's sampled
    backup; True is what d3rlpy 2.8.1's CQL does (`squashed_mu`), for cross-checks with it."""
    lagrange: bool = False
    """Lagrangian CQL: tune α' so that the penalty stays near `lagrange_threshold`."""
    lagrange_threshold: float = 10.0
    """Target of the penalty in the Lagrange variant (d3rlpy alpha_threshold, CORL
    cql_target_action_gap)."""
    lagrange_lr: float = 3e-4
    """Adam lr of log α' (CORL uses qf_lr)."""
    critics: int = 2
    """Twin critics."""
    critic: MLPConfig = field(default_factory=lambda: DEEP)
    """3×256 ReLU critics (CORL q_n_hidden_layers = 3)."""
    actor: MLPConfig = field(default_factory=lambda: DEEP)
    """3×256 ReLU actor (CORL TanhGaussianPolicy base network)."""


CHUNK_ROWS = 2048
"""Rows (state, action pairs) per member that go through the critic at once
(`CriticEnsemble.q_of_actions`): the (M, rows, 256) activations of a chunk stay a few MB, in
cache, instead of 16 MB per tensor for all 31×256 rows (docs/notes/devices.md)."""


def sample_many(
    mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """K tanh-Gaussian samples per state from one (mean, log std): (B, K, A), (B, K)."""
    pre = mean.unsqueeze(1) + noise * log_std.exp().unsqueeze(1)
    log_prob = _normal_log_prob(pre, mean.unsqueeze(1), log_std.unsqueeze(1))
    return torch.tanh(pre), log_prob - _tanh_log_det(pre)


def conservative_penalty(
    q_data: torch.Tensor,
    q_random: torch.Tensor,
    q_current: torch.Tensor,
    log_pi_current: torch.Tensor,
    q_next: torch.Tensor,
    log_pi_next: torch.Tensor,
    *,
    act_dim: int,
    temperature: float,
    importance_sample: bool,
) -> torch.Tensor:
    """E_s[T·logsumexp(X/T) - Q(s, a)] per member, (M,); q_* are (M, B, N), q_data (M, B).

    With importance sampling X subtracts the proposal log-densities (uniform on [-1, 1]^A:
    A·log 0.5); without, X is the plain Q values with Q(s, a) among them (CORL's
    cql_importance_sample=False).
    """
    if importance_sample:
        random_density = act_dim * math.log(0.5)
        values = [q_random - random_density, q_next - log_pi_next, q_current - log_pi_current]
    else:
        values = [q_random, q_data.unsqueeze(-1), q_next, q_current]
    ood = torch.logsumexp(torch.cat(values, dim=-1) / temperature, dim=-1) * temperature
    return (ood - q_data).mean(-1)


def critic_loss(q_data: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Σ_m MSE(Q_m(s, a), y); q_data is (M, B)."""
    return (q_data - targets).pow(2).mean(-1).sum()


def actor_loss(
    log_pi: torch.Tensor, q_pi: torch.Tensor, entropy_alpha: torch.Tensor
) -> torch.Tensor:
    """E[α_ent log π(ã|s) - min_m Q_m(s, ã)] with α_ent held fixed."""
    return (entropy_alpha.detach() * log_pi - q_pi).mean()


def entropy_loss(
    log_alpha: torch.Tensor, log_pi: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """CORL's temperature loss: -E[log α · (log π + H_target)] (log π detached)."""
    return -(log_alpha * (log_pi.detach() + target_entropy)).mean()




def lagrange_loss(
    log_alpha_prime: torch.Tensor, penalty: torch.Tensor, weight: float, threshold: float
) -> torch.Tensor:
    """CORL's α' loss: -½ Σ_m α'·α·(penalty_m - threshold), penalty held fixed (ascent on α')."""
    alpha_prime = log_alpha_prime.exp().clamp(0.0, 1e6)
    return -0.5 * (alpha_prime * weight * (penalty.detach() - threshold)).sum()


class LogScalar(nn.Module):
    """One learned log-coefficient (α_ent or α')."""

    def __init__(self, initial: float) -> None:
        super().__init__()
        self.value = nn.Parameter(torch.tensor(math.log(initial)))


class CQL(AgentBase):
    name = "cql"
    compilable = True
    # Every term a per-sample mean (the logsumexp is over each state's own 3N actions; the
    # Lagrange and entropy losses are linear in batch means): no whole-batch statistic.
    data_parallel = True

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        self.critic = CriticEnsemble(spec.obs_dim, spec.act_dim, config.critics, config.critic)
        self.critic_target = frozen_copy(self.critic)
        self.actor = GaussianActor(
            spec.obs_dim, spec.act_dim, config.actor, squash=True, tanh_mean=False
        )
        self.target_entropy = (
            -float(spec.act_dim) if config.target_entropy is None else config.target_entropy
        )
        self.nets.update(
            {"critic": self.critic, "critic_target": self.critic_target, "actor": self.actor}
        )
        self.optimizers = {
            "critic": adam(self.critic.parameters(), config.critic_lr),
            "actor": adam(self.actor.parameters(), config.actor_lr),
        }
        self.fixed_log_alpha = torch.tensor(math.log(config.initial_entropy_alpha))
        if config.automatic_entropy_tuning:
            self.nets["entropy"] = LogScalar(config.initial_entropy_alpha)
            self.optimizers["entropy"] = adam(self.nets["entropy"].parameters(), config.entropy_lr)
        if config.lagrange:
            self.nets["lagrange"] = LogScalar(1.0)
            self.optimizers["lagrange"] = adam(self.nets["lagrange"].parameters(),
                                              config.lagrange_lr)

    def losses(
        self, batch: Batch, noise: torch.Tensor, next_noise: torch.Tensor, uniform: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The losses of one minibatch and diagnostics, given its noise (`update` draws it; a
        pure function of tensors, for `self.optimise`)."""
        config, n = self.config, self.config.n_actions
        act_dim = batch.actions.shape[-1]
        with self.autocast():
            obs = self.normalizer(batch.observations)
            next_obs = self.normalizer(batch.next_observations)
            mean, log_std = self.actor.distribution(obs)
            pi_actions, log_pi = sample_many(mean, log_std, noise)
            with torch.no_grad():
                next_mean, next_log_std = self.actor.distribution(next_obs)
                next_actions, next_log_pi = sample_many(next_mean, next_log_std, next_noise)
                backup = (torch.tanh(next_mean) if config.deterministic_backup
                          else next_actions[:, 0])
                next_q = self.critic_target(next_obs, backup).min(0).values
                targets = batch.rewards + config.discount * (1.0 - batch.dones) * next_q

            features = self.critic.state_part(obs)
            candidates = torch.cat(
                [batch.actions.unsqueeze(1), uniform, pi_actions[:, 1:].detach(),
                 next_actions[:, 1:]],
                dim=1,
            )
            q_all = self.critic.q_of_actions(features, candidates, chunk_rows=CHUNK_ROWS)
            q_data = q_all[..., 0]
            penalty = conservative_penalty(
                q_data,
                q_all[..., 1 : n + 1],
                q_all[..., n + 1 : 2 * n + 1],
                log_pi[:, 1:].detach(),
                q_all[..., 2 * n + 1 :],
                next_log_pi[:, 1:],
                act_dim=act_dim,
                temperature=config.cql_temperature,
                importance_sample=config.importance_sample,
            )
            if config.lagrange:
                log_alpha_prime = self.nets["lagrange"].value
                weight = log_alpha_prime.exp().clamp(0.0, 1e6).detach() * config.conservative_weight
                conservative = (weight * (penalty - config.lagrange_threshold)).sum()
            else:
                conservative = config.conservative_weight * penalty.sum()

            log_alpha = (self.nets["entropy"].value if config.automatic_entropy_tuning
                         else self.fixed_log_alpha)
            q_pi = self.critic.q_of_actions(features.detach(), pi_actions[:, :1],
                                            detach_weights=True)
            losses = {
                "critic_loss": critic_loss(q_data, targets),
                "conservative_loss": conservative,
                "actor_loss": actor_loss(log_pi[:, 0], q_pi.min(0).values[:, 0], log_alpha.exp()),
            }
            if config.automatic_entropy_tuning:
                losses["entropy_loss"] = entropy_loss(log_alpha, log_pi[:, 0], self.target_entropy)
            if config.lagrange:
                losses["lagrange_loss"] = lagrange_loss(
                    log_alpha_prime, penalty, config.conservative_weight, config.lagrange_threshold
                )
        extra = {
            "penalty": penalty.detach().mean(),
            "entropy_alpha": log_alpha.detach().exp(),
            "q_data_mean": q_data.detach().mean(),
            "q_random_mean": q_all[..., 1 : n + 1].detach().mean(),
            "log_pi_mean": log_pi[:, 0].detach().mean(),
        }
        if config.lagrange:
            extra["lagrange_alpha"] = log_alpha_prime.detach().exp()
        return losses, extra

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """One stage of every loss, its policy, next-policy and uniform samples' noise drawn
        from `generator`."""
        n, (size, act_dim) = self.config.n_actions, batch.actions.shape
        noise = torch.randn((size, n + 1, act_dim), generator=generator).to(self.device)
        next_noise = torch.randn((size, n + 1, act_dim), generator=generator).to(self.device)
        uniform = torch.rand((size, n, act_dim), generator=generator).to(self.device)
        uniform = uniform * 2.0 - 1.0
        return [Stage(
            self.losses,
            (batch, noise, next_noise, uniform),
            tuple(self.optimizers),
            targets=[(self.critic_target, self.critic)],
            tau=self.config.tau,
        )]

    @torch.no_grad()
    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        obs = self.normalizer(observations)
        if deterministic:
            return self.actor.mode(obs)
        return self.actor.sample(obs, self.generator)[0]

    @torch.no_grad()
    def q_values(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """min_m Q_m(s, a) of raw observations, (B,) (for offline diagnostics)."""
        return self.critic(self.normalizer(observations), actions).min(0).values


ALGORITHM = CQL
