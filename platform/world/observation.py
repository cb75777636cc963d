"""Sensing: the 307-dim observation and the risk signals, computed once per step.

Everything here works in the ego frame: x along the ego heading, y along highway-env's lateral
axis (heading + pi/2 in world angles). highway-env's own Kinematics/LiDAR observations are in the
world frame or assume a straight road along x, which is wrong on curved town maps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.kinematics import Vehicle

from didrive.data.layout import (
    EGO_FIELDS,
    LANE_FIELDS,
    LIDAR_RAYS,
    NEAREST_VEHICLES,
    OBS_BLOCKS,
    OBS_DIM,
    ROUTE_WAYPOINTS,
    TTC_MAX,
)

LidarFn = Callable[..., np.ndarray]


def rotation_to_ego(heading: float) -> np.ndarray:
    """Matrix R with R @ world_vector = ego-frame vector."""
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, s], [-s, c]])


def to_ego_frame(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """World points (N, 2) to ego-frame coordinates (N, 2)."""
    return (np.asarray(points, dtype=float) - origin) @ rotation_to_ego(heading).T


def nearest_vehicles_block(
    ego_position: np.ndarray,
    ego_heading: float,
    ego_velocity: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    count: int = NEAREST_VEHICLES,
    radius: float = 50.0,
) -> np.ndarray:
    """(dx, dy, dvx, dvy) of the `count` nearest vehicles within `radius`, ego frame, nearest first.

    Empty slots read (radius, 0, 0, 0): a vehicle at the edge of sensing range straight ahead
    that moves with the ego, which keeps the block continuous as vehicles enter and leave range.
    """
    order = nearest_order(ego_position, positions, count, radius)
    return vehicles_block(
        ego_position,
        ego_heading,
        ego_velocity,
        positions[order],
        velocities[order],
        count,
        radius,
    )


def nearest_order(
    ego_position: np.ndarray,
    positions: np.ndarray,
    count: int = NEAREST_VEHICLES,
    radius: float = 50.0,
) -> np.ndarray:
    """Indices of the `count` positions nearest to the ego within `radius`, nearest first."""
    if not len(positions):
        return np.zeros(0, dtype=np.intp)
    offsets = positions - ego_position
    distances = np.hypot(offsets[:, 0], offsets[:, 1])
    order = np.argsort(distances, kind="stable")
    return order[distances[order] < radius][:count]


def vehicles_block(
    ego_position: np.ndarray,
    ego_heading: float,
    ego_velocity: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    count: int = NEAREST_VEHICLES,
    radius: float = 50.0,
) -> np.ndarray:
    """The nearest-vehicle block of already selected vehicles (see nearest_vehicles_block).

    Split out so that a caller can fetch the velocities of the selected vehicles only.
    """
    block = np.zeros((count, 4))
    block[:, 0] = radius
    if len(positions):
        rotation = rotation_to_ego(ego_heading)
        block[: len(positions), :2] = (positions - ego_position) @ rotation.T
        block[: len(positions), 2:] = (velocities - ego_velocity) @ rotation.T
    return block.reshape(-1)


@dataclass
class RouteTracker:
    """The ego's planned route (lane indices) and where the ego is along it."""

    network: RoadNetwork
    route: list[LaneIndex]
    position: int = 0
    """Index in `route` of the road the ego is on."""

    def roads_ahead(self) -> Sequence[LaneIndex]:
        return self.route[self.position + 1 :]

    def remaining_length(self) -> float:
        return float(sum(self.network.get_lane(index).length for index in self.roads_ahead()))

    def locate(self, position: np.ndarray, closest: LaneIndex) -> LaneIndex | None:
        """The route lane the ego is on, advancing along the route; None if it left the route.

        Near a fork both branches overlap, so the closest lane may belong to the branch the route
        does not take: a route lane that still contains the ego counts as being on the route.
        """
        window = self.route[self.position : self.position + 3]
        for offset, planned in enumerate(window):
            if planned[:2] == closest[:2]:
                self.position += offset
                return closest
        for offset, planned in enumerate(window):
            lanes = self.network.graph[planned[0]][planned[1]]
            lane_id = closest[2] if closest[2] < len(lanes) else planned[2]
            if lanes[lane_id].on_lane(position):
                self.position += offset
                return (planned[0], planned[1], lane_id)
        return None

    def extend(self, extra: Sequence[LaneIndex]) -> None:
        """Append a continuation that starts with the route's last road."""
        if extra and extra[0][:2] == self.route[-1][:2]:
            extra = extra[1:]
        self.route.extend(extra)
        drop = max(0, self.position - 2)
        if drop:
            del self.route[:drop]
            self.position -= drop

    def lanes_ahead(
        self, lane_index: LaneIndex, longitudinal: float, horizon: float
    ) -> list[tuple[AbstractLane, float]]:
        """(lane, offset) pairs covering `horizon` metres from the ego along the route.

        The ego's current lane comes first with offset -longitudinal, so that a point with lane
        coordinate s lies offset + s metres ahead of the ego. Later roads keep the ego's lane id
        when they have that lane.
        """
        lane = self.network.get_lane(lane_index)
        pieces = [(lane, -longitudinal)]
        covered = lane.length - longitudinal
        lane_id = lane_index[2]
        for planned in self.roads_ahead():
            if covered >= horizon:
                break
            lanes = self.network.graph[planned[0]][planned[1]]
            next_lane = lanes[lane_id] if lane_id < len(lanes) else lanes[planned[2]]
            pieces.append((next_lane, covered))
            covered += next_lane.length
        return pieces


def route_waypoints(
    pieces: list[tuple[AbstractLane, float]],
    spacing: float,
    count: int = ROUTE_WAYPOINTS,
) -> np.ndarray:
    """World positions of `count` lane-centre points every `spacing` m ahead of the ego."""
    points = np.zeros((count, 2))
    k = 0
    last = len(pieces) - 1
    for piece, (lane, offset) in enumerate(pieces):
        while k < count:
            ahead = spacing * (k + 1)
            s = ahead - offset
            if s > lane.length and piece < last:
                break
            points[k] = lane.position(s, 0.0)
            k += 1
    return points


@dataclass(frozen=True)
class FrontVehicle:
    """The vehicle ahead on the ego's route, as the risk terms need it."""

    gap: float
    """Bumper-to-bumper gap [m], capped at the sensing range."""
    closing_speed: float
    """v_ego - v_front [m/s] (0 without a front vehicle)."""

    @property
    def ttc(self) -> float:
        if self.closing_speed <= 1e-6:
            return TTC_MAX
        return float(min(TTC_MAX, max(0.0, self.gap) / self.closing_speed))


def find_front_vehicle(
    ego: Vehicle,
    others: Sequence[Vehicle],
    positions: np.ndarray,
    pieces: list[tuple[AbstractLane, float]],
    horizon: float,
) -> FrontVehicle:
    """Nearest vehicle ahead whose centre lies on one of the route lanes within `horizon`."""
    best_gap, best_speed = horizon, None
    if len(positions):
        near = np.flatnonzero(
            np.hypot(*(positions - ego.position).T) < horizon + 2 * Vehicle.LENGTH
        )
        maybe = maybe_on_lanes(positions[near], [lane for lane, _ in pieces], margin=1.0)
        for j, i in enumerate(near):
            other = others[int(i)]
            for p, (lane, offset) in enumerate(pieces):
                if not maybe[j, p]:  # certainly not on this lane: on_lane below would say so
                    continue
                s, lat = lane.local_coordinates(other.position)
                if not lane.on_lane(other.position, s, lat, margin=1.0):
                    continue
                centre_gap = offset + s
                if centre_gap > 0:
                    gap = centre_gap - (ego.LENGTH + other.LENGTH) / 2
                    if gap < best_gap:
                        best_gap, best_speed = gap, other.speed
                break
    closing = 0.0 if best_speed is None else ego.speed - best_speed
    return FrontVehicle(gap=float(min(best_gap, horizon)), closing_speed=float(closing))


_MAYBE_TOL = 1e-6
"""Margin [m] of ``maybe_on_lanes`` over its rounding errors (~1e-12)."""


def maybe_on_lanes(
    positions: np.ndarray, lanes: Sequence[AbstractLane], margin: float
) -> np.ndarray:
    """(points, lanes) mask, False only where stock ``lane.on_lane(point, margin=margin)`` is.

    A vectorised, conservative prefilter: the stock test is still made (and decides) wherever
    this says True, so results do not change; it only saves the stock per-point arithmetic.
    Straight lanes: lateral and longitudinal bounds; arcs: the lateral bound (distance to the
    circle); other lane types: always True.
    """
    maybe = np.ones((len(positions), len(lanes)), dtype=bool)
    if not len(positions):
        return maybe
    x, y = positions[:, 0], positions[:, 1]
    for p, lane in enumerate(lanes):
        if type(lane) is StraightLane:
            dx, dy = x - lane.start[0], y - lane.start[1]
            s = dx * lane.direction[0] + dy * lane.direction[1]
            lat = dx * lane.direction_lateral[0] + dy * lane.direction_lateral[1]
            low, high = -lane.VEHICLE_LENGTH - _MAYBE_TOL, lane.length + lane.VEHICLE_LENGTH
            maybe[:, p] = (np.abs(lat) <= lane.width / 2 + margin + _MAYBE_TOL) & (
                (s >= low) & (s < high + _MAYBE_TOL)
            )
        elif type(lane) is CircularLane:
            r = np.hypot(x - lane.center[0], y - lane.center[1])
            maybe[:, p] = np.abs(lane.radius - r) <= lane.width / 2 + margin + _MAYBE_TOL
    return maybe


@dataclass(frozen=True)
class EgoMotion:
    """Ego kinematics derived over the last policy step."""

    speed: float
    accel_long: float
    accel_lat: float
    yaw_rate: float
    steering: float
    prev_throttle: float
    prev_steer: float


def assemble_observation(
    motion: EgoMotion,
    front: FrontVehicle,
    lateral_offset: float,
    heading_error: float,
    lidar: np.ndarray,
    vehicles: np.ndarray,
    waypoints_ego: np.ndarray,
) -> np.ndarray:
    """Concatenate the blocks in the layout's order into one float32 vector."""
    ego_values = {
        "speed": motion.speed,
        "accel_long": motion.accel_long,
        "accel_lat": motion.accel_lat,
        "yaw_rate": motion.yaw_rate,
        "steering": motion.steering,
        "prev_throttle": motion.prev_throttle,
        "prev_steer": motion.prev_steer,
        "d_front": front.gap,
        "delta_v": front.closing_speed,
    }
    lane_values = {"lateral_offset": lateral_offset, "heading_error": heading_error}
    obs = np.empty(OBS_DIM, dtype=np.float32)
    obs[OBS_BLOCKS["ego"].slice] = [ego_values[name] for name in EGO_FIELDS]
    obs[OBS_BLOCKS["lane"].slice] = [lane_values[name] for name in LANE_FIELDS]
    obs[OBS_BLOCKS["lidar"].slice] = np.asarray(lidar).reshape(2 * LIDAR_RAYS)
    obs[OBS_BLOCKS["vehicles"].slice] = vehicles
    obs[OBS_BLOCKS["waypoints"].slice] = np.asarray(waypoints_ego).reshape(-1)
    return obs


def lane_errors(lane: AbstractLane, position: np.ndarray, heading: float) -> tuple[float, float]:
    """(lateral offset [m], heading error [rad]) relative to a lane centre line."""
    s, lat = lane.local_coordinates(position)
    return float(lat), float(wrap_to_pi(heading - lane.heading_at(s)))
