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
The equations are `didrive.algorithms.dice`'s pure functions; this file is the agent that
applies them (RHDif, the denoiser they steer, is `didrive.algorithms.rhdif`).

Where the paper is ambiguous the default is the paper as written and the alternative a field
(`clamp_at_zero`, `value_states`, `guidance_scale`); docs/notes/didrive.md records what each
did on the same data. Where we depart from the paper or its references, the field keeps their
choice selectable: `dice_units="absolute"` (α and λ_v in Q units, as the paper's equations are
written; the default "relative" measures them against mean |Q̃|), `guidance.action_repeat=1`
(the references' plain guidance input), `selection="mean"`. `steering` tells whether 3DICE acts
(guided against unguided candidates from the same noise, ESS of w). `dice_enabled=False` is
the ablation row A (behaviour diffusion only: no critics, value or guidance are built, and
`act` returns one diffusion sample per state).

`act_reference` is the decision written plainly; `act` computes the same decision with the
fused sampler of `didrive.algorithms.fast`, whose settings are `Config.acting`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from didrive.algorithms.base import AgentBase, Batch, Spec, adam, scalars
from didrive.algorithms.dice import (
    QScale,
    Selection,
    candidate_scores,
    critic_actions,
    critic_loss,
    effective_sample_share,
    guidance_loss,
    log_density_ratio,
    q_scale,
    value_loss,
)
from didrive.algorithms.diffusion import (
    Diffusion,
    DiffusionConfig,
    GuidanceNet,
    GuidanceNetConfig,
    repeat_rows,
)
from didrive.algorithms.fast import (
    ActingConfig,
    FastPolicy,
    Score,
    candidate_q,
    closed_form_applies,
    guidance_gradient,
)
from didrive.algorithms.nets import CriticEnsemble, MLPConfig, ValueNet, frozen_copy
from didrive.algorithms.rhdif import CMCMConfig, RGSEConfig, RHDif, RHDifConfig
from didrive.algorithms.step import Losses, Stage

LEGACY_DEFAULTS: dict[str, str] = {"selection": "mean", "dice_units": "absolute"}
"""What a stored config written before these settings existed (2d853c5 and earlier) meant by
leaving them out: `load_checkpoint` fills them in, so an old checkpoint acts as it did.
(`guidance.action_repeat` needs no entry: GuidanceNetConfig's own default is the old input.)"""
MOVED_KEYS: dict[str, str] = {"inference_dtype": "acting.inference_dtype",
                              "inference_compile": "acting.inference_compile"}
"""Settings that moved into a section, old name -> new dotted name: a stored config or an
override under the old name means the same (`didrive evaluate ... inference_dtype=bfloat16`)."""
STEERING = ("guidance_shift", "guidance_q_gain", "selection_changed", "selection_shift",
            "candidate_w_ess")
"""Per-state diagnostics of `DiDrive.steering`: whether 3DICE acts."""


@dataclass(frozen=True)
class Config:
    """DiDrive hyperparameters; the paper's values where it gives them, else named sources.
    What each of our choices measured: docs/notes/didrive.md."""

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
    """g(s, a_t, t): SiLU MLP (Diffusion-DICE 4×256; 3×256 here for the latency budget). The
    noisy action enters as 32 copies, the critics' treatment (ours; 1 is the references'
    plain input), so that g fits its dependence on the action, not the state's noise."""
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
    mean Q (the paper's Selection equation; the paper preset sets it); "min", of the ensemble
    minimum; "lcb", of mean − selection_k · std over the members (a candidate the critics
    disagree on is one they extrapolate to); "first", one guided sample, no critic (the
    guidance alone steers). The first of K i.i.d. samples is distributed as one sample, so
    "first" draws only one (`decision_candidates`): the same policy at 1/K of the sampling.
    Default "first", for what `didrive bench steering` measured (docs/notes/didrive.md)."""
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
    critics). "relative" (ours, TD3-BC's device): α multiplies and λ_v divides the minibatch's
    mean |Q̃| (`q_scale`), so y = (Q̃ − Ṽ)/(α mean|Q̃|) is the advantage as a share of the
    value: w, c_clip and the V² pull mean the same whatever the reward scale and while the
    critics are still growing towards their fixed point."""
    alpha: float = 0.05
    """α, strength of the dual constraint: a share of mean |Q̃| (dice_units="relative"; ours)
    or Q units ("absolute"; Diffusion-DICE uses 0.5). An action whose advantage is −α of the
    value gets w = e⁻¹."""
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
    guidance_copies: int = 4
    """Noised copies of each dataset action in the IGL loss (Diffusion-DICE uses several)."""
    critic_action_repeat: int = 32
    """The action enters each critic as this many copies next to the 307-dim state (1: the
    plain [s, a] concatenation of Diffusion-DICE). Adam moves every weight by about the same
    step, so with one copy the critics fit the reward through the state far faster than
    through the 2 action inputs; r copies are a fixed linear embedding that gives the action
    r times the step and √r times the initial scale. Decisions fold the copies into one
    weight, so they cost the same."""
    q_aggregate: Literal["mean", "min"] = "mean"
    """How Q̃ combines the target ensemble in the value loss and w (the paper selects by the
    mean; "min" is the pessimistic alternative)."""
    stage2_behaviour: bool = False
    """Keep training RHDif in stage 2 (False: frozen prior, as Diffusion-DICE)."""
    grad_clip: float | None = None
    """Gradient-norm clip for every optimiser (None: off)."""
    acting: ActingConfig = field(default_factory=ActingConfig)
    """How `act` computes a decision (dtype, compilation), not which: `didrive.algorithms.fast`."""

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
        if self.acting.inference_compile and not closed_form_applies(self.guidance.net):
            raise ValueError("acting.inference_compile: the compiled decision needs the "
                             "closed-form ∇g (guidance.net with SiLU and no LayerNorm); this "
                             "guidance net acts through autograd, uncompiled")

    def decision_candidates(self, select: bool = True) -> int:
        """Candidates a decision samples per state: K where a rule chooses among them (or all
        are asked for, `select=False`), one without 3DICE or under "first"."""
        if not self.dice_enabled or (select and self.selection == "first"):
            return 1
        return self.candidates

    def stage_updates(self, steps: int) -> list[tuple[str, str, int]]:
        """(stage key, label, updates) of a run of `steps` updates, zero-update stages left
        out: behaviour pretraining first (`pretrain_steps`), then 3DICE; without 3DICE (row A)
        a run never leaves stage 1."""
        first = steps if not self.dice_enabled else min(self.pretrain_steps, steps)
        stages = [("stage1", "stage 1 (behaviour)", first),
                  ("stage2", "stage 2 (3DICE)", steps - first)]
        return [stage for stage in stages if stage[2]]


# -- the agent -----------------------------------------------------------------------------------


class DiDrive(AgentBase):
    name = "didrive"
    compilable = True
    data_parallel = True
    diagnostics = STEERING

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        self.diffusion = Diffusion(config.diffusion, spec.act_dim)
        denoiser = RHDif(spec, self.normalizer, config.rhdif, config.rgse, config.cmcm)
        self.nets["denoiser"] = denoiser
        self.nets["diffusion"] = self.diffusion
        self.optimizers["behaviour"] = adam(denoiser.parameters(), config.behaviour_lr)
        self._fast: FastPolicy | None = None  # `act`'s sampler, dropped by `weights_changed`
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
            # the closed-form ∇g's probe check, here rather than inside a step
            guidance_gradient(guidance, config.guidance.net, spec.obs_dim, config.diffusion.steps)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """AgentBase's, accepting a state from before `QScale` existed (its value then 0: not
        yet tracked, so `steering` uses the candidates' own scale)."""
        nets = state.get("nets")
        if self.config.dice_enabled and nets is not None and "q_scale.value" not in nets:
            state = {**state, "nets": {**nets, "q_scale.value": torch.tensor(0.0)}}
        self.weights_changed()
        super().load_state_dict(state)

    def to(self, device: torch.device | str) -> None:
        self.weights_changed()
        super().to(device)

    def weights_changed(self) -> None:
        """Drop the fused sampler, which holds copies derived from the weights; the next
        decision builds it again. `update`, `load_state_dict` and `to` call it; so must any
        code that writes the weights by hand."""
        self._fast = None

    @property
    def stage(self) -> int:
        """1 while pretraining the behaviour model (always, without 3DICE), then 2."""
        pretraining = self.updates < self.config.pretrain_steps or not self.config.dice_enabled
        return 1 if pretraining else 2

    # -- training ----------------------------------------------------------------------------

    def update(self, batch: Batch) -> dict[str, float]:
        self.weights_changed()  # the steps below write the weights
        stages = self.training_stages(batch, self.generator)
        losses, extra = self.optimise(*stages)
        if self.stage == 2:
            self.nets["q_scale"].track(float(extra["q_tilde_abs_mean"]), self.config.eta)
            extra["guidance_grad_norm"] = self._guidance_grad_norm(*stages[0].inputs)
        self.updates += 1
        return scalars({**losses, **extra})

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """Stage 1: the behaviour stage. Stage 2: the 3DICE stage (critics, value, guidance
        and their targets), then the behaviour stage where `stage2_behaviour`. Their (t, ε)
        drawn from `generator`, in that order."""
        if self.stage == 1:
            return [self._behaviour_stage(batch, generator)]
        cfg = self.config
        guided = repeat_rows(batch.actions, cfg.guidance_copies)
        t, noise = self.diffusion.draw(guided, generator)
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
            stages.append(self._behaviour_stage(batch, generator))
        return stages

    def _behaviour_stage(self, batch: Batch, generator: torch.Generator) -> Stage:
        t, noise = self.diffusion.draw(batch.actions, generator)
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
                alpha, lambda_v = self._dice_weights(q_scale(q_tilde, self.reducer))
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
                                   lambda_mean=cfg.lambda_mean, reducer=self.reducer)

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
        """Guided reverse diffusion, `candidates` per state, the selection rule's pick.

        `deterministic` is accepted for the protocol: the sampler's noise comes from the agent's
        seeded generator, so a seed fixes the actions either way. Without 3DICE: one sample.
        """
        return self.sample_actions(observations, self.config.guidance_scale)

    @torch.inference_mode()
    def sample_actions(
        self, observations: torch.Tensor, guidance_scale: float, select: bool = True
    ) -> torch.Tensor:
        """act() with an explicit guidance scale; select=False returns all candidates (B·K, act).
        Computed by the fused sampler (`didrive.algorithms.fast`), equal to `act_reference`."""
        return self._policy()(observations, guidance_scale, self.generator, select)

    @torch.no_grad()
    def act_reference(
        self, observations: torch.Tensor, guidance_scale: float | None = None, select: bool = True
    ) -> torch.Tensor:
        """The decision as the paper writes it, which `act` must equal: RHDif's context once
        per state, `Diffusion.sample` guided by autograd's ∇g̃, the selection rule over the
        critics on the full (s, a) input."""
        cfg = self.config
        scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
        count = cfg.decision_candidates(select)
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
        if not select or count == 1:
            return actions
        grouped = actions.view(-1, count, actions.shape[1])
        q = self.nets["critic"](states, critic_actions(actions, cfg.critic_action_repeat))
        best = candidate_scores(q, cfg.selection, cfg.selection_k).view(-1, count).argmax(1)
        return grouped[torch.arange(len(best), device=best.device), best]

    def _policy(self) -> FastPolicy:
        """The fused sampler of the current weights and config, built on first use."""
        if self._fast is None or self._fast.config is not self.config:
            self._fast = FastPolicy(self.config, self.spec, self.nets, self._score())
        return self._fast

    def _score(self) -> Score | None:
        """The selection rule as a function of the critics' Q; None for "first" (no critic)."""
        cfg = self.config
        if cfg.selection == "first":
            return None
        return functools.partial(candidate_scores, rule=cfg.selection, k=cfg.selection_k)

    def warm_up(self, states: int) -> None:
        """With `acting.inference_compile`, compile the graph a batch of `states` runs in,
        outside the timed decisions of an evaluation (`FastPolicy.warm_up`): the generator is
        left as it was, so the decisions that follow are unchanged."""
        with torch.inference_mode():
            self._policy().warm_up(states, self.generator)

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
        policy = self._policy()
        batch, count = observations.shape[0], cfg.candidates
        noise = policy.draw_noise(batch * count, torch.Generator().manual_seed(seed),
                                  observations.device)
        guided = policy.decide(observations, noise, cfg.guidance_scale, select=False)
        unguided = policy.decide(observations, noise, 0.0, select=False)
        states = self.normalizer(observations)
        q_guided = candidate_q(self.nets["critic"], states, guided)
        q_unguided = candidate_q(self.nets["critic"], states, unguided)
        if cfg.selection == "first":
            best = torch.zeros(batch, dtype=torch.long, device=guided.device)
        else:
            best = candidate_scores(q_guided, cfg.selection, cfg.selection_k).view(
                batch, count).argmax(1)
        grouped = guided.view(batch, count, -1)
        chosen = grouped[torch.arange(batch, device=best.device), best]
        q_tilde = self._aggregate(candidate_q(self.nets["critic_target"], states, unguided))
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

    # -- diagnostics -------------------------------------------------------------------------

    def stage_optimizers(self, stage: str) -> tuple[str, ...]:
        """Stage 1 steps the behaviour model; stage 2 the critics, value and guidance, and the
        behaviour model too where `stage2_behaviour`."""
        if stage == "stage1":
            return ("behaviour",)
        third = ("critic", "value", "guidance")
        return (*third, "behaviour") if self.config.stage2_behaviour else third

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
