"""Speed beside the method: the inference twins of DiDrive's networks.

`didrive.algorithms.didrive` states the method with plain modules (`DiDrive.act_reference` is
its decision as the paper writes it). This package computes the same decision faster, from the
same networks, config and spec:

- `FastDenoiser` (denoiser.py): RHDif's denoising step as plain tensor maths, the time side
  tabulated for all K steps;
- `GuidanceGradient` (guidance.py): ∇_a g in closed form (SiLU, no LayerNorm), autograd's
  `AutogradGuidanceGradient` for any other guidance net;
- critics.py: the ensemble's Q of K candidates per state with layer 1's state part once;
- `FastPolicy` (policy.py): the whole decision, with the DDPM / DDIM update of
  `Diffusion.reverse_step` (not a copy of it), optionally one torch.compile graph;
- `ActingConfig` (acting.py): the settings of all this (`Config.acting`).

Each piece is tested equal to the plain one (tests/test_didrive.py). The agent owns one
`FastPolicy` and drops it whenever its weights change (`DiDrive.weights_changed`).
"""

from didrive.algorithms.fast.acting import ActingConfig
from didrive.algorithms.fast.critics import (
    Score,
    candidate_q,
    critic_action_weight,
    select_candidates,
)
from didrive.algorithms.fast.denoiser import FastDenoiser
from didrive.algorithms.fast.guidance import (
    AutogradGuidanceGradient,
    GuidanceGradient,
    closed_form_applies,
    guidance_gradient,
)
from didrive.algorithms.fast.policy import FastPolicy, compiled_batch

__all__ = [
    "ActingConfig",
    "AutogradGuidanceGradient",
    "FastDenoiser",
    "FastPolicy",
    "GuidanceGradient",
    "Score",
    "candidate_q",
    "closed_form_applies",
    "compiled_batch",
    "critic_action_weight",
    "guidance_gradient",
    "select_candidates",
]
