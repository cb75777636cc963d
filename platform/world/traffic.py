"""Background traffic for the closed town maps: urban IDM/MOBIL vehicles that never dead-end.

A fixed number of vehicles circulates on a closed map, so the traffic density seen by the ego
stays constant over a 1000-step episode. Background vehicles never collide with each other
(``check_collisions = False``; the ego still checks, so they do collide with the ego): without
priority rules, two streams meeting at a merge or crossing would otherwise pile up for good.
For the same reason a background vehicle does not brake for another background vehicle that
already overlaps it (they pass through each other until they separate), which rules out the
deadlock of two vehicles each seeing the other as its leader; it brakes instead for the nearest
vehicle beyond such a ghost, so that a ghost never hides a slow or stopped ego from it
(`TownVehicle.neighbours`, docs/notes/traffic.md).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork, Route
from highway_env.utils import Vector
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

from didrive.platform.world import maps

Rng = np.random.Generator | np.random.RandomState


class TownVehicle(IDMVehicle):
    """Urban IDM/MOBIL vehicle with a random, self-extending route.

    Constants are overridden on this subclass only, never on IDMVehicle / ControlledVehicle.

    The per-step arithmetic (lane following, IDM, the lane-change guards, the bicycle step) is
    the stock model written with Python floats and ``math`` (see ``ScalarLane``): the stock code
    spends most of a dense step in ``np.clip`` / ``np.linalg.norm`` / tiny arrays on scalars.
    Results equal the stock formulas up to float rounding; both simulators run this same code,
    so the fast simulator stays bit-identical to the stock one.
    """

    TARGET_SPEED_RANGE: tuple[float, float] = (4.0, 6.5)
    """Target speeds [m/s] of background vehicles; the ego's desired speed is 5 m/s."""
    ROUTE_HORIZON: float = 60.0
    """Planned road kept ahead of the current road [m]; extended at random at forks."""
    LANE_END_GUARD: float = 20.0
    """No new lane change this close [m] to the end of a lane (a fork, merge or bend follows) ..."""
    JUNCTION_GUARD_AFTER: float = 15.0
    """... or this close after a fork/merge, where the lanes of two roads still overlap."""
    DISTANCE_WANTED: float = 3.0 + ControlledVehicle.LENGTH
    """IDM jam distance [m], centre to centre: a 3 m bumper gap, urban rather than highway."""
    OVERLAP_GAP: float = ControlledVehicle.LENGTH
    """A background leader closer than this [m] (centre to centre) already overlaps: ignored."""

    # State that highway-env's vehicles set in __init__ without annotations (it ships no types).
    speed: float
    heading: float
    crashed: bool
    impact: np.ndarray | None
    timer: float
    route: Route | None
    target_lane_index: LaneIndex

    def __init__(
        self,
        road: Road,
        position: Vector,
        heading: float = 0,
        speed: float = 0,
        target_lane_index: LaneIndex | None = None,
        target_speed: float | None = None,
        route: Route | None = None,
        enable_lane_change: bool = True,
        timer: float | None = None,
    ) -> None:
        super().__init__(
            road,
            position,
            heading,
            speed,
            target_lane_index,
            target_speed,
            route,
            enable_lane_change,
            timer,
        )
        self.check_collisions = False

    # -- decision --------------------------------------------------------------------------------

    def act(self, action: dict | str | None = None) -> None:
        """Stock ``IDMVehicle.act`` (MOBIL, lane following, IDM) after extending the route."""
        if self.crashed:
            return
        self.route = extend_route(
            self.road.network,
            sync_route(self.route, self.target_lane_index),
            self.road.np_random,
            self.ROUTE_HORIZON,
        )
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = self.steering_control(self.target_lane_index)
        front, rear = self.neighbours(self.lane_index)
        acceleration = self.acceleration(self, front, rear)
        if self.lane_index != self.target_lane_index:  # changing lane: mind both lanes
            front, rear = self.neighbours(self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(self, front, rear))
        acceleration = _clamp(acceleration, -self.ACC_MAX, self.ACC_MAX)
        self.action = {"steering": steering, "acceleration": acceleration}

    def neighbours(self, lane_index: LaneIndex) -> tuple[RoadObject | None, RoadObject | None]:
        """The road's (leader, follower) on `lane_index`, looking past a ghost leader.

        The road's neighbour search returns the nearest vehicle ahead, whoever it is. A
        background leader that already overlaps this vehicle is a ghost (they drive through each
        other, see `acceleration`); if the search stopped there, IDM would run on a free road and
        drive through whatever stands beyond the ghost, the ego included, which background
        vehicles cannot drive through. So the leader is then the nearest vehicle beyond the
        ghosts, found with the road's own rule (the lane and its connected lanes, margin 1 m).
        """
        front, rear = self.road.neighbour_vehicles(self, lane_index)
        if front is not None and self._is_ghost(front):
            front = self._nearest_leader_past_ghosts(lane_index)
        return front, rear

    def _is_ghost(self, other: RoadObject) -> bool:
        """A background vehicle this one already overlaps (closer than OVERLAP_GAP)."""
        return isinstance(other, TownVehicle) and self.lane_distance_to(other) < self.OVERLAP_GAP

    def _nearest_leader_past_ghosts(self, lane_index: LaneIndex) -> RoadObject | None:
        """Stock ``Road.neighbour_vehicles``' leader (connected lanes), ghosts skipped."""
        network = self.road.network
        s = scalar_lane(network.get_lane(lane_index)).local(*self.position.tolist())[0]
        lanes = _connected_scalar_lanes(network, lane_index)
        leader, s_leader = None, math.inf
        for v in self.road.vehicles + self.road.objects:
            if v is self or isinstance(v, Landmark):
                continue
            vx, vy = v.position.tolist()
            for search_lane, offset in lanes:
                s_v, lat_v = search_lane.local(vx, vy)
                if not search_lane.on_lane(s_v, lat_v, margin=1.0):
                    continue
                s_v += offset
                if s <= s_v <= s_leader and not self._is_ghost(v):
                    leader, s_leader = v, s_v
                break  # matched on this lane, as in the stock search
        return leader

    def follow_road(self) -> None:
        """Stock ``follow_road``: at the end of the target lane, switch to the next one."""
        network = self.road.network
        lane = scalar_lane(network.get_lane(self.target_lane_index))
        s, _ = lane.local(*self.position.tolist())
        if s > lane.length - lane.vehicle_length / 2:
            self.target_lane_index = network.next_lane(
                self.target_lane_index,
                route=self.route,
                position=self.position,
                np_random=self.road.np_random,
            )

    # -- lateral ---------------------------------------------------------------------------------

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """Stock ``ControlledVehicle.steering_control`` (lane-following law) in float math."""
        lane = scalar_lane(self.road.network.get_lane(target_lane_index))
        s, lateral = lane.local(*self.position.tolist())
        speed = self.speed
        future_heading = lane.heading_at(s + speed * self.TAU_PURSUIT)
        lateral_speed_command = -self.KP_LATERAL * lateral
        heading_command = math.asin(_clamp(lateral_speed_command / _not_zero(speed), -1.0, 1.0))
        heading_ref = future_heading + _clamp(heading_command, -_PI / 4, _PI / 4)
        heading_rate_command = self.KP_HEADING * _wrap_to_pi(heading_ref - self.heading)
        slip_angle = math.asin(
            _clamp(self.LENGTH / 2 / _not_zero(speed) * heading_rate_command, -1.0, 1.0)
        )
        steering = math.atan(2 * math.tan(slip_angle))
        return _clamp(steering, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)

    def change_lane_policy(self) -> None:
        """Stock MOBIL policy, but only where a lane change can finish on the same straight piece.

        Stock logic: an ongoing change on the planned road is aborted when another vehicle
        changes into the same lane just ahead; otherwise, once per LANE_CHANGE_DELAY, each
        reachable side lane is offered to MOBIL.
        """
        if self.lane_index != self.target_lane_index:
            if self.lane_index[:2] == self.target_lane_index[:2]:
                self._abort_conflicting_change()
            return
        if not self.timer > self.LANE_CHANGE_DELAY:  # stock utils.do_every (cheap: test first)
            return
        if not self._lane_change_allowed():
            return
        self.timer = 0
        network = self.road.network
        x, y = self.position.tolist()
        for lane_index in network.side_lanes(self.lane_index):
            if not _reachable(network.get_lane(lane_index), x, y):
                continue
            if abs(self.speed) < 1:
                continue
            if self.mobil(lane_index):
                self.target_lane_index = lane_index

    def _abort_conflicting_change(self) -> None:
        """Stock: give up a lane change when someone else changes into that lane just ahead."""
        target = self.target_lane_index
        for v in self.road.vehicles:
            if (
                v is not self
                and v.lane_index != target
                and isinstance(v, ControlledVehicle)
                and v.target_lane_index == target
            ):
                d = self.lane_distance_to(v)
                d_star = self.desired_gap(self, v)
                if 0 < d < d_star:
                    self.target_lane_index = self.lane_index
                    break

    def _lane_change_allowed(self) -> bool:
        """On a straight, clear of its end and of a fork/merge it starts at.

        A lane change swerves up to 45 degrees off the lane at these speeds; on a bend or across
        a fork it carries the vehicle onto the wrong road or off the road.
        """
        if not isinstance(self.lane, StraightLane):
            return False
        s, _ = scalar_lane(self.lane).local(*self.position.tolist())
        after = (
            self.JUNCTION_GUARD_AFTER if self.lane_index[0] in _junctions(self.road.network) else 0
        )
        return after <= s <= self.lane.length - self.LANE_END_GUARD

    # -- longitudinal ----------------------------------------------------------------------------

    def acceleration(
        self,
        ego_vehicle: ControlledVehicle,
        front_vehicle: Vehicle | None = None,
        rear_vehicle: Vehicle | None = None,
    ) -> float:
        """Stock IDM, ignoring a background leader that already overlaps a background follower.

        ``ego_vehicle`` need not be a TownVehicle (MOBIL asks about the ego too); this vehicle's
        IDM constants are used, as in stock.
        """
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0.0
        target_speed = getattr(ego_vehicle, "target_speed", 0)
        lane = ego_vehicle.lane
        if lane and lane.speed_limit is not None:
            target_speed = _clamp(target_speed, 0, lane.speed_limit)
        ratio = max(ego_vehicle.speed, 0) / abs(_not_zero(target_speed))
        acceleration = self.COMFORT_ACC_MAX * (1 - ratio**self.DELTA)
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            if (
                d < self.OVERLAP_GAP
                and isinstance(ego_vehicle, TownVehicle)
                and isinstance(front_vehicle, TownVehicle)
            ):
                return acceleration
            gap = self.desired_gap(ego_vehicle, front_vehicle) / _not_zero(d)
            acceleration -= self.COMFORT_ACC_MAX * gap * gap
        return acceleration

    def desired_gap(
        self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True
    ) -> float:
        """Stock IDM desired gap; the projected closing speed from speeds and headings."""
        speed = ego_vehicle.speed
        if projected:
            c, s = math.cos(ego_vehicle.heading), math.sin(ego_vehicle.heading)
            front_speed, front_heading = front_vehicle.speed, front_vehicle.heading
            dv = (speed * c - front_speed * math.cos(front_heading)) * c + (
                speed * s - front_speed * math.sin(front_heading)
            ) * s
        else:
            dv = speed - front_vehicle.speed
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        return self.DISTANCE_WANTED + speed * self.TIME_WANTED + speed * dv / (2 * math.sqrt(ab))

    def lane_distance_to(self, other: RoadObject | None, lane: AbstractLane | None = None) -> float:
        """Distance along the road to `other`, measured where Road.neighbour_vehicles found it.

        The stock version projects `other` on the current lane only; on an arc that wraps a far
        vehicle on a later road onto a gap of a few metres and stops the follower for good. Here
        the current lane and the lanes connected to it are searched (as the neighbour search
        does), and a vehicle on none of them is as far as its straight-line distance.
        """
        if other is None or lane is not None or self.lane_index is None:
            return super().lane_distance_to(other, lane)
        x, y = self.position.tolist()
        s = scalar_lane(self.lane).local(x, y)[0]
        ox, oy = other.position.tolist()
        for search_lane, offset in _connected_scalar_lanes(self.road.network, self.lane_index):
            s_v, lat_v = search_lane.local(ox, oy)
            if search_lane.on_lane(s_v, lat_v, margin=1.0):
                return s_v + offset - s
        return math.hypot(ox - x, oy - y)

    # -- dynamics --------------------------------------------------------------------------------

    def step(self, dt: float) -> None:
        """Stock ``IDMVehicle.step`` (kinematic bicycle) in float math, never reversing.

        IDM must not drive a vehicle backwards: braking stops at a standstill.
        """
        action = self.action
        if not self.crashed and dt > 0:
            floor = -max(self.speed, 0.0) / dt
            action["acceleration"] = max(float(action["acceleration"]), floor)
        self.timer += dt
        self.clip_actions()
        speed, heading = self.speed, self.heading
        beta = math.atan(1 / 2 * math.tan(action["steering"]))
        x, y = self.position.tolist()
        position = self.position
        position[0] = x + speed * math.cos(heading + beta) * dt
        position[1] = y + speed * math.sin(heading + beta) * dt
        if self.impact is not None:
            position += self.impact
            self.crashed = True
            self.impact = None
        self.heading = heading + speed * math.sin(beta) / (self.LENGTH / 2) * dt
        self.speed = speed + action["acceleration"] * dt
        self.on_state_update()

    def clip_actions(self) -> None:
        """Stock ``Vehicle.clip_actions`` without numpy."""
        action, speed = self.action, self.speed
        if self.crashed:
            action["steering"] = 0
            action["acceleration"] = -1.0 * speed
        action["steering"] = float(action["steering"])
        acceleration = float(action["acceleration"])
        if speed > self.MAX_SPEED:
            acceleration = min(acceleration, 1.0 * (self.MAX_SPEED - speed))
        elif speed < self.MIN_SPEED:
            acceleration = max(acceleration, 1.0 * (self.MIN_SPEED - speed))
        action["acceleration"] = acceleration


class V1TownVehicle(TownVehicle):
    """The background vehicle of the v1 study's world (WorldConfig.traffic = "v1").

    Its leader is the road's nearest vehicle ahead, even a background vehicle that overlaps it;
    IDM then ignores that ghost and runs on a free road, so it drives into a slow or stopped
    ego standing beyond the ghost. Kept only to reproduce the v1 study's figures.
    """

    def neighbours(self, lane_index: LaneIndex) -> tuple[RoadObject | None, RoadObject | None]:
        return self.road.neighbour_vehicles(self, lane_index)


VEHICLE_CLASSES: dict[str, type[TownVehicle]] = {"v1": V1TownVehicle, "v2": TownVehicle}
"""The background vehicle of each WorldConfig.traffic model."""


@dataclass(frozen=True)
class Script:
    """What a staged vehicle of a scenario does besides driving IDM (scenarios.StagedVehicle).

    Braking: in each window (brake_at, resume_at) of `brakes` [s after the start] it decelerates
    at least at `brake_decel` [m/s^2] down to a standstill and holds there; outside them it
    drives IDM. A vehicle standing still from the start has speed 0 and a window from 0.
    Cut-in: once its centre is `cut_in_gap` metres ahead of the ego's along their common road,
    it changes into lane `cut_in_lane` of that road and takes `cut_in_speed` as its target speed.
    """

    brakes: tuple[tuple[float, float], ...] = ()
    brake_decel: float = 5.0
    cut_in_lane: int | None = None
    cut_in_gap: float = 0.0
    cut_in_speed: float = 0.0


class ScriptedVehicle(TownVehicle):
    """A v2 background vehicle that keeps its lane and follows its Script on its own clock."""

    def __init__(self, road: Road, position: Vector, heading: float, speed: float,
                 target_lane_index: LaneIndex, target_speed: float, route: Route,
                 script: Script) -> None:
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, route,
                         enable_lane_change=False)
        self.script = script
        self.clock = 0.0
        """Seconds since the scenario started (advanced in `step`)."""
        self.cut_in_done = False

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        if self.script.cut_in_lane is not None and not self.cut_in_done:
            self._maybe_cut_in()
        super().act()
        if any(start <= self.clock < end for start, end in self.script.brakes):
            self.action["acceleration"] = min(self.action["acceleration"],
                                              -self.script.brake_decel)

    def _maybe_cut_in(self) -> None:
        ego = next((v for v in self.road.vehicles if not isinstance(v, TownVehicle)), None)
        if ego is None or tuple(ego.lane_index[:2]) != tuple(self.lane_index[:2]):
            return
        lane = scalar_lane(self.lane)
        lead = lane.local(*self.position.tolist())[0] - lane.local(*ego.position.tolist())[0]
        if lead >= self.script.cut_in_gap:
            self.target_lane_index = (self.lane_index[0], self.lane_index[1],
                                      self.script.cut_in_lane)
            self.target_speed = self.script.cut_in_speed
            self.cut_in_done = True

    def step(self, dt: float) -> None:
        super().step(dt)
        self.clock += dt


# -- scalar helpers ------------------------------------------------------------------------------

_PI = math.pi
_TWO_PI = 2 * math.pi


def _clamp(x: float, low: float, high: float) -> float:
    """``np.clip`` for one Python number (np.clip costs ~2 us per scalar call)."""
    return low if x < low else high if x > high else x


def _not_zero(x: float, eps: float = 1e-2) -> float:
    """``highway_env.utils.not_zero``."""
    if abs(x) > eps:
        return x
    return eps if x >= 0 else -eps


def _wrap_to_pi(x: float) -> float:
    """``highway_env.utils.wrap_to_pi`` for one Python float."""
    return ((x + _PI) % _TWO_PI) - _PI


class ScalarLane:
    """A lane's geometry for one point at a time, in Python floats.

    Stock lanes compute ``local_coordinates`` with 2-element numpy arrays (``np.dot``,
    ``np.linalg.norm``), which costs microseconds per call; background vehicles call it dozens
    of times per step. Subclasses give the same formulas for StraightLane / CircularLane; this
    base class defers to the stock lane (any other lane type). Lanes are treated as immutable.
    """

    __slots__ = ("half_width", "lane", "length", "vehicle_length")

    def __init__(self, lane: AbstractLane) -> None:
        self.lane = lane
        self.length = float(lane.length)
        # the half width is constant on StraightLane / CircularLane; other types ask the lane
        self.half_width = float(lane.width_at(0.0)) / 2
        self.vehicle_length = float(lane.VEHICLE_LENGTH)

    def local(self, x: float, y: float) -> tuple[float, float]:
        """(longitudinal, lateral) lane coordinates of the world point (x, y)."""
        s, r = self.lane.local_coordinates(np.array([x, y]))
        return float(s), float(r)

    def heading_at(self, s: float) -> float:
        return float(self.lane.heading_at(s))

    def half_width_at(self, s: float) -> float:
        return self.lane.width_at(s) / 2

    def on_lane(self, s: float, lateral: float, margin: float = 0.0) -> bool:
        """Stock ``AbstractLane.on_lane`` given the lane coordinates."""
        return (
            abs(lateral) <= self.half_width_at(s) + margin
            and -self.vehicle_length <= s < self.length + self.vehicle_length
        )


class _StraightScalarLane(ScalarLane):
    __slots__ = ("heading", "sx", "sy", "ux", "uy")

    def __init__(self, lane: StraightLane) -> None:
        super().__init__(lane)
        self.sx, self.sy = (float(v) for v in lane.start)
        self.ux, self.uy = (float(v) for v in lane.direction)
        self.heading = float(lane.heading)

    def local(self, x: float, y: float) -> tuple[float, float]:
        dx, dy = x - self.sx, y - self.sy
        return dx * self.ux + dy * self.uy, dy * self.ux - dx * self.uy

    def heading_at(self, s: float) -> float:
        return self.heading

    def half_width_at(self, s: float) -> float:
        return self.half_width


class _CircularScalarLane(ScalarLane):
    __slots__ = ("cx", "cy", "direction", "phase", "radius")

    def __init__(self, lane: CircularLane) -> None:
        super().__init__(lane)
        self.cx, self.cy = (float(v) for v in lane.center)
        self.radius = float(lane.radius)
        self.phase = float(lane.start_phase)
        self.direction = float(lane.direction)

    def local(self, x: float, y: float) -> tuple[float, float]:
        dx, dy = x - self.cx, y - self.cy
        offset = _wrap_to_pi(math.atan2(dy, dx) - self.phase)
        s = self.direction * offset * self.radius
        return s, self.direction * (self.radius - math.hypot(dx, dy))

    def heading_at(self, s: float) -> float:
        phi = self.direction * s / self.radius + self.phase
        return phi + _PI / 2 * self.direction

    def half_width_at(self, s: float) -> float:
        return self.half_width


_SCALAR_LANES: dict[int, tuple[AbstractLane, ScalarLane]] = {}
_SCALAR_LANES_MAX = 50_000
"""Bound of the cache (cleared when full); a town map has ~100 lanes."""


def scalar_lane(lane: AbstractLane) -> ScalarLane:
    """The cached ScalarLane of a lane object (exact types only: a SineLane is not straight)."""
    entry = _SCALAR_LANES.get(id(lane))
    if entry is not None and entry[0] is lane:
        return entry[1]
    kind = type(lane)
    if kind is StraightLane:
        scalar: ScalarLane = _StraightScalarLane(lane)
    elif kind is CircularLane:
        scalar = _CircularScalarLane(lane)
    else:
        scalar = ScalarLane(lane)
    if len(_SCALAR_LANES) >= _SCALAR_LANES_MAX:
        _SCALAR_LANES.clear()
    _SCALAR_LANES[id(lane)] = (lane, scalar)
    return scalar


def _reachable(lane: AbstractLane, x: float, y: float) -> bool:
    """Stock ``AbstractLane.is_reachable_from``."""
    if lane.forbidden:
        return False
    scalar = scalar_lane(lane)
    s, lateral = scalar.local(x, y)
    return abs(lateral) <= 2 * lane.width_at(s) and 0 <= s < scalar.length + scalar.vehicle_length


# -- routes --------------------------------------------------------------------------------------


def sync_route(route: Route | None, current: LaneIndex) -> Route:
    """The route from the current road on (lane ids left free), or just the current road."""
    if route and route[0][0] == current[0] and route[0][1] == current[1]:
        return list(route)  # the usual case: still on the route's first road
    road = tuple(current[:2])
    keys = [tuple(step[:2]) for step in route or []]
    if road in keys:
        return list(route[keys.index(road) :])  # type: ignore[index]
    return [(current[0], current[1], None)]


def extend_route(network: RoadNetwork, route: Route, rng: Rng, horizon: float) -> Route:
    """Append random successor roads until `horizon` metres lie beyond the first road.

    Lane ids stay None so that highway-env keeps the lane id across joins (lane counts match on
    these maps) and MOBIL stays free to change lanes for speed.
    """
    graph = network.graph
    ahead = sum(graph[a][b][0].length for a, b, _ in route[1:])  # network.get_lane((a, b, 0))
    while ahead < horizon or len(route) < 2:
        nexts = list(network.graph.get(route[-1][1], {}))
        if not nexts:
            break
        road = nexts[maps._rand_index(rng, len(nexts))]
        route.append((route[-1][1], road, None))
        ahead += network.get_lane((route[-1][0], road, 0)).length
    return route


_CONNECTED: weakref.WeakKeyDictionary[
    RoadNetwork, dict[LaneIndex, list[tuple[AbstractLane, float]]]
] = weakref.WeakKeyDictionary()


def _connected_lanes(network: RoadNetwork, index: LaneIndex) -> list[tuple[AbstractLane, float]]:
    """(lane, offset) pairs searched by Road.neighbour_vehicles with connected lanes, cached.

    The offset maps a longitudinal coordinate on that lane into the frame of lane `index`.
    """
    table = _CONNECTED.setdefault(network, {})
    key = (index[0], index[1], int(index[2]))
    if key in table:
        return table[key]
    start, end, k = key
    lane = network.get_lane(key)
    pairs: list[tuple[AbstractLane, float]] = [(lane, 0.0)]
    for lanes in network.graph.get(end, {}).values():
        if lanes:
            pairs.append((lanes[k] if k < len(lanes) else lanes[0], lane.length))
    for tos in network.graph.values():
        lanes = tos.get(start, [])
        if lanes:
            previous = lanes[k] if k < len(lanes) else lanes[0]
            pairs.append((previous, -previous.length))
    table[key] = pairs
    return pairs


_CONNECTED_SCALAR: weakref.WeakKeyDictionary[
    RoadNetwork, dict[LaneIndex, list[tuple[ScalarLane, float]]]
] = weakref.WeakKeyDictionary()


def _connected_scalar_lanes(
    network: RoadNetwork, index: LaneIndex
) -> list[tuple[ScalarLane, float]]:
    """``_connected_lanes`` as (ScalarLane, offset) pairs, cached."""
    table = _CONNECTED_SCALAR.get(network)
    if table is None:
        table = _CONNECTED_SCALAR[network] = {}
    pairs = table.get(index)
    if pairs is None:
        pairs = [(scalar_lane(lane), offset) for lane, offset in _connected_lanes(network, index)]
        table[index] = pairs
    return pairs


_JUNCTIONS: weakref.WeakKeyDictionary[RoadNetwork, frozenset[str]] = weakref.WeakKeyDictionary()


def _junctions(network: RoadNetwork) -> frozenset[str]:
    """Fork/merge nodes of a network, computed once per network."""
    nodes = _JUNCTIONS.get(network)
    if nodes is None:
        nodes = frozenset(maps.junction_nodes(network))
        _JUNCTIONS[network] = nodes
    return nodes


# -- placement -----------------------------------------------------------------------------------

MIN_SPACING: float = 12.0
"""Least centre-to-centre distance [m] between two vehicles sharing a lane corridor at start."""
CORRIDOR_HALF_WIDTH: float = 3.0
"""Vehicles laterally closer than this [m] (in either one's frame) share a corridor."""
CANDIDATE_STEP: float = 3.0
"""Spacing [m] of the candidate start slots along every lane."""


@dataclass(frozen=True)
class StartSlots:
    """Candidate start positions every CANDIDATE_STEP metres along every lane of a network."""

    lanes: list[LaneIndex]
    s: np.ndarray
    positions: np.ndarray
    headings: np.ndarray


def start_slots(network: RoadNetwork) -> StartSlots:
    lanes, longs, points, headings = [], [], [], []
    for index in maps.lane_index_list(network):
        lane = network.get_lane(index)
        for s in np.arange(0.0, lane.length, CANDIDATE_STEP):
            lanes.append(index)
            longs.append(float(s))
            points.append(lane.position(float(s), 0.0))
            headings.append(lane.heading_at(float(s)))
    return StartSlots(lanes, np.array(longs), np.array(points), np.array(headings))


def _conflicts(point: np.ndarray, heading: float, points: np.ndarray, headings: np.ndarray) -> bool:
    """Whether a vehicle at (point, heading) would sit too close behind/ahead of any placed one."""
    if not len(points):
        return False
    delta = points - point
    ahead = np.array([np.cos(heading), np.sin(heading)])
    side = np.array([-ahead[1], ahead[0]])
    own = (np.abs(delta @ ahead) < MIN_SPACING) & (np.abs(delta @ side) < CORRIDOR_HALF_WIDTH)
    cos, sin = np.cos(headings), np.sin(headings)
    lon = delta[:, 0] * cos + delta[:, 1] * sin
    lat = -delta[:, 0] * sin + delta[:, 1] * cos
    theirs = (np.abs(lon) < MIN_SPACING) & (np.abs(lat) < CORRIDOR_HALF_WIDTH)
    return bool(np.any(own | theirs))


def populate_traffic(
    road: Road,
    count: int,
    np_random: Rng,
    keep_clear: Sequence[tuple[np.ndarray, float]] = (),
    vehicle_cls: type[TownVehicle] = TownVehicle,
    target_speeds: tuple[float, float] = TownVehicle.TARGET_SPEED_RANGE,
) -> list[TownVehicle]:
    """Place `count` TownVehicles at random over the map, append them to the road, return them.

    Target speeds are uniform in `target_speeds` [m/s] (a staged scenario widens the range to get
    closing traffic; the default is the world's).

    Start slots every CANDIDATE_STEP metres on every lane are visited in a random order and taken
    when no vehicle already on the road or placed here shares the corridor within MIN_SPACING,
    and the slot lies outside every keep-clear disc (centre, radius). Deterministic given
    `np_random`'s state.
    """
    network = road.network
    slots = start_slots(network)
    allowed = np.ones(len(slots.lanes), dtype=bool)
    for center, radius in keep_clear:
        allowed &= np.linalg.norm(slots.positions - np.asarray(center), axis=1) >= radius
    placed = [np.asarray(v.position, dtype=float) for v in road.vehicles]
    placed_headings = [float(v.heading) for v in road.vehicles]
    chosen: list[int] = []
    for i in np_random.permutation(len(slots.lanes)):
        if len(chosen) == count:
            break
        if not allowed[i]:
            continue
        points = np.array(placed).reshape(-1, 2)
        if _conflicts(slots.positions[i], slots.headings[i], points, np.array(placed_headings)):
            continue
        chosen.append(int(i))
        placed.append(slots.positions[i])
        placed_headings.append(float(slots.headings[i]))
    if len(chosen) < count:
        raise ValueError(f"vehicles: only {len(chosen)} of {count} fit the map with the spacing")
    low, high = target_speeds
    vehicles = []
    for i in chosen:
        index = slots.lanes[i]
        target_speed = float(np_random.uniform(low, high))
        route = extend_route(
            network, [(index[0], index[1], None)], np_random, TownVehicle.ROUTE_HORIZON
        )
        vehicle = vehicle_cls(
            road,
            slots.positions[i].copy(),
            heading=float(slots.headings[i]),
            speed=target_speed,
            target_lane_index=index,
            target_speed=target_speed,
            route=route,
        )
        vehicles.append(vehicle)
    road.vehicles.extend(vehicles)
    return vehicles
