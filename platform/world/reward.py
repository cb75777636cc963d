"""The paper's reward, term by term (Problem Formulation and Reward Design).

r = r_speed + r_lane + r_smooth + r_stop + r_collision + r_offroad
"""

from __future__ import annotations

from dataclasses import dataclass

from didrive.platform.world.config import RewardConfig

REWARD_TERMS: tuple[str, ...] = (
    "r_speed",
    "r_lane",
    "r_smooth",
    "r_stop",
    "r_collision",
    "r_offroad",
)


@dataclass(frozen=True)
class RewardInputs:
    """What the reward reads from one step: ego speed, lane offset, lateral acceleration, gap."""

    speed: float
    """v [m/s]."""
    lateral_offset: float
    """Δd_lat, offset from the lane centre [m] (sign ignored)."""
    accel_lat: float
    """a_lat [m/s^2] (sign ignored)."""
    d_front: float
    """Gap to the front vehicle [m] (the sensing cap when there is none)."""
    collision: bool
    offroad: bool


def speed_reward(speed: float, v_des: float) -> float:
    """r_speed = v for v <= v_des, -(v - v_des) above it."""
    return speed if speed <= v_des else -(speed - v_des)


def reward_terms(inputs: RewardInputs, config: RewardConfig) -> dict[str, float]:
    """Every term of the reward, as floats keyed by REWARD_TERMS."""
    stopped_in_free_flow = (
        inputs.d_front > config.stop_front_gap and inputs.speed < config.stop_speed
    )
    return {
        "r_speed": float(speed_reward(inputs.speed, config.v_des)),
        "r_lane": -abs(float(inputs.lateral_offset)),
        "r_smooth": -config.smooth_coef * abs(float(inputs.accel_lat)),
        "r_stop": config.stop_penalty if stopped_in_free_flow else 0.0,
        "r_collision": config.collision_penalty if inputs.collision else 0.0,
        "r_offroad": config.offroad_penalty if inputs.offroad else 0.0,
    }


def total_reward(terms: dict[str, float]) -> float:
    """Sum of the terms in the paper's order (a fixed order keeps float sums reproducible)."""
    return float(sum(terms[name] for name in REWARD_TERMS))
