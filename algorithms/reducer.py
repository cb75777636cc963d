"""The seam between an algorithm and data-parallel training: whole-batch statistics and the
gradient average, identity in one process, torch.distributed collectives in a group.

An algorithm never knows how many workers train it. Its training step is drawn at the full
minibatch (indices and noise from the run's generators, `training_stages`), `AgentBase.optimise`
gives each worker its contiguous slice (`shard_stage`), each worker's losses are means over
its shard, and before every optimiser step the gradients are averaged over the workers
(`all_reduce_grads`). With equal shards, the mean of N shard means is the whole-batch mean, so
the averaged gradient is the whole-batch gradient. What is not a per-sample mean, a statistic
of the whole minibatch (TD3-BC's mean |Q|, 3DICE's mean |Q̃|, Var(g)), goes through `mean` /
`var`, which return the whole-batch value on every worker.

Gradients through a reduced statistic: `mean(x)` is `local + (whole - local).detach()`, whose
value is the whole-batch mean and whose gradient is the local shard mean's. For any smooth
f of whole-batch means M, df/dθ = f'(M) · (1/N) Σ_r dm_r/dθ, which is what averaging each
worker's f'(M) dm_r/dθ gives: exact, as if one process had computed f on the whole batch.

This is an explicit all-reduce before each optimiser step, the arithmetic DDP performs, rather
than DDP itself: the algorithms step several networks with several optimisers per update
(critic, value, guidance; TD3-BC's delayed actor), some parameters reached only by some stages,
which DDP's one-forward-one-backward hook model does not fit.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import torch
import torch.distributed as dist


class Reducer:
    """One process: the reference. Every method is the identity (or the plain statistic)."""

    rank: int = 0
    world: int = 1

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """The whole-batch mean of `x` (a tensor of this worker's rows)."""
        return x.mean()

    def var(self, x: torch.Tensor) -> torch.Tensor:
        """The whole-batch unbiased variance of `x`, as `torch.var` computes it."""
        return x.var()

    def mean_values(self, values: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Each 0-d value averaged over the workers (one process: as they are)."""
        return dict(values)

    def all_reduce_grads(self, params: Sequence[torch.Tensor]) -> None:
        """Average `params`' gradients over the workers (nothing to do in one process)."""
        del params

    def shard_stage_inputs(self, inputs: tuple[Any, ...], batch_type: type[Any]) -> tuple[Any, ...]:
        """A stage's inputs as this worker's slice (one process: all of them); `batch_type`
        is the minibatch class (`base.Batch`, passed in: base imports this module)."""
        del batch_type
        return inputs

    @contextlib.contextmanager
    def sharded(self) -> Iterator[None]:
        """The span of one training step, in which `mean`/`var` reduce across the group."""
        yield


IDENTITY = Reducer()
"""The one-process reducer, the default of the loss functions that take one."""


class GroupReducer(Reducer):
    """N workers of one torch.distributed process group (gloo on CPUs, NCCL on GPUs), each
    with an equal contiguous slice of the minibatch.

    Outside `sharded()` (held-out losses, diagnostics, acting: computed on rank 0 alone, on
    whole batches), `mean` and `var` are local, so a collective never waits on a worker that
    is not computing the same thing.
    """

    def __init__(self, rank: int, world: int) -> None:
        if world < 1 or not 0 <= rank < world:
            raise ValueError(f"reducer: rank {rank} of {world} workers")
        self.rank, self.world = rank, world
        self._active = False

    @contextlib.contextmanager
    def sharded(self) -> Iterator[None]:
        self._active = True
        try:
            yield
        finally:
            self._active = False

    def _average(self, value: torch.Tensor) -> torch.Tensor:
        total = value.detach().clone()
        dist.all_reduce(total)
        return total / self.world

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        local = x.mean()
        if not self._active:
            return local
        return local + (self._average(local) - local).detach()

    def mean_values(self, values: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One all-reduce of all the values stacked (detached: for checks and logging)."""
        if not values:
            return {}
        names = sorted(values)
        stacked = torch.stack([torch.as_tensor(values[name]).detach().float().reshape(())
                               for name in names])
        return dict(zip(names, self._average(stacked).unbind(), strict=True))

    def var(self, x: torch.Tensor) -> torch.Tensor:
        """Two passes as torch.var: the whole-batch mean μ (held fixed: the variance's gradient
        with respect to μ is Σ(x − μ) = 0 at μ), then the mean square deviation, × n/(n − 1)."""
        if not self._active:
            return x.var()
        count = x.numel() * self.world
        centred = x - self.mean(x).detach()
        return self.mean(centred.pow(2)) * (count / (count - 1))

    def all_reduce_grads(self, params: Sequence[torch.Tensor]) -> None:
        """One all-reduce of all the gradients flattened together, then each divided by N."""
        with_grads = [param for param in params if param.grad is not None]
        if not with_grads:
            return
        flat = torch.cat([param.grad.reshape(-1) for param in with_grads])  # type: ignore[union-attr]
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for param in with_grads:
            grad = param.grad
            assert grad is not None
            grad.copy_(flat[offset:offset + grad.numel()].view_as(grad))
            offset += grad.numel()

    def shard_stage_inputs(self, inputs: tuple[Any, ...], batch_type: type[Any]) -> tuple[Any, ...]:
        """Each minibatch (`batch_type`), and each tensor whose rows are k per transition (the
        drawn noise and diffusion steps; `repeat_rows` keeps a transition's k copies together),
        cut to this worker's contiguous share of the transitions."""
        sizes = {item.size for item in inputs if isinstance(item, batch_type)}
        if len(sizes) != 1:
            raise ValueError(f"data-parallel: a stage needs exactly one minibatch size among "
                             f"its inputs, found {sorted(sizes)}")
        size = sizes.pop()
        if size % self.world:
            raise ValueError(f"data-parallel: batch size {size} does not divide into "
                             f"{self.world} workers")
        return tuple(self._shard(item, size, batch_type) for item in inputs)

    def _shard(self, item: Any, size: int, batch_type: type[Any]) -> Any:
        share = size // self.world
        if isinstance(item, batch_type):
            return shard_batch(item, self.rank * share, share)
        if isinstance(item, torch.Tensor) and item.dim() and item.shape[0] % size == 0:
            per = item.shape[0] // size
            return item[self.rank * share * per:(self.rank + 1) * share * per]
        return item


def shard_batch(batch: Any, start: int, count: int) -> Any:
    """Rows [start, start + count) of every field of a `Batch`."""
    return dataclasses.replace(batch, **{
        f.name: None if getattr(batch, f.name) is None else getattr(batch, f.name)[
            start:start + count] for f in dataclasses.fields(batch)})
