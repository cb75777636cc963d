"""3DICE's equations (paper section "3DICE"), as pure functions of tensors.

DiDrive (`didrive.algorithms.didrive`) wires them into its stage-2 update and its decision;
RHDif, the representation they train beside, is `didrive.algorithms.rhdif`. Notation as in the
paper: Q̃ the target critics' aggregate, V the value, Ṽ its PPI average, g the guidance, w the
density ratio, α the dual constraint's strength.

- the value loss (eq. value_loss_smooth) with the soft-χ² conjugate f*;
- the density ratio w = (f')⁻¹((Q̃ − Ṽ)/α), in log form, clipped;
- the guidance loss (eqs. igl, dual_loss_smooth), overflow-safe;
- the critics' TD loss and their action input;
- the relative units' scale mean |Q̃| (`q_scale`) and its running copy for acting (`QScale`);
- candidate selection (eq. Selection) over the ensemble's Q, and the effective sample share
  that says whether w can tell candidates apart.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import nn

from didrive.algorithms.reducer import IDENTITY, Reducer

EXP_LINEAR_ABOVE = 20.0
"""exp(z) is continued linearly above this exponent in the IGL loss (finite loss and gradient)."""
LOG_W_MIN = math.log(1e-40)
"""Lower clip of log w (Diffusion-DICE clamps w at 1e-40)."""
Selection = Literal["mean", "min", "lcb", "first"]
"""Candidate selection rules (DiDrive's `Config.selection`)."""


def soft_chi2_conjugate(y: torch.Tensor) -> torch.Tensor:
    """f*(y) of Diffusion-DICE's soft-χ²: y + y²/4 for y ≥ 0, eʸ − 1 for y < 0."""
    return torch.where(y >= 0, y + 0.25 * y * y, torch.expm1(y.clamp(max=0.0)))


def log_density_ratio(y: torch.Tensor, w_max: float) -> torch.Tensor:
    """log w with w = (f')⁻¹(y) = y/2 + 1 (y ≥ 0), eʸ (y < 0); clipped to [1e-40, w_max]."""
    log_w = torch.where(y >= 0, torch.log1p(0.5 * y.clamp(min=0.0)), y)
    return log_w.clamp(LOG_W_MIN, math.log(w_max))


def critic_actions(actions: torch.Tensor, repeat: int) -> torch.Tensor:
    """The critics' action input: `repeat` copies of each action side by side (B, repeat·act)."""
    return actions.repeat(1, repeat) if repeat > 1 else actions


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Σ_members mean_batch (Q_j(s, a) − y)² for q (M, B) and y (B,)."""
    return (q - target).pow(2).mean(1).sum()


def value_loss(
    q_tilde: torch.Tensor,
    v: torch.Tensor,
    v_term: torch.Tensor,
    *,
    alpha: float | torch.Tensor,
    gamma: float,
    c_clip: float,
    lambda_v: float | torch.Tensor,
    clamp_at_zero: bool,
) -> torch.Tensor:
    """Paper eq. value_loss_smooth: α E[clamp(f*((Q̃−V)/α), 0, c)] + (1−γ)E[V] + λ_v E[V²].

    `v` is V on the batch states (in f* and the V² term), `v_term` V on the states of the
    (1 − γ) E[V] term (the same tensor, or V at episode starts).
    """
    conj = soft_chi2_conjugate((q_tilde - v) / alpha)
    clipped = conj.clamp(0.0 if clamp_at_zero else None, c_clip)
    return alpha * clipped.mean() + (1.0 - gamma) * v_term.mean() + lambda_v * v.pow(2).mean()


def safe_exp(z: torch.Tensor) -> torch.Tensor:
    """exp(z), continued linearly above EXP_LINEAR_ABOVE (finite value and gradient)."""
    capped = z.clamp(max=EXP_LINEAR_ABOVE)
    return torch.exp(capped) * (1.0 + (z - capped))


def guidance_loss(
    g: torch.Tensor, log_w: torch.Tensor, *, lambda_var: float, lambda_mean: float,
    reducer: Reducer = IDENTITY,
) -> torch.Tensor:
    """Paper eq. dual_loss_smooth: E[w e^{−g} + g] + λ_var Var(g) + λ_mean |E g|, overflow-safe.
    Var(g) and E g are the whole minibatch's (`reducer`: across data-parallel workers)."""
    igl = (safe_exp(log_w - g) + g).mean()
    return igl + lambda_var * reducer.var(g) + lambda_mean * reducer.mean(g).abs()


class QScale(nn.Module):
    """A running mean |Q̃| (over minibatches, PPI decay η), kept for acting: `steering` measures
    w with the scale training used, where a decision has no minibatch of its own. Training
    itself divides by the minibatch's mean |Q̃| (`q_scale`), as TD3-BC does: a running value
    lags critics that are still growing. 0 until the first stage-2 update. A buffer, so
    checkpoints keep it."""

    value: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("value", torch.tensor(0.0))

    @torch.no_grad()
    def track(self, batch_value: float, decay: float) -> None:
        if math.isfinite(batch_value):
            self.value.copy_(torch.tensor(batch_value) if not bool(self.value > 0)
                             else decay * self.value + (1.0 - decay) * batch_value)


SCALE_FLOOR = 1e-3
"""Lower bound of mean |Q̃| as a scale (critics still near zero at the start of stage 2)."""


def q_scale(q_tilde: torch.Tensor, reducer: Reducer = IDENTITY) -> torch.Tensor:
    """mean |Q̃| over the pairs at hand (detached by the caller), floored; in training over the
    whole minibatch (`reducer`: across data-parallel workers)."""
    return reducer.mean(q_tilde.abs()).clamp_min(SCALE_FLOOR)


def candidate_scores(q: torch.Tensor, rule: Selection, k: float) -> torch.Tensor:
    """Paper eq. Selection: the score of each candidate from the M critics' Q (M, N) -> (N,):
    the ensemble mean (the paper), the ensemble minimum, or the lower confidence bound
    mean − k · std over the members."""
    if rule == "min":
        return q.amin(0)
    if rule == "lcb":
        return q.mean(0) - k * q.std(0)
    return q.mean(0)


def effective_sample_share(weights: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """ESS / N = (Σ w)² / (N Σ w²) along `dim`: 1 when all weights are equal (reweighting is
    inert), 1/N when one sample carries all the weight."""
    n = weights.shape[dim]
    return weights.sum(dim).pow(2) / (n * weights.pow(2).sum(dim)).clamp_min(1e-30)
