"""`didrive bench collect`: dataset collection throughput with 1 and with 2 Ray workers.

One plan (same episodes, same steps) is collected three ways:

- bare: in this process, policy.act + env.step per step, nothing recorded (the simulator's
  rate, what the collection layer is compared against);
- recorded: in this process, `record_episode` on the same episodes (the recording overhead);
- with Ray: `collect()` with 1 and then 2 collector actors (from the first shard submission to
  the last manifest update; actors already started and their environments built), including
  the shard writes (gzip HDF5 + fsync), the manifest rewrites and the driver loop.

`scaling` = steps/s with 2 workers / steps/s with 1; `efficiency_W` = steps/s per worker with W
workers / bare steps/s. On a machine shared with other jobs the wall-clock figures only show
the cores that were free (`load_average_before`); `efficiency_cpu_W` = bare CPU seconds /
collectors' CPU seconds for the same steps isolates what the collection layer itself costs.
Every measurement is repeated (bare, 1 worker, 2 workers, again) and the best of each reported.
Both runs must produce byte-identical shards (`identical`).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray

from didrive.platform.collect import (
    CollectConfig,
    CollectionPlan,
    CollectResult,
    EpisodeBuffers,
    RunOptions,
    collect,
    make_plan,
    policy_seed,
    record_episode,
    world_config,
)
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import make_policy


@dataclass
class InProcess:
    """The plan's episodes run in this process, bare and recorded (wall and CPU seconds)."""

    steps: int = 0
    bare: float = 0.0
    bare_cpu: float = 0.0
    recorded: float = 0.0
    recorded_cpu: float = 0.0


def bare_and_recorded(plan: CollectionPlan) -> InProcess:
    """Every planned episode twice in this process: policy + env.step only, then recorded."""
    config = plan.config
    envs = {v: DrivingEnv(world_config(config, v)) for v in config.densities}
    policies = {name: make_policy(name) for name in ("expert", "random")}
    buffers = EpisodeBuffers(config.max_steps)
    result = InProcess()
    for episode in plan.episodes:
        env, policy = envs[episode.vehicles], policies[episode.policy]
        started, started_cpu = time.perf_counter(), time.process_time()
        obs, _ = env.reset(seed=episode.seed)
        policy.reset(env, policy_seed(episode.seed))
        done, length = False, 0
        while not done:
            obs, _, terminated, truncated, _ = env.step(policy.act(obs, env))
            done = terminated or truncated
            length += 1
        result.bare += time.perf_counter() - started
        result.bare_cpu += time.process_time() - started_cpu
        started, started_cpu = time.perf_counter(), time.process_time()
        record = record_episode(env, policy, episode, buffers)
        result.recorded += time.perf_counter() - started
        result.recorded_cpu += time.process_time() - started_cpu
        assert record.meta.length == length, "recording changed the episode"
        result.steps += length
    return result


def run_with_workers(config: CollectConfig, workers: int, out: Path) -> CollectResult:
    return collect(config, out, RunOptions(workers=workers, progress=False), log=lambda _: None)


def run_collect_bench(
    episodes: int = 16,
    max_steps: int = 100,
    densities: tuple[int, ...] = (40,),
    seed: int = 0,
    shard_episodes: int = 6,
    repeats: int = 2,
) -> dict[str, Any]:
    """Lines for people and the figures for --json (see the module docstring)."""
    config = CollectConfig(
        map="town03",
        densities=tuple(densities),
        episodes=episodes,
        seed=seed,
        shard_episodes=shard_episodes,
        max_steps=max_steps,
    )
    plan = make_plan(config)
    load = os.getloadavg()[0]
    started_ray = not ray.is_initialized()
    if started_ray:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    runs: list[tuple[InProcess, CollectResult, CollectResult]] = []
    try:
        with tempfile.TemporaryDirectory(prefix="didrive-bench-collect-") as tmp:
            for repeat in range(repeats):
                local = bare_and_recorded(plan)
                one = run_with_workers(config, 1, Path(tmp) / f"w1-{repeat}")
                two = run_with_workers(config, 2, Path(tmp) / f"w2-{repeat}")
                runs.append((local, one, two))
    finally:
        if started_ray:
            ray.shutdown()
    local = InProcess(
        steps=runs[0][0].steps,
        bare=min(r[0].bare for r in runs),
        bare_cpu=min(r[0].bare_cpu for r in runs),
        recorded=min(r[0].recorded for r in runs),
        recorded_cpu=min(r[0].recorded_cpu for r in runs),
    )
    one = min((r[1] for r in runs), key=lambda result: result.seconds)
    two = min((r[2] for r in runs), key=lambda result: result.seconds)
    steps = local.steps
    bare_rate = steps / local.bare
    identical = [s.sha256 for s in one.manifest.shards] == [s.sha256 for s in two.manifest.shards]
    rate_1, rate_2 = one.steps_per_s, two.steps_per_s
    report: dict[str, Any] = {
        "episodes": episodes,
        "steps": steps,
        "max_steps": max_steps,
        "densities": list(densities),
        "shards": len(plan.shards),
        "repeats": repeats,
        "load_average_before": round(load, 2),
        "bare_steps_per_s": round(bare_rate, 1),
        "recorded_steps_per_s": round(steps / local.recorded, 1),
        "recording_overhead": round(local.recorded / local.bare - 1.0, 4),
        "recording_overhead_cpu": round(local.recorded_cpu / local.bare_cpu - 1.0, 4),
        "steps_per_s_1": round(rate_1, 1),
        "steps_per_s_2": round(rate_2, 1),
        "scaling": round(rate_2 / rate_1, 3),
        "efficiency_1": round(rate_1 / bare_rate, 3),
        "efficiency_2": round(rate_2 / 2 / bare_rate, 3),
        "efficiency_cpu_1": round(local.bare_cpu / one.cpu_seconds, 3),
        "efficiency_cpu_2": round(local.bare_cpu / two.cpu_seconds, 3),
        "write_seconds_1": round(one.write_seconds, 3),
        "seconds_1": round(one.seconds, 3),
        "seconds_2": round(two.seconds, 3),
        "identical": identical and one.steps == two.steps == steps,
    }
    report["lines"] = [
        f"plan: {episodes} episodes x <= {max_steps} steps at {list(densities)} vehicles, "
        f"{len(plan.shards)} shards, {steps} steps",
        f"bare env (policy + step)   {bare_rate:8.1f} steps/s (this process)",
        f"recorded (record_episode)  {report['recorded_steps_per_s']:8.1f} steps/s "
        f"(overhead {report['recording_overhead']:+.1%} wall, "
        f"{report['recording_overhead_cpu']:+.1%} CPU)",
        f"1 worker                   {rate_1:8.1f} steps/s in {one.seconds:.2f} s "
        f"(efficiency {report['efficiency_1']:.0%} of bare; "
        f"shard writes {one.write_seconds:.2f} s)",
        f"2 workers                  {rate_2:8.1f} steps/s in {two.seconds:.2f} s "
        f"(efficiency {report['efficiency_2']:.0%} of bare per worker)",
        f"CPU-time efficiency (bare CPU s / collector CPU s): 1 worker "
        f"{report['efficiency_cpu_1']:.0%}, 2 workers {report['efficiency_cpu_2']:.0%}; "
        f"load average before {load:.2f}",
        f"scaling x{report['scaling']:.2f} (target >= 1.7 on 2 cores); "
        f"identical shards: {report['identical']}",
    ]
    return report
