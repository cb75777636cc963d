"""Minibatches from in-RAM transition arrays: the one sampler every algorithm trains from.

The training loop builds `Transitions` from a loaded dataset's training split; tests build them
from small tasks. Sampling is uniform with replacement from a seeded torch generator, so a
seed fixes every minibatch.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch

from didrive.algorithms.base import Batch


@dataclass(frozen=True, eq=False)
class Transitions:
    """Transitions as rows into one table of states, so a dataset's observations are held once.

    Transition i is (s, a, r, s', done) with s = states[state_rows[i]] and s' =
    states[next_rows[i]], or, where next_rows[i] < 0 (an episode's last step, whose s' is no
    row's s), s' = finals[-1 - next_rows[i]]. The training loop passes the loaded dataset's
    observation array itself as `states` (no copy) and its per-episode final observations as
    `finals`; `from_arrays` keeps plain (s, s') arrays as states and finals.
    """

    states: torch.Tensor
    """(M, obs) float32."""
    finals: torch.Tensor
    """(F, obs) float32, F >= 1: next states that are no row of `states`."""
    state_rows: torch.Tensor
    """(N,) int64 rows of `states`."""
    next_rows: torch.Tensor
    """(N,) int64: a row of `states`, or -1 - (a row of `finals`)."""
    actions: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor
    initial_rows: torch.Tensor
    """int64 rows of `states` that are an episode's first state (s0 for DICE objectives)."""
    batch_device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    """Where `sample` delivers minibatches: the arrays' own device, or a GPU that their pinned
    host copies feed when they do not fit on it (`placed`)."""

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
        return cls.from_state_table(
            observations, next_observations, np.arange(size), -1 - np.arange(size), actions,
            rewards, dones, starts, reward_scale)

    @classmethod
    def from_state_table(
        cls,
        states: np.ndarray,
        finals: np.ndarray,
        state_rows: np.ndarray,
        next_rows: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        dones: np.ndarray,
        initial_rows: np.ndarray,
        reward_scale: float = 1.0,
    ) -> Transitions:
        """Transitions over a state table; float32 `states` and `finals` are used in place."""
        if len(initial_rows) == 0:
            raise ValueError("transitions: no episode starts")
        finals = np.asarray(finals, dtype=np.float32)
        if len(finals) == 0:  # gathers need a row; no next_rows entry points at it
            finals = np.zeros((1, np.shape(states)[1]), dtype=np.float32)
        return cls(
            states=torch.as_tensor(np.asarray(states, dtype=np.float32)),
            finals=torch.as_tensor(finals),
            state_rows=torch.as_tensor(np.asarray(state_rows, dtype=np.int64)),
            next_rows=torch.as_tensor(np.asarray(next_rows, dtype=np.int64)),
            actions=torch.as_tensor(np.asarray(actions, dtype=np.float32)),
            rewards=torch.as_tensor(np.asarray(rewards, dtype=np.float32) * reward_scale),
            dones=torch.as_tensor(np.asarray(dones, dtype=np.float32)),
            initial_rows=torch.as_tensor(np.asarray(initial_rows, dtype=np.int64)),
        )

    @property
    def size(self) -> int:
        return int(self.state_rows.shape[0])

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in fields(self) if f.name != "batch_device")

    def placed(self, device: torch.device, fits: float = 0.5) -> Transitions:
        """These transitions for training on `device`: moved there when they take at most
        `fits` of its free memory (minibatches are then gathered on it), else left in pinned
        host memory, gathered there and copied over per minibatch. The CPU: themselves."""
        if device.type == "cpu":
            return self
        arrays = [f.name for f in fields(self) if f.name != "batch_device"]
        if self.nbytes <= fits * _free_bytes(device):
            return replace(self, **{name: getattr(self, name).to(device) for name in arrays},
                           batch_device=device)
        return replace(self, **{name: getattr(self, name).pin_memory() for name in arrays},
                       batch_device=device)

    def observations_at(self, rows: torch.Tensor) -> torch.Tensor:
        """s of the given transitions (rows on any device)."""
        rows = rows.to(self.state_rows.device)
        return torch.index_select(self.states, 0, torch.index_select(self.state_rows, 0, rows))

    def next_observations_at(self, rows: torch.Tensor) -> torch.Tensor:
        """s' of the given transitions: from the state table, or from `finals` at an episode's
        end (two gathers and a select, no data-dependent branch)."""
        index = torch.index_select(self.next_rows, 0, rows.to(self.next_rows.device))
        final = index < 0
        from_states = torch.index_select(self.states, 0, index.clamp(min=0))
        from_finals = torch.index_select(self.finals, 0, (-1 - index).clamp(min=0))
        return torch.where(final.unsqueeze(1), from_finals, from_states)

    @property
    def observations(self) -> torch.Tensor:
        """Every transition's s, gathered (a copy: for small tasks and tests)."""
        return self.observations_at(torch.arange(self.size))

    @property
    def next_observations(self) -> torch.Tensor:
        """Every transition's s', gathered (a copy: for small tasks and tests)."""
        return self.next_observations_at(torch.arange(self.size))

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """`batch_size` rows uniformly with replacement, and as many episode starts.

        Rows are gathered with `index_select`, which copies whole rows, rather than advanced
        indexing (`t[rows]`, an element-wise gather, several times slower at 307 floats a
        row), with the same values.
        """
        rows = torch.randint(0, self.size, (batch_size,), generator=generator)
        start_picks = torch.randint(0, len(self.initial_rows), (batch_size,), generator=generator)
        here = self.states.device  # the draws come from a CPU generator on every device
        at = rows.to(here)
        starts = torch.index_select(self.initial_rows, 0, start_picks.to(here))
        batch = Batch(
            observations=self.observations_at(at),
            actions=torch.index_select(self.actions, 0, at),
            rewards=torch.index_select(self.rewards, 0, at),
            next_observations=self.next_observations_at(at),
            dones=torch.index_select(self.dones, 0, at),
            initial_observations=torch.index_select(self.states, 0, starts),
            rows=rows,
        )
        return batch if here == self.batch_device else batch.to(self.batch_device)


def _free_bytes(device: torch.device) -> int:
    free, _ = torch.cuda.mem_get_info(device)
    return int(free)
