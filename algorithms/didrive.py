"""DiDrive: the RHDif diffusion behaviour policy optimised with 3DICE (the paper's method).

Paper section "3DICE" (Representation-Guidance-Optimization-Selection); notation as there.

Stage 1 (`updates < pretrain_steps`): behaviour pretraining of RHDif, ε-matching loss
    L_bc = E ‖ε − ε_θ(√ᾱ_t a + √(1−ᾱ_t) ε, t | s)‖²           (lr 3e-4, batch 1024).
Stage 2 (3DICE), one step of each of:
- critics Q_1..Q_M (M = 16, one batched ensemble): TD towards r + γ(1 − d) Ṽ(s'), with Ṽ the
  PPI average of V; target ensemble Q̃ by Polyak EMA (τ);
- value (eq. value_loss_smooth):
    L_V = α E[clamp(f*((Q̃ − V)/α), 0, c_clip)] + (1 − γ) E[V(s)] + λ_v E[V(s)²],
  f* the soft-χ² conjugate (y + y²/4 for y ≥ 0, eʸ − 1 below);
- density ratio w = (f')⁻¹((Q̃ − Ṽ)/α) = y/2 + 1 (y ≥ 0), eʸ (y < 0): non-negative, clipped;
- guidance g(s, a_t, t) by IGL (eqs. igl, dual_loss_smooth) on `guidance_copies` noised copies
  of each dataset action:
    L_g = E[w e^{−g} + g] + λ_var Var(g) + λ_mean |E g|,
  with w e^{−g} evaluated as exp(log w − g) from the closed-form log w (no overflow of e^{−g},
  no log 0) and linearised above exp(EXP_LINEAR_ABOVE);
- PPI: Ṽ ← η Ṽ + (1 − η) V and g̃ ← η g̃ + (1 − η) g after every stage-2 update.
Selection: guided reverse diffusion (ε̂ = ε − s · √(1 − ᾱ_t) ∇_a g̃, the paper's s = 1),
K = 32 candidates per state, the action with the highest ensemble-mean Q (`selection="mean"`;
"min", "lcb" and "first", one guided sample, are the alternatives; "first" is the default).

Where the paper is ambiguous the default is the paper as written and the alternative a field
(`clamp_at_zero`, `value_states`, `guidance_scale`); docs/notes/didrive.md records what each
did on the same data. Where we depart from the paper or its references, the field keeps their
choice selectable: `dice_units="absolute"` (α and λ_v in Q units, as the paper's equations are
written; the default "relative" measures them against mean |Q̃|), `guidance.action_repeat=1`
(the references' plain guidance input), `selection="mean"`. `steering` tells whether 3DICE acts
(guided against unguided candidates from the same noise, ESS of w). `dice_enabled=False` is
the ablation row A (behaviour diffusion only: no critics, value or guidance are built, and
`act` returns one diffusion sample per state).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from didrive.algorithms.base import (
    AgentBase,
    Batch,
    Spec,
    adam,
    scalars,
)
from didrive.algorithms.compiling import compile_graph
from didrive.algorithms.diffusion import (
    Diffusion,
    DiffusionConfig,
    GuidanceNet,
    GuidanceNetConfig,
    repeat_rows,
)
from didrive.algorithms.nets import (
    CriticEnsemble,
    MLPConfig,
    ValueNet,
    cast_tensors,
    frozen_copy,
)
from didrive.algorithms.rhdif import CMCMConfig, RGSEConfig, RHDif, RHDifConfig
from didrive.algorithms.step import Losses, Stage

EXP_LINEAR_ABOVE = 20.0
"""exp(z) is continued linearly above this exponent in the IGL loss (finite loss and gradient)."""
LOG_W_MIN = math.log(1e-40)
"""Lower clip of log w (Diffusion-DICE clamps w at 1e-40)."""
Selection = Literal["mean", "min", "lcb", "first"]
"""Candidate selection rules (`Config.selection`)."""
LEGACY_DEFAULTS: dict[str, str] = {"selection": "mean", "dice_units": "absolute"}
"""What a stored config written before these settings existed (2d853c5 and earlier) meant by
leaving them out: `load_checkpoint` fills them in, so an old checkpoint acts as it did.
(`guidance.action_repeat` needs no entry: GuidanceNetConfig's own default is the old input.)"""
STEERING = ("guidance_shift", "guidance_q_gain", "selection_changed", "selection_shift",
            "candidate_w_ess")
"""Per-state diagnostics of `DiDrive.steering`: whether 3DICE acts."""


@dataclass(frozen=True)
class Config:
    """DiDrive hyperparameters; the paper's values where it gives them, else named sources."""

    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    """VP schedule, K = 15 steps (paper); sampler="ddim", sample_steps ≤ 5: the fast option."""
    rhdif: RHDifConfig = field(default_factory=RHDifConfig)
    rgse: RGSEConfig = field(default_factory=RGSEConfig)
    cmcm: CMCMConfig = field(default_factory=CMCMConfig)
    critic: MLPConfig = field(default_factory=lambda: MLPConfig(hidden=(256, 256)))
    """Each ensemble member (Diffusion-DICE: 2×256 ReLU)."""
    value: MLPConfig = field(default_factory=lambda: MLPConfig(hidden=(256, 256), layer_norm=True))
    """V(s) (Diffusion-DICE: 2×256 with LayerNorm)."""
    guidance: GuidanceNetConfig = field(
        default_factory=lambda: GuidanceNetConfig(
            time_dim=32, net=MLPConfig(hidden=(256, 256, 256), activation="silu"),
            action_repeat=32,
        )
    )
    """g(s, a_t, t): SiLU MLP (Diffusion-DICE 4×256; 3×256 here for the latency budget; other
    activations and LayerNorm act through autograd's ∇g, `guidance_gradient`). The
    noisy action enters as 32 copies, the critics' treatment (ours; 1 is the references'
    plain input): on the 8-mode bandit one guided sample reached mode 4 in 0.38 of draws
    instead of 0.26 after 200 3DICE updates (docs/notes/didrive.md)."""
    dice_enabled: bool = True
    """False: ablation row A, behaviour diffusion only (no critics, value, guidance)."""
    batch_size: int = 1024
    """Paper: 1024 (both stages)."""
    pretrain_steps: int = 50_000
    """Stage-1 updates before 3DICE starts (not given in the paper; our choice)."""
    behaviour_lr: float = 3e-4
    """Paper: 3e-4 for RHDif pretraining."""
    critic_lr: float = 3e-4
    """Q ensemble (Diffusion-DICE: 3e-4)."""
    value_lr: float = 4e-5
    """Paper: 4e-5 for the value network."""
    guidance_lr: float = 3e-4
    """g (Diffusion-DICE: 3e-4)."""
    gamma: float = 0.99
    """Paper: γ = 0.99."""
    critics: int = 16
    """M, the ensemble size (paper: 16)."""
    candidates: int = 32
    """K candidates per state at decision time (paper's inference_sample: 32)."""
    selection: Selection = "first"
    """How a decision picks among its K guided candidates: "mean", the argmax of the M-critic
    mean Q (the paper's Selection equation; the paper preset and Table 3's sweep set it);
    "min", of the ensemble minimum; "lcb", of mean − selection_k · std over the members (a
    candidate the critics disagree on is one they extrapolate to); "first", the first guided
    sample, no critic (the guidance alone steers; the same candidates as the other rules, so
    they can be compared decision by decision). Default "first", by the closed-loop
    measurement (`didrive bench steering`, docs/notes/didrive.md): after 8,000 3DICE updates
    every critic rule drove off the road in 60-83 % of 1000-step episodes at 60 vehicles (SR
    0-13 % against row A's 67-77 %), because the critics' spread over a state's candidates
    (0.023) was below their own disagreement (0.032) and the argmax turned that noise into a
    steady lean to steering and throttle."""
    selection_k: float = 1.0
    """k of the "lcb" rule (ours)."""
    steering_probe_every: int = 10
    """`diagnose` (evaluation) computes the steering diagnostics (`steering`) on every n-th
    call and reports NaN on the others: each probe costs a guided and an unguided sampling."""
    tau: float = 0.005
    """Polyak rate of the target critics Q̃ (Diffusion-DICE: 0.005)."""
    eta: float = 0.995
    """PPI decay η of Ṽ and g̃ (paper: η ∈ [0, 1), value not given; our choice)."""
    dice_units: Literal["relative", "absolute"] = "relative"
    """What α and λ_v are measured in. "absolute": Q units, the paper's equations as written
    (Diffusion-DICE's α = 0.5 assumes rewards normalised to about 1 a step and converged
    critics). "relative" (ours, TD3-BC's device): α multiplies and λ_v divides a running mean
    |Q̃| (`QScale`), so y = (Q̃ − Ṽ)/(α mean|Q̃|) is the advantage as a share of the value:
    w, c_clip and the V² pull mean the same whatever the reward scale and while the critics
    are still growing towards their fixed point. Measured: with absolute α = 0.5 the density
    ratio stayed within ±10 % of 1 for the first 3,000 3DICE updates on our world's data at
    either reward scale, and guided samples were the behaviour samples (docs/notes/didrive.md,
    "Calibration")."""
    alpha: float = 0.05
    """α, strength of the dual constraint: a share of mean |Q̃| (dice_units="relative"; ours,
    chosen by the calibration in docs/notes/didrive.md) or Q units ("absolute";
    Diffusion-DICE uses 0.5). An action whose advantage is −α of the value gets w = e⁻¹."""
    c_clip: float = 10.0
    """c_clip, upper clip of f* in the value loss (not given in the paper; our choice)."""
    lambda_v: float = 1e-3
    """λ_v, weight of E[V²] (not given in the paper; our choice); of E[V²]/mean|Q̃| with
    dice_units="relative" (its gradient 2 λ_v V / mean|Q̃| ≈ 2 λ_v then sits beside the
    (1 − γ) of the E[V] term at any scale; in Q units the pull grows with V)."""
    lambda_var: float = 1e-3
    """λ_var, weight of Var(g) (not given in the paper; our choice)."""
    lambda_mean: float = 1e-3
    """λ_mean, weight of |E g| (not given in the paper; our choice)."""
    w_max: float = 100.0
    """Upper clip of w (Diffusion-DICE: 100)."""
    clamp_at_zero: bool = True
    """Paper: clamp(f*, 0, c_clip), which zeroes the gradient of the y < 0 branch. False:
    clamp only from above (Diffusion-DICE's loss, which has no clamp, plus the c_clip cap)."""
    value_states: Literal["dataset", "initial"] = "dataset"
    """States of the (1 − γ) E[V] term: "dataset" = E over d^D as the paper writes it;
    "initial" = episode starts (Batch.initial_observations), as in DICE theory."""
    guidance_scale: float = 1.0
    """s in ε̂ = ε − s √(1 − ᾱ_t) ∇g (paper's score identity: 1; Diffusion-DICE tunes 1–4)."""
    inference_dtype: Literal["float32", "bfloat16"] = "float32"
    """dtype of the networks inside `act` (the fused sampler's weights are cast once per set of
    weights; noise, the DDPM update and the returned actions stay float32). bfloat16 pays off
    for batched decisions (lockstep evaluation) on CPUs with AMX, and is slower for one state
    (docs/notes/didrive.md). An acting setting, not a training one:
    `didrive evaluate ... inference_dtype=bfloat16`."""
    inference_compile: bool = False
    """Run each decision (encode, the K-step loop, the selection) as one torch.compile
    (Inductor) graph: the same noise draws and, to float rounding, the same actions as the eager
    fused loop, faster per decision (docs/notes/didrive.md). Batches are padded to a power of
    two (`compiled_batch`), one static graph each, compiled by its first decision (tens of
    seconds, a few with a warm Inductor cache; evaluation compiles outside its timed
    decisions). Needs a C++ compiler. An acting
    setting, like inference_dtype."""
    guidance_copies: int = 4
    """Noised copies of each dataset action in the IGL loss (Diffusion-DICE uses several)."""
    critic_action_repeat: int = 32
    """The action enters each critic as this many copies next to the 307-dim state (1: the
    plain [s, a] concatenation of Diffusion-DICE). With one copy the 2 action inputs sit next
    to 307 normalised state inputs, and since Adam moves every weight by about the same step,
    the critics fit the reward through the (per-sample unique) state far faster than through
    the action: on the 8-mode bandit they memorise it (train loss 0.003 after 1600 updates)
    while Q at the mode centres stays nearly linear in a (0.41 vs 0.44 for true 0.2 vs 1.0).
    r copies = a fixed linear embedding that gives the action r times the step and √r times
    the initial scale; 32 measured as sharp as critics without state noise (notes). Inference
    folds the copies into one (act, H) weight, so decisions cost the same."""
    q_aggregate: Literal["mean", "min"] = "mean"
    """How Q̃ combines the target ensemble in the value loss and w (the paper selects by the
    mean; "min" is the pessimistic alternative)."""
    stage2_behaviour: bool = False
    """Keep training RHDif in stage 2 (False: frozen prior, as Diffusion-DICE)."""
    grad_clip: float | None = None
    """Gradient-norm clip for every optimiser (None: off)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.eta < 1.0:
            raise ValueError(f"eta must be in [0, 1), got {self.eta}")
        if self.alpha <= 0 or self.c_clip <= 0 or self.w_max <= 0:
            raise ValueError("alpha, c_clip and w_max must be > 0")
        if min(self.candidates, self.critics, self.guidance_copies,
               self.critic_action_repeat) < 1:
            raise ValueError("candidates, critics, guidance_copies and critic_action_repeat "
                             "must be >= 1")
        if self.selection not in ("mean", "min", "lcb", "first"):
            raise ValueError(f"selection must be mean, min, lcb or first, got {self.selection!r}")
        if self.steering_probe_every < 1:
            raise ValueError("steering_probe_every must be >= 1")
        if self.inference_compile and not closed_form_applies(self.guidance.net):
            raise ValueError("inference_compile: the compiled decision needs the closed-form "
                             "∇g (guidance.net with SiLU and no LayerNorm); this guidance "
                             "net acts through autograd, uncompiled")

    def stage_updates(self, steps: int) -> list[tuple[str, str, int]]:
        """(stage key, label, updates) of a run of `steps` updates, zero-update stages left
        out: behaviour pretraining first (`pretrain_steps`), then 3DICE; without 3DICE (row A)
        a run never leaves stage 1."""
        first = steps if not self.dice_enabled else min(self.pretrain_steps, steps)
        stages = [("stage1", "stage 1 (behaviour)", first),
                  ("stage2", "stage 2 (3DICE)", steps - first)]
        return [stage for stage in stages if stage[2]]


# -- pure loss functions -------------------------------------------------------------------------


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
    g: torch.Tensor, log_w: torch.Tensor, *, lambda_var: float, lambda_mean: float
) -> torch.Tensor:
    """Paper eq. dual_loss_smooth: E[w e^{−g} + g] + λ_var Var(g) + λ_mean |E g|, overflow-safe."""
    igl = (safe_exp(log_w - g) + g).mean()
    return igl + lambda_var * g.var() + lambda_mean * g.mean().abs()


class QScale(nn.Module):
    """A running mean |Q̃| (over minibatches, PPI decay η), kept for acting: `steering` measures
    w with the scale training used, where a decision has no minibatch of its own. Training
    itself divides by the minibatch's mean |Q̃| (`q_scale`), as TD3-BC does: a running value
    lags critics that are still growing (measured 0.5 of the batch's value after 500 3DICE
    updates with η = 0.995). 0 until the first stage-2 update. A buffer, so checkpoints keep it."""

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


def q_scale(q_tilde: torch.Tensor) -> torch.Tensor:
    """mean |Q̃| over the pairs at hand (detached by the caller), floored."""
    return q_tilde.abs().mean().clamp_min(SCALE_FLOOR)


# -- fast inference pieces -----------------------------------------------------------------------


def closed_form_applies(net: MLPConfig) -> bool:
    """Whether `GuidanceGradient` covers a guidance network of this shape (SiLU, no LayerNorm);
    any other acts through `AutogradGuidanceGradient`."""
    return net.activation == "silu" and not net.layer_norm


def guidance_gradient(
    net: GuidanceNet, config: MLPConfig, obs_dim: int, steps: int
) -> GuidanceGradient | AutogradGuidanceGradient:
    """∇_a g for sampling: the closed form where it applies, else autograd (same values)."""
    if closed_form_applies(config):
        return GuidanceGradient(net, obs_dim, steps)
    return AutogradGuidanceGradient(net)


class AutogradGuidanceGradient:
    """∇_a g(s, a_t, t) of any GuidanceNet through autograd, with `GuidanceGradient`'s
    interface: the plain form, for the networks the closed form does not cover. It runs in
    float32 whatever the acting dtype and also inside `torch.inference_mode()` (it leaves it
    for the gradient)."""

    def __init__(self, net: GuidanceNet) -> None:
        self.net = net

    def to(self, dtype: torch.dtype) -> AutogradGuidanceGradient:
        del dtype  # the inputs are cast to float32 instead
        return self

    def state_rows(self, states: torch.Tensor, repeats: int) -> torch.Tensor:
        """The normalised states (B, obs), each repeated `repeats` times: (B·r, obs)."""
        return repeat_rows(states, repeats)

    def __call__(
        self, noisy: torch.Tensor, t: int | torch.Tensor, state_rows: torch.Tensor
    ) -> torch.Tensor:
        """∇_a g for a_t (N, act) at step t (an int, or (N,) indices), states (N, obs)."""
        steps = (torch.full((noisy.shape[0],), t, device=noisy.device) if isinstance(t, int)
                 else t)
        with torch.inference_mode(False), torch.enable_grad():
            probe = noisy.float().clone().requires_grad_(True)
            energy = self.net(state_rows.float().clone(), probe, steps.clone()).sum()
            (grad,) = torch.autograd.grad(energy, probe)
        return grad.to(noisy.dtype)


class GuidanceGradient:
    """∇_a g(s, a_t, t) of a GuidanceNet in closed form, no autograd (works in inference_mode).

    g's first layer is W [s; a; emb(t)] + b: `state_rows` computes W_s s + b once per decision
    and the W_t emb(t) rows of all K steps are tabulated once per set of weights. A step then
    costs the action-side matmul, the hidden layers and their transposed products: the forward
    keeps each layer's pre-activation z, and the backward applies δ ⊙ SiLU'(z) with
    `aten.silu_backward` (the kernel autograd uses), one op per layer.
    """

    def __init__(self, net: GuidanceNet, obs_dim: int, steps: int) -> None:
        layers = [m for m in net.net if isinstance(m, nn.Linear)]
        first, *hidden, head = layers
        time_dim = net.time.proj[-1].out_features
        obs, act_in = obs_dim, first.in_features - time_dim - obs_dim
        weight = first.weight
        self.state_weight = weight[:, :obs].t()
        self.first_bias = first.bias
        # (H, act), for the last product; with r action copies W [a, …, a] = (Σ_k W_k) a.
        self.action_weight = weight[:, obs : obs + act_in].unflatten(
            1, (net.action_repeat, -1)).sum(1)
        self.action_weight_t = self.action_weight.t().contiguous()
        self.time_part = F.linear(net.time(torch.arange(steps, device=weight.device)),
                                  weight[:, obs + act_in :])
        self.forward_weights = [(layer.bias, layer.weight.t().contiguous()) for layer in hidden]
        self.backward_weights = [layer.weight for layer in hidden]
        self.head = head.weight  # (1, H) = ∂g / ∂(last hidden activation)

    def to(self, dtype: torch.dtype) -> GuidanceGradient:
        """A copy whose tensors are `dtype` (inputs must then be `dtype` too)."""
        return cast_tensors(self, dtype)

    def state_rows(self, states: torch.Tensor, repeats: int) -> torch.Tensor:
        """W_s s + b for normalised states (B, obs), each repeated `repeats` times: (B·r, H)."""
        return repeat_rows(torch.addmm(self.first_bias, states, self.state_weight), repeats)

    def __call__(
        self, noisy: torch.Tensor, t: int | torch.Tensor, state_rows: torch.Tensor
    ) -> torch.Tensor:
        """∇_a g for a_t (N, act) at step t (an int, or (N,) indices), state rows (N, H)."""
        z = torch.addmm(state_rows + self.time_part[t], noisy, self.action_weight_t)
        pre_activations = [z]
        for bias, weight in self.forward_weights:
            z = torch.addmm(bias, F.silu(z), weight)
            pre_activations.append(z)
        delta = self.head.expand_as(z)
        for index in range(len(pre_activations) - 1, -1, -1):
            delta = torch.ops.aten.silu_backward(delta, pre_activations[index])
            weight = self.backward_weights[index - 1] if index else self.action_weight
            delta = delta @ weight
        return delta


def critic_action_weight(critic: CriticEnsemble, obs_dim: int, act_dim: int) -> torch.Tensor:
    """Layer 1's action columns with the r action copies summed: [a, …, a] W = a Σ_k W_k."""
    weight = critic.action_columns(obs_dim)  # (M, r·act, H)
    return weight.unflatten(1, (-1, act_dim)).sum(1) if weight.shape[1] != act_dim else weight


def candidate_scores(q: torch.Tensor, rule: Selection, k: float) -> torch.Tensor:
    """Score of each candidate from the M critics' Q (M, N) -> (N,): the ensemble mean (the
    paper), the ensemble minimum, or the lower confidence bound mean − k · std over members."""
    if rule == "min":
        return q.amin(0)
    if rule == "lcb":
        return q.mean(0) - k * q.std(0)
    return q.mean(0)


def select_candidates(
    critic: CriticEnsemble, states: torch.Tensor, candidates: torch.Tensor, count: int,
    rule: Selection = "mean", k: float = 1.0, action_weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The best of each state's `count` candidates by `candidate_scores` (state side once).

    states (B, obs) normalised, candidates (B·count, act) -> the chosen (B, act) and their
    indices (B,), through `CriticEnsemble.forward_repeated` with layer 1's action weight
    `critic_action_weight` (the action copies summed; pass it to reuse it across decisions).
    Runs in the critic's dtype and returns the given candidates.
    """
    dtype = critic.dtype
    if action_weight is None:
        action_weight = critic_action_weight(critic, states.shape[1], candidates.shape[1])
    q = critic.forward_repeated(states.to(dtype), candidates.to(dtype), action_weight)
    best = candidate_scores(q, rule, k).view(-1, count).argmax(1)  # q is float32
    rows = torch.arange(len(best), device=best.device)
    chosen = candidates.view(-1, count, candidates.shape[1])[rows, best]
    return chosen, best


def effective_sample_share(weights: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """ESS / N = (Σ w)² / (N Σ w²) along `dim`: 1 when all weights are equal (reweighting is
    inert), 1/N when one sample carries all the weight."""
    n = weights.shape[dim]
    return weights.sum(dim).pow(2) / (n * weights.pow(2).sum(dim)).clamp_min(1e-30)


class FastPolicy:
    """Everything `act` needs that depends only on the weights, built once per set of weights.

    The reverse-diffusion loop is fused: per step one call of the tabulated denoiser, one of
    the guidance gradient (`guidance_gradient`: closed form for a SiLU net without LayerNorm,
    autograd for any other) and the DDPM (or DDIM) update with precomputed coefficients.
    The noise is drawn first (`draw_noise`): the same draws from the same generator, in the
    same order, as `Diffusion.sample`; `DiDrive.act_reference` is the unfused path it must
    equal (tested). `decide`, a function of the observations and that noise only, is what
    `inference_compile` hands to torch.compile (static shapes: a dynamic-shape graph was much
    slower, docs/notes/didrive.md).
    """

    def __init__(self, agent: DiDrive) -> None:
        cfg = agent.config
        self.diffusion = agent.diffusion
        self.normalizer = agent.normalizer
        steps = agent.diffusion.steps
        self.denoiser = agent.nets["denoiser"].sampler(steps)
        self.dice = cfg.dice_enabled
        self.count = cfg.candidates if self.dice else 1
        self.selection, self.selection_k = cfg.selection, cfg.selection_k
        self.guidance = (guidance_gradient(agent.nets["guidance_ema"], cfg.guidance.net,
                                           agent.spec.obs_dim, steps) if self.dice else None)
        self.critic = agent.nets["critic"] if self.dice else None
        self.critic_action_weight = (
            critic_action_weight(self.critic, agent.spec.obs_dim, agent.spec.act_dim)
            if self.critic is not None else None)
        self.dtype = getattr(torch, cfg.inference_dtype)
        if self.dtype != torch.float32:  # encode stays float32: once per state, not per step
            self.denoiser = self.denoiser.to(self.dtype)
            self.guidance = self.guidance.to(self.dtype) if self.guidance is not None else None
            if self.critic is not None:
                self.critic = copy.deepcopy(self.critic).to(self.dtype)
            if self.critic_action_weight is not None:
                self.critic_action_weight = self.critic_action_weight.to(self.dtype)
        self.compiled = compiled(self.decide) if cfg.inference_compile else None

    def __call__(
        self, observations: torch.Tensor, guidance_scale: float, generator: torch.Generator,
        select: bool,
    ) -> torch.Tensor:
        states = observations.shape[0]
        noise = [z.to(observations.device) for z in self.draw_noise(states * self.count,
                                                                     generator)]
        if self.compiled is None:
            return self.decide(observations, noise, guidance_scale, select)
        # The padding rows (copies of the last state, zero noise) are decided independently of
        # the real ones and dropped. An inference tensor either way (`act` runs in
        # inference_mode): the graph's guards check the dispatch keys.
        padded = compiled_batch(states)
        if not observations.is_inference():
            observations = observations.clone()
        if padded != states:
            observations = torch.cat([observations,
                                      observations[-1:].expand(padded - states, -1)])
            noise = [torch.cat([z, z.new_zeros(((padded - states) * self.count, z.shape[1]))])
                     for z in noise]
        actions = self.compiled(observations, noise, guidance_scale, select)
        return actions[: states * (1 if select and self.critic is not None else self.count)]

    def draw_noise(self, rows: int, generator: torch.Generator) -> list[torch.Tensor]:
        """x_K, then (DDPM) the noise of each step above 0: Diffusion.sample's draws, in order."""
        ddpm = self.diffusion.config.sampler != "ddim"
        draws = self.diffusion.steps if ddpm else 1
        return [torch.randn((rows, self.diffusion.act_dim), generator=generator)
                for _ in range(draws)]

    def decide(
        self, observations: torch.Tensor, noise: list[torch.Tensor], guidance_scale: float,
        select: bool,
    ) -> torch.Tensor:
        """Raw observations (B, obs) and `draw_noise`'s tensors -> actions (B, act), or all
        B·count candidates without `select`."""
        count, dtype = self.count, self.dtype
        states = self.normalizer(observations)
        rows = self.denoiser.rows(self.denoiser.encode(observations).to(dtype), count)
        guidance = self.guidance if guidance_scale != 0.0 else None
        state_rows = (guidance.state_rows(states.to(dtype), count)
                      if guidance is not None else None)
        x = noise[0]
        alphas, betas, alpha_bars = self.diffusion.schedule
        clip = self.diffusion.config.clip_denoised
        ddim = self.diffusion.config.sampler == "ddim"
        visits = self.diffusion.ddim_steps() if ddim else range(self.diffusion.steps - 1, -1, -1)
        for i, step in enumerate(visits):
            ab = alpha_bars[step]
            sigma = math.sqrt(1.0 - ab)
            x_in = x.to(dtype)  # x itself when float32
            eps = self.denoiser.step(x_in, step, rows).float()
            if guidance is not None and state_rows is not None:  # both or neither
                eps = eps.sub_(guidance(x_in, step, state_rows).float(),
                               alpha=guidance_scale * sigma)
            x0 = torch.sub(x, eps, alpha=sigma).mul_(1.0 / math.sqrt(ab))
            if clip:
                x0 = x0.clamp_(-1.0, 1.0)
            if ddim:
                ab_prev = alpha_bars[visits[i + 1]] if i + 1 < len(visits) else 1.0
                eps = torch.sub(x, x0, alpha=math.sqrt(ab)).mul_(1.0 / sigma)
                x = x0.mul_(math.sqrt(ab_prev)).add_(eps, alpha=math.sqrt(1.0 - ab_prev))
                continue
            ab_prev = alpha_bars[step - 1] if step > 0 else 1.0
            beta = betas[step]
            mean = x0.mul_(beta * math.sqrt(ab_prev) / (1 - ab)).add_(
                x, alpha=(1 - ab_prev) * math.sqrt(alphas[step]) / (1 - ab))
            if step > 0:
                mean = mean.add_(noise[len(visits) - step],
                                 alpha=math.sqrt(beta * (1 - ab_prev) / (1 - ab)))
            x = mean
        actions = x.clamp_(-1.0, 1.0)  # x is the loop's own tensor, not noise[0]
        if self.critic is None or not select:
            return actions
        if self.selection == "first":
            return actions.view(-1, count, actions.shape[1])[:, 0]
        return select_candidates(self.critic, states, actions, count, self.selection,
                                 self.selection_k, self.critic_action_weight)[0]


def compiled_batch(states: int) -> int:
    """The batch a compiled decision of `states` states runs at: the next power of two, one
    static graph each, so a shrinking lockstep group needs a few graphs, not one per size."""
    return 1 << max(states - 1, 0).bit_length()


def compiled(decide: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """torch.compile (Inductor) of a whole decision (`compile_graph`)."""
    return compile_graph(decide, "inference_compile=true")


# -- the agent -----------------------------------------------------------------------------------


class DiDrive(AgentBase):
    name = "didrive"
    compilable = True

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        self.diffusion = Diffusion(config.diffusion, spec.act_dim)
        denoiser = RHDif(spec, self.normalizer, config.rhdif, config.rgse, config.cmcm)
        self.nets["denoiser"] = denoiser
        self.nets["diffusion"] = self.diffusion
        self.optimizers["behaviour"] = adam(denoiser.parameters(), config.behaviour_lr)
        self._inference: tuple[tuple[int, ...], FastPolicy] | None = None
        self._submodules: tuple[tuple[int, ...], list[nn.Module]] | None = None
        self._warm: set[tuple[int, int]] = set()  # (config, batch) pairs `warm_up` compiled
        self._diagnose_calls = 0
        if config.dice_enabled:
            critic = CriticEnsemble(spec.obs_dim, spec.act_dim * config.critic_action_repeat,
                                    config.critics, config.critic)
            value = ValueNet(spec.obs_dim, config.value)
            guidance = GuidanceNet(spec.obs_dim, spec.act_dim, config.guidance)
            self.nets.update({
                "q_scale": QScale(),
                "critic": critic, "critic_target": frozen_copy(critic),
                "value": value, "value_ema": frozen_copy(value),
                "guidance": guidance, "guidance_ema": frozen_copy(guidance),
            })
            self.optimizers["critic"] = adam(critic.parameters(), config.critic_lr)
            self.optimizers["value"] = adam(value.parameters(), config.value_lr)
            self.optimizers["guidance"] = adam(guidance.parameters(), config.guidance_lr)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """AgentBase's, accepting a state from before `QScale` existed (its value then 0: not
        yet tracked, so `steering` uses the candidates' own scale)."""
        nets = state.get("nets")
        if self.config.dice_enabled and nets is not None and "q_scale.value" not in nets:
            state = {**state, "nets": {**nets, "q_scale.value": torch.tensor(0.0)}}
        super().load_state_dict(state)

    @property
    def stage(self) -> int:
        """1 while pretraining the behaviour model (always, without 3DICE), then 2."""
        pretraining = self.updates < self.config.pretrain_steps or not self.config.dice_enabled
        return 1 if pretraining else 2

    # -- training ----------------------------------------------------------------------------

    def update(self, batch: Batch) -> dict[str, float]:
        if self.stage == 1:
            losses, extra = self.optimise(self._behaviour_stage(batch))
        else:
            cfg = self.config
            guided = repeat_rows(batch.actions, cfg.guidance_copies)
            t, noise = self.diffusion.draw(guided, self.generator)
            nets = self.nets
            stages = [Stage(
                self.dice_losses, (batch, guided, t, noise),
                ("critic", "value", "guidance"),
                targets=[(nets["critic_target"], nets["critic"]),
                         (nets["value_ema"], nets["value"]),
                         (nets["guidance_ema"], nets["guidance"])],
                tau=(cfg.tau, 1.0 - cfg.eta, 1.0 - cfg.eta),
                max_grad_norm=cfg.grad_clip,
            )]
            if cfg.stage2_behaviour:
                stages.append(self._behaviour_stage(batch))
            losses, extra = self.optimise(*stages)
            self.nets["q_scale"].track(float(extra["q_tilde_abs_mean"]), cfg.eta)
            extra["guidance_grad_norm"] = self._guidance_grad_norm(batch, guided, t, noise)
        self.updates += 1
        return scalars({**losses, **extra})

    def _behaviour_stage(self, batch: Batch) -> Stage:
        t, noise = self.diffusion.draw(batch.actions, self.generator)
        return Stage(self.behaviour_losses, (batch, t, noise), ("behaviour",),
                     max_grad_norm=self.config.grad_clip)

    def behaviour_losses(self, batch: Batch, t: torch.Tensor, noise: torch.Tensor) -> Losses:
        """RHDif's ε-matching loss at the drawn steps and noise (`Diffusion.draw`): a pure
        function of tensors, for `self.optimise`."""
        denoiser = self.nets["denoiser"]
        with self.autocast():
            context = denoiser.encode(batch.observations)
            loss = self.diffusion.loss_with(denoiser, batch.actions, context, t, noise).mean()
        return {"behaviour_loss": loss}, {}

    def dice_losses(self, batch: Batch, guided: torch.Tensor, t: torch.Tensor,
                    noise: torch.Tensor) -> Losses:
        """3DICE's critic, value and guidance losses (each trains only its own network, so one
        backward pass of their sum gives each its own gradient), all from the networks before
        the step, and their diagnostics; (t, ε) perturb `guided`, the guidance's action
        copies (`repeat_rows` of the batch's actions)."""
        cfg = self.config
        nets = self.nets
        with self.autocast():
            states = self.normalizer(batch.observations)
            next_states = self.normalizer(batch.next_observations)
            with torch.no_grad():
                next_v = nets["value_ema"](next_states)
                td_target = batch.rewards + cfg.gamma * (1.0 - batch.dones) * next_v
                critic_in = critic_actions(batch.actions, cfg.critic_action_repeat)
                q_target = nets["critic_target"](states, critic_in)
                q_tilde = self._aggregate(q_target)
                v_tilde = nets["value_ema"](states)
                advantage = q_tilde - v_tilde
                alpha, lambda_v = self._dice_weights(q_scale(q_tilde))
                log_w = log_density_ratio(advantage / alpha, cfg.w_max)
            q = nets["critic"](states, critic_in)
            q_loss = critic_loss(q, td_target)

            v = nets["value"](states)
            term_states = (self.normalizer(batch.initial_observations)
                           if cfg.value_states == "initial" else None)
            v_term = v if term_states is None else nets["value"](term_states)
            v_loss = value_loss(q_tilde, v, v_term, alpha=alpha, gamma=cfg.gamma,
                                c_clip=cfg.c_clip, lambda_v=lambda_v,
                                clamp_at_zero=cfg.clamp_at_zero)

            copies = cfg.guidance_copies
            noisy = self.diffusion.perturb_with(guided, t, noise)
            g = nets["guidance"](repeat_rows(states, copies), noisy, t)
            g_loss = guidance_loss(g, repeat_rows(log_w, copies), lambda_var=cfg.lambda_var,
                                   lambda_mean=cfg.lambda_mean)

        w = log_w.exp()
        losses = {"critic_loss": q_loss, "value_loss": v_loss, "guidance_loss": g_loss}
        return losses, {
            "q_mean": q.detach().mean(), "q_std_members": q.detach().std(0).mean(),
            "v_mean": v.detach().mean(), "v_std": v.detach().std(),
            "advantage_mean": advantage.mean(), "advantage_std": advantage.std(),
            "q_tilde_abs_mean": q_tilde.abs().mean(), "alpha_effective": torch.as_tensor(alpha),
            "w_mean": w.mean(), "w_std": w.std(), "w_max": w.max(), "w_min": w.min(),
            "w_ess": effective_sample_share(w),
            "w_clipped_share": (log_w >= math.log(cfg.w_max) - 1e-6).float().mean(),
            "g_mean": g.detach().mean(), "g_std": g.detach().std(),
        }

    def _aggregate(self, q_members: torch.Tensor) -> torch.Tensor:
        """Q̃ from the target ensemble's (M, N) values (`q_aggregate`)."""
        return q_members.mean(0) if self.config.q_aggregate == "mean" else q_members.amin(0)

    def _dice_weights(
        self, q_scale: torch.Tensor
    ) -> tuple[torch.Tensor | float, torch.Tensor | float]:
        """(α, λ_v) as the losses use them: the settings, or with dice_units="relative"
        α · mean|Q̃| and λ_v / mean|Q̃|."""
        cfg = self.config
        if cfg.dice_units == "absolute":
            return cfg.alpha, cfg.lambda_v
        return cfg.alpha * q_scale, cfg.lambda_v / q_scale

    @torch.no_grad()
    def _guidance_grad_norm(self, batch: Batch, guided: torch.Tensor, t: torch.Tensor,
                            noise: torch.Tensor) -> torch.Tensor:
        """‖∇_a g̃‖ of the stepped EMA guidance on the first copy of up to 64 rows: cheap next
        to the batch's updates."""
        copies, rows = self.config.guidance_copies, min(64, batch.size)
        first = slice(0, rows * copies, copies)  # the first copy of each of the first rows
        noisy = self.diffusion.perturb_with(guided[first], t[first], noise[first])
        states = self.normalizer(batch.observations[:rows])
        probe = guidance_gradient(self.nets["guidance_ema"], self.config.guidance.net,
                                  self.spec.obs_dim, self.diffusion.steps)
        return probe(noisy, t[first], probe.state_rows(states, 1)).norm(dim=-1).mean()

    # -- acting ------------------------------------------------------------------------------

    @torch.inference_mode()
    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """Guided reverse diffusion, `candidates` per state, argmax of the ensemble-mean Q.

        `deterministic` is accepted for the protocol: the sampler's noise comes from the agent's
        seeded generator, so a seed fixes the actions either way. Without 3DICE: one sample.
        """
        return self.sample_actions(observations, self.config.guidance_scale)

    @torch.inference_mode()
    def sample_actions(
        self, observations: torch.Tensor, guidance_scale: float, select: bool = True
    ) -> torch.Tensor:
        """act() with an explicit guidance scale; select=False returns all candidates (B·K, act).

        Runs the fused `FastPolicy`, rebuilt only when a weight or buffer it reads may have
        changed: after any update (the fused Adam kernel writes the weights without bumping
        their version counters), and after any other in-place write (EMA, load_state_dict,
        direct writes), which bumps a tensor's version counter.
        """
        return self._fast_policy()(observations, guidance_scale, self.generator, select)

    @torch.inference_mode()
    def steering(self, observations: torch.Tensor, seed: int = 0) -> dict[str, torch.Tensor]:
        """Whether 3DICE acts, per state (B,), for raw observations (B, obs).

        K guided and K unguided candidates are drawn from the same noise (a generator seeded
        with `seed`, not the agent's, so acting is unchanged):
        - `guidance_shift`: mean ‖a_guided − a_unguided‖ over the K pairs (0: inert guidance);
        - `guidance_q_gain`: mean over the pairs of Q̄(s, a_guided) − Q̄(s, a_unguided), Q̄ the
          ensemble mean (> 0: guidance moves towards what the critics value);
        - `selection_changed`: 1 where the selection rule picks another candidate than the
          first guided sample (0 for "first"), and `selection_shift` the distance between them;
        - `candidate_w_ess`: ESS / N of w = (f')⁻¹((Q̃ − Ṽ)/α) over the K unguided (behaviour)
          candidates: 1 when w cannot tell them apart, so guidance has nothing to steer by.
        Empty without 3DICE (row A has no guidance or critics).
        """
        cfg = self.config
        if not cfg.dice_enabled:
            return {}
        policy = self._fast_policy()
        batch, count = observations.shape[0], cfg.candidates
        noise = [z.to(observations.device)
                 for z in policy.draw_noise(batch * count, torch.Generator().manual_seed(seed))]
        guided = policy.decide(observations, noise, cfg.guidance_scale, select=False)
        unguided = policy.decide(observations, noise, 0.0, select=False)
        states = self.normalizer(observations)
        critic, target = self.nets["critic"], self.nets["critic_target"]
        obs_dim, act_dim = self.spec.obs_dim, self.spec.act_dim
        weight = critic_action_weight(critic, obs_dim, act_dim)
        q_guided = critic.forward_repeated(states, guided, weight)
        q_unguided = critic.forward_repeated(states, unguided, weight)
        if cfg.selection == "first":
            best = torch.zeros(batch, dtype=torch.long, device=guided.device)
        else:
            best = candidate_scores(q_guided, cfg.selection, cfg.selection_k).view(
                batch, count).argmax(1)
        grouped = guided.view(batch, count, act_dim)
        chosen = grouped[torch.arange(batch, device=best.device), best]
        q_behaviour = target.forward_repeated(
            states, unguided, critic_action_weight(target, obs_dim, act_dim))
        q_tilde = self._aggregate(q_behaviour)
        advantage = q_tilde - repeat_rows(self.nets["value_ema"](states), count)
        trained = self.nets["q_scale"].value
        alpha = self._dice_weights(trained if bool(trained > 0) else q_scale(q_tilde))[0]
        w = log_density_ratio(advantage / alpha, cfg.w_max).exp().view(batch, count)
        return {
            "guidance_shift": (guided - unguided).norm(dim=-1).view(batch, count).mean(1),
            "guidance_q_gain": (q_guided.mean(0) - q_unguided.mean(0)).view(batch, count).mean(1),
            "selection_changed": (best != 0).float(),
            "selection_shift": (chosen - grouped[:, 0]).norm(dim=-1),
            "candidate_w_ess": effective_sample_share(w, dim=1),
        }

    def training_diagnostics(self, observations: torch.Tensor) -> dict[str, float]:
        """`steering` averaged over a fixed probe of dataset states: logged with the training
        metrics (and so in MLflow) at every log step, so a run's curves show "inert" (shift and
        gain near 0, ESS near 1) or "steering". Empty in stage 1 and without 3DICE."""
        if self.stage == 1:
            return {}
        return {name: float(value.mean()) for name, value in self.steering(observations).items()}

    def _fast_policy(self) -> FastPolicy:
        key = self._inference_key()
        if self._inference is None or self._inference[0] != key:
            self._inference = (key, FastPolicy(self))
        return self._inference[1]

    def warm_up(self, states: int) -> None:
        """With `inference_compile`, compile the graph a batch of `states` runs in (one
        decision on zero observations) and leave the generator as it was, so that the decisions
        that follow are unchanged. Evaluation calls it outside its timed decisions. A no-op
        without compilation or when that graph is compiled already."""
        if not self.config.inference_compile:
            return
        batch = compiled_batch(states)
        if (id(self.config), batch) in self._warm:
            return
        saved = self.generator.get_state()
        self.act(torch.zeros(batch, self.spec.obs_dim, device=self.device))
        self.generator.set_state(saved)
        self._warm.add((id(self.config), batch))

    def _inference_key(self) -> tuple[int, ...]:
        """What `FastPolicy` depends on: the update count, the config, the modules and the
        identity and version counter of each of their tensors. The submodule list is cached
        per set of top-level modules (walking `parameters()` at every decision was a visible
        share of its cost)."""
        modules = [self.normalizer, self.nets["denoiser"]]
        if self.config.dice_enabled:
            modules += [self.nets["guidance_ema"], self.nets["critic"]]
        ids = tuple(id(module) for module in modules)
        if self._submodules is None or self._submodules[0] != ids:
            self._submodules = (ids, [sub for module in modules for sub in module.modules()])
        key = [self.updates, id(self.config), *ids]
        for sub in self._submodules[1]:
            for tensor in (*sub._parameters.values(), *sub._buffers.values()):
                if tensor is not None:
                    key += (id(tensor), tensor._version)
        return tuple(key)

    @torch.no_grad()
    def act_reference(
        self, observations: torch.Tensor, guidance_scale: float | None = None, select: bool = True
    ) -> torch.Tensor:
        """The unfused decision `act` must equal: RHDif.forward with the time embedding every
        step, `Diffusion.sample` with autograd for ∇g, the critics on the full (s, a) input."""
        cfg = self.config
        scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
        count = cfg.candidates if cfg.dice_enabled else 1
        denoiser = self.nets["denoiser"]
        context = repeat_rows(denoiser.encode(observations), count)
        if not cfg.dice_enabled:
            return self.diffusion.sample(denoiser, context, generator=self.generator)
        states = repeat_rows(self.normalizer(observations), count)
        guidance = self.nets["guidance_ema"]
        actions = self.diffusion.sample(
            denoiser, context, generator=self.generator,
            guidance=lambda a, t: guidance(states, a, t), guidance_scale=scale,
        )
        if not select:
            return actions
        grouped = actions.view(-1, count, actions.shape[1])
        if cfg.selection == "first":
            return grouped[:, 0]
        critic_in = critic_actions(actions, cfg.critic_action_repeat)
        q = self.nets["critic"](states, critic_in)
        best = candidate_scores(q, cfg.selection, cfg.selection_k).view(-1, count).argmax(1)
        return grouped[torch.arange(len(best), device=best.device), best]

    # -- diagnostics -------------------------------------------------------------------------

    @torch.inference_mode()
    def diagnose(self, observations: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-state risk diagnostics for the evaluation (paper section "Risk-Aware Module
        Analysis"), from raw observations (B, obs):

        - `risk_gate_activation` (B,): E_channels,modalities[risk_gate − 0.5] with
          risk_gate = σ(MLP(r_risk)) + c_base. NaN without RGSE (no risk gate exists).
        - `modality_risk_weights` (B, 5) in layout.MODALITIES order, summing to 1: the RGSE
          activation per modality (mean over channels of risk_gate − 0.5) times CMCM's spatial
          gate on that modality's token. Without CMCM: the RGSE factor alone; without RGSE:
          the spatial gate alone; without both: uniform 1/5.
        - with 3DICE, the `steering` diagnostics (names in STEERING) on every
          `steering_probe_every`-th call, NaN on the others.
        """
        encoded = self.nets["denoiser"].encode_full(observations)
        batch = observations.shape[0]
        modalities = len(self.nets["denoiser"].tokens.blocks)
        weights = observations.new_ones(batch, modalities)
        if encoded.risk_gate is not None:
            per_modality = (encoded.risk_gate - 0.5).mean(-1)
            activation = per_modality.mean(-1)
            weights = weights * per_modality
        else:
            activation = observations.new_full((batch,), float("nan"))
        if encoded.spatial_gate is not None:
            weights = weights * encoded.spatial_gate
        weights = weights / weights.sum(-1, keepdim=True).clamp_min(1e-12)
        out = {"risk_gate_activation": activation, "modality_risk_weights": weights}
        if self.config.dice_enabled:
            calls, self._diagnose_calls = self._diagnose_calls, self._diagnose_calls + 1
            if calls % self.config.steering_probe_every == 0:
                out.update(self.steering(observations, seed=calls))
            else:
                out.update({name: observations.new_full((batch,), float("nan"))
                            for name in STEERING})
        return out


ALGORITHM = DiDrive
