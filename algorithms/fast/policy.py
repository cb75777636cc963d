"""DiDrive's decision, fused: everything `act` needs that depends only on the weights, built
once per set of weights from the networks, the config and the spec (`FastPolicy`)."""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Protocol, cast

import torch
from torch import nn

from didrive.algorithms.base import Spec
from didrive.algorithms.compiling import compile_graph
from didrive.algorithms.diffusion import Diffusion, GuidanceNet, GuidanceNetConfig
from didrive.algorithms.fast.acting import ActingConfig
from didrive.algorithms.fast.critics import Score, critic_action_weight, select_candidates
from didrive.algorithms.fast.denoiser import FastDenoiser
from didrive.algorithms.fast.guidance import guidance_gradient
from didrive.algorithms.nets import CriticEnsemble
from didrive.algorithms.rhdif import RHDif


class PolicySettings(Protocol):
    """What the fused sampler reads of DiDrive's `Config` (which satisfies it): declared here
    so that this package does not import the method it speeds up."""

    @property
    def guidance(self) -> GuidanceNetConfig: ...
    @property
    def dice_enabled(self) -> bool: ...
    @property
    def guidance_scale(self) -> float: ...
    @property
    def acting(self) -> ActingConfig: ...
    def decision_candidates(self, select: bool = True) -> int: ...


class FastPolicy:
    """DiDrive's decision with the same noise and, to float rounding, the same actions as
    `DiDrive.act_reference` (tested), at a fraction of its cost.

    Per denoising step: one call of the tabulated denoiser (`FastDenoiser`), one of the
    guidance gradient (`guidance_gradient`: closed form for a SiLU net without LayerNorm,
    autograd for any other), and `Diffusion.reverse_step`, the update `Diffusion.sample`
    takes. The noise is drawn first (`Diffusion.sampling_noise`, the draws `sample` makes, in
    its order). `decide`, a function of the observations and that noise only, is what
    `acting.inference_compile` hands to torch.compile (static shapes).

    It holds derived copies of the weights: its owner rebuilds it whenever they change
    (`DiDrive.weights_changed`), and `config` is the config it was built from.
    """

    def __init__(self, config: PolicySettings, spec: Spec, nets: Mapping[str, nn.Module],
                 score: Score | None) -> None:
        """`nets`: DiDrive's networks by name; `score`: the method's selection rule over the
        critics' Q, or None to take the first candidate (no critic)."""
        self.config = config
        self.obs_dim = spec.obs_dim
        self.diffusion = cast(Diffusion, nets["diffusion"])
        self.normalizer = nets["normalizer"]
        steps = self.diffusion.steps
        self.denoiser = FastDenoiser(cast(RHDif, nets["denoiser"]), steps)
        self.guidance = (guidance_gradient(cast(GuidanceNet, nets["guidance_ema"]),
                                           config.guidance.net, spec.obs_dim, steps)
                         if config.dice_enabled else None)
        self.score = score if config.dice_enabled else None
        self.critic = cast(CriticEnsemble, nets["critic"]) if self.score is not None else None
        self.critic_action_weight = (
            critic_action_weight(self.critic, spec.obs_dim, spec.act_dim)
            if self.critic is not None else None)
        self.dtype = getattr(torch, config.acting.inference_dtype)
        if self.dtype != torch.float32:  # encode stays float32: once per state, not per step
            self.denoiser = self.denoiser.to(self.dtype)
            self.guidance = self.guidance.to(self.dtype) if self.guidance is not None else None
            if self.critic is not None and self.critic_action_weight is not None:
                self.critic = copy.deepcopy(self.critic).to(self.dtype)
                self.critic_action_weight = self.critic_action_weight.to(self.dtype)
        self.compiled = compiled(self.decide) if config.acting.inference_compile else None
        self.warm: set[int] = set()  # the padded batches `warm_up` has run

    def warm_up(self, states: int, generator: torch.Generator) -> None:
        """Compiled: run one `act` decision of zeros at the padded batch of `states`,
        so that its graph is compiled now, and put `generator` back where it was. A no-op
        uncompiled or when that batch has run here already."""
        batch = compiled_batch(states)
        if self.compiled is None or batch in self.warm:
            return
        saved = generator.get_state()
        zeros = torch.zeros(batch, self.obs_dim, device=self.denoiser.table.device)
        self(zeros, self.config.guidance_scale, generator, True)  # as `act` decides
        generator.set_state(saved)
        self.warm.add(batch)

    def __call__(
        self, observations: torch.Tensor, guidance_scale: float, generator: torch.Generator,
        select: bool,
    ) -> torch.Tensor:
        states, count = observations.shape[0], self.config.decision_candidates(select)
        noise = self.draw_noise(states * count, generator, observations.device)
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
            noise = [torch.cat([z, z.new_zeros(((padded - states) * count, z.shape[1]))])
                     for z in noise]
        actions = self.compiled(observations, noise, guidance_scale, select)
        return actions[: states if select else states * count]

    def draw_noise(self, rows: int, generator: torch.Generator,
                   device: torch.device) -> list[torch.Tensor]:
        """`Diffusion.sampling_noise` for `rows` candidates, on `device`."""
        return [z.to(device) for z in self.diffusion.sampling_noise(rows, generator)]

    def decide(
        self, observations: torch.Tensor, noise: list[torch.Tensor], guidance_scale: float,
        select: bool,
    ) -> torch.Tensor:
        """Raw observations (B, obs) and `draw_noise`'s tensors -> actions (B, act), or all
        B·count candidates without `select` (the same for one candidate per state)."""
        count = self.config.decision_candidates(select)
        dtype, diffusion = self.dtype, self.diffusion
        states = self.normalizer(observations)
        rows = self.denoiser.rows(self.denoiser.encode(observations).to(dtype), count)
        guidance = self.guidance if guidance_scale != 0.0 else None
        state_rows = (guidance.state_rows(states.to(dtype), count)
                      if guidance is not None else None)

        def eps(x: torch.Tensor, step: int) -> torch.Tensor:
            x_in = x.to(dtype)  # x itself when float32
            predicted = self.denoiser.step(x_in, step, rows).float()
            if guidance is None or state_rows is None:  # both or neither
                return predicted
            return diffusion.guide(predicted, guidance(x_in, step, state_rows).float(), step,
                                   guidance_scale)

        actions = diffusion.denoise(noise, eps)
        if not select or count == 1:
            return actions
        assert self.critic is not None and self.score is not None  # a rule that picks: K > 1
        return select_candidates(self.critic, states, actions, count, self.score,
                                 self.critic_action_weight)[0]


def compiled_batch(states: int) -> int:
    """The batch a compiled decision of `states` states runs at: the next power of two, one
    static graph each, so a shrinking lockstep group needs a few graphs, not one per size."""
    return 1 << max(states - 1, 0).bit_length()


def compiled(decide: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """torch.compile (Inductor) of a whole decision (`compile_graph`)."""
    return compile_graph(decide, "inference_compile=true")
