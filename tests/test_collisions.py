"""A world that does not punish caution, and every collision typed.

Background vehicles must not drive into a slow or stopped ego (they brake for it as IDM brakes
for any leader, also when another background vehicle overlaps them), on the fast simulator and on
stock highway-env; and what ended an episode is typed from the geometry at impact.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.vehicle.kinematics import Vehicle

from didrive.data.schema import END_CAUSES
from didrive.platform.evaluate.episode import eval_episode_seed
from didrive.platform.world import collisions, maps, traffic
from didrive.platform.world.env import DrivingEnv

SIMULATORS = {"fast": True, "stock": False}


def _straight_lane(env: DrivingEnv, length: float = 80.0) -> tuple:
    """A straight lane of the map at least `length` metres long (index, lane)."""
    for index in maps.lane_index_list(env.network):
        lane = env.network.get_lane(index)
        if isinstance(lane, StraightLane) and lane.length >= length:
            return index, lane
    raise AssertionError("no straight lane that long")


def _staged(map_name: str, fast: bool, ego_s: float, ego_speed: float,
            max_steps: int = 300) -> tuple[DrivingEnv, tuple]:
    """An env whose ego stands on a long straight lane at `ego_s`, with no background traffic."""
    env = DrivingEnv(map=map_name, vehicles=1, fast=fast, max_steps=max_steps)
    env.reset(seed=0)
    index, lane = _straight_lane(env)
    ego = env.ego
    ego.position = lane.position(ego_s, 0.0)
    ego.heading = lane.heading_at(ego_s)
    ego.speed = ego_speed
    ego.on_state_update()
    env.road.vehicles[:] = [ego]
    return env, (index, lane)


def _town_vehicle(env: DrivingEnv, where: tuple, s: float, speed: float,
                  cls: type[traffic.TownVehicle] = traffic.TownVehicle) -> traffic.TownVehicle:
    index, lane = where
    vehicle = cls(env.road, lane.position(s, 0.0), lane.heading_at(s), speed,
                  target_lane_index=index, target_speed=speed)
    vehicle.enable_lane_change = False
    env.road.vehicles.append(vehicle)
    return vehicle


def _drive(env: DrivingEnv, action: list[float], steps: int) -> dict:
    info: dict = {}
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info


class BlindVehicle(traffic.TownVehicle):
    """Test-only override: sees no leader at all, so it drives into whatever stands ahead."""

    def neighbours(self, lane_index):  # type: ignore[no-untyped-def]
        return None, None


class HardBraker(traffic.TownVehicle):
    """Test-only override: brakes as hard as IDM allows from the first step."""

    def act(self, action=None) -> None:  # type: ignore[no-untyped-def]
        super().act(action)
        self.action["acceleration"] = -self.ACC_MAX


# -- the cause: a ghost leader hid the ego -------------------------------------------------------


class Escort(traffic.TownVehicle):
    """Test-only: rides `gap` metres ahead of another vehicle, through which it can be seen but
    not hit (not collidable), so that the vehicle's nearest leader is a ghost all the way."""

    def __init__(self, env: DrivingEnv, where: tuple, ward: traffic.TownVehicle, gap: float):
        _, lane = where
        super().__init__(env.road, ward.position.copy(), ward.heading, ward.speed)
        self.collidable = False
        self.lane_of_travel, self.ward, self.gap = lane, ward, gap
        self.step(0.0)

    def act(self, action=None) -> None:  # type: ignore[no-untyped-def]
        self.action = {"steering": 0.0, "acceleration": 0.0}

    def step(self, dt: float) -> None:
        lane, ward = self.lane_of_travel, self.ward
        s = lane.local_coordinates(ward.position)[0] + self.gap
        self.position = lane.position(s, 0.0)
        self.heading, self.speed = lane.heading_at(s), ward.speed
        self.on_state_update()


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_a_follower_behind_an_overlapping_background_vehicle_still_stops_for_the_ego(
    simulator: str,
) -> None:
    """The cause found on the study's episodes: a background vehicle overlapping the follower
    (background vehicles drive through each other) was the follower's nearest leader; IDM
    ignores such a ghost, and the road's search returns only the nearest leader, so the follower
    ran on a free road into the stopped ego beyond it. Now it looks past the ghost."""
    env, where = _staged("town03", SIMULATORS[simulator], ego_s=60.0, ego_speed=0.0)
    follower = _town_vehicle(env, where, 30.0, 5.0)
    env.road.vehicles.append(Escort(env, where, follower, gap=1.5))
    info = _drive(env, [-1.0, 0.0], 150)
    assert info["end_cause"] == collisions.NONE, info["episode_step"]
    assert follower.speed < 0.1
    gap = where[1].local_coordinates(env.ego.position)[0] - where[1].local_coordinates(
        follower.position)[0]
    assert env.ego.LENGTH < gap < 12.0


@pytest.mark.parametrize("map_name", ["town03", "town05"])
def test_a_stopped_ego_is_never_hit_from_behind_in_dense_traffic_fast(map_name: str) -> None:
    """The study's evaluation episodes at 60 vehicles with the ego braking to a stop: before the
    fix town03's episodes 4 and 8 were rear-ended at steps 231 and 281 (and 4 of the first 10
    within 600 steps)."""
    episodes = [4, 8, 1] if map_name == "town03" else [0, 1, 2]
    env = DrivingEnv(map=map_name, vehicles=60, max_steps=400)
    for episode in episodes:
        env.reset(seed=eval_episode_seed(1000, map_name, 60, episode))
        info = _drive(env, [-1.0, 0.0], 400)
        assert info["end_cause"] != collisions.HIT_FROM_BEHIND, (episode, info["episode_step"])
        assert not info["crashed"], (episode, info["end_cause"], info["episode_step"])


def test_a_stopped_ego_is_never_hit_from_behind_in_dense_traffic_stock() -> None:
    """The same on stock highway-env (its Road and RoadNetwork), on the first rear-ended
    episode of the study's town03 set (step 231 before the fix)."""
    env = DrivingEnv(map="town03", vehicles=60, max_steps=260, fast=False)
    env.reset(seed=eval_episode_seed(1000, "town03", 60, 4))
    info = _drive(env, [-1.0, 0.0], 260)
    assert not info["crashed"], (info["end_cause"], info["episode_step"])


# -- every collision typed -----------------------------------------------------------------------


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_a_staged_rear_end_is_typed_ran_into_a_leader(simulator: str) -> None:
    env, where = _staged("town03", SIMULATORS[simulator], ego_s=10.0, ego_speed=5.0)
    leader = _town_vehicle(env, where, 25.0, 5.0, HardBraker)
    info = _drive(env, [0.0, 0.0], 100)  # the ego holds its speed and lane
    assert info["crashed"]
    assert info["end_cause"] == collisions.RAN_INTO_LEADER
    assert info["impact_dx"] == pytest.approx(env.ego.LENGTH, abs=1.0)
    assert abs(info["impact_dy"]) < 0.5
    assert info["impact_ego_speed"] > info["impact_other_speed"]
    assert leader.crashed


@pytest.mark.parametrize("simulator", SIMULATORS)
def test_a_follower_driving_into_a_stopped_ego_is_typed_hit_from_behind(simulator: str) -> None:
    env, where = _staged("town03", SIMULATORS[simulator], ego_s=60.0, ego_speed=0.0)
    _town_vehicle(env, where, 40.0, 5.0, BlindVehicle)
    info = _drive(env, [-1.0, 0.0], 100)
    assert info["crashed"]
    assert info["end_cause"] == collisions.HIT_FROM_BEHIND
    assert info["impact_dx"] == pytest.approx(-env.ego.LENGTH, abs=1.0)
    assert info["impact_ego_speed"] == 0.0
    assert info["impact_other_speed"] > 3.0


def test_a_stopped_ego_behind_a_normal_follower_is_not_hit() -> None:
    """The control of the test above: the same follower without the override stops."""
    env, where = _staged("town03", True, ego_s=60.0, ego_speed=0.0)
    follower = _town_vehicle(env, where, 40.0, 5.0)
    info = _drive(env, [-1.0, 0.0], 100)
    assert not info["crashed"]
    assert follower.speed < 0.1


def test_driving_off_the_road_is_typed_offroad() -> None:
    env, _ = _staged("town03", True, ego_s=10.0, ego_speed=5.0)
    info = _drive(env, [0.0, 1.0], 100)
    assert info["offroad"] and not info["crashed"]
    assert info["end_cause"] == collisions.OFFROAD
    assert math.isnan(info["impact_dx"])


def test_an_episode_run_to_its_end_has_no_cause() -> None:
    env, _ = _staged("town03", True, ego_s=60.0, ego_speed=0.0, max_steps=5)
    info = _drive(env, [-1.0, 0.0], 10)
    assert info["success"] and info["end_cause"] == collisions.NONE


def _vehicle_at(dx: float, dy: float, heading: float, speed: float) -> Vehicle:
    vehicle = Vehicle(None, np.array([dx, dy]), heading, speed)  # type: ignore[arg-type]
    return vehicle


@pytest.mark.parametrize(
    ("other", "ego_heading", "expected"),
    [
        ((5.0, 0.2, 0.0, 2.0), 0.0, collisions.RAN_INTO_LEADER),
        ((-4.8, -0.3, 0.0, 6.0), 0.0, collisions.HIT_FROM_BEHIND),
        ((1.0, 3.5, math.radians(90), 5.0), 0.0, collisions.CROSSING),
        ((-3.0, -3.0, math.radians(-35), 5.0), 0.0, collisions.CROSSING),
        ((1.0, 1.9, math.radians(-8), 5.0), 0.0, collisions.LANE_CHANGE_OTHER),
        ((1.0, 1.9, 0.0, 5.0), math.radians(8), collisions.LANE_CHANGE_EGO),
        ((-1.0, -1.9, 0.0, 5.0), math.radians(-8), collisions.LANE_CHANGE_EGO),
    ],
)
def test_collision_types_from_the_geometry_at_impact(
    other: tuple[float, float, float, float], ego_heading: float, expected: str
) -> None:
    """Poses in the frame of an ego at the origin heading along +x (no lane: lateral speed is
    the heading's sine times the speed, as on a lane along +x)."""
    ego = _vehicle_at(0.0, 0.0, ego_heading, 5.0)
    partner = _vehicle_at(other[0], other[1], other[2], other[3])
    lane = StraightLane([-100.0, 0.0], [100.0, 0.0])
    ego.lane = partner.lane = lane
    impact = collisions.classify_collision(ego, partner)
    assert impact.cause == expected
    assert impact.dx == pytest.approx(
        other[0] * math.cos(ego_heading) + other[1] * math.sin(ego_heading))
    assert impact.other_speed == other[3]


def test_reference_rows_score_the_expert_and_a_stopped_ego_in_both_worlds(tmp_path) -> None:
    """`didrive study --reference` on a tiny plan: four typed evaluations (expert, stopped ×
    v1, v2), labelled by world, on the same episodes, each world's traffic recorded."""
    import dataclasses as dc
    import json

    import polars as pl

    from didrive.platform.pipeline import preset
    from didrive.platform.study import REFERENCE_DIR, reference_evaluations, run_reference_rows

    tiny = dc.replace(preset("smoke"), eval_maps=("town03",), eval_densities=(20,),
                      eval_episodes=2, eval_max_steps=30, eval_seed=7)
    written = run_reference_rows(tmp_path, workers=1, study=tiny, say=lambda _: None)
    assert written == reference_evaluations(tmp_path)
    assert [p.relative_to(tmp_path / REFERENCE_DIR).as_posix() for p in written] == [
        "v1/expert", "v1/stopped", "v2/expert", "v2/stopped"]
    frames = [pl.read_parquet(p / "episodes.parquet") for p in written]
    assert [f["method"].unique().to_list() for f in frames] == [
        ["expert (v1 world)"], ["stopped (v1 world)"], ["expert (v2 world)"],
        ["stopped (v2 world)"]]
    for path, frame in zip(written, frames, strict=True):
        assert frame["seed"].to_list() == frames[0]["seed"].to_list()  # the same episodes
        assert set(frame["end_cause"]) <= set(END_CAUSES)
        summary = json.loads((path / "summary.json").read_text())
        assert path.parent.name in json.dumps(summary)  # the traffic model is recorded
    stopped = frames[3]
    assert (stopped["distance"] < 5.0).all()  # it braked to a stop at once


def test_collection_takes_the_traffic_model_and_records_it() -> None:
    """`didrive collect --traffic v1` recollects a dataset of the v1 world (every dataset before
    the fix is one); the model is part of the manifest's record, so a resume cannot mix two."""
    from didrive.platform.collect.plan import CollectConfig, manifest_config, world_config

    v1 = CollectConfig(episodes=2, traffic="v1")
    assert world_config(v1, 20).traffic == "v1"
    assert manifest_config(v1)["world"]["traffic"] == "v1"
    assert manifest_config(v1) != manifest_config(dataclasses.replace(v1, traffic="v2"))
    with pytest.raises(ValueError, match="--traffic"):
        CollectConfig(episodes=2, traffic="v3")
