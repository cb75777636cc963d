"""One episode loop shared by the demo, the expert check, videos and benchmarks."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

from didrive.platform.world.policies import DrivingPolicy

if TYPE_CHECKING:
    from didrive.platform.world.env import DrivingEnv


@dataclass(frozen=True)
class EpisodeSummary:
    """How an episode ended."""

    seed: int
    steps: int
    episode_return: float
    success: bool
    crashed: bool
    offroad: bool
    distance: float
    """Longitudinal progress along the road [m] (the paper's average distance)."""
    mean_lateral_deviation: float

    def to_dict(self) -> dict:
        return asdict(self)


def run_episode(
    env: DrivingEnv,
    policy: DrivingPolicy,
    seed: int,
    max_steps: int | None = None,
    on_step: Callable[[DrivingEnv], None] | None = None,
) -> EpisodeSummary:
    """Reset with `seed`, drive until termination, truncation or `max_steps`."""
    obs, info = env.reset(seed=seed)
    policy.reset(env, seed)
    if on_step:
        on_step(env)
    limit = max_steps or env.world.max_steps
    total, steps, deviation = 0.0, 0, 0.0
    terminated = truncated = False
    while not (terminated or truncated) and steps < limit:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs, env))
        total += reward
        steps += 1
        deviation += info["lateral_deviation"]
        if on_step:
            on_step(env)
    return EpisodeSummary(
        seed=seed,
        steps=steps,
        episode_return=total,
        success=bool(info["success"]),
        crashed=bool(info["crashed"]),
        offroad=bool(info["offroad"]),
        distance=float(info["progress"]),
        mean_lateral_deviation=deviation / max(steps, 1),
    )
