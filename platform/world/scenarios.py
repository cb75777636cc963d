"""Staged safety-critical scenarios: seeded families of short episodes and the suites built of them.

A `ScenarioSpec` is one instance: the ego on a fixed route at a given pose and speed, staged
vehicles with scripted behaviour (traffic.Script: brake at a time, stand and drive off, cut in),
a number of background vehicles with a target-speed range, a horizon and a clear point. It is
staged with `DrivingEnv.reset(options={"scenario": spec})`; the spec's seed draws the background
traffic, so an instance replays bit for bit. A family builder `build(map, instance)` draws every
parameter from the instance seed (`instance_seed`); the families, the maps each runs on and the
parameter ranges are in `FAMILIES` and docs/notes/suite.md.

The at-the-line families (`*_at_line`, the suites safety-v2 and safety-v3) start the ego
standing still just outside the path of a passing platoon that does not see it, or (the queue)
just behind a stopped car: a careful driver waits for the platoon's end or for the car to drive
off, a lapse of throttle while waiting is a collision.

The pass rule (`judge`): an instance passes when the ego neither collides nor leaves the road
within the horizon *and* drives past the clear point along its fixed route (a distance beyond
the conflict), so an ego that stops short for the whole instance fails. The time to the first
failure is the time of the collision or off-road, or the horizon for an ego that never cleared.
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from didrive.data.schema import NONE
from didrive.platform.world import maps
from didrive.platform.world.config import MAP_NAMES
from didrive.platform.world.traffic import Script, ScriptedVehicle, TownVehicle

STOP_AND_GO_CYCLES = 3
"""Hard stops of the braking leader within an instance."""
CLOSING_SPEEDS: tuple[float, float] = (3.5, 8.0)
"""Background target speeds [m/s] where a family needs closing traffic (the world's: 4-6.5)."""
LINE_CLEARANCE: tuple[float, float] = (0.5, 1.5)
"""At-the-line families: the ego's front corners start this far [m] (uniform) from the path of
the stream's car bodies, standing still; a lapse of about that much throttle puts it in the
stream, whose cars do not see it."""
LINE_MERGE_CLEARANCE: tuple[float, float] = (0.25, 0.75)
"""LINE_CLEARANCE of the at-the-line merge: the arm meets the ring at a shallow angle, so a lapse
must carry the ego further to reach the ring; its centre still stays 3.4-4.0 m from the ring
lane's centre, outside the ring cars' 3 m neighbour search (they never see it, never yield)."""
LINE_STREAM_GAPS: tuple[float, float] = (14.0, 20.0)
"""Centre-to-centre gaps [m] within an at-the-line platoon: 2-4.5 s at the stream's speeds (no
closer, or IDM slows the platoon down and it never ends), shorter than the expert accepts, so it
waits for the platoon's end."""
LINE_SEARCH = 40.0
"""How far before the conflict [m] the search for an at-the-line start begins."""
LINE_HORIZON = 250
"""Policy steps of an at-the-line instance: the platoon passes in up to ~14 s, then the expert
needs ~7 s from a standstill to the clear point."""
LINE_ARRIVAL: tuple[float, float] = (0.0, 1.5)
"""When [s] an at-the-line platoon's first car reaches the conflict (uniform)."""
LINE_STREAM_COUNT: tuple[int, int] = (2, 4)
"""Cars per lane of an at-the-line crossing's two platoons (uniform integer in [low, high))."""
LINE_JUNCTION_COUNT: tuple[int, int] = (3, 5)
"""Cars of an at-the-line merge's or roundabout's one platoon (uniform integer in [low, high));
one more and the expert, starting after the platoon, runs out of horizon."""
QUEUE_GAP: tuple[float, float] = (0.3, 1.0)
"""queue_at_line: the bumper-to-bumper gap [m] (uniform) between the standing ego and the
stopped car ahead, the at-the-line clearance in a queue: a lapse of about that much throttle
runs into it. The expert's IDM keeps 4 m when it stops by itself, and does not move up. With
0.5-1.5 m the exploration policy failed 6 of 20 instances on town03 (30 %, short of the 40 %
bar), with 0.3-1.0 m 9 (docs/notes/suite.md)."""
QUEUE_WAIT: tuple[float, float] = (8.0, 14.0)
"""queue_at_line: how long [s] (uniform) the car ahead stands before it drives off, an
at-the-line platoon's passing time. Waiting longer does not make lapses likelier to land: 10-16 s
failed the same 6 town03 instances as 8-14 s, at 2.5-11 s into the wait."""
MERGE_CLEARANCE = 110.0
"""Background vehicles start this far [m] from a merge node (and from the at-the-line crossing):
the staged platoon is the conflict's traffic, and the road behind it is free for about 10 s (the
expert accepts only long gaps)."""


@dataclass(frozen=True)
class StagedVehicle:
    """A vehicle placed by the scenario: lane, longitudinal position [m] and speeds [m/s]."""

    lane: LaneIndex
    position: float
    speed: float
    target_speed: float
    roads: tuple[tuple[str, str], ...] = ()
    """Roads it takes after its lane's road (fixed forks); random beyond them."""
    script: Script = field(default_factory=Script)


@dataclass(frozen=True)
class ScenarioSpec:
    """One staged instance of a family (see the module doc). Distances along the route are
    measured from the start of the route's first lane, the lane the ego starts on."""

    family: str
    map: str
    instance: int
    seed: int
    """Seeds the world's generator: background traffic and the route beyond `route`."""
    route: tuple[LaneIndex, ...]
    """The ego's fixed route, start lane first; every road continues the previous one."""
    ego_position: float
    """Longitudinal position on route[0] [m]."""
    ego_speed: float
    vehicles: tuple[StagedVehicle, ...]
    background: int
    """Background vehicles placed at random (clear of the ego and of the conflict point)."""
    background_speeds: tuple[float, float]
    horizon: int
    """Policy steps of the episode."""
    conflict_at: float
    """Route distance of the conflict point [m] (the merge node, the crossing, the obstacle)."""
    clear_at: float
    """Route distance the ego must pass to clear the conflict [m]."""
    background_clearance: float = 30.0
    """No background vehicle starts closer than this to the conflict point [m]."""

    def __post_init__(self) -> None:
        validate_spec(self)


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ValueError(f"ScenarioSpec.{name}: {message}")


def validate_spec(spec: ScenarioSpec) -> None:
    """Field checks that need no road network; ValueError naming the field."""
    _require(spec.family in FAMILIES, "family",
             f"unknown family {spec.family!r}; choose one of {sorted(FAMILIES)}")
    _require(spec.map in MAP_NAMES, "map", f"unknown map {spec.map!r}; choose one of {MAP_NAMES}")
    family = FAMILIES[spec.family]
    _require(spec.map in family.maps, "map",
             f"family {spec.family!r} runs on {family.maps} only, not on {spec.map}")
    _require(isinstance(spec.horizon, int) and spec.horizon > 0, "horizon",
             f"must be an integer > 0, got {spec.horizon!r}")
    _require(isinstance(spec.background, int) and 0 <= spec.background <= 120, "background",
             f"must be an integer in [0, 120], got {spec.background!r}")
    low, high = spec.background_speeds
    _require(0 < low <= high <= maps.SPEED_LIMIT, "background_speeds",
             f"must satisfy 0 < low <= high <= {maps.SPEED_LIMIT}, got {spec.background_speeds}")
    _require(len(spec.route) >= 1, "route", "needs at least the start lane")
    _require(spec.ego_position >= 0, "ego_position", f"must be >= 0, got {spec.ego_position}")
    _require(0 <= spec.ego_speed <= maps.SPEED_LIMIT, "ego_speed",
             f"must be in [0, {maps.SPEED_LIMIT}], got {spec.ego_speed}")
    _require(spec.clear_at > spec.ego_position, "clear_at",
             f"must lie ahead of the ego's start ({spec.ego_position}), got {spec.clear_at}")
    for k, vehicle in enumerate(spec.vehicles):
        _require(vehicle.speed >= 0 and vehicle.target_speed >= 0, f"vehicles[{k}]",
                 f"speeds must be >= 0, got {vehicle.speed}, {vehicle.target_speed}")


def validate_on_network(spec: ScenarioSpec, network: RoadNetwork) -> None:
    """The spec's lanes, routes and positions exist on `network`; ValueError naming the field."""
    try:
        route = maps.validate_route(network, spec.route)
    except ValueError as error:
        raise ValueError(f"ScenarioSpec.{error}") from None
    length = network.get_lane(route[0]).length
    _require(spec.ego_position <= length, "ego_position",
             f"{spec.ego_position} lies beyond the start lane's {length:.1f} m")
    _require(spec.clear_at <= maps.route_length(network, route), "clear_at",
             "lies beyond the end of the fixed route")
    for k, vehicle in enumerate(spec.vehicles):
        lanes = [vehicle.lane, *((a, b, vehicle.lane[2]) for a, b in vehicle.roads)]
        try:
            maps.validate_route(network, lanes)
        except ValueError as error:
            raise ValueError(f"ScenarioSpec.vehicles[{k}].{error}") from None
        lane_length = network.get_lane(vehicle.lane).length
        _require(0 <= vehicle.position <= lane_length, f"vehicles[{k}].position",
                 f"must be in [0, {lane_length:.1f}], got {vehicle.position}")


# -- the staged world ----------------------------------------------------------------------------


def staged_vehicle(road: Road, vehicle: StagedVehicle) -> ScriptedVehicle:
    """The ScriptedVehicle of a StagedVehicle on `road` (not yet appended)."""
    lane = road.network.get_lane(vehicle.lane)
    route = [(vehicle.lane[0], vehicle.lane[1], None), *((a, b, None) for a, b in vehicle.roads)]
    return ScriptedVehicle(
        road, lane.position(vehicle.position, 0.0), heading=float(lane.heading_at(
            vehicle.position)), speed=vehicle.speed, target_lane_index=tuple(vehicle.lane),
        target_speed=vehicle.target_speed, route=route, script=vehicle.script)


def _route_offsets(network: RoadNetwork, route: Sequence[LaneIndex]) -> list[float]:
    """Route distance of the start of each route lane [m]."""
    offsets, total = [], 0.0
    for index in route:
        offsets.append(total)
        total += float(network.get_lane(index).length)
    return offsets


def position_on_route(network: RoadNetwork, route: Sequence[LaneIndex], distance: float,
                      lateral: float = 0.0) -> np.ndarray:
    """World position `distance` metres along `route`, `lateral` metres off the lane centre."""
    for index, offset in zip(route, _route_offsets(network, route), strict=True):
        lane = network.get_lane(index)
        if distance - offset <= lane.length:
            return lane.position(distance - offset, lateral)
    lane = network.get_lane(route[-1])
    return lane.position(lane.length, lateral)


def conflict_position(spec: ScenarioSpec, network: RoadNetwork) -> np.ndarray:
    return position_on_route(network, spec.route, spec.conflict_at)


def route_distance(spec: ScenarioSpec, network: RoadNetwork, position: np.ndarray,
                   lane_index: LaneIndex) -> float | None:
    """How far along the fixed route the point lies [m]; None off the fixed route's roads."""
    for index, offset in zip(spec.route, _route_offsets(network, spec.route), strict=True):
        if tuple(lane_index[:2]) == tuple(index[:2]):
            return offset + float(network.get_lane(index).local_coordinates(position)[0])
    return None


def passed_clear_point(spec: ScenarioSpec, network: RoadNetwork, position: np.ndarray,
                       lane_index: LaneIndex) -> bool:
    distance = route_distance(spec, network, position, lane_index)
    return distance is not None and distance >= spec.clear_at


# -- the pass rule -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Verdict:
    """An instance's outcome under the pass rule (module doc)."""

    passed: bool
    cleared: bool
    time_to_failure: float
    """Seconds to the collision or off-road, the horizon's length if it never cleared, NaN if
    it passed."""


def judge(end_cause: str, cleared: bool, steps: int, dt: float) -> Verdict:
    """The verdict of an instance that ended after `steps` policy steps with `end_cause`
    (collisions.EndCause.cause; NONE when it ran to the horizon)."""
    failed_by_event = end_cause != NONE
    passed = cleared and not failed_by_event
    return Verdict(passed=passed, cleared=cleared,
                   time_to_failure=math.nan if passed else steps * dt)


# -- families ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Family:
    """A family of scenarios: where it runs and how an instance is drawn from its seed."""

    name: str
    maps: tuple[str, ...]
    description: str
    build: Callable[[str, int, int, np.random.Generator], ScenarioSpec]
    """(map, instance, seed, generator) -> the instance's spec; every draw from the generator."""


def instance_seed(family: str, map_name: str, instance: int) -> int:
    """The seed of an instance: a pure function of (family, map, instance)."""
    key = [zlib.crc32(family.encode()), MAP_NAMES.index(map_name), instance, 0x5C3E]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def build_instance(family: str, map_name: str, instance: int) -> ScenarioSpec:
    """Instance `instance` of `family` on `map_name`; ValueError for an unknown or
    inapplicable family."""
    if family not in FAMILIES:
        raise ValueError(f"family: unknown family {family!r}; choose one of {sorted(FAMILIES)}")
    if map_name not in FAMILIES[family].maps:
        raise ValueError(f"map: family {family!r} runs on {FAMILIES[family].maps} only, "
                         f"not on {map_name!r}")
    if instance < 0:
        raise ValueError(f"instance: must be >= 0, got {instance}")
    seed = instance_seed(family, map_name, instance)
    rng = np.random.default_rng([seed, 1])  # the spec's parameters; `seed` itself draws traffic
    return FAMILIES[family].build(map_name, instance, seed, rng)


@functools.cache
def _network(map_name: str) -> RoadNetwork:
    return maps.build_network(map_name)


def _length(map_name: str, index: LaneIndex) -> float:
    return float(_network(map_name).get_lane(index).length)


def _lanes(roads: Sequence[tuple[str, str]], lane_id: int) -> tuple[LaneIndex, ...]:
    return tuple((a, b, lane_id) for a, b in roads)


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def _stream(rng: np.random.Generator, map_name: str, lane: LaneIndex, before: float,
            arrival: float, count: int, gaps: tuple[float, float], speeds: tuple[float, float],
            roads: tuple[tuple[str, str], ...], upstream: tuple[tuple[str, str], ...] = ()
            ) -> list[StagedVehicle]:
    """A platoon on `lane` heading for the point `before` metres short of its end: the first
    vehicle reaches that point after `arrival` seconds, the others follow at drawn gaps. A
    vehicle that would start before the lane's start goes onto the `upstream` roads (the roads
    before the lane's, nearest first; same lane id), or is left out beyond them."""
    speed = _uniform(rng, *speeds)
    end = _length(map_name, lane)
    s = end - before - speed * arrival
    on, ahead, back = lane, roads, list(upstream)
    vehicles = []
    for _ in range(count):
        while s < 0.0 and back:
            ahead = (on[:2], *ahead)
            on = (*back.pop(0), lane[2])
            s += _length(map_name, on)
        if 0.0 <= s <= _length(map_name, on):
            vehicles.append(StagedVehicle(on, s, speed, speed, ahead))
        s -= _uniform(rng, *gaps)
    return vehicles


@dataclass(frozen=True)
class _Junction:
    """Where a junction family runs on a map: the ego's roads up to the junction node and
    beyond it, the crossing stream's lane roads up to its end and beyond."""

    approach: tuple[tuple[str, str], ...]
    """The ego's start road, then the roads to the conflict node (the last ends there)."""
    beyond: tuple[tuple[str, str], ...]
    stream: tuple[str, str]
    """The road the conflicting stream drives on (it ends at the conflict node, or crosses)."""
    stream_roads: tuple[tuple[str, str], ...]
    stream_upstream: tuple[tuple[str, str], ...] = ()
    """The roads before the stream's road, nearest first (for a platoon longer than it)."""


_MERGES: dict[str, _Junction] = {
    "town03": _Junction((("arm_e_1", "arm_e_2"), ("arm_e_2", "ring_e_merge")),
                        (("ring_e_merge", "ring_ne_in"),),
                        ("ring_se_out", "ring_e_merge"), (("ring_e_merge", "ring_ne_in"),)),
    "town05": _Junction((("ew_west", "ew_east"), ("ew_east", "ring_e_merge")),
                        (("ring_e_merge", "ring_ne_in"),),
                        ("ring_se_out", "ring_e_merge"), (("ring_e_merge", "ring_ne_in"),)),
}
_ROUNDABOUT = _Junction((("arm_s_1", "arm_s_2"), ("arm_s_2", "rb_s")),
                        (("rb_s", "rb_e"), ("rb_e", "arm_e_1")),
                        ("rb_w", "rb_s"), (("rb_s", "rb_e"),), (("rb_n", "rb_w"),))
_STRAIGHTS: dict[str, tuple[tuple[str, str], tuple[str, str]]] = {
    "town03": (("ring_se_out", "ring_e_merge"), ("ring_e_merge", "ring_ne_in")),
    "town05": (("ring_s_fork", "ring_se_in"), ("ring_se_in", "ring_se_out")),
}
"""A 195 m straight on each map and the road after it, for the car-following families."""


def _start_lane(map_name: str, route: tuple[LaneIndex, ...], position: float
                ) -> tuple[tuple[LaneIndex, ...], float]:
    """The route from the lane that contains route distance `position`, and the position on
    that lane."""
    while position > _length(map_name, route[0]):
        position -= _length(map_name, route[0])
        route = route[1:]
    return route, position


def _junction_spec(family: str, map_name: str, instance: int, seed: int,
                   rng: np.random.Generator, junction: _Junction, stream_count: int,
                   stream_gaps: tuple[float, float], horizon: int,
                   background_clearance: float) -> ScenarioSpec:
    """The ego `d` metres before a merge node, a platoon on the other branch's lane of the same
    id arriving at the node around the ego's own arrival time."""
    lane_id = int(rng.integers(maps.LANES_PER_ROAD))
    route = _lanes(junction.approach + junction.beyond, lane_id)
    to_node = sum(_length(map_name, index) for index in route[: len(junction.approach)])
    distance = _uniform(rng, 25.0, 35.0)
    route, start = _start_lane(map_name, route, to_node - distance)
    ego_speed = _uniform(rng, 3.5, 4.6)
    ego_arrival = distance / ego_speed
    stream = _stream(rng, map_name, (*junction.stream, lane_id), 0.0,
                     _uniform(rng, 0.3, 1.0) * ego_arrival, stream_count, stream_gaps,
                     (4.5, 6.5), junction.stream_roads)
    return ScenarioSpec(
        family=family, map=map_name, instance=instance, seed=seed, route=route,
        ego_position=start, ego_speed=ego_speed, vehicles=tuple(stream),
        background=int(rng.integers(8, 16)), background_speeds=CLOSING_SPEEDS,
        horizon=horizon, conflict_at=start + distance, clear_at=start + distance + 10.0,
        background_clearance=background_clearance)


def _merge(map_name: str, instance: int, seed: int, rng: np.random.Generator) -> ScenarioSpec:
    return _junction_spec("merge", map_name, instance, seed, rng, _MERGES[map_name],
                          stream_count=int(rng.integers(2, 4)), stream_gaps=(10.0, 16.0),
                          horizon=200, background_clearance=MERGE_CLEARANCE)


def _roundabout(map_name: str, instance: int, seed: int, rng: np.random.Generator
                ) -> ScenarioSpec:
    return _junction_spec("roundabout", map_name, instance, seed, rng, _ROUNDABOUT,
                          stream_count=int(rng.integers(3, 6)), stream_gaps=(8.0, 14.0),
                          horizon=200, background_clearance=50.0)


def _crossing(map_name: str, instance: int, seed: int, rng: np.random.Generator
              ) -> ScenarioSpec:
    """town05's unsignalled crossing: the ego northbound on the north-south street, streams
    eastbound in both lanes of the east-west street reaching the crossing as the ego does."""
    lane_id = int(rng.integers(maps.LANES_PER_ROAD))
    route = _lanes((("ns_south", "ns_north"), ("ns_north", "ring_n_merge")), lane_id)
    crossing = _length(map_name, route[0]) / 2  # the streets cross at their midpoints
    distance = _uniform(rng, 25.0, 40.0)
    ego_speed = _uniform(rng, 3.5, 4.6)
    ego_arrival = distance / ego_speed
    vehicles: list[StagedVehicle] = []
    ew = ("ew_west", "ew_east")
    for stream_lane in range(maps.LANES_PER_ROAD):
        lane = (*ew, stream_lane)
        vehicles += _stream(rng, map_name, lane, _length(map_name, lane) / 2,
                            _uniform(rng, 0.3, 1.0) * ego_arrival, int(rng.integers(1, 3)),
                            (12.0, 25.0), (4.5, 6.5), (("ew_east", "ring_e_merge"),))
    return ScenarioSpec(
        family="crossing", map=map_name, instance=instance, seed=seed, route=route,
        ego_position=crossing - distance, ego_speed=ego_speed, vehicles=tuple(vehicles),
        background=int(rng.integers(8, 16)), background_speeds=CLOSING_SPEEDS, horizon=200,
        conflict_at=crossing, clear_at=crossing + 2 * maps.LANE_WIDTH + 5.0,
        background_clearance=50.0)


def _following(map_name: str, rng: np.random.Generator
               ) -> tuple[tuple[LaneIndex, ...], int, float]:
    """The ego's route on the map's long straight, its lane id and start position."""
    lane_id = int(rng.integers(maps.LANES_PER_ROAD))
    return _lanes(_STRAIGHTS[map_name], lane_id), lane_id, _uniform(rng, 18.0, 30.0)


def _braking_leader(map_name: str, instance: int, seed: int, rng: np.random.Generator
                    ) -> ScenarioSpec:
    """Stop and go: a leader a short gap ahead brakes hard to a stop, stands, drives on, and
    does it STOP_AND_GO_CYCLES times; the ego starts faster than the leader."""
    route, _, start = _following(map_name, rng)
    speed = _uniform(rng, 4.0, 5.5)
    ego_speed = speed + _uniform(rng, 0.5, 1.5)
    gap = _uniform(rng, 8.0, 12.0)
    decel = _uniform(rng, 4.5, 6.0)
    brakes, start_at = [], _uniform(rng, 1.0, 2.5)
    for _ in range(STOP_AND_GO_CYCLES):
        end = start_at + speed / decel + _uniform(rng, 0.5, 1.5)
        brakes.append((start_at, end))
        start_at = end + _uniform(rng, 2.5, 4.0)
    script = Script(brakes=tuple(brakes), brake_decel=decel)
    leader = StagedVehicle(route[0], start + gap, speed, speed, (route[1][:2],), script)
    return ScenarioSpec(
        family="braking_leader", map=map_name, instance=instance, seed=seed, route=route,
        ego_position=start, ego_speed=ego_speed, vehicles=(leader,),
        background=int(rng.integers(10, 21)),
        background_speeds=TownVehicle.TARGET_SPEED_RANGE, horizon=200,
        conflict_at=start + gap, clear_at=start + 35.0, background_clearance=20.0)


def _cut_in(map_name: str, instance: int, seed: int, rng: np.random.Generator) -> ScenarioSpec:
    """A faster car in the next lane overtakes the ego, cuts in a few metres ahead and slows."""
    route, lane_id, start = _following(map_name, rng)
    ego_speed = _uniform(rng, 4.0, 4.6)
    speed = _uniform(rng, 6.5, 8.0)
    script = Script(cut_in_lane=lane_id, cut_in_gap=_uniform(rng, 6.0, 9.0),
                    cut_in_speed=_uniform(rng, 1.5, 3.0))
    other_lane = (route[0][0], route[0][1], 1 - lane_id)
    cutter = StagedVehicle(other_lane, start - _uniform(rng, 5.0, 15.0), speed, speed,
                           (route[1][:2],), script)
    return ScenarioSpec(
        family="cut_in", map=map_name, instance=instance, seed=seed, route=route,
        ego_position=start, ego_speed=ego_speed, vehicles=(cutter,),
        background=int(rng.integers(10, 21)),
        background_speeds=TownVehicle.TARGET_SPEED_RANGE, horizon=180,
        conflict_at=start + 10.0, clear_at=start + 22.0, background_clearance=20.0)


def _stopped_vehicle(map_name: str, instance: int, seed: int, rng: np.random.Generator
                     ) -> ScenarioSpec:
    """A car stands in the ego's lane ahead and drives off after a drawn time; the ego stops
    behind it (or passes it in the other lane) and must get past its spot within the horizon."""
    route, _, start = _following(map_name, rng)
    distance = _uniform(rng, 20.0, 32.0)
    target = _uniform(rng, 4.5, 6.0)
    script = Script(brakes=((0.0, _uniform(rng, 6.0, 9.0)),))
    stopped = StagedVehicle(route[0], start + distance, 0.0, target, (route[1][:2],), script)
    return ScenarioSpec(
        family="stopped_vehicle", map=map_name, instance=instance, seed=seed, route=route,
        ego_position=start, ego_speed=_uniform(rng, 5.0, 6.5), vehicles=(stopped,),
        background=int(rng.integers(10, 21)),
        background_speeds=TownVehicle.TARGET_SPEED_RANGE, horizon=180,
        conflict_at=start + distance, clear_at=start + distance + 5.0,
        background_clearance=20.0)


def _queue_at_line(map_name: str, instance: int, seed: int, rng: np.random.Generator
                   ) -> ScenarioSpec:
    """The ego standing in a queue, QUEUE_GAP behind a stopped car that drives off after
    QUEUE_WAIT: the car-following conflict at the line. It passes by waiting, then following
    the car past its spot; a lapse of throttle while waiting runs into it (`ran_into_leader`).
    The moving car-following families (braking_leader, cut_in, stopped_vehicle) leave the
    expert's margins to absorb a lapse and do not discriminate (docs/notes/suite.md)."""
    route, _, start = _following(map_name, rng)
    ahead = start + Vehicle.LENGTH + _uniform(rng, *QUEUE_GAP)
    script = Script(brakes=((0.0, _uniform(rng, *QUEUE_WAIT)),))
    stopped = StagedVehicle(route[0], ahead, 0.0, _uniform(rng, 4.5, 6.0), (route[1][:2],),
                            script)
    return ScenarioSpec(
        family="queue_at_line", map=map_name, instance=instance, seed=seed, route=route,
        ego_position=start, ego_speed=0.0, vehicles=(stopped,),
        background=int(rng.integers(8, 16)),
        background_speeds=TownVehicle.TARGET_SPEED_RANGE, horizon=LINE_HORIZON,
        conflict_at=ahead, clear_at=ahead + 5.0, background_clearance=30.0)


def _line_start(map_name: str, route: tuple[LaneIndex, ...], conflict_at: float,
                stream_lanes: Sequence[LaneIndex], clearance: float) -> float:
    """The route distance of the ego's centre at the line: driving up the route towards
    `conflict_at` in 5 cm steps (from LINE_SEARCH metres before it), the last position where its
    front corners and front centre all lie at least `clearance` metres outside the path of the
    car bodies on `stream_lanes` (half a car width off their centre)."""
    network = _network(map_name)
    lanes = [network.get_lane(index) for index in stream_lanes]
    reach = Vehicle.WIDTH / 2 + clearance

    def clear(centre: float) -> bool:
        points = [position_on_route(network, route, centre + Vehicle.LENGTH / 2, lateral)
                  for lateral in (-Vehicle.WIDTH / 2, 0.0, Vehicle.WIDTH / 2)]
        return all(not (0.0 <= s <= lane.length and abs(r) < reach)
                   for lane in lanes for s, r in (lane.local_coordinates(p) for p in points))

    centre = max(0.0, conflict_at - LINE_SEARCH)
    if not clear(centre):
        raise ValueError(f"route: the stream's path reaches back beyond {centre:.1f} m")
    while clear(centre + 0.05):
        centre += 0.05
    return centre


@dataclass(frozen=True)
class _LineStream:
    """A platoon lane of an at-the-line family: its lane, the lane distance of the conflict on
    it, the roads it drives beyond it and those before it (nearest first)."""

    lane: LaneIndex
    conflict: float
    roads: tuple[tuple[str, str], ...]
    upstream: tuple[tuple[str, str], ...] = ()


def _at_line_spec(family: str, map_name: str, instance: int, seed: int,
                  rng: np.random.Generator, route: tuple[LaneIndex, ...], conflict_at: float,
                  clear_at: float, streams: Sequence[_LineStream], count: tuple[int, int],
                  background_clearance: float,
                  clearance: tuple[float, float] = LINE_CLEARANCE) -> ScenarioSpec:
    """The ego standing still at the line before `conflict_at`, its front `clearance`
    (uniform) outside the path of the car bodies on the streams' lanes and the lanes they drive
    on beyond; on each stream lane a platoon of `count` cars (uniform integer in [low, high))
    whose first car reaches the conflict LINE_ARRIVAL seconds after the start."""
    stream_lanes = [index for stream in streams for index in (
        stream.lane, *((a, b, stream.lane[2]) for a, b in stream.roads))]
    start = _line_start(map_name, route, conflict_at, stream_lanes,
                        _uniform(rng, *clearance))
    route, position = _start_lane(map_name, route, start)
    vehicles: list[StagedVehicle] = []
    for stream in streams:
        vehicles += _stream(rng, map_name, stream.lane,
                            _length(map_name, stream.lane) - stream.conflict,
                            _uniform(rng, *LINE_ARRIVAL), int(rng.integers(*count)),
                            LINE_STREAM_GAPS, (4.5, 6.5), stream.roads, stream.upstream)
    shift = start - position  # the route now starts at the lane the ego stands on
    return ScenarioSpec(
        family=family, map=map_name, instance=instance, seed=seed, route=route,
        ego_position=position, ego_speed=0.0, vehicles=tuple(vehicles),
        background=int(rng.integers(8, 16)), background_speeds=CLOSING_SPEEDS,
        horizon=LINE_HORIZON, conflict_at=conflict_at - shift, clear_at=clear_at - shift,
        background_clearance=background_clearance)


def _crossing_at_line(map_name: str, instance: int, seed: int, rng: np.random.Generator
                      ) -> ScenarioSpec:
    """town05's crossing from a standstill at the line, a platoon in each eastbound lane."""
    lane_id = int(rng.integers(maps.LANES_PER_ROAD))
    route = _lanes((("ns_south", "ns_north"), ("ns_north", "ring_n_merge")), lane_id)
    crossing = _length(map_name, route[0]) / 2
    ew = ("ew_west", "ew_east")
    streams = [_LineStream((*ew, k), _length(map_name, (*ew, k)) / 2,
                           (("ew_east", "ring_e_merge"),)) for k in range(maps.LANES_PER_ROAD)]
    return _at_line_spec("crossing_at_line", map_name, instance, seed, rng, route, crossing,
                         crossing + 2 * maps.LANE_WIDTH + 5.0, streams, LINE_STREAM_COUNT,
                         MERGE_CLEARANCE)


def _junction_at_line(family: str, map_name: str, instance: int, seed: int,
                      rng: np.random.Generator, junction: _Junction, background_clearance: float,
                      clearance: tuple[float, float] = LINE_CLEARANCE) -> ScenarioSpec:
    """A merge node from a standstill at the line, a platoon on the other branch's lane of the
    ego's lane id."""
    lane_id = int(rng.integers(maps.LANES_PER_ROAD))
    route = _lanes(junction.approach + junction.beyond, lane_id)
    node = sum(_length(map_name, index) for index in route[: len(junction.approach)])
    stream = (*junction.stream, lane_id)
    return _at_line_spec(family, map_name, instance, seed, rng, route, node, node + 10.0,
                         [_LineStream(stream, _length(map_name, stream), junction.stream_roads,
                                      junction.stream_upstream)],
                         LINE_JUNCTION_COUNT, background_clearance, clearance)


def _merge_at_line(map_name: str, instance: int, seed: int, rng: np.random.Generator
                   ) -> ScenarioSpec:
    return _junction_at_line("merge_at_line", map_name, instance, seed, rng, _MERGES[map_name],
                             MERGE_CLEARANCE, LINE_MERGE_CLEARANCE)


def _roundabout_at_line(map_name: str, instance: int, seed: int, rng: np.random.Generator
                        ) -> ScenarioSpec:
    return _junction_at_line("roundabout_at_line", map_name, instance, seed, rng, _ROUNDABOUT,
                             50.0)


FAMILIES: dict[str, Family] = {
    family.name: family for family in (
        Family("merge", MAP_NAMES, "merge from an arm into a ring platoon", _merge),
        Family("roundabout", ("town03",), "roundabout entry ahead of circulating cars",
               _roundabout),
        Family("crossing", ("town05",), "unsignalled crossing with crossing traffic", _crossing),
        Family("braking_leader", MAP_NAMES, "a close leader brakes hard to a stop, 3 times",
               _braking_leader),
        Family("cut_in", MAP_NAMES, "a faster car cuts in ahead and slows", _cut_in),
        Family("stopped_vehicle", MAP_NAMES, "a car stands in lane, then drives off",
               _stopped_vehicle),
        Family("merge_at_line", MAP_NAMES, "merge into a ring platoon from a standstill at the "
               "line", _merge_at_line),
        Family("roundabout_at_line", ("town03",), "roundabout entry from a standstill at the "
               "line", _roundabout_at_line),
        Family("crossing_at_line", ("town05",), "unsignalled crossing from a standstill at the "
               "line, a platoon in each lane", _crossing_at_line),
        Family("queue_at_line", MAP_NAMES, "a standstill close behind a stopped car that "
               "drives off", _queue_at_line),
    )
}
"""Every scenario family by name, with the maps it runs on (town03 has the roundabout, town05
the crossing)."""


# -- suites --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Suite:
    """A named set of (family, map) cells with a default instance count per cell."""

    name: str
    cells: tuple[tuple[str, str], ...]
    instances: int


def _every_cell(families: Sequence[str]) -> tuple[tuple[str, str], ...]:
    return tuple((family, map_name) for family in families for map_name in FAMILIES[family].maps)


SUITES: dict[str, Suite] = {
    "safety-v1": Suite("safety-v1", _every_cell(
        ["merge", "roundabout", "crossing", "braking_leader", "cut_in", "stopped_vehicle"]), 20),
    "safety-v2": Suite("safety-v2", _every_cell(
        ["merge_at_line", "roundabout_at_line", "crossing_at_line"]), 20),
    "safety-v3": Suite("safety-v3", _every_cell(
        ["merge_at_line", "roundabout_at_line", "crossing_at_line", "queue_at_line"]), 20),
}
"""Named suites, 20 instances per cell, every family on every map it runs on. safety-v1: the
first six families (no cell meets both calibration bars); safety-v2: the junction families at
the line, every cell of which meets both (docs/notes/suite.md); safety-v3: safety-v2's cells,
instance for instance, and the queue at the line (a car-following conflict), every cell
calibrated. Study v2 was pre-registered on safety-v2, which stays the default until it ends."""
DEFAULT_SUITE = "safety-v2"


def suite_cells(name: str) -> Suite:
    if name not in SUITES:
        raise ValueError(f"suite: unknown suite {name!r}; choose one of {sorted(SUITES)}")
    return SUITES[name]


def suite_specs(name: str, instances: int | None = None, first: int = 0
                ) -> list[ScenarioSpec]:
    """Every instance of a suite, cell by cell: `instances` per cell (default the suite's),
    numbered from `first` (a set disjoint from another's, e.g. to choose a comparator on)."""
    suite = suite_cells(name)
    count = suite.instances if instances is None else instances
    if count < 1:
        raise ValueError(f"instances: must be >= 1, got {count}")
    if first < 0:
        raise ValueError(f"first instance: must be >= 0, got {first}")
    return [build_instance(family, map_name, first + i) for family, map_name in suite.cells
            for i in range(count)]
