"""`didrive bench device --device cuda`: every algorithm on a device against the same algorithm on
the CPU, and its updates per second there. What `scripts/gpu-check` runs on a GPU machine.

Parity: each algorithm is built twice from one seed, one copy moved to the device, and both
take the same `updates` updates on the same minibatches (one sampler seed each; the noise comes
from each copy's CPU generator, so it is the same too: `didrive.algorithms.devices`). The
device run then differs from the CPU run by floating-point rounding only, which grows with the
updates: the check compares every logged loss of the last update and the deterministic actions
on 256 training states, relative to their scale, against `TOLERANCE`. Speed: updates per
second at each batch size, on the CPU (one thread) and on the device (`bench.train.speed`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from didrive.algorithms.devices import resolve_device
from didrive.algorithms.registry import ALGORITHM_NAMES, make_algorithm, make_config
from didrive.algorithms.replay import Transitions
from didrive.data.loader import load_dataset
from didrive.platform.bench.train import REWARD_SCALE, dataset_path, speed
from didrive.platform.provenance import machine
from didrive.platform.train import training_data

TOLERANCE = 0.05
"""Largest relative difference allowed between device and CPU after the parity updates: a
loss's |device - cpu| / (|cpu| + 1), an action's max |device - cpu| (actions are in [-1, 1]).
Rounding differences in float32 stay orders of magnitude below it over a few hundred updates;
a device bug (a wrong draw, a missed transfer, another kernel's semantics) does not."""
PARITY_STATES = 256


def parity(
    name: str, transitions: Transitions, spec: Any, device: torch.device, updates: int,
    batch_size: int, seed: int,
) -> dict[str, Any]:
    """The CPU and `device` copies after `updates` identical updates (module docstring)."""
    config = make_config(name, overrides={"batch_size": batch_size})
    cpu, other = (make_algorithm(name, spec, config, seed=seed) for _ in range(2))
    other.to(device)
    on_device = transitions.placed(device)
    samplers = [torch.Generator().manual_seed(seed) for _ in range(2)]
    for _ in range(updates):
        cpu_line = cpu.update(transitions.sample(batch_size, samplers[0]))
        device_line = other.update(on_device.sample(batch_size, samplers[1]))
    losses = {key: abs(device_line[key] - value) / (abs(value) + 1.0)
              for key, value in cpu_line.items() if key.endswith("_loss")}
    states = transitions.observations_at(torch.arange(min(PARITY_STATES, transitions.size)))
    for agent in (cpu, other):
        agent.generator.manual_seed(seed)  # the same sampling noise for the stochastic actors
    with torch.no_grad():
        expected = cpu.act(states)
        acted = other.act(states.to(device)).cpu()
    action_error = float((acted - expected).abs().max())
    worst = max([action_error, *losses.values()])
    return {"loss_relative_error": {k: round(v, 6) for k, v in losses.items()},
            "action_max_error": round(action_error, 6), "passed": worst <= TOLERANCE}


def run_device_bench(
    device_name: str = "cuda", data: Path | None = None, updates: int = 200,
    batch_sizes: tuple[int, ...] = (256, 1024), speed_steps: int = 20, seed: int = 0,
    algorithms: tuple[str, ...] = ALGORITHM_NAMES,
) -> dict[str, Any]:
    """Lines for people and the figures for --json; `passed` is False if any parity failed."""
    device = resolve_device(device_name)
    torch.set_num_threads(1)
    with dataset_path(data) as path:
        transitions, spec = training_data(load_dataset(path), REWARD_SCALE)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    lines = [f"bench device: {device} ({where}) against the CPU ({machine()}), "
             f"{transitions.size:,} transitions, {updates} parity updates at batch "
             f"{batch_sizes[0]}, tolerance {TOLERANCE}"]
    results: dict[str, Any] = {}
    for name in algorithms:
        check = parity(name, transitions, spec, device, updates, batch_sizes[0], seed)
        rates = {str(size): {
            "cpu": round(speed(name, transitions, spec, size, speed_steps), 2),
            "device": round(speed(name, transitions, spec, size, speed_steps, device=device), 2),
        } for size in batch_sizes}
        results[name] = {**check, "updates_per_s": rates}
        worst_loss = max(check["loss_relative_error"].values(), default=0.0)
        lines.append(
            f"{name:13s} {'ok  ' if check['passed'] else 'FAIL'} loss error {worst_loss:.2e}, "
            f"action error {check['action_max_error']:.2e}; " + ", ".join(
                f"batch {size}: {rate['device']:.1f} updates/s ({rate['cpu']:.1f} on the CPU)"
                for size, rate in rates.items()))
    return {"lines": lines, "device": str(device), "device_name": where, "machine": machine(),
            "updates": updates, "tolerance": TOLERANCE, "algorithms": results,
            "passed": all(r["passed"] for r in results.values())}
