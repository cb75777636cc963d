"""Minibatches from in-RAM transition arrays: the one sampler every algorithm trains from.

The training loop builds `Transitions` from a loaded dataset's training split; tests build them
from small tasks. Sampling is uniform with replacement from a seeded torch generator, so a
seed fixes every minibatch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from didrive.algorithms.base import Batch


@dataclass(frozen=True, eq=False)
class Transitions:
    """Flat (N, ...) float32 tensors of transitions plus the rows that start an episode."""

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_observations: torch.Tensor
    dones: torch.Tensor
    initial_rows: torch.Tensor
    """int64 rows whose state is an episode's first (s0 for DICE objectives)."""

    @classmethod
    def from_arrays(
        cls,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        dones: np.ndarray,
        initial_rows: np.ndarray | None = None,
        reward_scale: float = 1.0,
    ) -> Transitions:
        """Copy numpy arrays in as float32 tensors; rewards multiplied by `reward_scale`."""
        size = len(observations)
        for name, array in (
            ("actions", actions),
            ("rewards", rewards),
            ("next_observations", next_observations),
            ("dones", dones),
        ):
            if len(array) != size:
                raise ValueError(f"transitions: {name} has {len(array)} rows, observations {size}")
        if size == 0:
            raise ValueError("transitions: no rows")
        starts = np.arange(size) if initial_rows is None else np.asarray(initial_rows)
        if len(starts) == 0:
            raise ValueError("transitions: no episode starts")
        return cls(
            observations=torch.as_tensor(np.asarray(observations, dtype=np.float32)),
            actions=torch.as_tensor(np.asarray(actions, dtype=np.float32)),
            rewards=torch.as_tensor(np.asarray(rewards, dtype=np.float32) * reward_scale),
            next_observations=torch.as_tensor(np.asarray(next_observations, dtype=np.float32)),
            dones=torch.as_tensor(np.asarray(dones, dtype=np.float32)),
            initial_rows=torch.as_tensor(starts.astype(np.int64)),
        )

    @property
    def size(self) -> int:
        return int(self.observations.shape[0])

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """`batch_size` rows uniformly with replacement, and as many episode starts.

        Rows are gathered with `index_select`, which copies whole rows: about 4x faster than
        advanced indexing (`t[rows]`, an element-wise gather) at 307 floats a row, with the same
        values (`didrive bench train` is sensitive to the ~0.7 ms this saves per update).
        """
        rows = torch.randint(0, self.size, (batch_size,), generator=generator)
        starts = torch.index_select(self.initial_rows, 0, torch.randint(
            0, len(self.initial_rows), (batch_size,), generator=generator))
        return Batch(
            observations=torch.index_select(self.observations, 0, rows),
            actions=torch.index_select(self.actions, 0, rows),
            rewards=torch.index_select(self.rewards, 0, rows),
            next_observations=torch.index_select(self.next_observations, 0, rows),
            dones=torch.index_select(self.dones, 0, rows),
            initial_observations=torch.index_select(self.observations, 0, starts),
            rows=rows,
        )
