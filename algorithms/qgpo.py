"""QGPO: Q-guided policy optimisation with contrastive energy prediction (CEP).

Lu, Chen, Chen, Zhu, Zhu, Ho (ICML 2023), following the official code
(ChenDRAG/CEP-energy-guided-diffusion, `diffusion_SDE/model.py` `QGPO_Critic`, `train_critic.py`,
`utils.get_args`).

The optimal policy π*(a|s) ∝ μ(a|s) e^{β Q(s, a)} is sampled by guiding a behaviour diffusion
model μ with an intermediate energy f(s, a_t, t) trained by contrastive energy prediction over K
support actions a_1..a_K ~ μ(·|s) (one shared noise step t per state):

    L_f = −E_s Σ_k softmax_k(β Q(s, a_k)) · log softmax_k f(s, a_k,t, t),

whose optimum is f = log E_{μ(a_0|a_t)}[e^{β Q(s, a_0)}] up to a per-(s, t) constant, i.e. the
exact guidance: ∇_{a_t} f + score of μ_t = score of π*_t. Twin Q-networks (3×256 ReLU) regress
to the in-support soft target r + γ (1 − d) Σ_k softmax_k(β_Q Q'(s', a'_k)) Q'(s', a'_k) over
support actions at s'; energy labels use the target Q (min of the twins).

Support actions: the original pre-samples 16 per dataset state (and per next state) once, after
the behaviour model is trained, and keeps them fixed. Here, once the behaviour model has stopped
training (`behavior_updates`), each dataset row's K actions at s and at s' are drawn the first
time a minibatch holds that row and reused from then on (`SupportCache`, keyed by `Batch.rows`):
the same fixed set, filled as the rows come up instead of in one pass over the dataset. While
the behaviour model still trains (the default schedule), or for batches without rows, they are
re-sampled for every minibatch: up to 2·B·K extra rows per denoising step, the dominant cost of
an update (support at s' is then drawn only while Q trains and only for non-terminal rows, the
only ones whose targets use it).

Stages: the original trains the behaviour model first, then Q for the first half of critic
training and the energy throughout. Here all parts train from update 0 by default (every
parameter moves on every update, as the contract test expects); `behavior_updates`,
`critic_start` and `q_updates` reproduce the staged schedule.

Protocol: the paper runs the diffusion baselines with DiDrive's K = 15 steps and 32 candidates,
so `act` samples `candidates` = 32 guided actions and keeps the one with the highest Q; the
original QGPO draws a single guided sample (`candidates=1`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F

from didrive.algorithms.base import AgentBase, Batch, Spec, adam, scalars
from didrive.algorithms.diffusion import (
    Diffusion,
    DiffusionConfig,
    GuidanceNet,
    GuidanceNetConfig,
    MLPDenoiser,
    MLPDenoiserConfig,
    repeat_rows,
)
from didrive.algorithms.nets import CriticEnsemble, MLPConfig, frozen_copy
from didrive.algorithms.replay import Transitions
from didrive.algorithms.step import Losses, Stage


@dataclass(frozen=True)
class Config:
    """QGPO hyperparameters; defaults from the official code (`utils.get_args`, `QGPO_Critic`)."""

    batch_size: int = 256
    """Minibatch size (official critic `DataLoader(batch_size=256)`)."""
    behavior_lr: float = 1e-4
    """Adam learning rate of the behaviour diffusion model (official `train_behavior.py` 1e-4)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin Q (official `q_optimizer` 3e-4)."""
    energy_lr: float = 3e-4
    """Adam learning rate of the energy network f (official `qt_optimizer` 3e-4)."""
    gamma: float = 0.99
    """Discount (official `self.discount = 0.99`)."""
    tau: float = 0.005
    """Polyak rate of the target Q (official `update_target(..., 0.005)`)."""
    beta: float = 3.0
    """Inverse temperature β of π* ∝ μ e^{βQ} in the contrastive labels (official `--alpha 3.0`,
    "beta parameter in the paper")."""
    q_beta: float | None = None
    """Temperature of the in-support soft Q target; None means `beta` (official `--q_alpha`)."""
    support_actions: int = 16
    """K support actions per state (official `M` = 16; 32 on antmaze)."""
    guidance_scale: float = 1.0
    """Scale s of ∇f added to the behaviour score (official default 1.0; evaluated on a grid
    {0, 1, 2, 3, 5, 8, 10} for locomotion)."""
    candidates: int = 32
    """Guided samples per state in `act`, best by Q (DiDrive's protocol 32; original 1)."""
    behavior_updates: int | None = None
    """Updates that train the behaviour model (None: all). The original trains it first, alone."""
    critic_start: int = 0
    """Update at which Q and f start training (set = behavior_updates for the staged schedule)."""
    q_updates: int | None = None
    """Q-network updates from critic_start (None: all; the original: half of the critic stage)."""
    cache_support: bool = True
    """Once the behaviour model is frozen, draw each dataset row's support actions once and reuse
    them (the original's fixed pre-sampled set); False re-samples them for every minibatch."""
    diffusion: DiffusionConfig = field(default_factory=lambda: DiffusionConfig(steps=15))
    """VP schedule; K = 15 steps (the paper's protocol and QGPO's own 15 DPM-Solver steps)."""
    behavior: MLPDenoiserConfig = field(default_factory=MLPDenoiserConfig)
    """Behaviour ε-network: the shared MLP denoiser (the original uses a residual U-Net MLP)."""
    critic: MLPConfig = field(default_factory=lambda: MLPConfig(hidden=(256, 256, 256)))
    """Twin Q: 3×256 ReLU (official `TwinQ`)."""
    energy: GuidanceNetConfig = field(default_factory=GuidanceNetConfig)
    """Energy f(s, a_t, t): 4×256 SiLU with a time embedding (official `GuidanceQt`)."""

    def stage_updates(self, steps: int) -> list[tuple[str, str, int]]:
        """(stage key, label, updates) of a run of `steps` updates, zero-update stages left
        out: the behaviour model alone before `critic_start`, all three networks together
        until `behavior_updates`, then Q and f with the behaviour frozen (the agent's `_due`;
        updates past `behavior_updates` and before `critic_start` train nothing)."""
        behaviour_end = steps if self.behavior_updates is None else min(self.behavior_updates,
                                                                        steps)
        critics_from = min(self.critic_start, steps)
        stages = [("behaviour", "behaviour alone", min(behaviour_end, critics_from)),
                  ("joint", "behaviour, Q, energy", max(0, behaviour_end - critics_from)),
                  ("critic", "Q and energy, behaviour frozen",
                   steps - max(behaviour_end, critics_from))]
        return [stage for stage in stages if stage[2]]


def support_value(q_support: torch.Tensor, q_beta: float) -> torch.Tensor:
    """In-support soft value Σ_k softmax_k(β_Q q_k) q_k, (B, K) -> (B,)."""
    return (F.softmax(q_beta * q_support, dim=1) * q_support).sum(1)


def critic_loss(q_values: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over the twins of MSE(Q_m(s, a), y), (M, B) and (B,) -> scalar."""
    return F.mse_loss(q_values, targets.expand_as(q_values))


def contrastive_energy_loss(
    energies: torch.Tensor, q_support: torch.Tensor, beta: float
) -> torch.Tensor:
    """CEP: −E_s Σ_k softmax_k(β Q(s, a_k)) log softmax_k f(s, a_k,t, t); both (B, K)."""
    labels = F.softmax(beta * q_support, dim=1)
    return -(labels * F.log_softmax(energies, dim=1)).sum(1).mean()


def _merged(step: Losses) -> dict[str, torch.Tensor]:
    """A stage's losses and diagnostics in one dict, losses first."""
    losses, extra = step
    return losses | extra


class SupportCache:
    """K behaviour actions at s and at s' per dataset row, drawn once: (rows, 2, K, act).

    Grows to the largest row index seen. Rows index the arrays of one `Transitions`, so an agent
    trains from one dataset while the cache lives (the training loop does); `clear()` forgets
    everything (the agent calls it when its weights are replaced).
    """

    def __init__(self, support_actions: int, act_dim: int) -> None:
        self.shape = (2, support_actions, act_dim)
        self.clear()

    def clear(self) -> None:
        self.actions = torch.empty((0, *self.shape))
        self.filled = torch.zeros(0, dtype=torch.bool)

    def __len__(self) -> int:
        """Rows cached so far."""
        return int(self.filled.sum())

    def missing(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The rows not cached yet, each once (sorted), and a batch position holding each."""
        size = int(rows.max()) + 1
        if size > len(self.filled):
            grown = max(size, 2 * len(self.filled))
            actions = torch.empty((grown, *self.shape))
            actions[: len(self.filled)] = self.actions
            filled = torch.zeros(grown, dtype=torch.bool)
            filled[: len(self.filled)] = self.filled
            self.actions, self.filled = actions, filled
        positions = (~self.filled[rows]).nonzero().squeeze(1)
        unique, inverse = torch.unique(rows[positions], return_inverse=True)
        first = torch.full((len(unique),), len(rows), dtype=torch.long)
        first = first.scatter_reduce_(0, inverse, positions, reduce="amin")
        return unique, first

    def store(self, rows: torch.Tensor, support: torch.Tensor, next_support: torch.Tensor) -> None:
        """support, next_support: (len(rows)·K, act), grouped by row (kept on the CPU, beside
        the dataset's row indices, whatever device drew them)."""
        k, act = self.shape[1], self.shape[2]
        self.actions[rows, 0] = support.view(-1, k, act).cpu()
        self.actions[rows, 1] = next_support.view(-1, k, act).cpu()
        self.filled[rows] = True

    def lookup(self, rows: torch.Tensor, which: int) -> torch.Tensor:
        """(len(rows)·K, act) cached actions at s (which=0) or s' (which=1)."""
        return self.actions[rows, which].reshape(-1, self.shape[2])


class QGPO(AgentBase):
    name = "qgpo"
    # Every loss a per-sample mean (the softmaxes are over each state's own K support actions),
    # the support and the energy's (t, ε) drawn at the full minibatch before the stages (each
    # worker draws the whole batch's, so the support caches stay equal): nothing to reduce.
    data_parallel = True

    def __init__(self, config: Config, spec: Spec, seed: int = 0) -> None:
        super().__init__(config, spec, seed)
        self.diffusion = Diffusion(config.diffusion, spec.act_dim)
        self.behavior = MLPDenoiser(spec.obs_dim, spec.act_dim, config.behavior, self.normalizer)
        self.critic = CriticEnsemble(spec.obs_dim, spec.act_dim, members=2, config=config.critic)
        self.critic_target = frozen_copy(self.critic)
        self.energy = GuidanceNet(spec.obs_dim, spec.act_dim, config.energy)
        self.nets.update({
            "behavior": self.behavior, "critic": self.critic,
            "critic_target": self.critic_target, "energy": self.energy,
        })
        self.optimizers = {
            "behavior": adam(self.behavior.parameters(), config.behavior_lr),
            "critic": adam(self.critic.parameters(), config.critic_lr),
            "energy": adam(self.energy.parameters(), config.energy_lr),
        }
        self.support_cache = SupportCache(config.support_actions, spec.act_dim)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        super().load_state_dict(state)
        self.support_cache.clear()  # drawn from the replaced behaviour model

    def training_state(self) -> dict[str, Any]:
        """The support actions drawn so far: a resumed run reuses them instead of drawing new
        ones from another point of the generator's stream."""
        return {"support_actions": self.support_cache.actions,
                "support_filled": self.support_cache.filled}

    def load_training_state(self, state: Mapping[str, Any]) -> None:
        self.support_cache.actions = state["support_actions"].clone()
        self.support_cache.filled = state["support_filled"].clone()

    def _due(self) -> tuple[bool, bool, bool]:
        cfg, step = self.config, self.updates
        behavior = cfg.behavior_updates is None or step < cfg.behavior_updates
        critics = step >= cfg.critic_start
        q = critics and (cfg.q_updates is None or step < cfg.critic_start + cfg.q_updates)
        return behavior, q, critics

    @torch.no_grad()
    def support(
        self, observations: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """K behaviour samples per state, (N, obs) raw -> (N·K, act), rows grouped by state,
        drawn from `generator` (the agent's when None)."""
        context = repeat_rows(self.behavior.encode(observations), self.config.support_actions)
        return self.diffusion.sample(self.behavior, context,
                                     generator=self.generator if generator is None else generator)

    def _caching(self, batch: Batch) -> bool:
        """Support comes from the cache once the behaviour model is frozen (and rows are known)."""
        cfg = self.config
        frozen = cfg.behavior_updates is not None and self.updates >= cfg.behavior_updates
        return cfg.cache_support and frozen and batch.rows is not None

    def _cached_support(
        self, batch: Batch, live: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Support at s for every row and at s' for the `live` rows, drawing uncached rows."""
        assert batch.rows is not None
        cache = self.support_cache
        new_rows, positions = cache.missing(batch.rows)
        if len(new_rows):
            self._draw_support(new_rows, batch.observations[positions],
                               batch.next_observations[positions], generator)
        at_s = cache.lookup(batch.rows, 0).to(self.device)
        return at_s, cache.lookup(batch.rows[live.cpu()], 1).to(self.device)

    def _draw_support(
        self, rows: torch.Tensor, observations: torch.Tensor, next_observations: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> None:
        drawn = self.support(torch.cat([observations, next_observations]), generator)
        self.support_cache.store(rows, *drawn.chunk(2))

    @torch.no_grad()
    def prefill_support(self, transitions: Transitions, chunk: int = 512) -> int:
        """Draw the support of every row of `transitions` not cached yet, in one pass over the
        dataset (how the original pre-samples after behaviour training) instead of as
        minibatches bring the rows up. Call it once the behaviour model is final; returns the
        number of rows drawn. Draws under the training precision, as the lazy fill in `update`
        does, so a row's support does not depend on which of the two drew it."""
        drawn = 0
        for start in range(0, transitions.size, chunk):
            rows = torch.arange(start, min(start + chunk, transitions.size))
            new_rows, _ = self.support_cache.missing(rows)
            if len(new_rows):
                with self.autocast():
                    self._draw_support(new_rows, transitions.observations_at(new_rows),
                                       transitions.next_observations_at(new_rows))
                drawn += len(new_rows)
        return drawn

    def behavior_losses(self, batch: Batch, t: torch.Tensor, noise: torch.Tensor) -> Losses:
        """The behaviour model's ε-matching loss at the drawn steps and noise (`Diffusion.draw`)."""
        with self.autocast():
            context = self.behavior.encode(batch.observations)
            loss = self.diffusion.loss_with(self.behavior, batch.actions, context, t, noise)
        return {"behavior_loss": loss.mean()}, {}

    def critic_losses(self, batch: Batch, support_next: torch.Tensor) -> Losses:
        """Q's TD loss towards the in-support soft value of the support at s', (B·K, act)
        grouped by row, read for the non-terminal rows only (the only ones whose targets use
        it; a terminal row's entries are zeros)."""
        cfg, k = self.config, self.config.support_actions
        live = (batch.dones < 1.0).nonzero().squeeze(1)
        with self.autocast():
            with torch.no_grad():
                next_obs = self.normalizer(batch.next_observations[live])
                q_next = self.critic_target.forward_repeated(
                    next_obs, support_next.view(batch.size, k, -1)[live].flatten(0, 1))
                q_next = q_next.min(0).values.view(-1, k)
                q_beta = cfg.beta if cfg.q_beta is None else cfg.q_beta
                next_value = torch.zeros_like(batch.rewards)
                next_value[live] = support_value(q_next, q_beta)
                targets = batch.rewards + cfg.gamma * (1.0 - batch.dones) * next_value
            q_data = self.critic(self.normalizer(batch.observations), batch.actions)
            loss = critic_loss(q_data, targets)
        return {"critic_loss": loss}, {"q_mean": q_data.detach().mean()}

    def energy_losses(
        self, batch: Batch, support_s: torch.Tensor, q_support: torch.Tensor, t: torch.Tensor,
        noise: torch.Tensor,
    ) -> Losses:
        """CEP on the support at s, noised at one step t per state, labelled by the target Q."""
        cfg, k, size = self.config, self.config.support_actions, batch.size
        with self.autocast():
            t_rep = repeat_rows(t.to(self.device), k)
            noisy = (
                self.diffusion.sqrt_alpha_bars[t_rep, None] * support_s
                + self.diffusion.sqrt_one_minus_alpha_bars[t_rep, None] * noise
            )
            obs = repeat_rows(self.normalizer(batch.observations), k)
            energies = self.energy(obs, noisy, t_rep).view(size, k)
            loss = contrastive_energy_loss(energies, q_support, cfg.beta)
        return {"energy_loss": loss}, {"support_q_std": q_support.std(1).mean()}

    def training_stages(self, batch: Batch, generator: torch.Generator) -> list[Stage]:
        """The stages due now (`_due`): behaviour, then Q and the energy on support drawn from
        `generator` (`update` draws that support after stepping the behaviour model)."""
        behavior_due, q_due, energy_due = self._due()
        stages = [self._behavior_stage(batch, generator)] if behavior_due else []
        if q_due or energy_due:
            stages += self._critic_stages(batch, generator, q_due, energy_due)
        return stages

    def _behavior_stage(self, batch: Batch, generator: torch.Generator) -> Stage:
        t, noise = self.diffusion.draw(batch.actions, generator)
        return Stage(self.behavior_losses, (batch, t, noise), ("behavior",))

    def _critic_stages(
        self, batch: Batch, generator: torch.Generator, q_due: bool, energy_due: bool
    ) -> list[Stage]:
        """Q's and the energy's stages with their support (cached or drawn from `generator`),
        the energy's labels from the target Q before Q's step, and the energy's (t, ε)."""
        cfg, k, size = self.config, self.config.support_actions, batch.size
        with self.autocast():
            # s' support only where it is used: for Q targets, and of non-terminal rows.
            live = (batch.dones < 1.0).nonzero().squeeze(1) if q_due else batch.dones[:0].long()
            if self._caching(batch):
                support_s, support_next = self._cached_support(batch, live, generator)
            else:
                support = self.support(
                    torch.cat([batch.observations, batch.next_observations[live]]), generator)
                support_s, support_next = support.split([size * k, live.numel() * k])
            with torch.no_grad():
                q_support = self.critic_target.forward_repeated(
                    self.normalizer(batch.observations), support_s)
                q_support = q_support.min(0).values.view(size, k)
        stages = []
        if q_due:
            # K rows per transition (zeros where terminal), so data-parallel shards slice it
            per_row = support_next.new_zeros(size, k, support_next.shape[-1])
            per_row[live] = support_next.view(-1, k, support_next.shape[-1])
            stages.append(Stage(self.critic_losses, (batch, per_row.flatten(0, 1)), ("critic",),
                                targets=[(self.critic_target, self.critic)], tau=cfg.tau))
        if energy_due:
            t = torch.randint(0, self.diffusion.steps, (size,), generator=generator)
            noise = torch.randn(support_s.shape, generator=generator).to(self.device)
            stages.append(Stage(self.energy_losses, (batch, support_s, q_support, t, noise),
                                ("energy",)))
        return stages

    def update(self, batch: Batch) -> dict[str, float]:
        behavior_due, q_due, energy_due = self._due()
        out: dict[str, torch.Tensor] = {}
        if behavior_due:
            out |= _merged(self.optimise(self._behavior_stage(batch, self.generator)))
        if q_due or energy_due:  # on support from the behaviour model just stepped
            for stage in self._critic_stages(batch, self.generator, q_due, energy_due):
                out |= _merged(self.optimise(stage))
        self.updates += 1
        return scalars(out)

    @torch.no_grad()
    def act(self, observations: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        """Energy-guided samples, `candidates` per state, the best by min-Q (one: no selection).

        Sampling is stochastic in both modes (seeded by the agent's generator).
        """
        del deterministic
        n, count = observations.shape[0], self.config.candidates
        states = repeat_rows(self.normalizer(observations), count)

        def guidance(noisy: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.energy(states, noisy, t)

        actions = self.diffusion.sample(
            self.behavior, states, generator=self.generator,
            guidance=guidance, guidance_scale=self.config.guidance_scale,
        )
        if count == 1:
            return actions
        q = self.critic(states, actions).min(0).values.view(n, count)
        return actions.view(n, count, -1)[torch.arange(n, device=q.device), q.argmax(1)]


ALGORITHM = QGPO
