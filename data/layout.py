"""The paper's 307-dim observation layout: one table, shared by the world, the datasets and models.

The world writes observations in this order, datasets store the table as an attribute, and models
and risk diagnostics slice observations by name through it, never by magic numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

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
