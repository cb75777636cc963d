"""`didrive bench allocator`: training updates/s with glibc's own malloc thresholds and with
`allocator.keep_freed_memory()`'s, side by side.

glibc reads its thresholds once per process and `mallopt` cannot give back its adaptive
default, so each sample is a fresh process: `python -m didrive.platform.bench.allocator` times
one training cell (`bench throughput`'s cells, `bench train`'s `speed`) on one torch thread,
started without the MALLOC_ENV variables, with the thresholds set first ("tuned") or not
("plain"). Rounds alternate which mode goes first, so a drift of the machine's load hits both
alike; the ratio of a round's tuned rate to its plain rate pairs them, and the report gives the
median ratio with a bootstrap interval over rounds. Issue 21's rule: tuning that gains under
5 % on this CPU goes.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import statistics
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from didrive.platform.allocator import MALLOC_ENV
from didrive.platform.provenance import machine

# Lazy (docs/notes/architecture-imports.md): torch and the benchmarks it runs in child processes.

DEFAULT_CELLS: dict[str, int] = {
    "train/didrive/stage1/b1024/float32/eager": 12,
    "train/didrive/stage2/b1024/float32/eager": 12,
    "train/cql/b256/float32/eager": 40,
    "train/iql/b256/float32/eager": 300,
}
"""Cell (a `bench throughput` training key) -> timed updates, about 5 s each on a 2-core AMD
EPYC: DiDrive's two stages at the paper's batch, CQL and IQL at theirs."""
KEEP_GAIN = 1.05
"""The thresholds earn their place where some cell's paired ratio has a 90 % interval that
starts at this or above."""
MODES = ("plain", "tuned")


def measure_in_this_process(key: str, data: Path, steps: int, tuned: bool) -> dict[str, Any]:
    """One sample (the child's side): set the thresholds if `tuned`, time `key`'s cell."""
    took = False
    if tuned:
        from didrive.platform.allocator import keep_freed_memory

        took = keep_freed_memory()
    import torch

    from didrive.platform.bench.throughput import cell_rate, training_cell, training_inputs

    torch.set_num_threads(1)
    transitions, spec = training_inputs(data)
    rate = cell_rate(training_cell(key), transitions, spec, steps)
    return {"updates_per_s": rate, "thresholds_set": took,
            "page_faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt}


def sample(key: str, data: Path, steps: int, mode: str) -> dict[str, Any]:
    """One sample in a fresh process started without the MALLOC_ENV variables."""
    env = {name: value for name, value in os.environ.items() if name not in MALLOC_ENV}
    command = [sys.executable, "-m", "didrive.platform.bench.allocator", "--cell", key,
               "--data", str(data), "--steps", str(steps)] + (["--tuned"] if mode == "tuned"
                                                               else [])
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"allocator bench: the {mode} sample of {key} failed: {tail[0]}")
    return {"mode": mode, **json.loads(done.stdout.strip().splitlines()[-1])}


def paired_ratio(plain: Sequence[float], tuned: Sequence[float], seed: int = 0,
                 resamples: int = 4000) -> tuple[float, float, float]:
    """(median, 5th, 95th percentile of the bootstrap median) of tuned/plain, round by round."""
    ratios = [t / p for p, t in zip(plain, tuned, strict=True)]
    rng = random.Random(seed)
    medians = sorted(statistics.median(rng.choices(ratios, k=len(ratios)))
                     for _ in range(resamples))
    return (statistics.median(ratios), medians[int(0.05 * resamples)],
            medians[int(0.95 * resamples) - 1])


def run_allocator_bench(data: Path | None, rounds: int, cells: dict[str, int],
                        log: Callable[[str], None] = print) -> dict[str, Any]:
    """Lines for people and the figures for --json (see the module docstring)."""
    from didrive.platform.bench.train import dataset_path

    if rounds < 2:
        raise ValueError(f"allocator: --rounds {rounds}: at least 2 (the order alternates)")
    samples: dict[str, list[dict[str, Any]]] = {key: [] for key in cells}
    with dataset_path(data) as path:
        for round_index in range(rounds):
            order = MODES if round_index % 2 == 0 else MODES[::-1]
            for key, steps in cells.items():
                for mode in order:
                    samples[key].append({"round": round_index,
                                         **sample(key, path, steps, mode)})
            log(f"round {round_index + 1}/{rounds} done, load average "
                f"{os.getloadavg()[0]:.2f}")
    lines = [f"glibc malloc thresholds, plain vs tuned: {rounds} rounds, one fresh process per "
             f"sample, one torch thread; {machine()}"]
    table: dict[str, Any] = {}
    for key, rows in samples.items():
        rate = {mode: [r["updates_per_s"] for r in rows if r["mode"] == mode] for mode in MODES}
        faults = {mode: statistics.median(r["page_faults"] for r in rows if r["mode"] == mode)
                  for mode in MODES}
        median, low, high = paired_ratio(rate["plain"], rate["tuned"])
        table[key] = {"updates_per_s": rate, "ratio": round(median, 3),
                      "ratio_interval_90": [round(low, 3), round(high, 3)],
                      "page_faults_per_process": faults, "timed_updates": cells[key],
                      "order": [r["mode"] for r in rows],
                      "thresholds_set": {mode: sorted({bool(r["thresholds_set"]) for r in rows
                                                          if r["mode"] == mode})
                                         for mode in MODES}}
        lines.append(
            f"{key}: {statistics.median(rate['plain']):.2f} -> "
            f"{statistics.median(rate['tuned']):.2f} updates/s (medians), paired x{median:.3f} "
            f"[{low:.3f}, {high:.3f}]; page faults per process {faults['plain']:,.0f} -> "
            f"{faults['tuned']:,.0f}")
    best = max(table, key=lambda key: table[key]["ratio_interval_90"][0])
    keep = table[best]["ratio_interval_90"][0] >= KEEP_GAIN
    lines.append(
        f"{'keep' if keep else 'drop'} the thresholds: the surest gain is {best}'s, whose 90 % "
        f"interval starts at x{table[best]['ratio_interval_90'][0]:.3f} "
        f"({'>=' if keep else '<'} x{KEEP_GAIN}, what tuning must gain to stay)")
    return {"lines": lines, "rounds": rounds, "cells": table, "keep": keep,
            "keep_gain": KEEP_GAIN, "machine": machine()}


def main(argv: Sequence[str] | None = None) -> int:
    """The child's command line (not a user's: they run `didrive bench allocator`)."""
    parser = argparse.ArgumentParser(prog="python -m didrive.platform.bench.allocator")
    parser.add_argument("--cell", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--tuned", action="store_true")
    args = parser.parse_args(argv)
    print(json.dumps(measure_in_this_process(args.cell, Path(args.data), args.steps,
                                             args.tuned)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
