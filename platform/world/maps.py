"""Two closed town maps standing in for CARLA Town03 (training) and Town05 (unseen), and routes.

Every map is a closed network of one-way, two-lane roads built only from highway-env
``StraightLane`` and ``CircularLane`` pieces (a vectorised closest-lane search relies on that).
Roads join tangentially: each lane ends exactly where the same lane id of every successor road
starts, with the same heading, so highway-env's ``next_lane`` (which keeps the lane id when lane
counts match) is always legal and any vehicle can drive forever.

Roads are laid out by a small turtle: a road starts at a node's pose (position of the road's
centre line and heading), is one straight or one arc, and ends at the next node's pose. A node
reached twice must be reached at the same pose, which makes every loop close exactly.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

LANE_WIDTH: float = 4.0
"""Width of every lane [m]."""
LANES_PER_ROAD: int = 2
"""Every road is one-way with this many lanes; lane 0 is at the road's negative lateral side."""
SPEED_LIMIT: float = 10.0
"""Urban speed limit [m/s] set on every lane; above all background target speeds (4-6.5 m/s)."""
JOIN_TOLERANCE: float = 1e-6
"""Largest position / heading mismatch [m, rad] accepted where two roads meet."""
JUNCTION_CLEARANCE: float = 15.0
"""Start poses keep at least this distance [m] from forks, merges and crossings."""
CROSSING_ANGLE: float = math.radians(30.0)
"""Lanes meeting at more than this angle without sharing a node count as an at-grade crossing."""

Rng = np.random.Generator | np.random.RandomState


@dataclass(frozen=True)
class MapInfo:
    """What a map is for, in words and in size."""

    name: str
    role: str
    """'train' (seen during training) or 'unseen' (held out for generalisation)."""
    description: str
    total_lane_length: float
    """Sum of all lane lengths [m]: capacity for background traffic."""
    roads: int
    lanes: int


# -- layout primitives ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Pose:
    """Position of a road's centre line and its heading [m, m, rad]."""

    x: float
    y: float
    heading: float

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y], dtype=float)

    @property
    def left(self) -> np.ndarray:
        """Unit vector of positive lateral offset (highway-env's lane lateral axis)."""
        return np.array([-math.sin(self.heading), math.cos(self.heading)])

    def matches(self, other: Pose) -> bool:
        gap = math.hypot(self.x - other.x, self.y - other.y)
        turn = abs(_wrap(self.heading - other.heading))
        return gap <= JOIN_TOLERANCE and turn <= JOIN_TOLERANCE


@dataclass(frozen=True)
class Straight:
    """A straight road piece of a given length [m]."""

    length: float


@dataclass(frozen=True)
class Arc:
    """A circular road piece: centre-line radius [m] and signed turn [rad], positive = left."""

    radius: float
    angle: float


Segment = Straight | Arc


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _lane_offsets() -> list[float]:
    """Lateral offsets of the lanes from the road centre line, lane 0 first."""
    return [(k - (LANES_PER_ROAD - 1) / 2) * LANE_WIDTH for k in range(LANES_PER_ROAD)]


def _line_types(lane_id: int) -> tuple[int, int]:
    """Solid road edges (CONTINUOUS is drawn along arcs), a dashed line between lanes."""
    low = LineType.CONTINUOUS if lane_id == 0 else LineType.NONE
    high = LineType.CONTINUOUS if lane_id == LANES_PER_ROAD - 1 else LineType.STRIPED
    return low, high


def segment_lanes(pose: Pose, segment: Segment) -> tuple[list[AbstractLane], Pose]:
    """The lanes of one road piece starting at `pose`, and the pose where its centre line ends."""
    lanes: list[AbstractLane] = []
    p, left = pose.position, pose.left
    if isinstance(segment, Straight):
        forward = np.array([math.cos(pose.heading), math.sin(pose.heading)])
        for k, offset in enumerate(_lane_offsets()):
            start = p + offset * left
            lanes.append(
                StraightLane(
                    start,
                    start + segment.length * forward,
                    width=LANE_WIDTH,
                    line_types=_line_types(k),
                    speed_limit=SPEED_LIMIT,
                )
            )
        end = p + segment.length * forward
        return lanes, Pose(float(end[0]), float(end[1]), pose.heading)
    turn_left = segment.angle > 0
    side = 1.0 if turn_left else -1.0
    center = p + side * segment.radius * left
    start_phase = pose.heading - side * math.pi / 2
    for k, offset in enumerate(_lane_offsets()):
        radius = segment.radius - side * offset
        if radius <= LANE_WIDTH / 2:
            raise ValueError(f"arc radius {segment.radius} too tight for {LANES_PER_ROAD} lanes")
        lanes.append(
            CircularLane(
                center,
                radius,
                start_phase,
                start_phase + segment.angle,
                clockwise=turn_left,
                width=LANE_WIDTH,
                line_types=list(_line_types(k)),
                speed_limit=SPEED_LIMIT,
            )
        )
    heading = pose.heading + segment.angle
    end_left = np.array([-math.sin(heading), math.cos(heading)])
    end = center - side * segment.radius * end_left
    return lanes, Pose(float(end[0]), float(end[1]), _wrap(heading))


class _Layout:
    """Adds roads node to node; checks that a node reached twice is reached at the same pose."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        self.poses: dict[str, Pose] = {}

    def anchor(self, node: str, pose: Pose) -> None:
        self._settle(node, pose)

    def road(self, start: str, end: str, segment: Segment) -> None:
        lanes, end_pose = segment_lanes(self.poses[start], segment)
        self._settle(end, end_pose)
        for lane in lanes:
            self.network.add_lane(start, end, lane)

    def chain(self, nodes: Sequence[str], segments: Sequence[Segment]) -> None:
        """Roads nodes[0] -> nodes[1] -> ... , one segment each."""
        if len(nodes) != len(segments) + 1:
            raise ValueError("a chain needs one more node than segments")
        for start, end, segment in zip(nodes[:-1], nodes[1:], segments, strict=True):
            self.road(start, end, segment)

    def _settle(self, node: str, pose: Pose) -> None:
        known = self.poses.get(node)
        if known is None:
            self.poses[node] = pose
        elif not known.matches(pose):
            raise ValueError(f"layout does not close at node {node!r}: {known} vs {pose}")


QUARTER = math.pi / 2


def _town03(layout: _Layout) -> None:
    """Outer ring road (360 m square, counter-clockwise) with four arms to a central roundabout.

    Arms alternate: south and north arms fork off the ring and merge into the roundabout, east and
    west arms fork off the roundabout and merge back into the ring. Each arm is an S-bend
    (90-degree arc, straight, 90-degree arc of radius 20 m). Junctions: 4 forks, 4 merges.
    """
    half, corner, rb, bend = 180.0, 25.0, 25.0, 20.0
    edge = half - corner  # half-length of the ring's straight edges
    arm_offset = 2 * bend  # along-ring distance an arm covers
    shift = half - rb - 2 * bend  # straight part of an arm
    layout.anchor("ring_w_merge", Pose(-half, -arm_offset, -QUARTER))
    ring: list[tuple[str, str, Segment]] = [
        ("ring_w_merge", "ring_sw_in", Straight(edge - arm_offset)),
        ("ring_sw_in", "ring_sw_out", Arc(corner, QUARTER)),
        ("ring_sw_out", "ring_s_fork", Straight(edge - arm_offset)),
        ("ring_s_fork", "ring_se_in", Straight(edge + arm_offset)),
        ("ring_se_in", "ring_se_out", Arc(corner, QUARTER)),
        ("ring_se_out", "ring_e_merge", Straight(edge + arm_offset)),
        ("ring_e_merge", "ring_ne_in", Straight(edge - arm_offset)),
        ("ring_ne_in", "ring_ne_out", Arc(corner, QUARTER)),
        ("ring_ne_out", "ring_n_fork", Straight(edge - arm_offset)),
        ("ring_n_fork", "ring_nw_in", Straight(edge + arm_offset)),
        ("ring_nw_in", "ring_nw_out", Arc(corner, QUARTER)),
        ("ring_nw_out", "ring_w_merge", Straight(edge + arm_offset)),
    ]
    for start, end, segment in ring:
        layout.road(start, end, segment)
    layout.anchor("rb_s", Pose(0.0, -rb, 0.0))
    for start, end in (("rb_s", "rb_e"), ("rb_e", "rb_n"), ("rb_n", "rb_w"), ("rb_w", "rb_s")):
        layout.road(start, end, Arc(rb, QUARTER))
    s_bend_in: list[Segment] = [Arc(bend, QUARTER), Straight(shift), Arc(bend, -QUARTER)]
    s_bend_out: list[Segment] = [Arc(bend, -QUARTER), Straight(shift), Arc(bend, QUARTER)]
    layout.chain(["ring_s_fork", "arm_s_1", "arm_s_2", "rb_s"], s_bend_in)
    layout.chain(["ring_n_fork", "arm_n_1", "arm_n_2", "rb_n"], s_bend_in)
    layout.chain(["rb_e", "arm_e_1", "arm_e_2", "ring_e_merge"], s_bend_out)
    layout.chain(["rb_w", "arm_w_1", "arm_w_2", "ring_w_merge"], s_bend_out)


def _town05(layout: _Layout) -> None:
    """Rounded rectangular ring (400 m x 300 m, counter-clockwise) with two cross streets.

    A north-south street forks off the south edge and merges into the north edge; an east-west
    street forks off the west edge and merges into the east edge. The streets cross at grade in
    the centre with no signal and no shared node. Junctions: 2 forks, 2 merges, 1 crossing.
    """
    half_x, half_y, corner, bend = 200.0, 150.0, 25.0, 20.0
    edge_x, edge_y = half_x - corner, half_y - corner
    layout.anchor("ring_s_fork", Pose(-bend, -half_y, 0.0))
    ring: list[tuple[str, str, Segment]] = [
        ("ring_s_fork", "ring_se_in", Straight(edge_x + bend)),
        ("ring_se_in", "ring_se_out", Arc(corner, QUARTER)),
        ("ring_se_out", "ring_e_merge", Straight(edge_y + bend)),
        ("ring_e_merge", "ring_ne_in", Straight(edge_y - bend)),
        ("ring_ne_in", "ring_ne_out", Arc(corner, QUARTER)),
        ("ring_ne_out", "ring_n_merge", Straight(edge_x + bend)),
        ("ring_n_merge", "ring_nw_in", Straight(edge_x - bend)),
        ("ring_nw_in", "ring_nw_out", Arc(corner, QUARTER)),
        ("ring_nw_out", "ring_w_fork", Straight(edge_y - bend)),
        ("ring_w_fork", "ring_sw_in", Straight(edge_y + bend)),
        ("ring_sw_in", "ring_sw_out", Arc(corner, QUARTER)),
        ("ring_sw_out", "ring_s_fork", Straight(edge_x - bend)),
    ]
    for start, end, segment in ring:
        layout.road(start, end, segment)
    layout.chain(
        ["ring_s_fork", "ns_south", "ns_north", "ring_n_merge"],
        [Arc(bend, QUARTER), Straight(2 * (half_y - bend)), Arc(bend, QUARTER)],
    )
    layout.chain(
        ["ring_w_fork", "ew_west", "ew_east", "ring_e_merge"],
        [Arc(bend, QUARTER), Straight(2 * (half_x - bend)), Arc(bend, QUARTER)],
    )


@dataclass(frozen=True)
class _MapSpec:
    role: str
    layout: Callable[[_Layout], None]


_MAPS: dict[str, _MapSpec] = {
    "town03": _MapSpec("train", _town03),
    "town05": _MapSpec("unseen", _town05),
}


def _spec(name: str) -> _MapSpec:
    if name not in _MAPS:
        raise ValueError(f"map: unknown map {name!r}; choose one of {tuple(_MAPS)}")
    return _MAPS[name]


def build_network(name: str, network_cls: type[RoadNetwork] = RoadNetwork) -> RoadNetwork:
    """Build the named closed map as an instance of `network_cls` (a RoadNetwork subclass)."""
    spec = _spec(name)
    layout = _Layout(network_cls())
    spec.layout(layout)
    return layout.network


def map_info(name: str) -> MapInfo:
    """Role, description and size of a map."""
    spec = _spec(name)
    network = build_network(name)
    lanes = network.lanes_list()
    roads = sum(len(tos) for tos in network.graph.values())
    doc = (spec.layout.__doc__ or "").strip()
    return MapInfo(
        name=name,
        role=spec.role,
        description=" ".join(doc.split()),
        total_lane_length=float(sum(lane.length for lane in lanes)),
        roads=roads,
        lanes=len(lanes),
    )


# -- topology ------------------------------------------------------------------------------------


def lane_index_list(network: RoadNetwork) -> list[LaneIndex]:
    """All lane indices in the network's (deterministic) insertion order."""
    return [
        (start, end, k)
        for start, tos in network.graph.items()
        for end, lanes in tos.items()
        for k in range(len(lanes))
    ]


def junction_nodes(network: RoadNetwork) -> set[str]:
    """Nodes where roads fork (several successors) or merge (several predecessors)."""
    incoming: dict[str, int] = {}
    for tos in network.graph.values():
        for end in tos:
            incoming[end] = incoming.get(end, 0) + 1
    forks = {node for node, tos in network.graph.items() if len(tos) > 1}
    merges = {node for node, count in incoming.items() if count > 1}
    return forks | merges


def successors(network: RoadNetwork, lane_index: LaneIndex) -> list[LaneIndex]:
    """Lanes that geometrically continue `lane_index`: start where it ends, at its heading."""
    _, end, _ = lane_index
    lane = network.get_lane(lane_index)
    tip = lane.position(lane.length, 0.0)
    heading = lane.heading_at(lane.length)
    found = []
    for nxt, lanes in network.graph.get(end, {}).items():
        for k, candidate in enumerate(lanes):
            gap = np.linalg.norm(candidate.position(0.0, 0.0) - tip)
            turn = abs(_wrap(candidate.heading_at(0.0) - heading))
            if gap <= JOIN_TOLERANCE and turn <= JOIN_TOLERANCE:
                found.append((end, nxt, k))
    return found


def _rand_index(rng: Rng, n: int) -> int:
    """A uniform index below n from either numpy RNG flavour."""
    if isinstance(rng, np.random.Generator):
        return int(rng.integers(n))
    return int(rng.randint(n))


def route_length(network: RoadNetwork, route: Sequence[LaneIndex]) -> float:
    """Total length [m] of the lanes of a route."""
    return float(sum(network.get_lane(index).length for index in route))


def validate_route(network: RoadNetwork, route: Sequence[LaneIndex]) -> list[LaneIndex]:
    """`route` as lane indices, checked: every lane exists and every road continues the one
    before it (its start node is the previous road's end node); ValueError naming the step."""
    checked: list[LaneIndex] = []
    for step, index in enumerate(route):
        start, end, lane_id = index
        lanes = network.graph.get(start, {}).get(end)
        if lanes is None or not 0 <= int(lane_id) < len(lanes):
            raise ValueError(f"route[{step}]: no lane {tuple(index)} on this map")
        if checked and checked[-1][1] != start:
            raise ValueError(f"route[{step}]: road {start}->{end} does not continue "
                             f"{checked[-1][0]}->{checked[-1][1]}")
        checked.append((start, end, int(lane_id)))
    return checked


def plan_route(
    network: RoadNetwork,
    start: LaneIndex,
    np_random: Rng,
    min_length: float,
    fixed: Sequence[LaneIndex] = (),
) -> list[LaneIndex]:
    """A random route from `start` of at least `min_length` metres, choosing uniformly at forks.

    The route follows `fixed` (lanes that continue `start`, see validate_route) first, then
    chooses at random. The lane id is kept across a join whenever that lane continues (it always
    does on these maps); otherwise the first continuing lane is taken, so every step of the
    route is drivable.
    """
    route = validate_route(network, [start, *fixed])
    length = route_length(network, route)
    while length < min_length:
        options = successors(network, route[-1])
        if not options:
            raise ValueError(f"dead end after lane {route[-1]}: the map is not closed")
        roads = list(dict.fromkeys(index[:2] for index in options))
        road = roads[_rand_index(np_random, len(roads))]
        on_road = [index for index in options if index[:2] == road]
        same = [index for index in on_road if index[2] == route[-1][2]]
        step = same[0] if same else on_road[0]
        route.append(step)
        length += network.get_lane(step).length
    return route


# -- start poses ---------------------------------------------------------------------------------


def _samples(network: RoadNetwork, step: float) -> tuple[list[tuple[LaneIndex, float]], np.ndarray]:
    """Points every `step` metres along every lane centre line: (lane, s) list and positions."""
    where: list[tuple[LaneIndex, float]] = []
    points: list[np.ndarray] = []
    for index in lane_index_list(network):
        lane = network.get_lane(index)
        for s in np.arange(0.0, lane.length, step):
            where.append((index, float(s)))
            points.append(lane.position(float(s), 0.0))
    return where, np.array(points)


def crossing_points(network: RoadNetwork, step: float = 1.0) -> np.ndarray:
    """Points where lanes of roads that share no node cross at a sharp angle (at-grade crossings).

    Found by sampling: pairs of centre-line samples closer than half a lane width whose headings
    differ by more than CROSSING_ANGLE. Returns an (n, 2) array, one point per crossing cluster.
    """
    where, points = _samples(network, step)
    headings = np.array([network.get_lane(index).heading_at(s) for index, s in where])
    roads = [index[:2] for index, _ in where]
    hits: list[np.ndarray] = []
    for i in range(len(points)):
        close = np.linalg.norm(points[i + 1 :] - points[i], axis=1) < LANE_WIDTH / 2
        for j in np.flatnonzero(close) + i + 1:
            a, b = roads[i], roads[j]
            if a == b or set(a) & set(b):
                continue
            if abs(_wrap(headings[i] - headings[j])) > CROSSING_ANGLE:
                hits.append((points[i] + points[j]) / 2)
    clusters: list[list[np.ndarray]] = []
    for point in hits:
        for cluster in clusters:
            if np.linalg.norm(cluster[0] - point) < 2 * JUNCTION_CLEARANCE:
                cluster.append(point)
                break
        else:
            clusters.append([point])
    return np.array([np.mean(c, axis=0) for c in clusters]).reshape(-1, 2)


def conflict_points(network: RoadNetwork) -> np.ndarray:
    """Positions of forks, merges and at-grade crossings, (n, 2) [m]."""
    cached = _CONFLICTS.get(network)
    if cached is not None:
        return cached
    nodes = junction_nodes(network)
    node_points = []
    for index in lane_index_list(network):
        start, end, _ = index
        lane = network.get_lane(index)
        if start in nodes:
            node_points.append(lane.position(0.0, 0.0))
        if end in nodes:
            node_points.append(lane.position(lane.length, 0.0))
    points = np.concatenate([np.array(node_points).reshape(-1, 2), crossing_points(network)])
    points = np.unique(np.round(points, 6), axis=0)
    _CONFLICTS[network] = points
    return points


_CONFLICTS: weakref.WeakKeyDictionary[RoadNetwork, np.ndarray] = weakref.WeakKeyDictionary()


def start_pose(network: RoadNetwork, np_random: Rng) -> tuple[LaneIndex, float]:
    """A random (lane, longitudinal) start, uniform over lane length, away from junctions.

    Positions within JUNCTION_CLEARANCE of a fork, merge or crossing are excluded so that an
    episode never begins inside a conflict zone.
    """
    where, points = _samples(network, 1.0)
    conflicts = conflict_points(network)
    if len(conflicts):
        nearest = np.min(np.linalg.norm(points[:, None, :] - conflicts[None], axis=2), axis=1)
        free = np.flatnonzero(nearest >= JUNCTION_CLEARANCE)
    else:
        free = np.arange(len(points))
    if not len(free):
        raise ValueError("no start position clear of junctions")
    index, s = where[int(free[_rand_index(np_random, len(free))])]
    return (index[0], index[1], int(index[2])), s


__all__ = [
    "LANES_PER_ROAD",
    "LANE_WIDTH",
    "Arc",
    "MapInfo",
    "Pose",
    "Straight",
    "build_network",
    "conflict_points",
    "crossing_points",
    "junction_nodes",
    "lane_index_list",
    "map_info",
    "plan_route",
    "route_length",
    "start_pose",
    "successors",
    "validate_route",
]
