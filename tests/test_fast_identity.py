"""FastRoad / FastRoadNetwork give bit-identical trajectories to stock highway-env; the vectorised
ego LiDAR gives values identical to its scalar reference.

Scenes are built once and deep-copied; the copy is converted with ``to_fast`` (same vehicles,
same lane objects, same RNG state), both are stepped, and every vehicle's state is compared byte
for byte after every step. Each scene forces at least one crash.

``python tests/test_fast_identity.py --bench`` prints the stock vs fast speed table.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from collections.abc import Callable, Iterator

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock env ids)
import numpy as np
import pytest
from highway_env.envs.common.observation import LidarObservation
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, Obstacle, RoadObject

from didrive.platform.world import config as world_config
from didrive.platform.world import env as env_module
from didrive.platform.world import fast_road, maps, observation, policies, traffic
from didrive.platform.world.fast_road import FastRoad, FastRoadNetwork, to_fast
from didrive.platform.world.lidar import ego_lidar, ego_lidar_reference

TOWN_MAPS = ("town03", "town05")


# -- helpers -------------------------------------------------------------------------------------


def _bits(x: object) -> bytes:
    return np.asarray(x, dtype=np.float64).tobytes()


def vehicle_state(v: RoadObject) -> tuple:
    """Everything that defines a vehicle's trajectory, compared bit for bit."""
    return (
        type(v).__name__,
        _bits(v.position),
        _bits(v.heading),
        _bits(v.speed),
        v.lane_index,
        v.crashed,
        v.hit,
        getattr(v, "target_lane_index", None),
        _bits(getattr(v, "target_speed", 0.0)),
        _bits(getattr(v, "timer", 0.0)),
        _bits(v.impact) if v.impact is not None else None,
    )


def assert_same_world(stock: Road, fast: Road, where: str) -> None:
    assert len(stock.vehicles) == len(fast.vehicles), where
    for k, (a, b) in enumerate(zip(stock.vehicles, fast.vehicles, strict=True)):
        assert vehicle_state(a) == vehicle_state(b), f"{where}: vehicle {k} differs"
    assert len(stock.objects) == len(fast.objects), where
    for k, (a, b) in enumerate(zip(stock.objects, fast.objects, strict=True)):
        assert vehicle_state(a) == vehicle_state(b), f"{where}: object {k} differs"


def assert_same_neighbours(stock: Road, fast: Road, where: str) -> None:
    """Queries made outside act() (as an observation or expert does) agree too."""
    index_a = {id(v): k for k, v in enumerate(stock.vehicles + stock.objects)}
    index_b = {id(v): k for k, v in enumerate(fast.vehicles + fast.objects)}
    for a, b in zip(stock.vehicles, fast.vehicles, strict=True):
        lanes = [None, *stock.network.side_lanes(a.lane_index)]
        for lane_index in lanes:
            got_a = [index_a.get(id(x)) for x in stock.neighbour_vehicles(a, lane_index)]
            got_b = [index_b.get(id(x)) for x in fast.neighbour_vehicles(b, lane_index)]
            assert got_a == got_b, f"{where}: neighbours of a vehicle on {lane_index}"


def run_pair(
    stock: Road,
    fast: Road,
    steps: int,
    dt: float,
    check_neighbours_every: int = 10,
) -> None:
    assert isinstance(fast, FastRoad) and isinstance(fast.network, FastRoadNetwork)
    for step in range(steps):
        for road in (stock, fast):
            road.act()
            road.step(dt)
        assert_same_world(stock, fast, f"step {step}")
        if step % check_neighbours_every == 0:
            assert_same_neighbours(stock, fast, f"step {step}")


def crashed_count(road: Road) -> int:
    return sum(bool(v.crashed) for v in road.vehicles)


def add_rammer(
    road: Road,
    lane_index: LaneIndex,
    longitudinal: float,
    speed: float,
    destination: str | None = None,
) -> ControlledVehicle:
    """A lane-following vehicle that never brakes and checks collisions: it drives into traffic."""
    lane = road.network.get_lane(lane_index)
    rammer = ControlledVehicle(
        road, lane.position(longitudinal, 0), lane.heading_at(longitudinal), speed
    )
    rammer.target_speed = speed
    rammer.check_collisions = True
    if destination is not None:
        rammer.plan_route_to(destination)
    road.vehicles.append(rammer)
    return rammer


def fast_copy(thing: object, road_of: Callable[[object], Road]) -> object:
    other = copy.deepcopy(thing)
    to_fast(road_of(other))
    return other


# -- stock highway-env scenes --------------------------------------------------------------------


@pytest.mark.parametrize("connected", [False, True])
def test_highway_identical_with_crash(connected: bool) -> None:
    env = gym.make(
        "highway-v0",
        config={
            "vehicles_count": 40,
            "lanes_count": 4,
            "simulation_frequency": 15,
            "neighbour_vehicles_connected_lanes": connected,
        },
    ).unwrapped
    env.reset(seed=7)
    road = env.road
    ego = road.vehicles[0]
    lane_index = (*ego.lane_index[:2], 2)
    s = road.network.get_lane(lane_index).local_coordinates(ego.position)[0]
    add_rammer(road, lane_index, s - 30.0, 40.0)
    road.objects.append(Obstacle(road, road.network.get_lane(lane_index).position(s + 150, 0)))
    road.objects.append(Landmark(road, road.network.get_lane(lane_index).position(s + 60, 0)))
    fast_env = fast_copy(env, lambda e: e.road)
    run_pair(env.road, fast_env.road, steps=150, dt=1 / 15)
    assert crashed_count(env.road) >= 1
    assert crashed_count(env.road) == crashed_count(fast_env.road)


def _discrete_actions(n: int, choices: int, seed: int) -> list[int]:
    """Mostly IDLE (1), sometimes any other meta-action."""
    rng = np.random.default_rng(seed)
    return [1 if rng.uniform() < 0.6 else int(rng.integers(choices)) for _ in range(n)]


def test_roundabout_env_step_identical_with_crash() -> None:
    env = gym.make("roundabout-v0").unwrapped
    env.reset(seed=3)
    road = env.road
    rng = np.random.default_rng(0)
    destinations = ["exr", "sxr", "nxr", "wxr"]
    ring = [index for index in _lane_indexes(road.network) if index[0] in ("se", "ex", "ee", "nx")]
    for k in range(8):
        index = ring[k % len(ring)]
        lane = road.network.get_lane(index)
        v = IDMVehicle.make_on_lane(road, index, float(rng.uniform(0, lane.length)), speed=8.0)
        v.plan_route_to(destinations[k % 4])
        road.vehicles.append(v)
    add_rammer(road, ("se", "ex", 0), 2.0, 16.0, destination="nxs")  # rear-ends ring traffic
    fast_env = fast_copy(env, lambda e: e.road)
    for step, action in enumerate(_discrete_actions(30, env.action_space.n, seed=1)):
        env.step(action)
        fast_env.step(action)
        assert_same_world(env.road, fast_env.road, f"env step {step}")
        assert_same_neighbours(env.road, fast_env.road, f"env step {step}")
    assert crashed_count(env.road) >= 1
    assert crashed_count(env.road) == crashed_count(fast_env.road)


@pytest.fixture
def restore_idm_constants() -> Iterator[None]:
    """intersection-v0 overwrites IDMVehicle class constants for the whole process."""
    names = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")
    saved = {name: IDMVehicle.__dict__[name] for name in names}
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(IDMVehicle, name, value)


@pytest.mark.usefixtures("restore_idm_constants")
def test_intersection_env_step_identical_with_crash() -> None:
    """RegulatedRoad (priorities, yielding) with vehicles spawned and removed every step."""
    env = gym.make(
        "intersection-v0", config={"initial_vehicle_count": 14, "spawn_probability": 0.9}
    ).unwrapped
    env.reset(seed=11)
    add_rammer(env.road, ("o1", "ir1", 0), 5.0, 12.0, destination="o3")
    add_rammer(env.road, ("o2", "ir2", 0), 5.0, 12.0, destination="o0")
    fast_env = fast_copy(env, lambda e: e.road)
    assert type(fast_env.road).__name__ == "FastRegulatedRoad"
    for step, action in enumerate(_discrete_actions(25, env.action_space.n, seed=2)):
        env.step(action)
        fast_env.step(action)
        assert_same_world(env.road, fast_env.road, f"env step {step}")
        assert_same_neighbours(env.road, fast_env.road, f"env step {step}")
    assert any(v.crashed for v in env.road.vehicles) or env.vehicle.crashed
    assert crashed_count(env.road) == crashed_count(fast_env.road)


# -- the project's town maps ---------------------------------------------------------------------


def town_scene(name: str, count: int, fast: bool, seed: int = 0) -> Road:
    network = maps.build_network(name, network_cls=FastRoadNetwork if fast else RoadNetwork)
    road = (FastRoad if fast else Road)(
        network=network,
        np_random=np.random.RandomState(seed),
        neighbour_vehicles_connected_lanes=True,
    )
    traffic.populate_traffic(road, count, np.random.default_rng(seed))
    return road


@pytest.mark.parametrize("name", TOWN_MAPS)
def test_town_identical_with_crash(name: str) -> None:
    stock = town_scene(name, 30, fast=False)
    fast = town_scene(name, 30, fast=True)
    assert_same_world(stock, fast, "initial")
    for road in (stock, fast):  # background vehicles do not check collisions; these do
        victim = road.vehicles[0]
        s = victim.lane.local_coordinates(victim.position)[0]
        add_rammer(road, victim.lane_index, max(s - 12.0, 0.0), 12.0)
        lane = road.network.get_lane(road.vehicles[5].lane_index)
        road.objects.append(Obstacle(road, lane.position(lane.length / 2, 0)))
    run_pair(stock, fast, steps=300, dt=0.1, check_neighbours_every=15)
    assert crashed_count(stock) >= 1
    assert crashed_count(stock) == crashed_count(fast)


@pytest.mark.parametrize("name", TOWN_MAPS)
def test_driving_env_fast_equals_stock(name: str) -> None:
    """The project env with fast=True (FastRoad + ego_lidar) matches fast=False bit for bit."""
    runs = []
    for fast in (False, True):
        env = env_module.DrivingEnv(world_config.WorldConfig(map=name, vehicles=40, fast=fast))
        trace, episodes_ended = [], 0
        explore = policies.ExplorationPolicy()
        for seed, swerve in ((5, False), (6, True)):  # a swerve ends the episode off the road
            obs, _ = env.reset(seed=seed)
            explore.reset(env, seed)
            trace.append(obs)
            for _ in range(120):
                action = np.array([0.5, 0.4]) if swerve else explore.act(obs, env)
                obs, reward, terminated, truncated, info = env.step(action)
                trace += [obs, np.float64(reward), np.asarray(info["crashed"] or info["offroad"])]
                trace.append(np.asarray([v.position for v in env.road.vehicles]))
                if terminated or truncated:
                    episodes_ended += int(terminated)
                    break
        assert episodes_ended >= 1, "no crash or off-road exit: the comparison missed that path"
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    for step, (a, b) in enumerate(zip(*runs, strict=True)):
        np.testing.assert_array_equal(a, b, err_msg=f"entry {step}")


# -- closest lane and neighbour search, adversarial points ---------------------------------------


def _lane_indexes(network: RoadNetwork) -> list[LaneIndex]:
    return [
        (a, b, i)
        for a, tos in network.graph.items()
        for b, lanes in tos.items()
        for i in range(len(lanes))
    ]


def _networks() -> dict[str, Callable[[], RoadNetwork]]:
    def env_network(env_id: str) -> Callable[[], RoadNetwork]:
        def build() -> RoadNetwork:
            env = gym.make(env_id).unwrapped
            env.reset(seed=0)
            return env.road.network

        return build

    networks = {
        "highway": lambda: RoadNetwork.straight_road_network(4, length=500.0),
        "roundabout": env_network("roundabout-v0"),
        "loops": lambda: loops_network(2),
    }
    if maps is not None:
        networks.update({name: (lambda name=name: maps.build_network(name)) for name in TOWN_MAPS})
    return networks


def _tricky_points(
    network: RoadNetwork, rng: np.random.Generator, count: int
) -> list[tuple[np.ndarray, float | None]]:
    """Points on lane borders and joins (exact ties), near arc cuts, random and far away."""
    lanes = network.lanes_list()
    points: list[tuple[np.ndarray, float | None]] = []
    for lane in lanes:
        for s in (0.0, lane.length, lane.length / 2, -3.0, lane.length + 3.0):
            heading = float(lane.heading_at(s))
            for lateral in (0.0, lane.width / 2, -lane.width / 2, 3.0):
                points.append((lane.position(s, lateral), heading))
            points.append((lane.position(s, 0.0), None))
        if isinstance(lane, CircularLane):  # the +-pi cut of local_coordinates
            cut = lane.start_phase + math.pi
            for eps in (0.0, 1e-9, -1e-9):
                p = lane.center + lane.radius * np.array([math.cos(cut + eps), math.sin(cut + eps)])
                points.append((p, float(rng.uniform(-math.pi, math.pi))))
    everything = np.array([lane.position(s, 0) for lane in lanes for s in (0, lane.length)])
    low, high = everything.min(axis=0) - 30, everything.max(axis=0) + 30
    for _ in range(count):
        heading = None if rng.uniform() < 0.1 else float(rng.uniform(-4, 4))
        points.append((rng.uniform(low, high), heading))
    points.append((high + 500.0, 0.3))
    return points


@pytest.mark.parametrize("name", list(_networks()))
def test_closest_lane_index_identical(name: str) -> None:
    stock = _networks()[name]()
    fast = FastRoadNetwork.from_network(stock)
    rng = np.random.default_rng(5)
    for position, heading in _tricky_points(stock, rng, 1500):
        expected = stock.get_closest_lane_index(position, heading)
        assert fast.get_closest_lane_index(position, heading) == expected, (position, heading)


def _random_entities(road: Road, rng: np.random.Generator, count: int) -> None:
    """Vehicles (some at identical positions, on lane borders and joins), obstacles, landmarks."""
    lanes = _lane_indexes(road.network)
    for k in range(count):
        index = lanes[int(rng.integers(len(lanes)))]
        lane = road.network.get_lane(index)
        choice = k % 5
        if choice == 0 and road.vehicles:  # exactly on top of another vehicle
            position = road.vehicles[int(rng.integers(len(road.vehicles)))].position.copy()
        elif choice == 1:  # on the margin of on_lane(margin=1) or at a lane join
            s = float(rng.choice([0.0, lane.length, -lane.VEHICLE_LENGTH, lane.length + 5.0]))
            position = lane.position(s, float(rng.choice([0.0, lane.width / 2 + 1])))
        else:
            position = lane.position(float(rng.uniform(-5, lane.length + 5)), rng.uniform(-3, 3))
        v = IDMVehicle(road, position, float(lane.heading_at(0)), 5.0)
        road.vehicles.append(v)
    for _ in range(count // 6):
        lane = road.network.get_lane(lanes[int(rng.integers(len(lanes)))])
        cls = Obstacle if rng.uniform() < 0.7 else Landmark
        road.objects.append(cls(road, lane.position(float(rng.uniform(0, lane.length)), 0)))


@pytest.mark.parametrize("connected", [False, True])
@pytest.mark.parametrize("name", ["roundabout", "loops", *(TOWN_MAPS if maps else ())])
def test_neighbour_vehicles_identical(name: str, connected: bool) -> None:
    network = _networks()[name]()
    stock = Road(network, neighbour_vehicles_connected_lanes=connected)
    _random_entities(stock, np.random.default_rng(9), 80)
    fast = FastRoad(
        FastRoadNetwork.from_network(network),
        vehicles=stock.vehicles,
        road_objects=stock.objects,
        neighbour_vehicles_connected_lanes=connected,
    )
    rng = np.random.default_rng(1)
    lanes = _lane_indexes(network)
    for round_ in range(3):
        for v in stock.vehicles:
            for lane_index in (None, lanes[int(rng.integers(len(lanes)))]):
                a = stock.neighbour_vehicles(v, lane_index)
                b = fast.neighbour_vehicles(v, lane_index)
                assert a[0] is b[0] and a[1] is b[1], (round_, lane_index)
        for v in stock.vehicles[::3]:  # move some in place: the fast index must notice
            v.position += rng.uniform(-2, 2, 2)


@pytest.mark.parametrize("name", ["loops", *(TOWN_MAPS if maps else ())])
def test_neighbour_shortcut_agrees_near_ties(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Vehicles spaced around the filters' tolerance along a lane: wherever the approximate
    shortcut decides, and wherever it defers to the exact scan, the stock neighbours result."""
    network = _networks()[name]()
    stock = Road(network, neighbour_vehicles_connected_lanes=True)
    rng = np.random.default_rng(4)
    lanes = _lane_indexes(network)
    for _ in range(12):
        lane = network.get_lane(lanes[int(rng.integers(len(lanes)))])
        s = float(rng.uniform(0, lane.length - 3))
        for gap in (0.0, 3e-7, 1.2e-6, 2.5e-6, 1e-5, 1.0):  # around fast_road._TOL = 1e-6
            s += gap
            stock.vehicles.append(IDMVehicle(stock, lane.position(s, 0.0), lane.heading_at(s), 5))
    fast = FastRoad(
        FastRoadNetwork.from_network(network),
        vehicles=stock.vehicles,
        road_objects=stock.objects,
        neighbour_vehicles_connected_lanes=True,
    )
    decided: list[bool] = []
    shortcut = fast_road._decided

    def counting(*args: object) -> object:
        result = shortcut(*args)
        decided.append(result is not None)
        return result

    monkeypatch.setattr(fast_road, "_decided", counting)
    for v in stock.vehicles:
        for lane_index in (None, *network.side_lanes(v.lane_index)):
            a = stock.neighbour_vehicles(v, lane_index)
            b = fast.neighbour_vehicles(v, lane_index)
            assert a[0] is b[0] and a[1] is b[1], lane_index
    assert any(decided) and not all(decided)


def test_deepcopy_drops_fast_caches() -> None:
    road = FastRoad(FastRoadNetwork.from_network(loops_network(1)))
    _random_entities(road, np.random.default_rng(0), 12)
    road.act()
    clone = copy.deepcopy(road)
    assert clone._index is None and clone.network._table is None
    position = {id(v): k for k, v in enumerate(road.vehicles)}
    clone_position = {id(v): k for k, v in enumerate(clone.vehicles)}
    for original, copied in zip(road.vehicles, clone.vehicles, strict=True):
        expected = [position.get(id(x)) for x in road.neighbour_vehicles(original)]
        assert [clone_position.get(id(x)) for x in clone.neighbour_vehicles(copied)] == expected


# -- sensing and expert shortcuts ----------------------------------------------------------------


@pytest.mark.parametrize("name", TOWN_MAPS)
def test_on_lane_prefilter_is_conservative(name: str) -> None:
    """observation.maybe_on_lanes is False only where the stock on_lane(margin=1) is False."""
    network = maps.build_network(name)
    lanes = network.lanes_list()
    rng = np.random.default_rng(6)
    points = [p for p, _ in _tricky_points(network, rng, 400)]
    for lane in lanes:  # exactly on the borders of on_lane(margin=1)
        for s in (-lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH, lane.length / 2):
            points += [lane.position(s, lateral) for lane in (lane,) for lateral in (3.0, -3.0)]
    positions = np.array(points)
    maybe = observation.maybe_on_lanes(positions, lanes, margin=1.0)
    for p, lane in enumerate(lanes):
        for i in np.flatnonzero(~maybe[:, p]).tolist():
            assert not lane.on_lane(positions[i], margin=1.0), (p, positions[i])
    assert (~maybe).mean() > 0.5


Pieces = list[tuple[AbstractLane, float]]


def _front_vehicle_reference(
    ego: Vehicle, others: list[Vehicle], positions: np.ndarray, pieces: Pieces, horizon: float
) -> tuple[float, float]:
    """observation.find_front_vehicle without its prefilter (the stock test on every lane)."""
    best_gap, best_speed = horizon, None
    near = np.flatnonzero(np.hypot(*(positions - ego.position).T) < horizon + 2 * Vehicle.LENGTH)
    for i in near:
        other = others[i]
        for lane, offset in pieces:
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
    return float(min(best_gap, horizon)), float(closing)


def _conflict_gap_reference(expert: object, env: object, pieces: Pieces) -> float | None:
    """ExpertPolicy._conflict_gap one candidate at a time."""
    config, ego = expert.config, env.ego
    times = np.arange(0.25, config.conflict_horizon + 1e-9, 0.25)
    ego_speed = max(ego.speed, 2.0)
    reach = ego_speed * config.conflict_horizon + 2 * config.conflict_radius
    others = [v for v in env.road.vehicles if v is not ego]
    positions = np.array([v.position for v in others])
    velocities = np.array([v.velocity for v in others])
    candidates = np.hypot(*(positions - ego.position).T) < reach + 8.0 * config.conflict_horizon
    lane, offset = pieces[0]
    s_ego = lane.local_coordinates(ego.position)[0] + offset
    travel = ego_speed * times
    ego_path = np.array([policies.position_along(pieces, s_ego + d) for d in travel])
    for i in np.flatnonzero(candidates):
        s_other, lat_other = lane.local_coordinates(others[i].position)
        if s_other + offset < s_ego and abs(lat_other) < lane.width_at(s_other) / 2:
            continue
        predicted = positions[i] + velocities[i] * times[:, None]
        hits = np.flatnonzero(np.hypot(*(predicted - ego_path).T) < config.conflict_radius)
        if len(hits):
            return float(max(0.0, travel[hits[0]] - config.conflict_margin))
    return None


@pytest.mark.parametrize("name", TOWN_MAPS)
def test_sensing_and_expert_shortcuts_equal_their_plain_loops(name: str) -> None:
    """The front-vehicle prefilter, the batched conflict prediction and the nearest-vehicle
    block built from the selected vehicles' velocities give exactly the plain loops' values."""
    config = pytest.importorskip("didrive.platform.world.config")
    env = env_module.DrivingEnv(config.WorldConfig(map=name, vehicles=60))
    obs, _ = env.reset(seed=0)
    expert = policies.ExpertPolicy()
    conflicts = 0
    for _ in range(130):  # the expert meets conflicts from step ~105 on with this seed
        ego = env.ego
        others = [v for v in env.road.vehicles if v is not ego]
        positions = np.array([v.position for v in others])
        pieces = env.route_pieces(100.0)
        front = observation.find_front_vehicle(ego, others, positions, pieces, 100.0)
        reference = _front_vehicle_reference(ego, others, positions, pieces, 100.0)
        assert (front.gap, front.closing_speed) == reference
        pieces = env.route_pieces(horizon=80.0)
        gap = expert._conflict_gap(env, pieces)
        assert gap == _conflict_gap_reference(expert, env, pieces)
        conflicts += gap is not None
        velocities = np.array([v.velocity for v in others])
        args = (ego.position, ego.heading, ego.velocity, positions, velocities)
        order = observation.nearest_order(ego.position, positions)
        np.testing.assert_array_equal(
            observation.nearest_vehicles_block(*args),
            observation.vehicles_block(*args[:3], positions[order], velocities[order]),
        )
        obs, _, terminated, truncated, _ = env.step(expert.act(obs, env))
        if terminated or truncated:
            obs, _ = env.reset(seed=1)
    assert conflicts > 0


# -- LiDAR ---------------------------------------------------------------------------------------


def _lidar_scene(
    rng: np.random.Generator, count: int, spread: float, duplicates: bool = True
) -> tuple[Vehicle, list[RoadObject]]:
    road = Road(RoadNetwork.straight_road_network(2, length=100.0))
    ego = Vehicle(road, rng.uniform(-5, 5, 2), float(rng.uniform(-math.pi, math.pi)), 8.0)
    others: list[RoadObject] = []
    for k in range(count):
        kind = k % 6
        if kind == 0:  # straddling ray 0, close ahead
            offset = float(rng.uniform(3, 20)) * ego.direction
        elif kind == 1:  # straddling +-pi, close behind
            offset = -float(rng.uniform(3, 20)) * ego.direction
        else:
            offset = rng.uniform(-spread, spread, 2)
        position = ego.position + offset
        heading = float(rng.uniform(-4, 4))
        if kind == 2 and others and duplicates:  # duplicate of an earlier obstacle (ties)
            position, heading = others[-1].position.copy(), others[-1].heading
        obstacle: RoadObject = Vehicle(road, position, heading, float(rng.uniform(-5, 20)))
        if kind == 3 and rng.uniform() < 0.5:
            obstacle = Obstacle(road, position, heading)
        if kind == 4 and rng.uniform() < 0.3:
            obstacle = Landmark(road, position, heading)  # not solid: invisible
        others.append(obstacle)
    return ego, others


def test_lidar_vectorised_equals_reference() -> None:
    rng = np.random.default_rng(2)
    for trial in range(150):
        ego, others = _lidar_scene(rng, int(rng.integers(1, 40)), spread=60.0)
        rays = 120 if trial % 5 else int(rng.integers(8, 200))
        args = (ego.position, ego.heading, ego.velocity, others, rays, 50.0)
        reference = ego_lidar_reference(*args)
        assert reference.shape == (rays, 2)
        np.testing.assert_array_equal(ego_lidar(*args), reference)


def test_lidar_edge_cases() -> None:
    road = Road(RoadNetwork.straight_road_network(1))
    for heading in (0.0, math.pi, -math.pi, math.pi - 1e-12, 1.0):
        ego = Vehicle(road, [10.0, 0.0], heading, 5.0)
        ahead = Vehicle(road, ego.position + 10 * ego.direction, heading, 2.0)
        behind = Vehicle(road, ego.position - 10 * ego.direction, heading + 0.5, 9.0)
        on_top = Vehicle(road, ego.position.copy(), heading, 1.0)  # contains the origin
        at_range = Vehicle(road, ego.position + np.array([0.0, 50.0]), 0.0, 1.0)
        for obstacles in ([], [ahead, behind], [ahead, behind, on_top, at_range]):
            args = (ego.position, heading, ego.velocity, obstacles)
            grid = ego_lidar(*args)
            np.testing.assert_array_equal(grid, ego_lidar_reference(*args))
        grid = ego_lidar(ego.position, heading, ego.velocity, [ahead])
        assert grid[0, 0] == pytest.approx(10 - ahead.LENGTH / 2)  # ray 0 along the heading
        assert grid[0, 1] == pytest.approx(2.0 - 5.0)
        assert grid[60, 0] == 50.0 and grid[60, 1] == 0.0  # absent: (max_range, 0)


def test_lidar_matches_stock_trace_at_heading_zero() -> None:
    """With the ego heading along world +x the ego frame is stock's world frame.

    No exact ties here: stock stores float32, so its ties can resolve differently.
    """
    rng = np.random.default_rng(4)
    lidar = LidarObservation.__new__(LidarObservation)
    lidar.cells, lidar.maximum_range, lidar.angle = 120, 50.0, 2 * np.pi / 120
    for _ in range(40):
        ego, others = _lidar_scene(rng, 30, spread=60.0, duplicates=False)
        ego.heading = 0.0
        lidar.env = type("Env", (), {"road": Road(None, [ego, *others])})()
        lidar.observer_vehicle = ego
        stock = lidar.trace(ego.position, ego.velocity).astype(np.float64)
        ours = ego_lidar_reference(ego.position, 0.0, ego.velocity, others)
        hit = stock[:, 0] < 50.0
        np.testing.assert_array_equal(hit, ours[:, 0] < 50.0)
        np.testing.assert_allclose(ours[hit], stock[hit], atol=1e-4)  # stock stores float32


# -- a larger closed network (benchmark and extra identity coverage) ------------------------------


def loop_lanes(
    x0: float, y0: float, width: float, height: float, radius: float = 20.0, lanes: int = 2
) -> list[tuple[int, list[AbstractLane]]]:
    """A counter-clockwise rounded rectangle: 4 straights + 4 quarter arcs, ``lanes`` lanes."""
    w, h, r = width, height, radius
    corners = [  # (arc centre, start phase) after each straight
        ((x0 + w - r, y0 + r), -math.pi / 2),
        ((x0 + w - r, y0 + h - r), 0.0),
        ((x0 + r, y0 + h - r), math.pi / 2),
        ((x0 + r, y0 + r), math.pi),
    ]
    straights = [
        ((x0 + r, y0), (x0 + w - r, y0)),
        ((x0 + w, y0 + r), (x0 + w, y0 + h - r)),
        ((x0 + w - r, y0 + h), (x0 + r, y0 + h)),
        ((x0, y0 + h - r), (x0, y0 + r)),
    ]
    pieces: list[tuple[int, list[AbstractLane]]] = []
    for k, ((start, end), (center, phase)) in enumerate(zip(straights, corners, strict=True)):
        start, end = np.array(start), np.array(end)
        direction = (end - start) / np.linalg.norm(end - start)
        left = np.array([-direction[1], direction[0]])
        pieces.append(
            (2 * k, [StraightLane(start + 4 * i * left, end + 4 * i * left) for i in range(lanes)])
        )
        arcs = [
            CircularLane(center, r - 4 * i, phase, phase + math.pi / 2, clockwise=True)
            for i in range(lanes)
        ]
        pieces.append((2 * k + 1, arcs))
    return pieces


def loops_network(loops: int, network_cls: type[RoadNetwork] = RoadNetwork) -> RoadNetwork:
    """``loops`` closed rounded rectangles side by side, 16 lanes each."""
    network = network_cls()
    for n in range(loops):
        for k, lanes in loop_lanes(n * 180.0, 0.0, 160.0, 120.0):
            for lane in lanes:
                network.add_lane(f"L{n}.{k}", f"L{n}.{(k + 1) % 8}", lane)
    return network


def loops_scene(loops: int, count: int, fast: bool, seed: int = 0) -> Road:
    network = loops_network(loops, FastRoadNetwork if fast else RoadNetwork)
    road = (FastRoad if fast else Road)(
        network, np_random=np.random.RandomState(seed), neighbour_vehicles_connected_lanes=True
    )
    rng = np.random.default_rng(seed)
    indexes = _lane_indexes(network)
    slots = [(index, s) for index in indexes for s in (5.0, 40.0, 75.0)]
    slots = [slot for slot in slots if slot[1] < network.get_lane(slot[0]).length - 5]
    for i in rng.permutation(len(slots))[:count]:
        index, s = slots[int(i)]
        v = IDMVehicle.make_on_lane(road, index, s, speed=float(rng.uniform(6, 10)))
        v.target_speed = float(rng.uniform(8, 12))
        road.vehicles.append(v)
    return road


def test_loops_identical_with_crash() -> None:
    stock, fast = loops_scene(2, 40, fast=False), loops_scene(2, 40, fast=True)
    for road in (stock, fast):
        victim = road.vehicles[3]
        add_rammer(road, victim.lane_index, 0.0, 18.0)
    run_pair(stock, fast, steps=120, dt=0.1, check_neighbours_every=20)
    assert crashed_count(stock) >= 1
    assert crashed_count(stock) == crashed_count(fast)


def test_collision_pile_up_identical() -> None:
    """Several overlapping vehicles: impacts are overwritten pair by pair, so order matters."""

    def scene() -> Road:
        road = FastRoad(FastRoadNetwork.from_network(loops_network(1)))
        rng = np.random.default_rng(3)
        lane = road.network.get_lane(("L0.0", "L0.1", 0))
        for k in range(8):
            position = lane.position(60 + float(rng.uniform(0, 8)), float(rng.uniform(-2, 6)))
            v = Vehicle(road, position, float(rng.uniform(-0.5, 0.5)), float(rng.uniform(0, 6)))
            v.check_collisions = k % 3 != 0
            road.vehicles.append(v)
        road.objects.append(Obstacle(road, lane.position(66, 0)))
        road.objects.append(Landmark(road, lane.position(64, 2)))
        return road

    fast = scene()
    stock = copy.deepcopy(fast)
    stock.__class__ = Road
    stock.network.__class__ = RoadNetwork
    run_pair(stock, fast, steps=30, dt=0.1, check_neighbours_every=5)
    assert crashed_count(stock) >= 3 and any(o.hit for o in stock.objects)


# -- benchmark -----------------------------------------------------------------------------------


def _steps_per_second(road: Road, steps: int, dt: float) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        road.act()
        road.step(dt)
    return steps / (time.perf_counter() - start)


def benchmark(steps: int = 100) -> None:
    """Stock vs fast steps/s (road.act(); road.step(dt)) and the LiDAR speed-up."""
    scenes: dict[str, Callable[[int, bool], Road]] = {
        "loops x5 (80 lanes)": lambda n, fast: loops_scene(5, n, fast),
    }
    if maps is not None:
        for name in TOWN_MAPS:
            lanes = len(maps.build_network(name).lanes_list())
            scenes[f"{name} ({lanes} lanes)"] = lambda n, fast, name=name: town_scene(name, n, fast)
    print(f"{'scene':24} {'vehicles':>8} {'stock/s':>9} {'fast/s':>9} {'speed-up':>8}")
    for label, make in scenes.items():
        for count in (20, 40, 60):
            stock_rate = _steps_per_second(make(count, False), steps, 0.1)
            fast_rate = _steps_per_second(make(count, True), steps, 0.1)
            print(
                f"{label:24} {count:8d} {stock_rate:9.1f} {fast_rate:9.1f} "
                f"{fast_rate / stock_rate:7.1f}x",
                flush=True,
            )
    rng = np.random.default_rng(0)
    ego, others = _lidar_scene(rng, 0, 0.0)
    while len(others) < 60:
        others.append(Vehicle(ego.road, rng.uniform(-110, 110, 2), float(rng.uniform(-4, 4)), 9.0))
    visible = sum(np.linalg.norm(o.position - ego.position) <= 50 for o in others)
    args = (ego.position, ego.heading, ego.velocity, others)
    timings = {}
    for fn in (ego_lidar_reference, ego_lidar):
        start = time.perf_counter()
        for _ in range(500):
            fn(*args)
        timings[fn.__name__] = (time.perf_counter() - start) / 500
    print(
        f"lidar, 60 obstacles ({visible} within 50 m): reference "
        f"{timings['ego_lidar_reference'] * 1e3:.3f} ms, vectorised "
        f"{timings['ego_lidar'] * 1e3:.3f} ms, "
        f"{timings['ego_lidar_reference'] / timings['ego_lidar']:.1f}x"
    )


if __name__ == "__main__" and "--bench" in sys.argv:
    benchmark()
