"""One closed-loop evaluation episode and its metrics row (plain Python, no Ray).

Any `DrivingPolicy` runs here: `LearnedPolicy` wraps a trained algorithm (one state per decision,
torch inference mode, decision latency timed), and the world's expert or exploration policies
give reference rows. The episode seed is a pure function of (evaluation seed, map, density,
episode id), and a learned policy's sampling generator is reseeded from it at every reset, so
an episode's row is the same whichever worker runs it, in whatever order, however often.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import polars as pl
import torch

from didrive.algorithms.base import Algorithm
from didrive.platform.evaluate.risk import cosine, step_risk
from didrive.platform.world.config import MAP_NAMES, WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import DrivingPolicy


@dataclass(frozen=True)
class EvalEpisode:
    """One planned evaluation episode."""

    map: str
    vehicles: int
    episode_id: int
    seed: int


def eval_episode_seed(eval_seed: int, map_name: str, vehicles: int, episode_id: int) -> int:
    """Environment seed of an evaluation episode: every method faces the same episodes."""
    key = [eval_seed, MAP_NAMES.index(map_name), vehicles, episode_id, 0xE7A1]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def plan_episodes(
    eval_seed: int, maps: tuple[str, ...], densities: tuple[int, ...], episodes: int
) -> list[EvalEpisode]:
    return [
        EvalEpisode(m, v, i, eval_episode_seed(eval_seed, m, v, i))
        for m in maps
        for v in densities
        for i in range(episodes)
    ]


class EvalPlan(Protocol):
    """What the episode plan needs (EvalConfig in driver.py satisfies it)."""

    maps: tuple[str, ...]
    densities: tuple[int, ...]
    episodes: int
    seed: int
    max_steps: int


class LearnedPolicy:
    """A trained algorithm as a DrivingPolicy, with per-decision latency and diagnostics."""

    def __init__(self, algorithm: Algorithm, name: str | None = None) -> None:
        self.algorithm = algorithm
        self.name = name or algorithm.name
        self.latencies: list[float] = []
        self._diagnose = getattr(algorithm, "diagnose", None)

    def reset(self, env: DrivingEnv, seed: int) -> None:
        del env
        generator = getattr(self.algorithm, "generator", None)
        if isinstance(generator, torch.Generator):
            generator.manual_seed(seed)
        self.latencies = []

    def act(self, observation: np.ndarray, env: DrivingEnv) -> np.ndarray:
        del env
        state = torch.as_tensor(np.asarray(observation, dtype=np.float32)).unsqueeze(0)
        started = time.perf_counter()
        with torch.inference_mode():
            action = self.algorithm.act(state, deterministic=True)
        self.latencies.append(time.perf_counter() - started)
        return action[0].numpy().astype(np.float64)

    def diagnose(self, observation: np.ndarray) -> dict[str, np.ndarray] | None:
        """Risk gate activation and per-modality weights for one state (DiDrive only)."""
        if self._diagnose is None:
            return None
        state = torch.as_tensor(np.asarray(observation, dtype=np.float32)).unsqueeze(0)
        with torch.inference_mode():
            out = self._diagnose(state)
        return {name: value[0].numpy() for name, value in out.items()}


def run_eval_episode(
    env: DrivingEnv, policy: DrivingPolicy, episode: EvalEpisode, method: str
) -> dict[str, Any]:
    """Drive one episode to its end; returns the metrics row (plain values, Parquet-ready)."""
    if (env.world.map, env.world.vehicles) != (episode.map, episode.vehicles):
        raise ValueError(f"env is {env.world.map}/{env.world.vehicles}, episode wants "
                         f"{episode.map}/{episode.vehicles}")
    v_des = env.world.reward.v_des
    observation, info = env.reset(seed=episode.seed)
    policy.reset(env, episode.seed)
    diagnose = getattr(policy, "diagnose", None)
    total, steps = 0.0, 0
    lateral, near_steps = 0.0, 0
    high_risk_throttle: list[float] = []
    gate_values: list[float] = []
    alignments: list[float] = []
    sim_seconds = 0.0
    terminated = truncated = False
    started = time.perf_counter()
    while not (terminated or truncated):
        diagnostics = diagnose(observation) if diagnose is not None else None
        action = policy.act(observation, env)
        step_started = time.perf_counter()
        next_observation, reward, terminated, truncated, info = env.step(action)
        sim_seconds += time.perf_counter() - step_started
        risk = step_risk(observation, info, v_des)
        total += reward
        steps += 1
        lateral += float(info["lateral_deviation"])
        near_steps += int(risk.near_collision)
        if risk.high_risk:
            high_risk_throttle.append(float(info["throttle"]))
        if diagnostics is not None:
            gate_values.append(float(diagnostics["risk_gate_activation"]))
            alignments.append(cosine(diagnostics["modality_risk_weights"], risk.r_true))
        observation = next_observation
    latencies = np.asarray(getattr(policy, "latencies", []) or [math.nan]) * 1000.0
    return {
        "method": method,
        "policy": policy.name,
        "map": episode.map,
        "vehicles": episode.vehicles,
        "episode_id": episode.episode_id,
        "seed": episode.seed,
        "steps": steps,
        "return": float(total),
        "distance": float(info["progress"]),
        "success": bool(info["success"]),
        "collision": bool(info["crashed"]),
        "offroad": bool(info["offroad"]),
        "mean_lateral_deviation": lateral / max(steps, 1),
        "ttc_below_2_5_rate": near_steps / max(steps, 1),
        "high_risk_steps": len(high_risk_throttle),
        "high_risk_throttle_mean": _mean(high_risk_throttle),
        "risk_gate_activation": _mean(gate_values),
        "risk_attention_alignment": _nanmean(alignments),
        "latency_ms_mean": float(np.mean(latencies)),
        "latency_ms_median": float(np.median(latencies)),
        "latency_ms_p95": float(np.percentile(latencies, 95)),
        "episode_seconds": time.perf_counter() - started,
        "sim_seconds": sim_seconds,
    }


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def evaluate_in_process(
    policy: DrivingPolicy, label: str, config: EvalPlan
) -> pl.DataFrame:
    """The same episodes in this process (periodic evaluation during training, no Ray)."""
    envs: dict[tuple[str, int], DrivingEnv] = {}
    rows = []
    for episode in plan_episodes(config.seed, config.maps, config.densities, config.episodes):
        key = (episode.map, episode.vehicles)
        if key not in envs:
            envs[key] = DrivingEnv(WorldConfig(map=episode.map, vehicles=episode.vehicles,
                                               max_steps=config.max_steps))
        rows.append(run_eval_episode(envs[key], policy, episode, label))
    return pl.DataFrame(rows)
