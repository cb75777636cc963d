"""The gradient all-reduce's bandwidth on loopback: N gloo processes on this host.

A data-parallel plan prices each update's all-reduce of the gradients at a link's bandwidth
(`plan.DataParallel`, at `CLUSTER_NETWORK_GBIT` between nodes, an assumption). This measures what
the same collective achieves between processes of one host: torch.distributed's gloo backend
(what Ray Train's TorchTrainer uses on CPUs), N processes on 127.0.0.1, one flat float32 tensor
of the gradients' size all-reduced again and again. The figure is the bus bandwidth
2 (N − 1) / N · bytes / seconds, the bytes each process sends through its link in a ring
(nccl-tests' convention), so it reads as the link speed the plan's model assumes: the plan's
all-reduce time is exactly that share of the bytes over the link's bandwidth.

On one host the "link" is memory copies and the loopback interface, on the same cores that
compute; so the figure is the ceiling a single host offers a data-parallel run, not a network's.
"""

from __future__ import annotations

import multiprocessing
import queue
import socket
import statistics
import time
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

START_TIMEOUT_S = 120.0
"""Seconds the processes have to join the group and report (a wedged child is killed)."""


@dataclass(frozen=True)
class AllReduceFigure:
    """One loopback measurement: `repeats` all-reduces of `tensor_bytes` on `workers` processes."""

    workers: int
    tensor_bytes: int
    repeats: int
    seconds: float
    """The median all-reduce's wall time (the slowest process's: each is timed between
    barriers)."""
    checked: bool
    """Every process ended with the sum of all processes' tensors (the collective computed)."""

    @property
    def bus_bytes_per_second(self) -> float:
        return 2 * (self.workers - 1) / self.workers * self.tensor_bytes / self.seconds

    @property
    def bus_gbit(self) -> float:
        return self.bus_bytes_per_second * 8 / 1e9


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (for the group's rendezvous)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _member(rank: int, workers: int, port: int, numel: int, repeats: int, warmup: int,
            results: Any) -> None:
    """One process of the group: `warmup` untimed all-reduces, then `repeats` timed ones, each
    between barriers; rank 0 puts (seconds per all-reduce, checked) on `results`."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                            world_size=workers)
    try:
        tensor = torch.full((numel,), float(rank + 1))
        expected = workers * (workers + 1) / 2  # Σ (rank + 1)
        dist.all_reduce(tensor)
        checked = bool(torch.all(tensor == expected))
        for _ in range(warmup):
            dist.all_reduce(tensor)
        times = []
        for _ in range(repeats):
            dist.barrier()
            started = time.perf_counter()
            dist.all_reduce(tensor)
            dist.barrier()
            times.append(time.perf_counter() - started)
        flags = torch.tensor([1.0 if checked else 0.0])
        dist.all_reduce(flags, op=dist.ReduceOp.MIN)
        if rank == 0:
            results.put((times, bool(flags.item() == 1.0)))
    finally:
        dist.destroy_process_group()


def measure_allreduce(tensor_bytes: int, workers: int = 2, repeats: int = 20,
                      warmup: int = 3) -> AllReduceFigure:
    """All-reduce `tensor_bytes` (rounded down to whole float32 values) on `workers` gloo
    processes on loopback; RuntimeError in one line if the group does not report in time."""
    if workers < 2:
        raise ValueError(f"an all-reduce needs at least 2 workers, got {workers}")
    if tensor_bytes < 4 or repeats < 1:
        raise ValueError("tensor_bytes must be >= 4 and repeats >= 1")
    numel = tensor_bytes // 4
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    port = free_port()
    members = [context.Process(target=_member, args=(rank, workers, port, numel, repeats,
                                                      warmup, results), daemon=True)
               for rank in range(workers)]
    for member in members:
        member.start()
    try:
        times, checked = results.get(timeout=START_TIMEOUT_S)
    except queue.Empty:  # a member died or hung
        codes = [member.exitcode for member in members]
        raise RuntimeError(f"the {workers} gloo processes did not report within "
                           f"{START_TIMEOUT_S:g} s (exit codes {codes})") from None
    finally:
        for member in members:
            member.join(timeout=10)
            if member.is_alive():
                member.kill()
    return AllReduceFigure(workers, numel * 4, repeats, statistics.median(times), checked)
