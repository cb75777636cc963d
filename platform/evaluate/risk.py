"""The paper's diagnostic risk signals, computed from one step's observation and info.

Used only to *evaluate* (risk-attention alignment, high-risk throttle); never for training or
action selection. Each modality's rule-based risk lies in [0, 1]:

- r_ego: excessive speed or acceleration: max((v − v_des)₊ / v_des, |a_long| / 6, |a_lat| / 4);
  6 m/s² is the ego's braking limit, 4 m/s² a comfortable lateral acceleration.
- r_lane: |lateral offset| / 2 m (half a 4 m lane: 1 at the lane border).
- r_lidar: 1 − min LiDAR distance / 10 m.
- r_veh: max(1 − d_front / 20 m, 2.5 s / TTC): a close or fast-closing leading vehicle.
- r_wp: |angle between the ego's heading and the direction to the first waypoint ≥ 3 m ahead|
  / (π / 4).

r_true = Normalize[r_ego, r_lane, r_lidar, r_veh, r_wp] with Normalize(x) = x / (Σ x + ε), in
the order of `didrive.data.layout.MODALITIES`. The composite environmental risk of the paper's
high-risk definition integrates front distance, lane deviation and LiDAR obstacles; we take
the largest of the three (any one of them alone can make a state dangerous), so a step is
high-risk when TTC < 2.5 s or max(1 − d_front / 20, r_lane, r_lidar) > 0.5.

Which TTC (`RISK_TTCS`): "front", the paper's, the gap to the leader on the ego's route over
the difference of scalar speeds (`info["ttc"]`, the default); or "conflict",
`didrive.data.layout.conflict_ttc` of the step's observation, a constant-velocity closest
approach of every listed vehicle that also sees merging and crossing traffic (the front TTC
reads its cap until a crosser is already in the ego's lane). Both are computed every step (see
`StepRisk`); the setting picks the one r_veh and the high-risk test use. docs/notes/risk.md
has the definition, the reasons and the warning shares of both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from didrive.data.layout import (
    MODALITIES,
    OBS_BLOCKS,
    TTC_THRESHOLD,
    conflict_ttc,
    ego_index,
)

COMPOSITE_THRESHOLD = 0.5
EPSILON = 1e-6
FRONT_SAFE_GAP = 20.0
LIDAR_SAFE_DISTANCE = 10.0
HALF_LANE = 2.0
WAYPOINT_LOOKAHEAD = 3.0
RISK_TTCS: tuple[str, ...] = ("front", "conflict")
"""The TTCs the risk metrics can use: the paper's front-vehicle TTC, or the conflict TTC."""
WARNING_WINDOW = 3.0
"""Seconds before a collision in which a TTC < TTC_THRESHOLD reading counts as a warning."""

assert MODALITIES == ("ego", "lane", "lidar", "vehicles", "waypoints"), MODALITIES


@dataclass(frozen=True)
class StepRisk:
    r_true: np.ndarray
    """(5,) normalised reference risk per modality (sums to ~1, or 0 when nothing is risky)."""
    composite: float
    high_risk: bool
    near_collision: bool
    """The selected TTC < 2.5 s."""
    front_ttc: float
    """The paper's front-vehicle TTC [s] (`info["ttc"]`)."""
    conflict_ttc: float
    """`didrive.data.layout.conflict_ttc` of the observation [s]."""


def check_risk_ttc(risk_ttc: str) -> str:
    """`risk_ttc` if it names one of RISK_TTCS; ValueError naming the setting otherwise."""
    if risk_ttc not in RISK_TTCS:
        raise ValueError(f"risk_ttc: must be one of {list(RISK_TTCS)}, got {risk_ttc!r}")
    return risk_ttc


def modality_risks(observation: np.ndarray, info: dict[str, Any], v_des: float,
                   ttc: float | None = None) -> np.ndarray:
    """(5,) raw rule-based risks in [0, 1] (before normalisation); `ttc` [s] defaults to the
    paper's front-vehicle TTC, `info["ttc"]`."""
    speed = float(info["speed"])
    r_ego = max(
        max(speed - v_des, 0.0) / v_des,
        abs(float(observation[ego_index("accel_long")])) / 6.0,
        abs(float(info["accel_lat"])) / 4.0,
    )
    r_lane = float(info["lateral_deviation"]) / HALF_LANE
    r_lidar = 1.0 - float(info["min_lidar"]) / LIDAR_SAFE_DISTANCE
    ttc = float(info["ttc"]) if ttc is None else ttc
    r_veh = max(1.0 - float(info["d_front"]) / FRONT_SAFE_GAP, TTC_THRESHOLD / max(ttc, 1e-3))
    r_wp = _waypoint_angle(observation) / (math.pi / 4)
    return np.clip(np.array([r_ego, r_lane, r_lidar, r_veh, r_wp]), 0.0, 1.0)


def _waypoint_angle(observation: np.ndarray) -> float:
    """|bearing| of the first route waypoint at least 3 m ahead, in the ego frame."""
    points = observation[OBS_BLOCKS["waypoints"].slice].reshape(-1, 2)
    far = np.flatnonzero(np.hypot(points[:, 0], points[:, 1]) >= WAYPOINT_LOOKAHEAD)
    if not len(far):
        return 0.0
    x, y = points[far[0]]
    return abs(math.atan2(float(y), float(x)))


def step_risk(observation: np.ndarray, info: dict[str, Any], v_des: float,
              risk_ttc: str = "front") -> StepRisk:
    """The step's risks, with r_veh and the high-risk test on the TTC `risk_ttc` selects."""
    front_ttc = float(info["ttc"])
    conflict = float(conflict_ttc(np.asarray(observation)))
    ttc = front_ttc if check_risk_ttc(risk_ttc) == "front" else conflict
    raw = modality_risks(observation, info, v_des, ttc)
    r_true = raw / (raw.sum() + EPSILON)
    front = max(0.0, 1.0 - float(info["d_front"]) / FRONT_SAFE_GAP)
    composite = max(front, raw[1], raw[2])
    near = ttc < TTC_THRESHOLD
    return StepRisk(r_true, float(composite), bool(near or composite > COMPOSITE_THRESHOLD), near,
                    front_ttc, conflict)


def warning_lead(ttcs: Sequence[float], dt: float, window: float = WARNING_WINDOW) -> float:
    """Seconds before a collision of the first TTC < TTC_THRESHOLD reading within `window`
    seconds of it; NaN when none reads so (no warning). `ttcs`: the readings of the states
    strictly before the impact, oldest first, one per step of `dt` seconds (the last one is
    `dt` before the impact; the impact's own state is no warning)."""
    if dt <= 0:
        raise ValueError(f"dt: must be > 0, got {dt}")
    steps = round(window / dt)
    recent = list(ttcs)[-steps:] if steps > 0 else []
    first = next((k for k, ttc in enumerate(recent) if ttc < TTC_THRESHOLD), None)
    return math.nan if first is None else (len(recent) - first) * dt


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """cos(a, b); NaN when either is the zero vector (no alignment defined)."""
    norm = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.dot(a, b) / norm) if norm > 0 else math.nan
