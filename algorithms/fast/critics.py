"""The critic ensemble on K candidates per state, layer 1's state part once per state."""

from __future__ import annotations

from collections.abc import Callable

import torch

from didrive.algorithms.nets import CriticEnsemble

Score = Callable[[torch.Tensor], torch.Tensor]
"""The method's selection rule: the M critics' Q (M, N) -> a score per candidate (N,)."""


def critic_action_weight(critic: CriticEnsemble, obs_dim: int, act_dim: int) -> torch.Tensor:
    """Layer 1's action columns with the r action copies summed: [a, …, a] W = a Σ_k W_k."""
    weight = critic.action_columns(obs_dim)  # (M, r·act, H)
    return weight.unflatten(1, (-1, act_dim)).sum(1) if weight.shape[1] != act_dim else weight


def candidate_q(
    critic: CriticEnsemble, states: torch.Tensor, candidates: torch.Tensor,
    action_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Q of each state's candidates, (M, B·K), for normalised states (B, obs) and candidates
    (B·K, act) grouped by state: `CriticEnsemble.forward_repeated` with the action copies
    folded into one weight (`critic_action_weight`; pass it to reuse it across decisions).
    Runs in the critic's dtype; the values are float32."""
    if action_weight is None:
        action_weight = critic_action_weight(critic, states.shape[1], candidates.shape[1])
    dtype = critic.dtype
    return critic.forward_repeated(states.to(dtype), candidates.to(dtype), action_weight)


def select_candidates(
    critic: CriticEnsemble, states: torch.Tensor, candidates: torch.Tensor, count: int,
    score: Score, action_weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The best of each state's `count` candidates by `score` of their `candidate_q`:
    the chosen (B, act) of the given candidates and their indices (B,)."""
    q = candidate_q(critic, states, candidates, action_weight)
    best = score(q).view(-1, count).argmax(1)
    rows = torch.arange(len(best), device=best.device)
    return candidates.view(-1, count, candidates.shape[1])[rows, best], best
