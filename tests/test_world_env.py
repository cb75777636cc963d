"""The driving MDP: observation, reward, termination, determinism and bad input."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import didrive.platform.world  # noqa: F401  (registers the env ids)
from didrive.data.layout import (
    LIDAR_RAYS,
    OBS_BLOCKS,
    OBS_DIM,
    RISK_INPUTS,
    ego_index,
    lane_index,
)
from didrive.platform.world import ENV_IDS
from didrive.platform.world.config import RewardConfig, WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import (
    ExpertPolicy,
    ExplorationPolicy,
    UniformRandomPolicy,
)
from didrive.platform.world.reward import REWARD_TERMS, RewardInputs, reward_terms, total_reward
from didrive.platform.world.rollout import run_episode
from didrive.platform.world.traffic import TownVehicle


@pytest.fixture(scope="module")
def env() -> DrivingEnv:
    return DrivingEnv(WorldConfig(map="town03", vehicles=40))


def drive(env: DrivingEnv, seed: int, steps: int) -> list[tuple[np.ndarray, float, dict]]:
    obs, info = env.reset(seed=seed)
    policy = ExpertPolicy()
    out = [(obs, 0.0, info)]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(policy.act(obs, env))
        out.append((obs, reward, info))
        if terminated or truncated:
            break
    return out


# -- layout and observation --------------------------------------------------------------------


def test_layout_is_the_papers_order_and_sizes() -> None:
    sizes = {name: block.size for name, block in OBS_BLOCKS.items()}
    assert sizes == {"ego": 9, "lane": 2, "lidar": 240, "vehicles": 20, "waypoints": 36}
    assert list(OBS_BLOCKS) == ["ego", "lane", "lidar", "vehicles", "waypoints"]
    assert OBS_DIM == 307
    assert [name for name, _ in RISK_INPUTS] == [
        "speed",
        "abs_lateral_offset",
        "d_front",
        "delta_v",
    ]


def test_observation_shape_dtype_finite_and_slices(env: DrivingEnv) -> None:
    for obs, _, info in drive(env, seed=3, steps=40):
        assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32
        assert np.all(np.isfinite(obs))
        assert env.observation_space.contains(obs)
        assert obs[ego_index("speed")] == pytest.approx(info["speed"], abs=1e-5)
        assert obs[ego_index("d_front")] == pytest.approx(info["d_front"], abs=1e-4)
        assert abs(obs[lane_index("lateral_offset")]) == pytest.approx(
            info["lateral_deviation"], abs=1e-5
        )
        lidar = obs[OBS_BLOCKS["lidar"].slice].reshape(LIDAR_RAYS, 2)
        assert np.all((lidar[:, 0] >= 0) & (lidar[:, 0] <= env.world.lidar_range + 1e-6))
        waypoints = obs[OBS_BLOCKS["waypoints"].slice].reshape(-1, 2)
        # Waypoints lie ahead along the route, spaced as configured.
        assert waypoints[0, 0] > 0
        gaps = np.hypot(*np.diff(waypoints, axis=0).T)
        assert np.all(gaps < env.world.waypoint_spacing + 0.5)
        np.testing.assert_allclose(
            info["risk_inputs"],
            [info["speed"], info["lateral_deviation"], info["d_front"], info["delta_v"]],
            rtol=1e-5,
            atol=1e-5,
        )


def test_nearest_vehicles_block_in_ego_frame(env: DrivingEnv) -> None:
    obs, _ = env.reset(seed=5)
    block = obs[OBS_BLOCKS["vehicles"].slice].reshape(-1, 4)
    ego = env.ego
    others = [v for v in env.road.vehicles if v is not ego]
    distances = sorted(np.hypot(*(v.position - ego.position)) for v in others)
    present = [d for d in distances if d < env.world.vehicle_range][: len(block)]
    np.testing.assert_allclose(
        np.hypot(block[: len(present), 0], block[: len(present), 1]), present, rtol=1e-4
    )
    for row in block[len(present) :]:
        assert row.tolist() == [env.world.vehicle_range, 0.0, 0.0, 0.0]


# -- reward ------------------------------------------------------------------------------------


def reward_for(**overrides: object) -> dict[str, float]:
    values = dict(
        speed=3.0, lateral_offset=0.4, accel_lat=-1.2, d_front=25.0, collision=False, offroad=False
    )
    values.update(overrides)
    return reward_terms(RewardInputs(**values), RewardConfig(v_des=5.0))


def test_reward_terms_hand_computed() -> None:
    assert reward_for() == {
        "r_speed": 3.0,
        "r_lane": -0.4,
        "r_smooth": -0.6,
        "r_stop": 0.0,
        "r_collision": 0.0,
        "r_offroad": 0.0,
    }
    assert reward_for(speed=5.0)["r_speed"] == 5.0  # at v_des: still v
    assert reward_for(speed=6.5)["r_speed"] == pytest.approx(-1.5)  # above: -(v - v_des)
    assert reward_for(lateral_offset=-0.7)["r_lane"] == pytest.approx(-0.7)
    assert reward_for(accel_lat=2.0)["r_smooth"] == pytest.approx(-1.0)
    assert reward_for(speed=0.05, d_front=10.5)["r_stop"] == -1.0
    assert reward_for(speed=0.05, d_front=10.0)["r_stop"] == 0.0  # gap must exceed 10 m
    assert reward_for(speed=0.1, d_front=50.0)["r_stop"] == 0.0  # speed must be below 0.1
    assert reward_for(collision=True)["r_collision"] == -100.0
    assert reward_for(offroad=True)["r_offroad"] == -100.0
    terms = reward_for(speed=0.0, d_front=80.0, collision=True, offroad=True)
    assert total_reward(terms) == pytest.approx(0.0 - 0.4 - 0.6 - 1.0 - 100.0 - 100.0)


def test_env_reward_is_the_sum_of_reported_terms(env: DrivingEnv) -> None:
    for _, reward, info in drive(env, seed=4, steps=30)[1:]:
        assert reward == pytest.approx(sum(info[name] for name in REWARD_TERMS))
        assert info["r_speed"] == pytest.approx(
            info["speed"] if info["speed"] <= 5.0 else 5.0 - info["speed"]
        )
        assert info["r_lane"] == pytest.approx(-info["lateral_deviation"])
        assert info["r_smooth"] == pytest.approx(-0.5 * abs(info["accel_lat"]))


# -- termination and truncation ----------------------------------------------------------------


def test_collision_terminates_with_penalty(env: DrivingEnv) -> None:
    env.reset(seed=7)
    ego = env.ego
    lane = env.network.get_lane(env.route_lane)
    s, _ = lane.local_coordinates(ego.position)
    blocker = TownVehicle(env.road, lane.position(s + 9.0, 0.0), lane.heading_at(s + 9.0), 0.0)
    blocker.target_speed = 0.0
    env.road.vehicles.append(blocker)
    for _ in range(40):
        _, reward, terminated, truncated, info = env.step([1.0, 0.0])
        if terminated:
            break
    assert terminated and not truncated
    assert info["crashed"] and info["r_collision"] == -100.0 and not info["success"]
    assert reward <= -100.0 + 10.0


def test_offroad_terminates_with_penalty(env: DrivingEnv) -> None:
    env.reset(seed=8)
    for _ in range(100):
        _, _, terminated, _, info = env.step([0.3, 1.0])
        if terminated:
            break
    assert terminated and info["offroad"] and info["r_offroad"] == -100.0


def test_truncation_at_max_steps_is_success() -> None:
    short = DrivingEnv(WorldConfig(map="town03", vehicles=20, max_steps=25))
    steps = drive(short, seed=2, steps=100)
    assert len(steps) == 26
    last_info = steps[-1][2]
    assert last_info["success"] and last_info["episode_step"] == 25
    assert last_info["progress"] > 25 * 0.1 * 2.0  # moved at > 2 m/s on average


def test_random_policies_drive_worse_than_the_expert() -> None:
    """Uniform actions barely move the car; exploration drives on but departs from the expert."""
    env = DrivingEnv(WorldConfig(map="town03", vehicles=40))
    seeds = range(4)
    expert = [run_episode(env, ExpertPolicy(), seed=s, max_steps=250) for s in seeds]
    uniform = [run_episode(env, UniformRandomPolicy(), seed=s, max_steps=250) for s in seeds]
    explore = [run_episode(env, ExplorationPolicy(), seed=s, max_steps=250) for s in seeds]
    expert_distance = np.mean([e.distance for e in expert])
    assert all(e.success or e.steps == 250 for e in expert)
    assert not any(e.crashed or e.offroad for e in expert)
    assert np.mean([e.distance for e in uniform]) < 0.3 * expert_distance
    assert np.mean([e.distance for e in explore]) > 0.4 * expert_distance
    assert np.mean([e.episode_return for e in explore]) < np.mean(
        [e.episode_return for e in expert]
    )


# -- determinism -------------------------------------------------------------------------------


def episode_digest(map_name: str, seed: int, steps: int) -> str:
    env = DrivingEnv(WorldConfig(map=map_name, vehicles=40))
    digest = hashlib.sha256()
    for obs, reward, info in drive(env, seed=seed, steps=steps):
        digest.update(obs.tobytes())
        digest.update(np.float64(reward).tobytes())
        digest.update(
            json.dumps(
                {k: v for k, v in info.items() if isinstance(v, (int, float, bool))}, sort_keys=True
            ).encode()
        )
        digest.update(np.asarray([v.position for v in env.road.vehicles]).tobytes())
    return digest.hexdigest()


@pytest.mark.parametrize("map_name", ["town03", "town05"])
def test_same_seed_same_episode_across_processes(map_name: str) -> None:
    here = episode_digest(map_name, seed=21, steps=60)
    assert episode_digest(map_name, seed=21, steps=60) == here
    assert episode_digest(map_name, seed=22, steps=60) != here
    code = (
        "from tests.test_world_env import episode_digest;"
        f"print(episode_digest({map_name!r}, 21, 60))"
    )
    other = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONHASHSEED": "123", "PATH": "/usr/bin:/bin"},
        cwd=Path(__file__).resolve().parents[1],
    )
    assert other.stdout.strip() == here


def test_episodes_start_at_varied_places(env: DrivingEnv) -> None:
    starts = {tuple(np.round(env.reset(seed=seed)[1]["position"], 1)) for seed in range(8)}
    assert len(starts) >= 6


# -- registration and bad input ----------------------------------------------------------------


@pytest.mark.parametrize("map_name", ["town03", "town05"])
def test_registered_ids_make_the_maps(map_name: str) -> None:
    made = gym.make(ENV_IDS[map_name], vehicles=20)
    obs, _ = made.reset(seed=0)
    assert obs.shape == (OBS_DIM,)
    assert made.unwrapped.world.map == map_name and made.unwrapped.world.vehicles == 20
    assert len(made.unwrapped.road.vehicles) == 21  # constant: background + ego
    made.close()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"map": "town99"}, "map"),
        ({"vehicles": 0}, "vehicles"),
        ({"vehicles": -5}, "vehicles"),
        ({"vehicles": 2.5}, "vehicles"),
        ({"max_steps": 0}, "max_steps"),
        ({"simulation_frequency": 15}, "simulation_frequency"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_config_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        DrivingEnv(**kwargs)


@pytest.mark.parametrize(
    "action", [np.zeros(3), np.zeros((2, 1)), [np.nan, 0.0], [0.0, np.inf], "fast", None]
)
def test_bad_action_names_the_field(env: DrivingEnv, action: object) -> None:
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def test_out_of_range_action_is_clipped(env: DrivingEnv) -> None:
    env.reset(seed=0)
    _, _, _, _, info = env.step([5.0, -3.0])
    assert info["throttle"] == 1.0 and info["steer"] == -1.0
