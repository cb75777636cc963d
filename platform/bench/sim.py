"""`didrive bench sim`: the stock and the fast simulator side by side, step by step.

Both environments get the same seed and the same action every step (from the exploration policy
driven on the stock env, so episodes include collisions and off-road exits); after every step
every vehicle's state, the observation, the reward and the termination flags are compared
bit for bit, and the time of each env.step is measured separately.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from didrive.platform.world.config import MAP_NAMES, WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import ExpertPolicy, ExplorationPolicy


def scene_state(env: DrivingEnv) -> list[tuple]:
    """Every vehicle's full dynamic state, exactly (floats as they are)."""
    return [
        (
            tuple(v.position.tolist()),
            float(v.heading),
            float(v.speed),
            bool(v.crashed),
            v.lane_index,
            getattr(v, "target_lane_index", None),
        )
        for v in env.road.vehicles
    ]


@dataclass
class CellResult:
    """One (map, density) cell of the benchmark."""

    map: str
    vehicles: int
    steps: int = 0
    mismatches: int = 0
    first_mismatch: str | None = None
    crashes: int = 0
    offroads: int = 0
    stock_seconds: float = 0.0
    fast_seconds: float = 0.0
    expert_seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def stock_steps_per_s(self) -> float:
        return self.steps / self.stock_seconds

    @property
    def fast_steps_per_s(self) -> float:
        return self.steps / self.fast_seconds

    @property
    def full_steps_per_s(self) -> float:
        """Fast env step plus the expert's decision: what a collector pays per step."""
        return self.steps / (self.fast_seconds + self.expert_seconds)

    @property
    def speedup(self) -> float:
        return self.stock_seconds / self.fast_seconds


def compare_step(
    stock: tuple, fast: tuple, stock_env: DrivingEnv, fast_env: DrivingEnv
) -> str | None:
    """None if the two steps are identical, else what differs first."""
    if not np.array_equal(stock[0], fast[0]):
        return "observation"
    if stock[1:4] != fast[1:4]:
        return "reward/terminated/truncated"
    if scene_state(stock_env) != scene_state(fast_env):
        return "vehicle states"
    return None


def run_cell(map_name: str, vehicles: int, steps: int, seed: int) -> CellResult:
    world = WorldConfig(map=map_name, vehicles=vehicles)
    stock_env = DrivingEnv(world, fast=False)
    fast_env = DrivingEnv(world, fast=True)
    policy, expert = ExplorationPolicy(), ExpertPolicy()
    result = CellResult(map=map_name, vehicles=vehicles)
    episode_seed = seed
    stock_obs, _ = stock_env.reset(seed=episode_seed)
    fast_env.reset(seed=episode_seed)
    policy.reset(stock_env, episode_seed)
    while result.steps < steps:
        action = policy.act(stock_obs, stock_env)
        started = time.perf_counter()
        expert.act(stock_obs, fast_env)
        result.expert_seconds += time.perf_counter() - started
        started = time.perf_counter()
        stock_step = stock_env.step(action)
        result.stock_seconds += time.perf_counter() - started
        started = time.perf_counter()
        fast_step = fast_env.step(action)
        result.fast_seconds += time.perf_counter() - started
        result.steps += 1
        difference = compare_step(stock_step, fast_step, stock_env, fast_env)
        if difference:
            result.mismatches += 1
            result.first_mismatch = result.first_mismatch or (
                f"{difference} at step {result.steps} (episode seed {episode_seed})"
            )
        stock_obs, _, terminated, truncated, info = stock_step
        if terminated or truncated:
            result.crashes += int(info["crashed"])
            result.offroads += int(info["offroad"])
            episode_seed += 1
            stock_obs, _ = stock_env.reset(seed=episode_seed)
            fast_env.reset(seed=episode_seed)
            policy.reset(stock_env, episode_seed)
    return result


def run_sim_bench(
    steps: int = 300, seed: int = 0, densities: list[int] | None = None
) -> dict[str, Any]:
    """Every (map, density) cell; lines for people and the summary figures for --json."""
    densities = densities or [20, 40, 60]
    cells = [run_cell(m, n, steps, seed) for m in MAP_NAMES for n in densities]
    lines = [
        f"{c.map:7s} {c.vehicles:3d} veh: stock {c.stock_steps_per_s:7.1f} steps/s  "
        f"fast {c.fast_steps_per_s:7.1f} steps/s  x{c.speedup:5.2f}  "
        f"full(fast+expert) {c.full_steps_per_s:6.1f} steps/s  "
        f"identical {c.mismatches == 0} ({c.steps} steps, {c.crashes} crashes, "
        f"{c.offroads} off-road)"
        + (f"  FIRST MISMATCH: {c.first_mismatch}" if c.mismatches else "")
        for c in cells
    ]
    densest = max(densities)
    at_densest = [c for c in cells if c.vehicles == densest]
    report: dict[str, Any] = {
        "lines": lines,
        "identical": all(c.mismatches == 0 for c in cells),
        "densest": densest,
        f"speedup_at_{densest}": min(c.speedup for c in at_densest),
        f"full_steps_per_s_at_{densest}": min(c.full_steps_per_s for c in at_densest),
        "cells": [
            {
                "map": c.map,
                "vehicles": c.vehicles,
                "steps": c.steps,
                "stock_steps_per_s": round(c.stock_steps_per_s, 2),
                "fast_steps_per_s": round(c.fast_steps_per_s, 2),
                "full_steps_per_s": round(c.full_steps_per_s, 2),
                "speedup": round(c.speedup, 3),
                "mismatches": c.mismatches,
                "first_mismatch": c.first_mismatch,
                "crashes": c.crashes,
                "offroads": c.offroads,
            }
            for c in cells
        ],
    }
    return report
