"""The paper's driving MDP as a gymnasium environment on highway-env.

A closed town map (town03 for training, town05 unseen) with a constant number of background
vehicles, continuous [longitudinal, steering] actions, the 307-dim ego-frame observation and the
paper's reward with every term reported in `info`.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.kinematics import Vehicle

from didrive.data.layout import OBS_DIM, ROUTE_WAYPOINTS
from didrive.platform.world import collisions, maps, scenarios, traffic
from didrive.platform.world.config import WorldConfig
from didrive.platform.world.fast_road import FastRoad, FastRoadNetwork
from didrive.platform.world.lidar import ego_lidar, ego_lidar_reference
from didrive.platform.world.observation import (
    EgoMotion,
    FrontVehicle,
    RouteTracker,
    assemble_observation,
    find_front_vehicle,
    lane_errors,
    nearest_order,
    route_waypoints,
    to_ego_frame,
    vehicles_block,
)
from didrive.platform.world.reward import RewardInputs, reward_terms, total_reward

ROUTE_PLAN_LENGTH = 1500.0
"""Metres of route planned ahead at reset; extended whenever fewer than ROUTE_MIN_AHEAD remain."""
ROUTE_MIN_AHEAD = 300.0
EGO_CLEARANCE = 25.0
"""No background vehicle is placed closer than this to the ego's start [m]."""


class EgoVehicle(Vehicle):
    """The controlled car: a kinematic bicycle whose speed never goes below zero.

    highway-env's continuous-action ego has MIN_SPEED = -40, so hard braking drives it backwards;
    here the speed is clamped at 0 (a stop, not a reverse gear).
    """

    MIN_SPEED = 0.0
    MAX_SPEED = 20.0
    speed: float  # set by highway-env's untyped Vehicle.__init__
    MAX_ACCELERATION = 3.0
    """Acceleration at longitudinal action +1 [m/s^2]."""
    MAX_BRAKING = 6.0
    """Deceleration at longitudinal action -1 [m/s^2]."""
    MAX_STEERING = np.pi / 6
    """Front-wheel angle at steering action +-1 [rad]."""

    def apply_action(self, action: np.ndarray) -> None:
        longitudinal, steer = float(action[0]), float(action[1])
        scale = self.MAX_ACCELERATION if longitudinal >= 0 else self.MAX_BRAKING
        self.act({"acceleration": longitudinal * scale, "steering": steer * self.MAX_STEERING})

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = min(max(float(self.speed), self.MIN_SPEED), self.MAX_SPEED)


def validate_action(action: Any) -> np.ndarray:
    """A finite [longitudinal, steering] pair, clipped to [-1, 1]^2; ValueError otherwise."""
    try:
        array = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"action: expected 2 numbers [longitudinal, steering] ({error})") from None
    if array.shape != (2,):
        raise ValueError(
            f"action: expected shape (2,) [longitudinal, steering], got shape {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"action: must be finite, got {array.tolist()}")
    return np.clip(array, -1.0, 1.0)


class DrivingEnv(AbstractEnv):
    """Closed-loop driving on a town map; see WorldConfig for every setting."""

    ego: EgoVehicle
    route: RouteTracker
    route_lane: LaneIndex
    """The route lane the ego is on (see RouteTracker.locate)."""
    last_observation: np.ndarray
    """What the last reset or step returned (where a branch restored from a snapshot starts)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        config: WorldConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        self.world = with_overrides(config or WorldConfig(), overrides)
        self._network: RoadNetwork | None = None
        self.end_cause = collisions.EndCause()
        """What ended the episode (collisions.NONE while it runs or when it ran to the end)."""
        self.front_vehicle = FrontVehicle(gap=0.0, closing_speed=0.0)
        self.scenario: scenarios.ScenarioSpec | None = None
        """The staged scenario of this episode (reset(options={"scenario": spec})), or None."""
        self.scenario_cleared = False
        """Whether the ego has passed the staged scenario's clear point (latched)."""
        self.max_episode_steps = self.world.max_steps
        """This episode's horizon: the world's, or the staged scenario's."""
        # AbstractEnv.__init__ calls reset(), which builds the scene: ego, route and route lane
        # exist from here on.
        super().__init__(config=self._highway_config(), render_mode=render_mode)

    def _highway_config(self) -> dict[str, Any]:
        return {
            "simulation_frequency": self.world.simulation_frequency,
            "policy_frequency": self.world.policy_frequency,
            "screen_width": 640,
            "screen_height": 640,
            "centering_position": [0.5, 0.5],
            "scaling": 4.0,
            "offscreen_rendering": True,
            "show_trajectories": False,
            "render_agent": True,
        }

    # -- gymnasium API -------------------------------------------------------------------------

    def define_spaces(self) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """A new episode: a random scene drawn from `seed`, or the staged scenario
        `options={"scenario": spec}` (a scenarios.ScenarioSpec for this env's map; its own seed
        draws the background traffic and route beyond the fixed part, so `seed` must be None,
        and its horizon replaces WorldConfig.max_steps for the episode)."""
        scenario = self._scenario_option(seed, options)
        gym.Env.reset(self, seed=seed if scenario is None else scenario.seed)
        self.scenario = scenario
        self.scenario_cleared = False
        self.max_episode_steps = self.world.max_steps if scenario is None else scenario.horizon
        self.time = self.steps = 0
        self.episode_step = 0
        self.done = False
        self.end_cause = collisions.EndCause()
        self._build_scene()
        self._prev_action = np.zeros(2)
        self._progress = 0.0
        self._step_progress = 0.0
        obs, info = self._observe(self._motion(prev_speed=self.ego.speed, prev_heading=None))
        self._mark_scenario(info)
        self.last_observation = obs
        return obs, info

    def _scenario_option(self, seed: int | None, options: dict | None
                         ) -> scenarios.ScenarioSpec | None:
        if not options:
            return None
        unknown = sorted(set(options) - {"scenario"})
        if unknown:
            raise ValueError(f"options: unknown key(s) {unknown}; the only option is 'scenario'")
        spec = options["scenario"]
        if not isinstance(spec, scenarios.ScenarioSpec):
            raise ValueError(f"options['scenario']: expected a ScenarioSpec, got "
                             f"{type(spec).__name__}")
        if spec.map != self.world.map:
            raise ValueError(f"options['scenario']: a {spec.map} scenario, this env's map is "
                             f"{self.world.map}")
        if seed is not None:
            raise ValueError("seed: a staged scenario carries its own seed (ScenarioSpec.seed); "
                             f"pass seed=None, got {seed}")
        scenarios.validate_on_network(spec, self.network)
        return spec

    def _mark_scenario(self, info: dict) -> None:
        """Latch whether the ego passed the scenario's clear point; report it in `info`."""
        if self.scenario is None:
            return
        if not self.scenario_cleared:
            self.scenario_cleared = scenarios.passed_clear_point(
                self.scenario, self.network, self.ego.position, self.ego.lane_index)
        info["scenario_cleared"] = self.scenario_cleared

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = validate_action(action)
        prev_position = self.ego.position.copy()
        prev_speed, prev_heading = self.ego.speed, self.ego.heading
        self.ego.apply_action(action)
        frames = self.world.simulation_frequency // self.world.policy_frequency
        for _ in range(frames):
            self.road.act()
            self.road.step(1.0 / self.world.simulation_frequency)
            self.steps += 1
            if self.ego.crashed and not self.end_cause.recorded:
                self.end_cause = collisions.collision_cause(self.ego, self.road)  # at impact
        self.time += self.world.dt
        self.episode_step += 1
        self._prev_action = action
        self._advance_progress(prev_position)
        motion = self._motion(prev_speed=prev_speed, prev_heading=prev_heading)
        obs, info = self._observe(motion)
        terminated = bool(info["crashed"] or info["offroad"])
        if info["offroad"] and not self.end_cause.recorded:  # _observe read the cause before
            self.end_cause = collisions.offroad_cause(motion.speed)
            info.update(self.end_cause.info())
        truncated = bool(not terminated and self.episode_step >= self.max_episode_steps)
        info["success"] = truncated
        self._mark_scenario(info)
        self.done = terminated or truncated
        self.last_observation = obs
        return obs, info["reward"], terminated, truncated, info

    @property
    def progress(self) -> float:
        """Metres driven along the route since the episode's start."""
        return self._progress

    # -- branching -----------------------------------------------------------------------------

    def snapshot(self) -> WorldSnapshot:
        """The whole mutable state of the world now: every vehicle (its lane, route, timers,
        action), the road with the fast simulator's state, the one numpy generator that drives
        every random choice of the world, the ego's route and every counter. Restoring it and
        stepping with the same actions replays the same trajectory bit for bit. A policy's own
        state (its generator, an exploration policy's noise) is the caller's to branch."""
        return WorldSnapshot(self.world, self._copy_state(
            {name: getattr(self, name) for name in _BRANCHED_STATE}))

    def restore(self, snapshot: WorldSnapshot) -> None:
        """Put the world back into `snapshot`'s state (a copy of it: restore as often as
        needed); ValueError for a snapshot of another world configuration."""
        if snapshot.world != self.world:
            raise ValueError(f"restore: the snapshot is of {snapshot.world}, this env is "
                             f"{self.world}")
        for name, value in self._copy_state(snapshot.state).items():
            setattr(self, name, value)

    def _copy_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """A deep copy that shares the road network and its lanes (they never change)."""
        network = self.network
        memo: dict[int, Any] = {id(network): network}
        memo.update((id(lane), lane) for lane in network.lanes_list())
        return copy.deepcopy(state, memo)

    # -- scene ---------------------------------------------------------------------------------

    @property
    def network(self) -> RoadNetwork:
        if self._network is None:
            network_cls = FastRoadNetwork if self.world.fast else RoadNetwork
            self._network = maps.build_network(self.world.map, network_cls=network_cls)
        return self._network

    def _build_scene(self) -> None:
        road_cls = FastRoad if self.world.fast else Road
        self.road = road_cls(
            network=self.network,
            np_random=self.np_random,
            record_history=False,
            neighbour_vehicles_connected_lanes=True,
        )
        if self.scenario is not None:
            self._stage(self.scenario)
            return
        start_lane, longitudinal = maps.start_pose(self.network, self.np_random)
        lane = self.network.get_lane(start_lane)
        speed = float(self.np_random.uniform(0.5, 0.9) * self.world.reward.v_des)
        self.ego = EgoVehicle(
            self.road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed
        )
        self.road.vehicles.append(self.ego)
        self.controlled_vehicles = [self.ego]
        route = maps.plan_route(self.network, start_lane, self.np_random, ROUTE_PLAN_LENGTH)
        self.route = RouteTracker(self.network, route)
        traffic.populate_traffic(
            self.road,
            self.world.vehicles,
            self.np_random,
            keep_clear=[(self.ego.position.copy(), EGO_CLEARANCE)],
            vehicle_cls=traffic.VEHICLE_CLASSES[self.world.traffic],
            target_speeds=self.world.background_speeds or traffic.TownVehicle.TARGET_SPEED_RANGE,
        )

    def _stage(self, spec: scenarios.ScenarioSpec) -> None:
        """The scenario's scene: the ego on its fixed route, the staged vehicles, then the
        background traffic (clear of the ego and of the conflict point) drawn from the seed."""
        start = spec.route[0]
        lane = self.network.get_lane(start)
        self.ego = EgoVehicle(self.road, lane.position(spec.ego_position, 0.0),
                              lane.heading_at(spec.ego_position), spec.ego_speed)
        self.road.vehicles.append(self.ego)
        self.controlled_vehicles = [self.ego]
        route = maps.plan_route(self.network, start, self.np_random, ROUTE_PLAN_LENGTH,
                                fixed=spec.route[1:])
        self.route = RouteTracker(self.network, route)
        for staged in spec.vehicles:
            self.road.vehicles.append(scenarios.staged_vehicle(self.road, staged))
        keep_clear = [(self.ego.position.copy(), EGO_CLEARANCE),
                      (scenarios.conflict_position(spec, self.network), spec.background_clearance)]
        traffic.populate_traffic(
            self.road, spec.background, self.np_random, keep_clear=keep_clear,
            vehicle_cls=traffic.VEHICLE_CLASSES[self.world.traffic],
            target_speeds=spec.background_speeds)

    def _keep_route(self) -> None:
        """Follow the ego along its route; replan from wherever it is when it leaves the route."""
        located = self.route.locate(self.ego.position, self.ego.lane_index)
        if located is None:
            fresh = maps.plan_route(
                self.network, self.ego.lane_index, self.np_random, ROUTE_PLAN_LENGTH
            )
            self.route = RouteTracker(self.network, fresh)
            self.route_lane = self.ego.lane_index
            return
        self.route_lane = located
        if self.route.remaining_length() < ROUTE_MIN_AHEAD:
            last = self.route.route[-1]
            self.route.extend(
                maps.plan_route(self.network, last, self.np_random, ROUTE_PLAN_LENGTH)
            )

    # -- sensing -------------------------------------------------------------------------------

    def route_pieces(self, horizon: float) -> list[tuple[AbstractLane, float]]:
        """(lane, offset) pairs covering `horizon` metres along the route (see RouteTracker)."""
        lane = self.network.get_lane(self.route_lane)
        longitudinal, _ = lane.local_coordinates(self.ego.position)
        return self.route.lanes_ahead(self.route_lane, longitudinal, horizon)

    def _motion(self, prev_speed: float, prev_heading: float | None) -> EgoMotion:
        ego, dt = self.ego, self.world.dt
        yaw_rate = 0.0 if prev_heading is None else wrap_to_pi(ego.heading - prev_heading) / dt
        return EgoMotion(
            speed=float(ego.speed),
            accel_long=float((ego.speed - prev_speed) / dt),
            accel_lat=float(ego.speed * yaw_rate),
            yaw_rate=float(yaw_rate),
            steering=float(ego.action["steering"]),
            prev_throttle=float(self._prev_action[0]),
            prev_steer=float(self._prev_action[1]),
        )

    def _advance_progress(self, prev_position: np.ndarray) -> None:
        lane = self.ego.lane
        s, _ = lane.local_coordinates(self.ego.position)
        heading = lane.heading_at(s)
        step = float(np.dot(self.ego.position - prev_position, [np.cos(heading), np.sin(heading)]))
        self._step_progress = max(0.0, step)
        self._progress += self._step_progress

    def _observe(self, motion: EgoMotion) -> tuple[np.ndarray, dict]:
        ego, world = self.ego, self.world
        self._keep_route()
        others = [v for v in self.road.vehicles if v is not ego]
        positions = np.array([v.position for v in others]).reshape(-1, 2)
        horizon = max(world.front_range, world.waypoint_spacing * ROUTE_WAYPOINTS)
        pieces = self.route_pieces(horizon)
        front = find_front_vehicle(ego, others, positions, pieces, world.front_range)
        self.front_vehicle = front
        lateral_offset, heading_error = lane_errors(pieces[0][0], ego.position, ego.heading)
        lidar_fn = ego_lidar if world.fast else ego_lidar_reference
        lidar = lidar_fn(
            ego.position,
            ego.heading,
            ego.velocity,
            others + list(self.road.objects),
            max_range=world.lidar_range,
        )
        nearest = nearest_order(ego.position, positions, radius=world.vehicle_range)
        vehicles = vehicles_block(  # velocities of the selected vehicles only
            ego.position,
            ego.heading,
            ego.velocity,
            positions[nearest],
            np.array([others[i].velocity for i in nearest.tolist()]).reshape(-1, 2),
            radius=world.vehicle_range,
        )
        waypoints = route_waypoints(pieces, world.waypoint_spacing)
        obs = assemble_observation(
            motion,
            front,
            lateral_offset,
            heading_error,
            lidar,
            vehicles,
            to_ego_frame(waypoints, ego.position, ego.heading),
        )
        offroad = not ego.on_road
        terms = reward_terms(
            RewardInputs(
                speed=motion.speed,
                lateral_offset=lateral_offset,
                accel_lat=motion.accel_lat,
                d_front=front.gap,
                collision=bool(ego.crashed),
                offroad=offroad,
            ),
            world.reward,
        )
        info = self._info_dict(motion, front, lateral_offset, heading_error, lidar, terms)
        info["offroad"] = offroad
        return obs, info

    def _info_dict(
        self,
        motion: EgoMotion,
        front: FrontVehicle,
        lateral_offset: float,
        heading_error: float,
        lidar: np.ndarray,
        terms: dict[str, float],
    ) -> dict[str, Any]:
        ego = self.ego
        return {
            "reward": total_reward(terms),
            **terms,
            "crashed": bool(ego.crashed),
            "success": False,
            "episode_step": self.episode_step,
            "progress": self._progress,
            "step_progress": self._step_progress,
            "speed": motion.speed,
            "lateral_deviation": abs(lateral_offset),
            "heading_error": heading_error,
            "accel_lat": motion.accel_lat,
            "ttc": front.ttc,
            "d_front": front.gap,
            "delta_v": front.closing_speed,
            "throttle": float(self._prev_action[0]),
            "steer": float(self._prev_action[1]),
            "min_lidar": float(np.min(lidar[:, 0])),
            "risk_inputs": np.array(
                [motion.speed, abs(lateral_offset), front.gap, front.closing_speed],
                dtype=np.float32,
            ),
            "position": ego.position.copy(),
            "lane_index": self.route_lane,
            **self.end_cause.info(),
        }


_BRANCHED_STATE: tuple[str, ...] = (
    "road", "ego", "controlled_vehicles", "route", "route_lane", "time", "steps",
    "episode_step", "done", "_prev_action", "_progress", "_step_progress", "end_cause",
    "front_vehicle", "_np_random", "last_observation", "scenario", "scenario_cleared",
    "max_episode_steps",
)
"""DrivingEnv attributes that change while an episode runs (copied together, so that the road's
generator stays the env's and the ego stays one of the road's vehicles)."""


@dataclass(frozen=True)
class WorldSnapshot:
    """A DrivingEnv's state at one step (DrivingEnv.snapshot / restore)."""

    world: WorldConfig
    state: dict[str, Any]


def with_overrides(config: WorldConfig, overrides: dict[str, Any]) -> WorldConfig:
    """WorldConfig with keyword overrides; unknown names raise ValueError naming them."""
    if not overrides:
        return config
    unknown = set(overrides) - {f.name for f in dataclasses.fields(WorldConfig)}
    if unknown:
        raise ValueError(f"WorldConfig: unknown field(s) {sorted(unknown)}")
    return dataclasses.replace(config, **overrides)
