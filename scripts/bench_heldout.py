"""Cost of one held-out evaluation against one update, per algorithm (docs/notes/study.md).

`.venv/bin/python scripts/bench_heldout.py [case ...]`: default configs, random 307-dim
transitions, one thread; a held-out evaluation is `heldout_losses` over ceil(1024 / batch)
minibatches, as `didrive train` runs it at `--eval-loss-samples 1024`. Medians of 3 after two
warm-up updates.
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from didrive.algorithms.base import Spec
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.algorithms.replay import Transitions

SAMPLES = 1024
CASES = {
    "didrive-stage1": ("didrive", {}),
    "didrive-stage2": ("didrive", {"pretrain_steps": 1}),
    "iql": ("iql", {}),
    "cql": ("cql", {}),
    "optidice": ("optidice", {}),
    "td3_bc": ("td3_bc", {}),
    "qgpo": ("qgpo", {}),
    "diffusion_ql": ("diffusion_ql", {}),
}


def random_transitions(rows: int = 4096) -> tuple[Transitions, Spec]:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((rows, 307)).astype(np.float32)
    actions = np.clip(rng.standard_normal((rows, 2)) * 0.5, -1, 1).astype(np.float32)
    transitions = Transitions.from_arrays(
        obs, actions, rng.standard_normal(rows).astype(np.float32) * 0.1,
        rng.standard_normal((rows, 307)).astype(np.float32),
        (rng.random(rows) < 0.05).astype(np.float32), initial_rows=np.arange(0, rows, 100))
    return transitions, Spec.from_arrays(obs, actions)


def median_seconds(run: Callable[[], object], repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(case: str, transitions: Transitions, spec: Spec) -> None:
    """Print one case's update and held-out times."""
    name, overrides = CASES[case]
    config = make_config(name, {}, overrides)
    algorithm = make_algorithm(name, spec, config, seed=0)
    size = config.batch_size
    sampler = torch.Generator().manual_seed(1)
    for _ in range(2):
        algorithm.update(transitions.sample(size, sampler))
    minibatches = [transitions.sample(size, sampler) for _ in range(3)]
    update = median_seconds(lambda: algorithm.update(minibatches.pop()))
    held = torch.Generator().manual_seed(3)
    batches = [transitions.sample(size, held) for _ in range(-(-SAMPLES // size))]

    def evaluate() -> None:
        noise = torch.Generator().manual_seed(4)
        for batch in batches:
            algorithm.heldout_losses(batch, noise)

    heldout = median_seconds(evaluate)
    print(f"{case:15s} batch {size:4d} x{len(batches)}  update {update * 1e3:8.1f} ms  "
          f"held-out ({SAMPLES}) {heldout * 1e3:8.1f} ms  ratio {heldout / update:.2f}",
          flush=True)


def main(cases: list[str]) -> None:
    torch.set_num_threads(1)
    transitions, spec = random_transitions()
    for case in cases:
        measure(case, transitions, spec)


if __name__ == "__main__":
    main(sys.argv[1:] or list(CASES))
