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
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import polars as pl
import torch

from didrive.algorithms.base import Algorithm
from didrive.platform.evaluate.risk import (
    TTC_THRESHOLD,
    check_risk_ttc,
    cosine,
    step_risk,
    warning_lead,
)
from didrive.platform.world.collisions import IMPACT_KEYS
from didrive.platform.world.config import MAP_NAMES, WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import DrivingPolicy
from didrive.platform.world.scenarios import ScenarioSpec, judge


@dataclass(frozen=True)
class EvalEpisode:
    """One planned evaluation episode: a random scene drawn from `seed`, or a staged scenario
    instance (`scenario`, evaluate/suite.py; its `seed` is the spec's)."""

    map: str
    vehicles: int
    episode_id: int
    seed: int
    scenario: ScenarioSpec | None = None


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
    lockstep: int
    traffic: str


def warm_up(subject: object, states: int) -> None:
    """`subject.warm_up(states)` where it has one (a compiled policy compiles its graph for
    batches of `states` there, outside the timed decisions); nothing for anything else."""
    method = getattr(subject, "warm_up", None)
    if callable(method):
        method(states)


class LearnedPolicy:
    """A trained algorithm as a DrivingPolicy, with per-decision latency and diagnostics."""

    def __init__(self, algorithm: Algorithm, name: str | None = None) -> None:
        self.algorithm = algorithm
        self.name = name or algorithm.name
        self.latencies: list[float] = []
        self._diagnose = getattr(algorithm, "diagnose", None)
        self.diagnostics: tuple[str, ...] = tuple(getattr(algorithm, "diagnostics", ()))
        """What `diagnose_many` returns per state beyond the risk gate and weights."""

    def reset(self, env: DrivingEnv, seed: int) -> None:
        del env
        generator = getattr(self.algorithm, "generator", None)
        if isinstance(generator, torch.Generator):
            generator.manual_seed(seed)
        self.latencies = []

    def warm_up(self, states: int) -> None:
        """Let the algorithm prepare for batches of `states` outside the timed decisions (DiDrive
        with `inference_compile` compiles its graph there); a no-op for the others."""
        warm_up(self.algorithm, states)

    def act(self, observation: np.ndarray, env: DrivingEnv) -> np.ndarray:
        del env
        state = self._on_device(np.asarray(observation)[None])
        started = time.perf_counter()
        with torch.inference_mode():
            action = self.algorithm.act(state, deterministic=True).cpu()
        self.latencies.append(time.perf_counter() - started)
        return action[0].numpy().astype(np.float64)

    def _on_device(self, observations: np.ndarray) -> torch.Tensor:
        """(B, obs) float32 states where the algorithm's networks are."""
        states = torch.as_tensor(np.asarray(observations, dtype=np.float32))
        return states.to(self.algorithm.device)

    def diagnose(self, observation: np.ndarray) -> dict[str, np.ndarray] | None:
        """Risk gate activation and per-modality weights for one state (DiDrive only)."""
        many = self.diagnose_many(np.asarray(observation)[None])
        return None if many is None else {name: value[0] for name, value in many.items()}

    def diagnose_many(self, observations: np.ndarray) -> dict[str, np.ndarray] | None:
        if self._diagnose is None:
            return None
        with torch.inference_mode():
            out = self._diagnose(self._on_device(observations))
        return {name: value.cpu().numpy() for name, value in out.items()}

    def act_many(self, observations: np.ndarray) -> np.ndarray:
        """(B, obs) -> (B, act): one batched decision (timed by the caller)."""
        with torch.inference_mode():
            actions = self.algorithm.act(self._on_device(observations), deterministic=True)
        return actions.cpu().numpy().astype(np.float64)


@dataclass
class EpisodeStats:
    """Running sums of one episode's metrics (shared by the sequential, lockstep and branch
    runners).

    `add` gets the observation the policy acted in and the info of the state the step led to,
    so the conflict TTC (from the observation) of step k and the front TTC (`info["ttc"]`) of
    step k - 1 describe the same state: the warning before a collision reads the states before
    the impact from both (`warning`).
    """

    episode: EvalEpisode
    v_des: float
    dt: float = WorldConfig().dt
    """Seconds per step (the world's policy period): the length of the warning window in steps."""
    risk_ttc: str = "front"
    """The TTC of r_veh and the high-risk metrics (risk.RISK_TTCS); the rows carry both TTCs'
    near-collision and warning shares whichever it is."""
    total: float = 0.0
    steps: int = 0
    lateral: float = 0.0
    near_steps: int = 0
    """Steps with the paper's front TTC < 2.5 s (`ttc_below_2_5_rate`, whatever `risk_ttc`)."""
    conflict_near_steps: int = 0
    front_ttcs: list[float] = field(default_factory=list)
    """info["ttc"] per step: the states after each step, the last one the episode's end."""
    conflict_ttcs: list[float] = field(default_factory=list)
    """The conflict TTC per step: the states each step started from."""
    sim_seconds: float = 0.0
    policy_seconds: float = 0.0
    high_risk_throttle: list[float] = field(default_factory=list)
    gate_values: list[float] = field(default_factory=list)
    alignments: list[float] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    diagnostic_names: tuple[str, ...] = ()
    """The policy's own per-decision diagnostics (`Algorithm.diagnostics`; DiDrive's steering,
    NaN where not probed), each averaged into a row column of its name."""
    diagnostics: dict[str, list[float]] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_risk_ttc(self.risk_ttc)
        self.diagnostics = {name: [] for name in self.diagnostic_names}

    def add(self, observation: np.ndarray, reward: float, info: dict[str, Any],
            diagnostics: dict[str, np.ndarray] | None) -> None:
        risk = step_risk(observation, info, self.v_des, self.risk_ttc)
        self.total += reward
        self.steps += 1
        self.lateral += float(info["lateral_deviation"])
        self.near_steps += int(risk.front_ttc < TTC_THRESHOLD)
        self.conflict_near_steps += int(risk.conflict_ttc < TTC_THRESHOLD)
        self.front_ttcs.append(risk.front_ttc)
        self.conflict_ttcs.append(risk.conflict_ttc)
        if risk.high_risk:
            self.high_risk_throttle.append(float(info["throttle"]))
        if diagnostics is not None:
            # RGSE's gate and CMCM's modality weights, where a policy reports them (DiDrive
            # with those modules); the alignment needs the world's true risk, so it is made here
            if "risk_gate_activation" in diagnostics:
                self.gate_values.append(float(diagnostics["risk_gate_activation"]))
            if "modality_risk_weights" in diagnostics:
                self.alignments.append(cosine(diagnostics["modality_risk_weights"],
                                              risk.r_true))
            for name, values in self.diagnostics.items():
                if name in diagnostics:
                    values.append(float(diagnostics[name]))
        self.info = info

    def warning_lead(self, ttc: str) -> float:
        """Seconds before the collision that ended the episode of the first warning of the TTC
        `ttc` (< 2.5 s) in the WARNING_WINDOW before it (risk.warning_lead); NaN without a
        collision or without a warning. The states before the impact: every conflict reading,
        and all front readings but the last (the impact's own state)."""
        if not bool(self.info.get("crashed", False)):
            return math.nan
        readings = self.front_ttcs[:-1] if check_risk_ttc(ttc) == "front" else self.conflict_ttcs
        return warning_lead(readings, self.dt)

    def warning(self, ttc: str) -> float:
        """1.0 if the episode ended in a collision that the TTC `ttc` warned of in the
        WARNING_WINDOW before it, 0.0 if it did not warn, NaN without a collision (undefined,
        like a mean over no high-risk step; NaN rather than None so that a column whose first
        rows have no collision keeps its float type)."""
        if not bool(self.info.get("crashed", False)):
            return math.nan
        return float(math.isfinite(self.warning_lead(ttc)))

    def row(self, method: str, policy: str, seconds: float, group: int) -> dict[str, Any]:
        latencies = np.asarray(self.latencies or [math.nan]) * 1000.0
        info, steps = self.info, max(self.steps, 1)
        return {
            "method": method,
            "policy": policy,
            "map": self.episode.map,
            "vehicles": self.episode.vehicles,
            "episode_id": self.episode.episode_id,
            "seed": self.episode.seed,
            "steps": self.steps,
            "return": float(self.total),
            "distance": float(info["progress"]),
            "success": bool(info["success"]),
            "collision": bool(info["crashed"]),
            "offroad": bool(info["offroad"]),
            **{key: info[key] for key in IMPACT_KEYS},  # what ended it: world/collisions.py
            "mean_lateral_deviation": self.lateral / steps,
            "ttc_below_2_5_rate": self.near_steps / steps,
            "conflict_ttc_below_2_5_rate": self.conflict_near_steps / steps,
            "collision_warned_front": self.warning("front"),
            "collision_warned_conflict": self.warning("conflict"),
            "warning_lead_front": self.warning_lead("front"),
            "warning_lead_conflict": self.warning_lead("conflict"),
            "risk_ttc": self.risk_ttc,
            "high_risk_steps": len(self.high_risk_throttle),
            "high_risk_throttle_mean": _mean(self.high_risk_throttle),
            "risk_gate_activation": _mean(self.gate_values),
            "risk_attention_alignment": _nanmean(self.alignments),
            **{name: _nanmean(values) for name, values in self.diagnostics.items()},
            "latency_ms_mean": float(np.mean(latencies)),
            "latency_ms_median": float(np.median(latencies)),
            "latency_ms_p95": float(np.percentile(latencies, 95)),
            "policy_seconds": self.policy_seconds,
            "episode_seconds": seconds,
            "sim_seconds": self.sim_seconds,
            "lockstep_group": group,
            **({} if self.episode.scenario is None
               else staged_columns(self.episode.scenario, info, self.steps, self.dt)),
        }


def staged_columns(spec: ScenarioSpec, info: dict[str, Any], steps: int, dt: float
                   ) -> dict[str, Any]:
    """A staged instance's columns: which instance, and its verdict under the suite's pass rule
    (scenarios.judge), `success` being its pass (no collision, no off-road, the conflict
    cleared) rather than the random episode's "ran to the horizon"."""
    verdict = judge(str(info["end_cause"]), bool(info["scenario_cleared"]), steps, dt)
    return {"family": spec.family, "instance": spec.instance, "background": spec.background,
            "horizon": spec.horizon, "success": verdict.passed, "cleared": verdict.cleared,
            "time_to_failure": verdict.time_to_failure}


def _check_env(env: DrivingEnv, episode: EvalEpisode) -> None:
    if (env.world.map, env.world.vehicles) != (episode.map, episode.vehicles):
        raise ValueError(f"env is {env.world.map}/{env.world.vehicles}, episode wants "
                         f"{episode.map}/{episode.vehicles}")


def start(env: DrivingEnv, episode: EvalEpisode) -> tuple[np.ndarray, dict[str, Any]]:
    """Reset `env` to the episode's first state: its seed's random scene, or its staged
    scenario."""
    if episode.scenario is None:
        return env.reset(seed=episode.seed)
    return env.reset(options={"scenario": episode.scenario})


def run_eval_episode(
    env: DrivingEnv, policy: DrivingPolicy, episode: EvalEpisode, method: str,
    risk_ttc: str = "front",
) -> dict[str, Any]:
    """Drive one episode to its end; returns the metrics row (plain values, Parquet-ready).
    A staged episode (`episode.scenario`) starts from its spec and ends at its horizon."""
    _check_env(env, episode)
    stats = EpisodeStats(episode, env.world.reward.v_des, env.world.dt, risk_ttc,
                         diagnostic_names=tuple(getattr(policy, "diagnostics", ())))
    observation, info = start(env, episode)
    policy.reset(env, episode.seed)
    diagnose = getattr(policy, "diagnose", None)
    terminated = truncated = False
    started = time.perf_counter()
    while not (terminated or truncated):
        diagnostics = diagnose(observation) if diagnose is not None else None
        decided = time.perf_counter()
        action = policy.act(observation, env)
        step_started = time.perf_counter()
        stats.policy_seconds += step_started - decided
        next_observation, reward, terminated, truncated, info = env.step(action)
        stats.sim_seconds += time.perf_counter() - step_started
        stats.add(observation, reward, info, diagnostics)
        observation = next_observation
    stats.latencies = list(getattr(policy, "latencies", []))
    return stats.row(method, policy.name, time.perf_counter() - started, 1)


def run_eval_lockstep(
    envs: Sequence[DrivingEnv], policy: Any, episodes: Sequence[EvalEpisode],
    method: str, risk_ttc: str = "front",
) -> list[dict[str, Any]]:
    """Several episodes side by side, one batched decision per step for all still running.

    One forward pass for B states costs far less than B passes (the denoising loop's work is
    mostly per call), so this is how evaluation keeps diffusion inference from dominating the
    simulator. The policy's generator is reseeded once, from the first episode's seed: a row
    depends on its group (`EvalConfig.lockstep`), which is part of the evaluation's config.
    Latencies are per state (the batch's time divided by its size).
    """
    for env, episode in zip(envs, episodes, strict=True):
        _check_env(env, episode)
    names = tuple(getattr(policy, "diagnostics", ()))
    stats = [EpisodeStats(e, env.world.reward.v_des, env.world.dt, risk_ttc,
                          diagnostic_names=names)
             for env, e in zip(envs, episodes, strict=True)]
    observations = [start(env, e)[0] for env, e in zip(envs, episodes, strict=True)]
    policy.reset(envs[0], episodes[0].seed)
    running = list(range(len(envs)))
    started = time.perf_counter()
    finished_at = [0.0] * len(envs)
    while running:
        batch = np.stack([observations[i] for i in running])
        diagnostics = policy.diagnose_many(batch)
        warm_up(policy, len(running))  # a compiled policy's new graph is compiled off the clock
        decided = time.perf_counter()
        actions = policy.act_many(batch)
        share = (time.perf_counter() - decided) / len(running)
        still = []
        for k, i in enumerate(running):
            stats[i].latencies.append(share)
            stats[i].policy_seconds += share
            step_started = time.perf_counter()
            next_observation, reward, terminated, truncated, info = envs[i].step(actions[k])
            stats[i].sim_seconds += time.perf_counter() - step_started
            diag = None if diagnostics is None else {n: v[k] for n, v in diagnostics.items()}
            stats[i].add(observations[i], reward, info, diag)
            observations[i] = next_observation
            if terminated or truncated:
                finished_at[i] = time.perf_counter() - started
            else:
                still.append(i)
        running = still
    return [s.row(method, policy.name, finished_at[i], len(envs)) for i, s in enumerate(stats)]


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def episode_groups(
    episodes: Sequence[EvalEpisode], size: int
) -> list[tuple[EvalEpisode, ...]]:
    """Consecutive episodes of the same (map, density), at most `size` per group, plan order."""
    groups: list[tuple[EvalEpisode, ...]] = []
    current: list[EvalEpisode] = []
    for episode in episodes:
        if current and (len(current) == size or (current[0].map, current[0].vehicles)
                        != (episode.map, episode.vehicles)):
            groups.append(tuple(current))
            current = []
        current.append(episode)
    if current:
        groups.append(tuple(current))
    return groups


class EnvPool:
    """Environments by (map, density, slot), built on first use and reused."""

    def __init__(self, max_steps: int, traffic: str = "v2") -> None:
        self.max_steps, self.traffic = max_steps, traffic
        self._envs: dict[tuple[str, int, int], DrivingEnv] = {}

    def get(self, map_name: str, vehicles: int, slot: int = 0) -> DrivingEnv:
        key = (map_name, vehicles, slot)
        if key not in self._envs:
            world = WorldConfig(map=map_name, vehicles=vehicles, max_steps=self.max_steps,
                                traffic=self.traffic)
            self._envs[key] = DrivingEnv(world)
        return self._envs[key]


def run_group(
    pool: EnvPool, policy: DrivingPolicy, group: Sequence[EvalEpisode], method: str,
    risk_ttc: str = "front",
) -> list[dict[str, Any]]:
    """A learned policy drives a group in lockstep; other policies run it episode by episode.
    `risk_ttc`: the TTC of the high-risk metrics (risk.RISK_TTCS)."""
    if callable(getattr(policy, "act_many", None)) and len(group) > 1:
        envs = [pool.get(e.map, e.vehicles, slot) for slot, e in enumerate(group)]
        return run_eval_lockstep(envs, policy, group, method, risk_ttc)  # warms up per batch
    warm_up(policy, 1)  # before the timed decisions of one state at a time
    return [run_eval_episode(pool.get(e.map, e.vehicles), policy, e, method, risk_ttc)
            for e in group]


def evaluate_in_process(
    policy: DrivingPolicy, label: str, config: EvalPlan, risk_ttc: str = "front"
) -> pl.DataFrame:
    """The same episodes and groups as the Ray evaluation, in this process (no Ray)."""
    check_risk_ttc(risk_ttc)
    pool = EnvPool(config.max_steps, config.traffic)
    episodes = plan_episodes(config.seed, config.maps, config.densities, config.episodes)
    rows = [row for group in episode_groups(episodes, config.lockstep)
            for row in run_group(pool, policy, group, label, risk_ttc)]
    return pl.DataFrame(rows)
