"""Comparing two agents' training state: the compiled-step tests train one eager and one
compiled agent from the same seed and expect the same weights and Adam state."""

from __future__ import annotations

import torch

from didrive.algorithms.base import AgentBase


def assert_same_training_state(eager: AgentBase, compiled: AgentBase, values: bool = True) -> None:
    """The same Adam state format (keys and dtypes) in every optimiser, and, with `values`,
    the same weights and moments to float32 rounding. The compiled step keeps its Adam state
    in the torch.optim objects, so this is also what a checkpoint of either would hold."""
    if values:
        for (key, want), have in zip(eager.nets.state_dict().items(),
                                     compiled.nets.state_dict().values(), strict=True):
            torch.testing.assert_close(have, want, rtol=1e-4, atol=1e-5, msg=key)
    for label, optimizer in eager.optimizers.items():
        want_state = optimizer.state_dict()["state"]
        have_state = compiled.optimizers[label].state_dict()["state"]
        assert want_state.keys() == have_state.keys(), label
        for index, fields in want_state.items():
            for field_, value in fields.items():
                assert have_state[index][field_].dtype == value.dtype, (label, field_)
                if values:
                    torch.testing.assert_close(have_state[index][field_], value, rtol=1e-4,
                                               atol=1e-6, msg=f"{label} {field_}")
