"""The paper's 307-dim observation layout: one table, shared by the world, the datasets and models.

The world writes observations in this order, datasets store the table as an attribute, and models
and risk diagnostics slice observations by name through it, never by magic numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# Lazy (docs/notes/architecture-imports.md): torch (+1.4 s), only for a tensor input; data/ loads
# without it.

LIDAR_RAYS = 120
"""LiDAR rays, ray 0 along the ego heading, counter-clockwise in the ego frame."""
NEAREST_VEHICLES = 5
"""Surrounding vehicles in the observation, nearest first."""
ROUTE_WAYPOINTS = 18
"""Route waypoints ahead of the ego in the observation."""

EGO_FIELDS: tuple[str, ...] = (
    "speed",  # v [m/s], >= 0
    "accel_long",  # longitudinal acceleration [m/s^2] over the last step
    "accel_lat",  # lateral acceleration [m/s^2] = v * yaw rate
    "yaw_rate",  # [rad/s]
    "steering",  # front-wheel steering angle applied [rad]
    "prev_throttle",  # previous action, longitudinal component in [-1, 1]
    "prev_steer",  # previous action, steering component in [-1, 1]
    "d_front",  # gap to the vehicle ahead on the ego's route [m], capped at FRONT_RANGE
    "delta_v",  # closing speed v_ego - v_front [m/s], 0 without a front vehicle
)
LANE_FIELDS: tuple[str, ...] = (
    "lateral_offset",  # signed offset from the lane centre [m]
    "heading_error",  # ego heading minus lane heading, wrapped to [-pi, pi) [rad]
)


@dataclass(frozen=True)
class Block:
    """A named contiguous block of the observation vector."""

    name: str
    start: int
    stop: int

    @property
    def size(self) -> int:
        return self.stop - self.start

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)


def _blocks(sizes: dict[str, int]) -> dict[str, Block]:
    blocks: dict[str, Block] = {}
    start = 0
    for name, size in sizes.items():
        blocks[name] = Block(name, start, start + size)
        start += size
    return blocks


OBS_BLOCKS: dict[str, Block] = _blocks(
    {
        "ego": len(EGO_FIELDS),
        "lane": len(LANE_FIELDS),
        "lidar": 2 * LIDAR_RAYS,  # per ray: (distance [m], relative radial speed [m/s])
        "vehicles": 4 * NEAREST_VEHICLES,  # per vehicle: (dx, dy, dvx, dvy), ego frame
        "waypoints": 2 * ROUTE_WAYPOINTS,  # per waypoint: (x, y), ego frame
    }
)
"""Modality blocks in the paper's order: ego 9, lane 2, LiDAR 240, vehicles 20, waypoints 36."""

OBS_DIM: int = max(block.stop for block in OBS_BLOCKS.values())

MODALITIES: tuple[str, ...] = tuple(OBS_BLOCKS)


def ego_index(field: str) -> int:
    """Index of a named ego-state field in the full observation."""
    return OBS_BLOCKS["ego"].start + EGO_FIELDS.index(field)


def lane_index(field: str) -> int:
    """Index of a named lane field in the full observation."""
    return OBS_BLOCKS["lane"].start + LANE_FIELDS.index(field)


RISK_INPUTS: tuple[tuple[str, int], ...] = (
    ("speed", ego_index("speed")),
    ("abs_lateral_offset", lane_index("lateral_offset")),  # take abs() of this entry
    ("d_front", ego_index("d_front")),
    ("delta_v", ego_index("delta_v")),
)
"""The paper's risk vector r_risk = [v, |Δd_lat|, d_front, Δv] as observation indices."""


def layout_table() -> dict[str, list[int]]:
    """JSON-friendly table {block: [start, stop]}, stored with datasets and checkpoints."""
    return {name: [block.start, block.stop] for name, block in OBS_BLOCKS.items()}


assert OBS_DIM == 307, OBS_DIM


# -- conflict-aware time to collision ----------------------------------------------------------

TTC_MAX = 100.0
"""Time to collision reported when nothing closes in [s] (finite so datasets hold no inf); the
cap of the front-vehicle TTC (`platform/world/observation.py`) and of `conflict_ttc`."""
TTC_THRESHOLD = 2.5
"""Seconds; the paper's near-collision margin: a step with a TTC below it is a near miss (the
evaluation's risk metrics, `didrive data stats`)."""
CONFLICT_AXES: tuple[float, float] = (5.0, 3.0)
"""Semi-axes (longitudinal a, lateral b) [m] of the ego-frame collision ellipse of
`conflict_ttc`: a = one car length (two 5 m cars nose to tail touch at 5 m between centres);
b = 3 m lies between the 2 m at which two parallel 2 m wide cars touch side by side and the
3.5 m at which a perpendicular car's nose reaches the ego's side, and below the 4 m between
neighbouring lane centres, so that traffic passing in the next lane never warns."""


def _namespace(values: Any) -> Any:
    """numpy for numpy input, torch for a tensor (imported only when a tensor is passed, so
    this module stays importable without torch)."""
    if isinstance(values, np.ndarray):
        return np
    import torch

    if isinstance(values, torch.Tensor):
        return torch
    raise ValueError(f"conflict_ttc: observations must be a numpy array or a torch tensor, "
                     f"got {type(values).__name__}")


def conflict_ttc(observations: Any, axes: tuple[float, float] = CONFLICT_AXES) -> Any:
    """Constant-velocity time [s] until any listed vehicle enters the ego's collision ellipse.

    (..., OBS_DIM) observations (numpy or torch, any batch shape) -> (...) times, capped at
    TTC_MAX. For each vehicle of the "vehicles" block, p = (dx / a, dy / b) and
    w = (dvx / a, dvy / b) (ego frame, relative velocity, `CONFLICT_AXES`); the first t >= 0 with
    |p + w t| <= 1 solves A t² + 2 B t + C = 0, A = w·w, B = p·w, C = p·p − 1:
    t = 0 when C <= 0 (already inside), none when B >= 0 (not closing) or B² − A C < 0 (passes
    outside), else t = C / (−B + √(B² − A C)) (the smaller root, written without dividing by
    A, which vanishes for a vehicle that moves with the ego). The TTC is the minimum over the
    vehicles. Why this and not the front vehicle's gap / Δv: a crossing or merging vehicle is
    never "ahead on the route" until it is in the ego's lane, so the front TTC stays at its cap
    until the impact; a closest approach of the two straight-line extrapolations sees it as
    soon as it is listed (within 50 m), from the observation alone, so datasets, evaluation and
    RGSE read the same number. Limits: constant velocity (a braking or turning vehicle, and
    every vehicle on a curve, is extrapolated along its tangent), an ellipse in place of two
    oriented boxes, and only the nearest `NEAREST_VEHICLES`. Empty slots (range, 0, 0, 0) move
    with the ego and never warn.
    """
    xp = _namespace(observations)
    if observations.shape[-1] != OBS_DIM:
        raise ValueError(f"conflict_ttc: observations must end in {OBS_DIM} values, got shape "
                         f"{tuple(observations.shape)}")
    long_axis, lat_axis = axes
    if long_axis <= 0 or lat_axis <= 0:
        raise ValueError(f"conflict_ttc: axes must be > 0, got {axes}")
    block = OBS_BLOCKS["vehicles"]
    vehicles = observations[..., block.start : block.stop]
    vehicles = vehicles.reshape(*vehicles.shape[:-1], NEAREST_VEHICLES, 4)
    px, py = vehicles[..., 0] / long_axis, vehicles[..., 1] / lat_axis
    wx, wy = vehicles[..., 2] / long_axis, vehicles[..., 3] / lat_axis
    a = wx * wx + wy * wy
    b = px * wx + py * wy
    c = px * px + py * py - 1.0
    discriminant = b * b - a * c
    closing = (b < 0) & (discriminant >= 0)
    root = xp.sqrt(xp.where(closing, discriminant, xp.zeros_like(discriminant)))
    safe = xp.where(closing, root - b, xp.ones_like(b))  # −B + √·, > 0 where closing
    entry = xp.where(closing, c / safe, xp.full_like(c, TTC_MAX))
    times = xp.where(c <= 0, xp.zeros_like(c), entry)
    return xp.amin(xp.clip(times, 0.0, TTC_MAX), -1)
