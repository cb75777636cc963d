"""OptiDICE: offline policy optimisation by stationary distribution correction estimation.

Lee, Jeon, Lee, Pineau, Kim (ICML 2021), following the official code (secury/optidice,
`neural_dice_rl.py` and `default_config.py`). The DiDrive paper labels this baseline "ODICE" and
cites OptiDICE; "ODICE" of Mao et al. (2024, orthogonal-gradient DICE) is a different algorithm
and is not what is implemented here.

With a convex f and the closed-form inner maximiser, OptiDICE minimises over ν (a state value V)
and a normaliser λ (E_D[w] = 1, the official `gendice_v` / "bestdice" form)

    L(V, λ) = (1 − γ) E_{s0}[V(s0)] + E_D[−α f(w) + w (e_v − λ)] + λ,
    e_v = r + γ (1 − d) V(s') − V(s),    w = relu((f')⁻¹((e_v − λ) / α)).

Because e_v depends on a single next state, the official code also learns e(s, a) ≈ e_v with the
same closed form (`e_loss_type = minimax`, its own normaliser λ_e), and the policy is extracted by
w-weighted behaviour cloning with w_e = relu((f')⁻¹((e(s, a) − λ_e) / α)) (`policy_extraction =
wbc`), from a tanh-squashed Gaussian actor with a SAC-style entropy constraint (target −|A|).

f is the official default `elu`, the paper's "soft-χ²": f(x) = x log x − x + 1 for x < 1 and
½ (x − 1)² for x ≥ 1, so (f')⁻¹(y) = e^y for y < 0 and y + 1 for y ≥ 0 (always > 0). The plain
χ² (½ (x − 1)², whose w needs the relu) and KL are the other official choices.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from didrive.algorithms.base import AgentBase, Batch, Spec, adam
from didrive.algorithms.nets import GaussianActor, MLPConfig, ValueNet
from didrive.algorithms.step import Losses, Stage

Divergence = Literal["soft_chi2", "chi2", "kl"]


@dataclass(frozen=True)
class Config:
    """OptiDICE hyperparameters; defaults from secury/optidice `default_config.py`."""

    batch_size: int = 512
    """Minibatch size (official `--batch_size 512`)."""
    lr: float = 3e-4
    """Adam learning rate of every component: V, e, λ_v, λ_e, policy, entropy coefficient."""
    gamma: float = 0.99
    """Discount (official `--gamma 0.99`)."""
    alpha: float = 1.0
    """Weight α of the f-divergence regulariser (official `--alpha 1.0`)."""
    f: Divergence = "soft_chi2"
    """f-divergence: soft_chi2 is the official default `--f elu`; chi2 and kl the alternatives."""
    net: MLPConfig = field(default_factory=lambda: MLPConfig(hidden=(256, 256)))
    """V, e and policy networks: 256×256 ReLU (official `--hidden_sizes (256, 256)`)."""
    entropy_constraint: bool = True
    """Learn an entropy coefficient towards entropy −|A| (`use_policy_entropy_constraint`)."""
    warmup_updates: int = 0
    """Updates before the policy starts training. The official code waits 500k of 3M iterations
    (`--warmup_iterations`); 0 here so the policy trains from the start of runs of any length
    (set it to total_updates / 6 to match the reference schedule)."""


def inverse_f_prime(y: torch.Tensor, f: Divergence) -> torch.Tensor:
    """w = relu((f')⁻¹(y)) (the official `r_fn`)."""
    if f == "soft_chi2":
        return torch.where(y < 0, torch.exp(y.clamp(max=0.0)), y + 1.0)
    if f == "chi2":
        return torch.relu(y + 1.0)
    return torch.exp(y - 1.0)


def f_of_w(y: torch.Tensor, f: Divergence) -> torch.Tensor:
    """f(relu((f')⁻¹(y))) in closed form, numerically safe (the official `g_fn`)."""
    if f == "soft_chi2":
        neg = y.clamp(max=0.0)
        return torch.where(y < 0, torch.exp(neg) * (neg - 1.0) + 1.0, 0.5 * y.pow(2))
    if f == "chi2":
        return 0.5 * (torch.relu(y + 1.0) - 1.0).pow(2)
    return torch.exp(y - 1.0) * (y - 1.0)


def dice_loss(
    e_v: torch.Tensor, lamb: torch.Tensor, alpha: float, f: Divergence
) -> tuple[torch.Tensor, torch.Tensor]:
    """E_D[−α f(w) + w (e_v − λ)] + λ and w, with w = relu((f')⁻¹((e_v − λ) / α)), (B,).

    This is L(V, λ) without the initial-state term; the normaliser λ minimises it (its gradient
    is 1 − E[w], zero exactly when the weights average to one).
    """
    y = (e_v - lamb) / alpha
    w = inverse_f_prime(y, f)
    return (-alpha * f_of_w(y, f) + w * (e_v - lamb)).mean() + lamb, w


def value_loss(
    initial_values: torch.Tensor,
    e_v: torch.Tensor,
    lamb_v: torch.Tensor,
    gamma: float,
    alpha: float,
    f: Divergence,
) -> tuple[torch.Tensor, torch.Tensor]:
    """OptiDICE's L(V, λ_v) = (1 − γ) E[V(s0)] + E[−α f(w) + w (e_v − λ_v)] + λ_v, and w_v."""
    dice, w = dice_loss(e_v, lamb_v, alpha, f)
    return (1.0 - gamma) * initial_values.mean() + dice, w


def e_loss(
    e_values: torch.Tensor, e_v: torch.Tensor, lamb_e: torch.Tensor, alpha: float, f: Divergence
) -> tuple[torch.Tensor, torch.Tensor]:
    """Official minimax e-loss, E[α f(w_e) − w_e (e_v − λ_e)], and w_e (e_v, λ_e held fixed).

    Its maximiser over e(s, a) puts w_e where the closed-form w of E[e_v | s, a] is.
    """
    y = (e_values - lamb_e) / alpha
    w = inverse_f_prime(y, f)
    return (alpha * f_of_w(y, f) - w * (e_v - lamb_e)).mean(), w


def lamb_e_loss(
    e_values: torch.Tensor, e_v: torch.Tensor, lamb_e: torch.Tensor, alpha: float, f: Divergence
) -> torch.Tensor:
    """λ_e's loss E[−α f(w_e) + w_e (e_v − λ_e)] + λ_e with w_e from e(s, a) (e, e_v fixed)."""
    y = (e_values - lamb_e) / alpha
    w = inverse_f_prime(y, f)
    return (-alpha * f_of_w(y, f) + w * (e_v - lamb_e)).mean() + lamb_e


def policy_loss(
    log_prob_data: torch.Tensor,
    weights: torch.Tensor,
    log_prob_sampled: torch.Tensor,
    entropy_coeff: torch.Tensor,
) -> torch.Tensor:
    """w-weighted behaviour cloning, −E[w log π(a|s)], plus entropy coeff · E[log π(ã|s)]."""
    return -(weights * log_prob_data).mean() + entropy_coeff * log_prob_sampled.mean()


def entropy_coeff_loss(
    log_entropy_coeff: torch.Tensor, log_prob_sampled: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """SAC's temperature loss −log c · (log π + target), as the official code writes it."""
    return -(log_entropy_coeff * (log_prob_sampled + target_entropy)).mean()


class _Multipliers(nn.Module):
    """The scalars: normalisers λ_v, λ_e and the entropy coefficient's log (all start at 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.lamb_v = nn.Parameter(torch.zeros(()))
        self.lamb_e = nn.Parameter(torch.zeros(()))
        self.log_entropy_coeff = nn.Parameter(torch.zeros(()))


class _StateActionNet(nn.Module):
    """e(s, a): (B, obs), (B, act) -> (B,)."""

    def __init__(self, obs_dim: int, act_dim: int, config: MLPConfig) -> None:
        super().__init__()
        self.net = ValueNet(obs_dim + act_dim, config)

    def forward(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observations, actions], dim=-1))


class OptiDICE(AgentBase):
    name = "optidice"
    compilable = True
    # Every term a per-sample mean plus the normalisers λ themselves (∂L/∂λ = 1 − E[w] is
    # then the whole batch's once averaged): no whole-batch statistic.
    data_parallel = True

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        self.value = ValueNet(spec.obs_dim, config.net)
        self.e_net = _StateActionNet(spec.obs_dim, spec.act_dim, config.net)
        self.actor = GaussianActor(
            spec.obs_dim, spec.act_dim, config.net, squash=True, tanh_mean=False
        )
        self.multipliers = _Multipliers()
        self.multipliers.log_entropy_coeff.requires_grad_(config.entropy_constraint)
        self.nets.update(
            {"value": self.value, "e": self.e_net, "actor": self.actor,
             "multipliers": self.multipliers}
        )
        mult = self.multipliers
        self.optimizers = {
            "value": adam([*self.value.parameters(), mult.lamb_v], config.lr),
            "e": adam([*self.e_net.parameters(), mult.lamb_e], config.lr),
            # The coefficient is a parameter of the actor's optimiser only where it is learned.
            "actor": adam([*self.actor.parameters(),
                           *([mult.log_entropy_coeff] if config.entropy_constraint else [])],
                          config.lr),
        }
        self.target_entropy = -float(spec.act_dim)

    # Two loss functions, not one with a flag: the compiled step keeps one graph per function.
    def dice_losses(self, batch: Batch, noise: torch.Tensor) -> Losses:
        """The losses of V, λ_v, e and λ_e, which every update trains; the policy's are
        diagnostics (a pure function of the minibatch and the policy's noise, for
        `self.optimise`)."""
        return self._losses(batch, noise, train_policy=False)

    def all_losses(self, batch: Batch, noise: torch.Tensor) -> Losses:
        """`dice_losses` with the policy's (and, with the entropy constraint, the entropy
        coefficient's) losses trained too, from `warmup_updates` on."""
        return self._losses(batch, noise, train_policy=True)

    def _losses(self, batch: Batch, noise: torch.Tensor, train_policy: bool) -> Losses:
        cfg, mult = self.config, self.multipliers
        with self.autocast():
            obs = self.normalizer(batch.observations)
            next_obs = self.normalizer(batch.next_observations)
            init_obs = self.normalizer(batch.initial_observations)

            # One V pass over [s0; s; s'].
            values = self.value(torch.cat([init_obs, obs, next_obs]))
            v0, v, v_next = values.split([init_obs.shape[0], obs.shape[0], next_obs.shape[0]])
            e_v = batch.rewards + cfg.gamma * (1.0 - batch.dones) * v_next - v
            loss_v, w_v = value_loss(v0, e_v, mult.lamb_v, cfg.gamma, cfg.alpha, cfg.f)

            e_values = self.e_net(obs, batch.actions)
            e_v_fixed = e_v.detach()
            loss_e, w_e = e_loss(e_values, e_v_fixed, mult.lamb_e.detach(), cfg.alpha, cfg.f)
            # λ_e minimises the DICE objective at the e-network's weights (e held fixed).
            loss_lamb_e = lamb_e_loss(e_values.detach(), e_v_fixed, mult.lamb_e, cfg.alpha, cfg.f)

            log_prob_data = self.actor.log_prob(obs, batch.actions)
            _, log_prob_sampled = self.actor.sample_from(obs, noise)
            coeff = mult.log_entropy_coeff.exp()
            loss_pi = policy_loss(
                log_prob_data,
                w_e.detach(),
                log_prob_sampled,
                coeff.detach() if cfg.entropy_constraint else coeff.new_zeros(()),
            )
            loss_coeff = entropy_coeff_loss(
                mult.log_entropy_coeff, log_prob_sampled.detach(), self.target_entropy
            )
        # Every parameter gets its gradient from its own loss only, so one backward suffices.
        trained = {"value_loss": loss_v, "e_loss": loss_e, "lamb_e_loss": loss_lamb_e}
        reported = {"policy_loss": loss_pi, "entropy_coeff_loss": loss_coeff}
        if train_policy:
            trained["policy_loss"] = reported.pop("policy_loss")
            if cfg.entropy_constraint:
                trained["entropy_coeff_loss"] = reported.pop("entropy_coeff_loss")
        return trained, {
            **{name: loss.detach() for name, loss in reported.items()},
            "lamb_v": mult.lamb_v.detach(),
            "lamb_e": mult.lamb_e.detach(),
            "w_v_mean": w_v.detach().mean(),
            "w_e_mean": w_e.detach().mean(),
            "w_e_max": w_e.detach().max(),
            "v_mean": v.detach().mean(),
            "entropy_coeff": coeff.detach(),
        }

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """One stage: the DICE losses, with the policy's from `warmup_updates` on (before, they
        are diagnostics); the policy's noise from `generator`."""
        noise = torch.randn(batch.actions.shape, generator=generator).to(self.device)
        if self.updates >= self.config.warmup_updates:
            return [Stage(self.all_losses, (batch, noise), ("value", "e", "actor"))]
        return [Stage(self.dice_losses, (batch, noise), ("value", "e"))]

    @torch.no_grad()
    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        obs = self.normalizer(observations)
        if deterministic:
            return self.actor.mode(obs)
        action, _ = self.actor.sample(obs, self.generator)
        return action

    @torch.no_grad()
    def weights(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """w_e(s, a), the learned stationary distribution correction d*/d^D, (B,)."""
        e_values = self.e_net(self.normalizer(observations), actions)
        y = (e_values - self.multipliers.lamb_e) / self.config.alpha
        return inverse_f_prime(y, self.config.f)


ALGORITHM = OptiDICE
