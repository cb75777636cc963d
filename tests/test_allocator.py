"""glibc malloc thresholds (platform/allocator.py): freed tensor memory stays mapped, in the
`didrive` process and in every Ray worker. Measured by the kernel's page-fault counter."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest
import ray

from didrive.platform.allocator import MALLOC_ENV

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)

FAULTS_PER_STEP = """
import resource, torch
torch.set_num_threads(1)
def faults_per_step(warm_up=100, blocks=6, steps=20):
    weight = torch.randn(256, 256)
    x = torch.randn(1024, 256)  # 1 MiB activations, as in a batched decision or an update
    def step(x):
        y = torch.relu(x @ weight)
        return (y * 0.5 - y.mean()) / (y.std() + 1.0)
    for _ in range(warm_up):  # the heap grows to the loop's working set first
        x = step(x)
    per_block = []
    for _ in range(blocks):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(steps):
            x = step(x)
        per_block.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / steps)
    # The quietest block: the allocator's faults come every step, while the kernel's own
    # (NUMA balancing unmaps the working set once per scan period) land in one block.
    return min(per_block)
"""


def _faults_in_fresh_process(tune: bool) -> float:
    env = {k: v for k, v in os.environ.items() if k not in MALLOC_ENV}
    code = FAULTS_PER_STEP + (
        "from didrive.platform.allocator import keep_freed_memory\n"
        "assert keep_freed_memory()\n" if tune else "") + "print(faults_per_step())"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True, timeout=120)
    return float(done.stdout.split()[-1])


def test_keep_freed_memory_stops_the_page_faults_of_each_step() -> None:
    untuned, tuned = _faults_in_fresh_process(False), _faults_in_fresh_process(True)
    assert untuned > 20, f"glibc's own thresholds already avoid the faults ({untuned}/step)"
    assert tuned < 2, (untuned, tuned)


def test_thresholds_set_in_the_environment_are_left_to_the_user(monkeypatch) -> None:
    from didrive.platform import allocator

    allocator.keep_freed_memory.cache_clear()
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    try:
        assert allocator.keep_freed_memory() is False
    finally:
        allocator.keep_freed_memory.cache_clear()


def test_ray_workers_start_with_the_thresholds() -> None:
    from didrive.platform.raycluster import init_ray

    assert not ray.is_initialized()
    assert init_ray(None, 1)
    try:
        namespace: dict[str, object] = {}
        exec(FAULTS_PER_STEP, namespace)

        @ray.remote(num_cpus=1)
        def worker_side() -> tuple[dict[str, str], float]:
            return ({k: os.environ.get(k, "") for k in MALLOC_ENV},
                    namespace["faults_per_step"]())  # type: ignore[operator]

        env, faults = ray.get(worker_side.remote())
    finally:
        ray.shutdown()
    assert env == MALLOC_ENV
    # Relative, not near zero: the worker's own threads (gRPC, the core worker) fault too.
    untuned = _faults_in_fresh_process(False)
    assert faults < 0.1 * untuned, f"{faults} page faults per step in a Ray worker ({untuned} " \
        "without the thresholds)"


def test_bench_allocator_times_each_mode_in_its_own_fresh_process(
    driving_dataset, capsys: pytest.CaptureFixture[str]
) -> None:
    """`didrive bench allocator`, tiny: every sample ran in a process of its own mode (the
    thresholds set in each tuned one, never in a plain one, whatever this process has), the
    order alternates by round, and the verdict follows the paired ratios it reports."""
    import json

    from didrive.platform.bench.allocator import KEEP_GAIN, paired_ratio
    from didrive.platform.cli import main

    key = "train/iql/b256/float32/eager"
    assert main(["bench", "allocator", "--data", str(driving_dataset), "--rounds", "2",
                 "--cell", f"{key}=3", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    cell = payload["cells"][key]
    assert cell["thresholds_set"] == {"plain": [False], "tuned": [True]}
    assert cell["order"] == ["plain", "tuned", "tuned", "plain"]
    rates = cell["updates_per_s"]
    assert len(rates["plain"]) == len(rates["tuned"]) == 2 and min(rates["plain"]) > 0
    assert cell["ratio"] == round(paired_ratio(rates["plain"], rates["tuned"])[0], 3)
    assert payload["keep"] == (cell["ratio_interval_90"][0] >= KEEP_GAIN)


def test_bench_allocator_refuses_a_cell_it_cannot_train(capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    from didrive.platform.cli import main

    assert main(["bench", "allocator", "--cell", "train/nope/b256/float32/eager=3"]) == 2
    assert "no algorithm 'nope'" in capsys.readouterr().err
    assert main(["bench", "allocator", "--cell", "train/iql/b256/float32/eager=0"]) == 2
    assert "positive whole number" in capsys.readouterr().err
