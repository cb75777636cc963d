"""Background traffic for the closed town maps: urban IDM/MOBIL vehicles that never dead-end.

A fixed number of vehicles circulates on a closed map, so the traffic density seen by the ego
stays constant over a 1000-step episode. Background vehicles never collide with each other
(``check_collisions = False``; the ego still checks, so they do collide with the ego): without
priority rules, two streams meeting at a merge or crossing would otherwise pile up for good.
For the same reason a background vehicle does not brake for another background vehicle that
already overlaps it (they pass through each other until they separate), which rules out the
deadlock of two vehicles each seeing the other as its leader.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork, Route
from highway_env.utils import Vector
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from didrive.platform.world import maps

Rng = np.random.Generator | np.random.RandomState


class TownVehicle(IDMVehicle):
    """Urban IDM/MOBIL vehicle with a random, self-extending route.

    Constants are overridden on this subclass only, never on IDMVehicle / ControlledVehicle.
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

    # -- route -----------------------------------------------------------------------------------

    def act(self, action: dict | str | None = None) -> None:
        if not self.crashed:
            self.route = extend_route(
                self.road.network,
                sync_route(self.route, self.target_lane_index),
                self.road.np_random,
                self.ROUTE_HORIZON,
            )
        super().act(action)

    # -- lateral ---------------------------------------------------------------------------------

    def change_lane_policy(self) -> None:
        """MOBIL, but only where a lane change can finish on the same straight piece."""
        if self.lane_index == self.target_lane_index and not self._lane_change_allowed():
            return
        super().change_lane_policy()

    def _lane_change_allowed(self) -> bool:
        """On a straight, clear of its end and of a fork/merge it starts at.

        A lane change swerves up to 45 degrees off the lane at these speeds; on a bend or across
        a fork it carries the vehicle onto the wrong road or off the road.
        """
        if not isinstance(self.lane, StraightLane):
            return False
        s, _ = self.lane.local_coordinates(self.position)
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
        """IDM, ignoring a background leader that already overlaps a background follower."""
        if (
            isinstance(ego_vehicle, TownVehicle)
            and isinstance(front_vehicle, TownVehicle)
            and ego_vehicle.lane_distance_to(front_vehicle) < self.OVERLAP_GAP
        ):
            front_vehicle = None
        return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)

    def lane_distance_to(self, other: RoadObject | None, lane: AbstractLane | None = None) -> float:
        """Distance along the road to `other`, measured where Road.neighbour_vehicles found it.

        The stock version projects `other` on the current lane only; on an arc that wraps a far
        vehicle on a later road onto a gap of a few metres and stops the follower for good. Here
        the current lane and the lanes connected to it are searched (as the neighbour search
        does), and a vehicle on none of them is as far as its straight-line distance.
        """
        if other is None or lane is not None or self.lane_index is None:
            return super().lane_distance_to(other, lane)
        s = self.lane.local_coordinates(self.position)[0]
        for search_lane, offset in _connected_lanes(self.road.network, self.lane_index):
            s_v, lat_v = search_lane.local_coordinates(other.position)
            if search_lane.on_lane(other.position, s_v, lat_v, margin=1):
                return s_v + offset - s
        return float(np.linalg.norm(other.position - self.position))

    def step(self, dt: float) -> None:
        """Step, braking at most to a standstill: IDM must not drive a vehicle backwards."""
        if not self.crashed and dt > 0:
            floor = -max(self.speed, 0.0) / dt
            self.action["acceleration"] = max(float(self.action["acceleration"]), floor)
        super().step(dt)


# -- routes --------------------------------------------------------------------------------------


def sync_route(route: Route | None, current: LaneIndex) -> Route:
    """The route from the current road on (lane ids left free), or just the current road."""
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
    ahead = sum(network.get_lane((a, b, 0)).length for a, b, _ in route[1:])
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
class _Slots:
    lanes: list[LaneIndex]
    s: np.ndarray
    positions: np.ndarray
    headings: np.ndarray


def _slots(network: RoadNetwork) -> _Slots:
    lanes, longs, points, headings = [], [], [], []
    for index in maps.lane_index_list(network):
        lane = network.get_lane(index)
        for s in np.arange(0.0, lane.length, CANDIDATE_STEP):
            lanes.append(index)
            longs.append(float(s))
            points.append(lane.position(float(s), 0.0))
            headings.append(lane.heading_at(float(s)))
    return _Slots(lanes, np.array(longs), np.array(points), np.array(headings))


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
) -> list[TownVehicle]:
    """Place `count` TownVehicles at random over the map, append them to the road, return them.

    Start slots every CANDIDATE_STEP metres on every lane are visited in a random order and taken
    when no vehicle already on the road or placed here shares the corridor within MIN_SPACING,
    and the slot lies outside every keep-clear disc (centre, radius). Deterministic given
    `np_random`'s state.
    """
    network = road.network
    slots = _slots(network)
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
    low, high = TownVehicle.TARGET_SPEED_RANGE
    vehicles = []
    for i in chosen:
        index = slots.lanes[i]
        target_speed = float(np_random.uniform(low, high))
        route = extend_route(
            network, [(index[0], index[1], None)], np_random, TownVehicle.ROUTE_HORIZON
        )
        vehicle = TownVehicle(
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


# -- flow measurement ----------------------------------------------------------------------------


@dataclass(frozen=True)
class FlowStats:
    """What a traffic-only run measured."""

    map: str
    vehicles: int
    steps: int
    mean_speed: float
    """Mean speed over all vehicles and steps [m/s]."""
    min_window_speed: float
    """Lowest mean speed over any 100-step window [m/s]: a jam shows up here."""
    stopped_fraction: float
    """Share of vehicle-steps below 0.5 m/s."""
    within_100m: float
    """Mean number of vehicles within 100 m of a random point on the road."""
    offroad: int
    """Vehicle-steps off the road."""
    least_travelled: float
    """Shortest distance driven by any one vehicle [m]: a vehicle stuck for good shows up here."""
    final_count: int


def measure_flow(
    map_name: str,
    count: int,
    steps: int = 1000,
    seed: int = 0,
    dt: float = 0.1,
    road_cls: type[Road] = Road,
    network_cls: type[RoadNetwork] = RoadNetwork,
) -> FlowStats:
    """Run background traffic alone (one act/step per step) and summarise the flow."""
    rng = np.random.default_rng(seed)
    network = maps.build_network(map_name, network_cls=network_cls)
    road = road_cls(
        network=network,
        np_random=rng,
        record_history=False,
        neighbour_vehicles_connected_lanes=True,
    )
    vehicles = populate_traffic(road, count, rng)
    slots = _slots(network)
    speeds = np.zeros((steps, len(vehicles)))
    nearby = []
    offroad = 0
    for t in range(steps):
        road.act()
        road.step(dt)
        speeds[t] = [v.speed for v in vehicles]
        offroad += sum(not v.on_road for v in vehicles)
        if t % 10 == 0:
            point = slots.positions[maps._rand_index(rng, len(slots.lanes))]
            nearby.append(sum(np.linalg.norm(v.position - point) < 100.0 for v in vehicles))
    window = min(100, steps)
    windows = [speeds[i : i + window].mean() for i in range(0, steps - window + 1, window)]
    return FlowStats(
        map=map_name,
        vehicles=count,
        steps=steps,
        mean_speed=float(speeds.mean()),
        min_window_speed=float(min(windows)),
        stopped_fraction=float((speeds < 0.5).mean()),
        within_100m=float(np.mean(nearby)),
        offroad=int(offroad),
        least_travelled=float(speeds.sum(axis=0).min() * dt),
        final_count=len(road.vehicles),
    )


def _main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description="Measure background traffic flow on the maps.")
    parser.add_argument("--maps", nargs="+", default=list(maps._MAPS))
    parser.add_argument("--vehicles", nargs="+", type=int, default=[20, 40, 60])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fast", action="store_true", help="use the bit-identical FastRoad")
    args = parser.parse_args()
    classes: dict[str, type] = {}
    if args.fast:
        from didrive.platform.world.fast_road import FastRoad, FastRoadNetwork

        classes = {"road_cls": FastRoad, "network_cls": FastRoadNetwork}
    for map_name in args.maps:
        for count in args.vehicles:
            print(measure_flow(map_name, count, args.steps, args.seed, **classes), flush=True)


if __name__ == "__main__":
    _main()
