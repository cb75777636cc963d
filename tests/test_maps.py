"""Town maps, routes and background traffic: geometry, legality, placement and flow."""

from __future__ import annotations

import copy
import itertools
import json
import math

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from didrive.platform.bench.flow import measure_flow
from didrive.platform.world import maps, traffic
from didrive.platform.world.config import MAP_NAMES


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _road(name: str, seed: int = 0) -> Road:
    return Road(
        network=maps.build_network(name),
        np_random=np.random.default_rng(seed),
        record_history=False,
        neighbour_vehicles_connected_lanes=True,
    )


@pytest.fixture(params=MAP_NAMES)
def name(request: pytest.FixtureRequest) -> str:
    return request.param


# -- maps ----------------------------------------------------------------------------------------


def test_registry_covers_config_map_names() -> None:
    assert set(MAP_NAMES) == set(maps._MAPS)
    assert maps.map_info("town03").role == "train"
    assert maps.map_info("town05").role == "unseen"


def test_unknown_map_raises_naming_the_field() -> None:
    with pytest.raises(ValueError, match="map"):
        maps.build_network("town99")
    with pytest.raises(ValueError, match="map"):
        maps.map_info("town01")


def test_network_cls_is_built_directly(name: str) -> None:
    class Tagged(RoadNetwork):
        pass

    network = maps.build_network(name, network_cls=Tagged)
    assert type(network) is Tagged
    assert len(network.lanes_list()) == len(maps.build_network(name).lanes_list())


def test_only_straight_and_circular_lanes_of_width_4(name: str) -> None:
    network = maps.build_network(name)
    lanes = network.lanes_list()
    assert len(lanes) >= 30
    for lane in lanes:
        assert type(lane) in (StraightLane, CircularLane)
        assert lane.width_at(0.0) == 4.0


def test_every_road_has_two_parallel_lanes(name: str) -> None:
    network = maps.build_network(name)
    for tos in network.graph.values():
        for lanes in tos.values():
            assert len(lanes) == 2
            for fraction in (0.0, 0.5, 1.0):
                s0, s1 = fraction * lanes[0].length, fraction * lanes[1].length
                gap = np.linalg.norm(lanes[0].position(s0, 0.0) - lanes[1].position(s1, 0.0))
                assert gap == pytest.approx(4.0, abs=1e-6)
                assert abs(_wrap(lanes[0].heading_at(s0) - lanes[1].heading_at(s1))) < 1e-9


def test_closed_network_with_continuous_joins(name: str) -> None:
    """Every lane has a successor, and every successor road continues the same lane id."""
    network = maps.build_network(name)
    joins = 0
    for start, tos in network.graph.items():
        for end, lanes in tos.items():
            assert network.graph.get(end), f"road {start}->{end} is a dead end"
            for k, lane in enumerate(lanes):
                tip = lane.position(lane.length, 0.0)
                heading = lane.heading_at(lane.length)
                for nxt, next_lanes in network.graph[end].items():
                    assert len(next_lanes) == len(lanes)
                    follower = next_lanes[k]
                    gap = np.linalg.norm(follower.position(0.0, 0.0) - tip)
                    assert gap < 1e-6, f"{start}->{end}->{nxt} lane {k}: gap {gap}"
                    assert abs(_wrap(follower.heading_at(0.0) - heading)) < 1e-6
                    joins += 1
    assert joins >= 2 * len(network.graph)


def test_every_road_reachable_from_every_other(name: str) -> None:
    """Strongly connected: a vehicle starting anywhere can reach any road."""
    network = maps.build_network(name)
    nodes = list(network.graph)
    for origin in nodes:
        seen, frontier = {origin}, [origin]
        while frontier:
            node = frontier.pop()
            for nxt in network.graph.get(node, {}):
                if nxt not in seen:
                    seen.add(nxt)
                    frontier.append(nxt)
        assert seen == set(nodes)


def test_map_layouts_have_their_junction_types() -> None:
    town03, town05 = maps.build_network("town03"), maps.build_network("town05")
    ring = ["rb_s", "rb_e", "rb_n", "rb_w"]
    for a, b in zip(ring, ring[1:] + ring[:1], strict=True):
        assert isinstance(town03.get_lane((a, b, 0)), CircularLane)
    assert len(maps.junction_nodes(town03)) >= 8
    assert len(maps.crossing_points(town03)) == 0
    crossings = maps.crossing_points(town05)
    assert len(crossings) == 1
    assert np.linalg.norm(crossings[0]) < 2.0


def test_map_sizes_hold_the_traffic(name: str) -> None:
    info = maps.map_info(name)
    assert info.lanes == 2 * info.roads
    assert 120 * 12.0 < info.total_lane_length < 8000.0
    assert info.name == name and len(info.description) > 40


# -- routes --------------------------------------------------------------------------------------


def test_plan_route_is_legal_and_long_enough(name: str) -> None:
    network = maps.build_network(name)
    branches: set[tuple[str, str]] = set()
    for seed in range(12):
        rng = np.random.default_rng(seed)
        start = maps.start_pose(network, rng)[0]
        route = maps.plan_route(network, start, rng, 600.0)
        assert route[0] == start
        assert maps.route_length(network, route) >= 600.0
        assert maps.route_length(network, route[:-1]) < 600.0
        for prev, nxt in itertools.pairwise(route):
            assert nxt[0] == prev[1]
            assert nxt in maps.successors(network, prev)
            a, b = network.get_lane(prev), network.get_lane(nxt)
            assert np.linalg.norm(a.position(a.length, 0) - b.position(0, 0)) < 1e-6
        branches.update(step[:2] for step in route)
    forks = [node for node, tos in network.graph.items() if len(tos) > 1]
    assert forks
    taken_both = [n for n in forks if all((n, to) in branches for to in network.graph[n])]
    assert taken_both, "random routes never explored both sides of any fork"


def test_plan_route_is_deterministic_given_the_seed(name: str) -> None:
    network = maps.build_network(name)
    start = maps.lane_index_list(network)[0]
    first = maps.plan_route(network, start, np.random.default_rng(3), 800.0)
    again = maps.plan_route(network, start, np.random.default_rng(3), 800.0)
    assert first == again


def test_start_poses_vary_and_keep_clear_of_junctions(name: str) -> None:
    network = maps.build_network(name)
    conflicts = maps.conflict_points(network)
    rng = np.random.default_rng(0)
    poses = [maps.start_pose(network, rng) for _ in range(40)]
    assert len({lane for lane, _ in poses}) >= 10
    for lane_index, s in poses:
        lane = network.get_lane(lane_index)
        assert 0.0 <= s <= lane.length
        point = lane.position(s, 0.0)
        assert np.min(np.linalg.norm(conflicts - point, axis=1)) >= maps.JUNCTION_CLEARANCE


# -- traffic -------------------------------------------------------------------------------------


def _lane_coordinates(road: Road, vehicle: Vehicle) -> tuple[tuple, float]:
    lane = road.network.get_lane(vehicle.target_lane_index)
    return vehicle.target_lane_index, lane.local_coordinates(vehicle.position)[0]


@pytest.mark.parametrize("count", [60, 120])
def test_populate_traffic_count_spacing_and_keep_clear(name: str, count: int) -> None:
    road = _road(name)
    clear = (
        np.array(road.network.get_lane(maps.lane_index_list(road.network)[0]).position(5, 0)),
        30.0,
    )
    lane = road.network.get_lane(("ring_s_fork", "ring_se_in", 0))
    ego = Vehicle(road, lane.position(60, 0), lane.heading_at(60), 5.0)
    road.vehicles.append(ego)
    vehicles = traffic.populate_traffic(road, count, np.random.default_rng(1), keep_clear=[clear])
    assert len(vehicles) == count
    assert road.vehicles == [ego, *vehicles]
    for v in vehicles:
        if v.lane_index == ego.lane_index:
            assert abs(ego.lane_distance_to(v)) >= traffic.MIN_SPACING - 1e-6
    low, high = traffic.TownVehicle.TARGET_SPEED_RANGE
    positions = np.array([v.position for v in vehicles])
    for i, v in enumerate(vehicles):
        assert isinstance(v, traffic.TownVehicle)
        assert not v.check_collisions
        assert low <= v.target_speed <= high
        assert v.on_road
        assert np.linalg.norm(v.position - clear[0]) >= clear[1]
        others = np.delete(positions, i, axis=0)
        nearest = np.min(np.linalg.norm(others - v.position, axis=1))
        assert nearest >= traffic.CORRIDOR_HALF_WIDTH - 1e-6
    by_lane: dict[tuple, list[float]] = {}
    for v in vehicles:
        lane, s = _lane_coordinates(road, v)
        by_lane.setdefault(lane, []).append(s)
    for longs in by_lane.values():
        if len(longs) > 1:
            assert np.min(np.diff(sorted(longs))) >= traffic.MIN_SPACING - 1e-6


def test_populate_traffic_is_deterministic_given_the_seed(name: str) -> None:
    def place(seed: int) -> np.ndarray:
        road = _road(name)
        vehicles = traffic.populate_traffic(road, 40, np.random.default_rng(seed))
        return np.array([[*v.position, v.target_speed] for v in vehicles])

    assert np.array_equal(place(7), place(7))
    assert not np.array_equal(place(7), place(8))


def test_populate_traffic_refuses_more_than_fit() -> None:
    with pytest.raises(ValueError, match="vehicles"):
        traffic.populate_traffic(_road("town03"), 1000, np.random.default_rng(0))


def test_background_vehicles_collide_with_the_ego_only() -> None:
    road = _road("town03")
    lane_index = ("ring_s_fork", "ring_se_in", 0)
    lane = road.network.get_lane(lane_index)
    a = traffic.TownVehicle(road, lane.position(50, 0), lane.heading_at(50), 5.0)
    b = traffic.TownVehicle(road, lane.position(51, 0), lane.heading_at(51), 5.0)
    road.vehicles.extend([a, b])
    road.step(0.1)
    assert not a.crashed and not b.crashed
    ego = Vehicle(road, lane.position(52, 0), lane.heading_at(52), 5.0)
    road.vehicles.insert(0, ego)
    road.step(0.1)
    assert ego.crashed and b.crashed


def test_gap_to_a_vehicle_beyond_an_arc_is_not_wrapped() -> None:
    """On the roundabout, a vehicle two roads ahead must not look a few metres away."""
    road = _road("town03")
    ring = road.network.get_lane(("rb_s", "rb_e", 0))
    far = road.network.get_lane(("arm_e_2", "ring_e_merge", 0))
    follower = traffic.TownVehicle(road, ring.position(35, 0), ring.heading_at(35), 0.0)
    leader = traffic.TownVehicle(road, far.position(10, 0), far.heading_at(10), 4.0)
    assert follower.lane_distance_to(leader) > 50.0
    near = road.network.get_lane(("rb_e", "arm_e_1", 0))
    ahead = traffic.TownVehicle(road, near.position(6, 0), near.heading_at(6), 4.0)
    expected = ring.length - 35 + 6
    assert follower.lane_distance_to(ahead) == pytest.approx(expected, abs=0.5)


def test_idm_class_constants_are_untouched() -> None:
    assert IDMVehicle.DISTANCE_WANTED == 10.0
    assert IDMVehicle.TIME_WANTED == 1.5
    assert IDMVehicle.COMFORT_ACC_MAX == 3.0
    assert Vehicle.MIN_SPEED == -40.0
    assert traffic.TownVehicle.DISTANCE_WANTED < IDMVehicle.DISTANCE_WANTED


def test_routes_extend_and_stay_on_successor_roads() -> None:
    road = _road("town03", seed=2)
    vehicles = traffic.populate_traffic(road, 20, np.random.default_rng(2))
    visited: set[tuple[str, str]] = set()
    for _ in range(150):
        road.act()
        for v in vehicles:
            assert v.route and tuple(v.route[0][:2]) == tuple(v.target_lane_index[:2])
            for prev, nxt in itertools.pairwise(v.route):
                assert nxt[1] in road.network.graph[prev[1]]
                assert nxt[0] == prev[1]
            visited.add(tuple(v.target_lane_index[:2]))
        road.step(0.1)
    assert len(visited) >= 20


@pytest.mark.parametrize("map_name", MAP_NAMES)
def test_dense_traffic_keeps_flowing(map_name: str) -> None:
    stats = measure_flow(map_name, 60, steps=200, seed=1)
    assert stats.final_count == 60
    assert stats.offroad == 0
    assert stats.mean_speed > 3.0
    assert stats.min_window_speed > 2.5
    assert stats.least_travelled > 200 * 0.1 * 1.0, "a vehicle sat still for most of the run"
    assert 4.0 < stats.within_100m < 20.0


def test_bench_flow_prints_a_line_per_run_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    from didrive.platform.cli import main

    assert main(["bench", "flow", "--map", "town05", "--vehicles", "10", "--steps", "20",
                 "--fast", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("town05 10 vehicles, 20 steps: mean speed")
    (run,) = json.loads(lines[-1])["runs"]
    assert run["final_count"] == 10 and run["steps"] == 20


def test_overlapping_background_vehicles_do_not_deadlock() -> None:
    """Two background vehicles on the same spot (as after a merge) must both drive on."""
    road = _road("town03")
    lane = road.network.get_lane(("ring_s_fork", "ring_se_in", 1))
    pair = [
        traffic.TownVehicle(road, lane.position(40, 0), lane.heading_at(40), 5.0, target_speed=5.0)
        for _ in range(2)
    ]
    road.vehicles.extend(pair)
    start = [v.position.copy() for v in pair]
    for _ in range(50):
        road.act()
        road.step(0.1)
    for v, p in zip(pair, start, strict=True):
        assert np.linalg.norm(v.position - p) > 15.0
        assert v.speed >= 0.0


# -- scalar arithmetic of background vehicles ----------------------------------------------------


def test_scalar_lanes_match_stock_lane_geometry(name: str) -> None:
    """ScalarLane (float math) gives the stock local coordinates, headings and on_lane."""
    network = maps.build_network(name)
    rng = np.random.default_rng(3)
    for lane in network.lanes_list():
        scalar = traffic.scalar_lane(lane)
        assert traffic.scalar_lane(lane) is scalar
        for _ in range(20):
            point = lane.position(
                float(rng.uniform(-10, lane.length + 10)), float(rng.uniform(-4, 4))
            )
            s, lateral = lane.local_coordinates(point)
            assert scalar.local(*point.tolist()) == pytest.approx((s, lateral), abs=1e-9)
            assert scalar.heading_at(s) == pytest.approx(lane.heading_at(s), abs=1e-12)
            assert scalar.on_lane(s, lateral, margin=1.0) == lane.on_lane(
                point, s, lateral, margin=1
            )


def _stock_lane_distance(vehicle: traffic.TownVehicle, other: Vehicle) -> float:
    """TownVehicle.lane_distance_to written with the stock lane geometry."""
    s = vehicle.lane.local_coordinates(vehicle.position)[0]
    for lane, offset in traffic._connected_lanes(vehicle.road.network, vehicle.lane_index):
        s_v, lat_v = lane.local_coordinates(other.position)
        if lane.on_lane(other.position, s_v, lat_v, margin=1):
            return s_v + offset - s
    return float(np.linalg.norm(other.position - vehicle.position))


def test_town_vehicle_float_math_matches_the_stock_formulas(name: str) -> None:
    """Lane following, IDM, desired gap, lane distance and the bicycle step equal the stock
    numpy code up to rounding."""
    road = _road(name, seed=4)
    vehicles = traffic.populate_traffic(road, 30, np.random.default_rng(4))
    for _ in range(30):
        road.act()
        road.step(0.1)
    road.act()
    for v in vehicles:
        target = v.target_lane_index
        stock_steering = ControlledVehicle.steering_control(v, target)
        assert v.steering_control(target) == pytest.approx(stock_steering, abs=1e-9)
        assert v.acceleration(v) == pytest.approx(IDMVehicle.acceleration(v, v), abs=1e-9)
        front, _ = road.neighbour_vehicles(v)
        if front is not None:
            assert v.lane_distance_to(front) == pytest.approx(
                _stock_lane_distance(v, front), abs=1e-9
            )
            assert v.desired_gap(v, front) == pytest.approx(
                IDMVehicle.desired_gap(v, v, front), abs=1e-9
            )
            if v.lane_distance_to(front) >= v.OVERLAP_GAP:
                assert v.acceleration(v, front) == pytest.approx(
                    IDMVehicle.acceleration(v, v, front), abs=1e-9
                )
        twin = copy.copy(v)
        twin.position, twin.action = v.position.copy(), dict(v.action)
        floor = -max(twin.speed, 0.0) / 0.1  # TownVehicle never reverses
        twin.action["acceleration"] = max(float(twin.action["acceleration"]), floor)
        IDMVehicle.step(twin, 0.1)  # stock dynamics (numpy)
        v.step(0.1)
        assert v.position.tolist() == pytest.approx(twin.position.tolist(), abs=1e-9)
        assert (v.heading, v.speed, v.timer) == pytest.approx(
            (twin.heading, twin.speed, twin.timer), abs=1e-12
        )
        assert v.lane_index == twin.lane_index
