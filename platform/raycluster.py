"""Starting or joining Ray, the same way for every Ray job (collect, evaluate, sweeps).

Local by default: a private Ray with exactly `num_cpus` CPUs, no dashboard and a small object
store. With an address, join that cluster. Workers run one BLAS/OpenMP thread each.
"""

from __future__ import annotations

import os
import signal
import threading
from typing import Any

import ray

from didrive.platform.allocator import MALLOC_ENV

# Lazy (docs/notes/architecture-imports.md): torch (algorithms.devices), for the CPU-only checks.

WORKER_ENV = {"PYGAME_HIDE_SUPPORT_PROMPT": "1", "OMP_NUM_THREADS": "1", **MALLOC_ENV}
"""Every worker's environment; MALLOC_ENV keeps freed tensor memory mapped (allocator.py)."""


def init_ray(address: str | None, num_cpus: int) -> bool:
    """Start (or join) Ray unless it already runs; True when this call started it.

    A SIGTERM handler the caller installed (tracking.sigterm_raises) stays in place: ray.init
    replaces it with `sys.exit(signum)`, and a SystemExit raised while the driver blocks in
    ray.wait or ray.get comes out of Ray as SystemExit(1), so a preempted job would look like a
    crash. A KeyboardInterrupt raised there comes out as KeyboardInterrupt."""
    if ray.is_initialized():
        return False
    caller_handler = _caller_sigterm_handler()
    _start_ray(address, num_cpus)
    if caller_handler is not None:
        signal.signal(signal.SIGTERM, caller_handler)
    return True


def _caller_sigterm_handler() -> Any:
    """The Python SIGTERM handler in force in the main thread, or None (default or elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    handler = signal.getsignal(signal.SIGTERM)
    return handler if callable(handler) else None


def _start_ray(address: str | None, num_cpus: int) -> None:
    runtime_env = {"env_vars": dict(WORKER_ENV)}
    if address:
        # A Ray Job may set OMP_NUM_THREADS (or any of these) in its own runtime_env, which its
        # driver then sees in its environment, and Ray refuses to merge two values of one key;
        # Ray already gives each 1-CPU worker OMP_NUM_THREADS=1 by default.
        env = {k: v for k, v in WORKER_ENV.items()
               if k != "OMP_NUM_THREADS" and k not in os.environ}
        ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=True)
    else:
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            runtime_env=runtime_env,
            object_store_memory=128 * 1024**2,
        )


def worker_device(device: str, address: str | None) -> str:
    """The device Ray workers (evaluator actors, training tasks) run on for `--device`:
    "cpu" or "cuda" (Ray picks the GPU of each worker and exposes it to it as cuda:0). On a
    local machine "auto" and "cuda" are checked against this machine (one clear line where it
    has no CUDA device); with an address (a cluster whose driver may have no GPU) "auto" means
    the CPU and "cuda" is taken at its word."""
    from didrive.algorithms.devices import check_device_name, resolve_device

    name = check_device_name(device).strip().lower()
    if address is None:
        return "cuda" if resolve_device(name).type == "cuda" else "cpu"
    return "cpu" if name in ("auto", "cpu") else "cuda"


def gpu_share(device: str, workers: int) -> float:
    """The fraction of a GPU each of `workers` workers on `device` asks Ray for, so that they
    share one GPU: 0 on the CPU."""
    return 1.0 / max(workers, 1) if device == "cuda" else 0.0


def check_cpus_fit(cpus: int, what: str) -> None:
    """ValueError in one line when no alive node of the Ray cluster has `cpus` CPUs, which a
    task asking for them would wait for forever (Ray places one task on one node)."""
    largest = max((int(node["Resources"].get("CPU", 0)) for node in ray.nodes()
                   if node.get("Alive")), default=0)
    if cpus > largest:
        raise ValueError(f"{what}: asks for {cpus} CPUs in one task; the largest node of this "
                         f"Ray cluster has {largest}")
