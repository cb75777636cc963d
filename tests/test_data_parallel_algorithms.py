"""Data-parallel training of CQL, OptiDICE, QGPO and Diffusion-QL (issue 30, item 2): 2 workers
of a real gloo process group, each with the real `GroupReducer` and the algorithm's own
`update`, train as one process on the whole minibatch; Diffusion-QL with its E|Q| taken over
each worker's half only does not, so the check can fail.

tests/test_data_parallel.py runs TD3-BC, IQL and DiDrive through Ray Train (`didrive train
--data-parallel 2`: MLflow, rank 0's files, restarts), at one to two minutes per run on this
host. The seam these four need is the same (`AgentBase.set_reducer`, `optimise`'s shards and
gradient all-reduce), so here two `torch.multiprocessing` processes meet through a file://
rendezvous and train all four, one start-up in all."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
import torch.distributed as dist
from toy_tasks import point_mass

from didrive.algorithms.reducer import GroupReducer, Reducer
from didrive.algorithms.registry import make_algorithm, make_config

WORLD, BATCH, UPDATES = 2, 16, 24
CASES: dict[str, dict[str, Any]] = {
    "cql": {"critic.hidden": [32, 32], "actor.hidden": [32, 32], "n_actions": 3,
            "lagrange": True},  # α' and the entropy coefficient train too
    "optidice": {"net.hidden": [32, 32], "warmup_updates": 4},  # both loss functions
    # The behaviour model trains (support redrawn per minibatch) for 12 updates, then is
    # frozen (support from the per-row cache); point_mass has terminal rows (no s' support).
    "qgpo": {"diffusion.steps": 5, "behavior.net.hidden": [32, 32], "critic.hidden": [32, 32],
             "energy.net.hidden": [32, 32], "support_actions": 4, "candidates": 4,
             "behavior_updates": 12},
    # actor_lr 1e-3: at 3e-4 the unreduced run below left the tolerance by only 9× in 24 updates.
    "diffusion_ql": {"diffusion.steps": 5, "denoiser.net.hidden": [32, 32],
                     "critic.hidden": [32, 32], "candidates": 4, "ema_start": 4, "ema_every": 2,
                     "actor_lr": 1e-3},
}
INVARIANT: dict[str, frozenset[str]] = {"qgpo": frozenset({"energy.net.4.bias"})}
"""Weights the losses do not depend on, left out of the comparison: CEP's softmax over each
state's K support actions is unchanged by the energy's output bias, so its gradient is 0 but
for rounding, which Adam's g / √v turns into steps of ±lr in either run (measured: 8.7e-4
apart after 24 updates, every other QGPO weight within 1e-5)."""
UNREDUCED = "diffusion_ql"
"""The algorithm also trained with `LocalStatistics`: its η · Q / E|Q| from each half."""

Run = tuple[dict[str, torch.Tensor], list[dict[str, float]]]
"""The floating-point weights after the updates, and each update's logged values."""


class LocalStatistics(GroupReducer):
    """`mean` and `var` over this worker's shard only: whole-batch statistics left unreduced."""

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean()

    def var(self, x: torch.Tensor) -> torch.Tensor:
        return x.var()


def train(name: str, reducer: Reducer) -> Run:
    """UPDATES of `name` from seed 0, every process drawing the same full minibatches."""
    task = point_mass(episodes=8, seed=0)
    config = make_config(name, {"batch_size": BATCH}, CASES[name])
    agent = make_algorithm(name, task.spec, config, seed=0)
    agent.set_reducer(reducer)  # type: ignore[attr-defined]
    sampler = torch.Generator().manual_seed(1)
    logs = [agent.update(task.transitions.sample(BATCH, sampler)) for _ in range(UPDATES)]
    nets = agent.state_dict()["nets"]
    return {k: v.clone() for k, v in nets.items() if v.is_floating_point()}, logs


def _worker(rank: int, folder: Path) -> None:
    """One of the WORLD processes: every case with the group's reducer, then the unreduced one;
    each rank's runs saved for the test process."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{folder / 'rendezvous'}", rank=rank,
                            world_size=WORLD)
    try:
        runs = {name: train(name, GroupReducer(rank, WORLD)) for name in CASES}
        runs["unreduced"] = train(UNREDUCED, LocalStatistics(rank, WORLD))
        torch.save(runs, folder / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def parallel(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Run]]:
    """Each rank's runs of 2 data-parallel workers."""
    folder = tmp_path_factory.mktemp("gloo")
    torch.multiprocessing.spawn(_worker, args=(folder,), nprocs=WORLD)
    return [torch.load(folder / f"rank{rank}.pt") for rank in range(WORLD)]


@pytest.fixture(scope="module")
def single() -> dict[str, Run]:
    """Each algorithm trained by one process on the whole batch: the reference."""
    return {name: train(name, Reducer()) for name in CASES}


def largest_difference(first: dict[str, torch.Tensor], second: dict[str, torch.Tensor],
                       leave_out: frozenset[str] = frozenset()) -> float:
    assert set(first) == set(second) and leave_out <= set(first)
    return max(float((first[name] - second[name]).abs().max())
               for name in first if name not in leave_out)


@pytest.mark.parametrize("name", list(CASES))
def test_two_workers_train_as_one_process_on_the_whole_batch(
    name: str, single: dict[str, Run], parallel: list[dict[str, Run]]
) -> None:
    from test_data_parallel import TOLERANCE  # the Ray Train test's bound and its reasoning

    (weights, logs), (reference, reference_logs) = parallel[0][name], single[name]
    difference = largest_difference(weights, reference, INVARIANT.get(name, frozenset()))
    assert difference <= TOLERANCE, f"{name}: weights differ by {difference}"
    other_rank = parallel[1][name][0]
    assert all(torch.equal(weights[k], other_rank[k]) for k in weights)  # the same step on both
    for line, expected in zip(logs, reference_logs, strict=True):
        assert set(line) == set(expected)
        for key, value in expected.items():  # the logged losses are the whole batch's
            if key.endswith("_loss"):
                assert line[key] == pytest.approx(value, rel=1e-3, abs=1e-5), key


def test_a_whole_batch_statistic_left_unreduced_breaks_the_equivalence(
    single: dict[str, Run], parallel: list[dict[str, Run]]
) -> None:
    """Diffusion-QL's E|Q_j| over each worker's half: the weights leave the tolerance."""
    from test_data_parallel import TOLERANCE

    difference = largest_difference(parallel[0]["unreduced"][0], single[UNREDUCED][0])
    assert difference > 10 * TOLERANCE, difference
