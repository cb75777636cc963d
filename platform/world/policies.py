"""Behaviour policies behind one interface: the privileged expert and random exploration.

Both produce the environment's continuous [longitudinal, steering] action in [-1, 1]^2. The
expert reads the simulator (route, surrounding vehicles) the way CARLA's autopilot does; learned
policies read only the observation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from highway_env import utils

if TYPE_CHECKING:
    from didrive.platform.world.env import DrivingEnv


class DrivingPolicy(Protocol):
    """What collectors and evaluators call: reset once per episode, then act every step."""

    name: str

    def reset(self, env: DrivingEnv, seed: int) -> None: ...

    def act(self, observation: np.ndarray, env: DrivingEnv) -> np.ndarray: ...


@dataclass(frozen=True)
class ExpertConfig:
    """IDM longitudinal control, a pure-pursuit lane follower and conflict-aware yielding."""

    target_speed: float = 4.6
    """Cruise speed [m/s], kept under the reward's v_des (5 m/s) with margin."""
    time_headway: float = 1.5
    """IDM desired time gap [s]."""
    min_gap: float = 4.0
    """IDM jam distance [m]."""
    max_accel: float = 2.0
    comfort_brake: float = 3.0
    delta: float = 4.0
    tau_pursuit: float = 0.1
    """Look-ahead time of the heading reference [s] (highway-env's ControlledVehicle value)."""
    kp_lateral: float = 1.0 / 0.6
    kp_heading: float = 1.0 / 0.2
    conflict_horizon: float = 4.0
    """How far ahead [s] constant-velocity predictions are checked for crossing conflicts."""
    conflict_radius: float = 5.0
    """Predicted centre distance [m] that counts as a conflict."""
    conflict_margin: float = 6.0
    """Stop this far [m] before the predicted conflict point."""
    prediction: str = "straight"
    """How other vehicles' positions are predicted: "straight", at constant velocity along
    their heading (every dataset's expert so far), or "route", at constant speed along the
    lanes each background vehicle has planned (`TownVehicle.route`, ROUTE_HORIZON metres
    ahead), which follows a curve or a turn where a straight line leaves it (on a 25 m arc, 20 m
    of travel departs about 7.6 m from the line, beyond `conflict_radius`)."""

    def __post_init__(self) -> None:
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction: one of {list(PREDICTIONS)}, got {self.prediction!r}")


PREDICTIONS: tuple[str, ...] = ("straight", "route")


def idm_acceleration(speed: float, gap: float, closing_speed: float, config: ExpertConfig) -> float:
    """Intelligent Driver Model acceleration [m/s^2] for a gap [m] and a closing speed [m/s]."""
    free_road = 1.0 - (max(speed, 0.0) / config.target_speed) ** config.delta
    desired = (
        config.min_gap
        + speed * config.time_headway
        + speed * closing_speed / (2.0 * np.sqrt(config.max_accel * config.comfort_brake))
    )
    interaction = (max(desired, 0.0) / max(gap, 0.1)) ** 2
    return float(config.max_accel * (free_road - interaction))


class ExpertPolicy:
    """Route-following IDM/pure-pursuit driver that yields to predicted crossing conflicts."""

    name = "expert"

    def __init__(self, config: ExpertConfig | None = None) -> None:
        self.config = config or ExpertConfig()

    def reset(self, env: DrivingEnv, seed: int) -> None:
        """The expert is deterministic; nothing to reset."""

    def act(self, observation: np.ndarray, env: DrivingEnv) -> np.ndarray:
        ego = env.ego
        pieces = env.route_pieces(horizon=80.0)
        steering = self._steering(env, pieces)
        front = env.front_vehicle
        acceleration = idm_acceleration(ego.speed, front.gap, front.closing_speed, self.config)
        conflict_gap = self._conflict_gap(env, pieces)
        if conflict_gap is not None:
            acceleration = min(
                acceleration, idm_acceleration(ego.speed, conflict_gap, ego.speed, self.config)
            )
        return np.array(
            [self._longitudinal_action(acceleration, env), steering / ego.MAX_STEERING]
        ).clip(-1.0, 1.0)

    @staticmethod
    def _longitudinal_action(acceleration: float, env: DrivingEnv) -> float:
        ego = env.ego
        scale = ego.MAX_ACCELERATION if acceleration >= 0 else ego.MAX_BRAKING
        return acceleration / scale

    def _steering(self, env: DrivingEnv, pieces: list) -> float:
        """highway-env's lane-following law (ControlledVehicle.steering_control) along the route."""
        ego, config = env.ego, self.config
        lane, offset = pieces[0]
        s, lateral = lane.local_coordinates(ego.position)
        ahead = max(ego.speed, 1.0) * config.tau_pursuit
        future_heading = heading_along(pieces, s + offset + ahead)
        lateral_speed = -config.kp_lateral * lateral
        heading_command = np.arcsin(np.clip(lateral_speed / utils.not_zero(ego.speed), -1, 1))
        heading_ref = future_heading + np.clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate = config.kp_heading * utils.wrap_to_pi(heading_ref - ego.heading)
        speed = max(ego.speed, 1.0)
        slip = np.arcsin(np.clip(ego.LENGTH / 2 / speed * heading_rate, -1, 1))
        steering = np.arctan(2 * np.tan(slip))
        return float(np.clip(steering, -ego.MAX_STEERING, ego.MAX_STEERING))

    def _conflict_gap(self, env: DrivingEnv, pieces: list) -> float | None:
        """Distance to stop short of the first predicted conflict with any nearby vehicle.

        Background vehicles never yield, so the expert predicts every vehicle within reach at
        constant velocity and its own position along the route at cruise speed, and treats the
        first predicted encounter as a standing obstacle. Vehicles behind the ego in its own lane
        are left to their car-following model.
        """
        config, ego = self.config, env.ego
        times = np.arange(0.25, config.conflict_horizon + 1e-9, 0.25)
        ego_speed = max(ego.speed, 2.0)
        reach = ego_speed * config.conflict_horizon + 2 * config.conflict_radius
        others = [v for v in env.road.vehicles if v is not ego]
        if not others:
            return None
        positions = np.array([v.position for v in others])
        distance = np.hypot(*(positions - ego.position).T)
        candidates = np.flatnonzero(distance < reach + 8.0 * config.conflict_horizon)
        if not len(candidates):
            return None
        lane, offset = pieces[0]
        s_ego = lane.local_coordinates(ego.position)[0] + offset
        travel = ego_speed * times
        ego_path = np.array([position_along(pieces, s_ego + d) for d in travel])
        # All candidates' predictions at once (the same elementwise arithmetic as one by one);
        # only candidates with a predicted encounter need the behind-in-my-lane test.
        velocities = np.array([others[i].velocity for i in candidates.tolist()])
        predicted = positions[candidates][:, None, :] + velocities[:, None, :] * times[:, None]
        if config.prediction == "route":
            for row, index in enumerate(candidates.tolist()):
                along = route_prediction(others[index], env.network, times)
                if along is not None:
                    predicted[row] = along
        offsets = predicted - ego_path
        close = np.hypot(offsets[..., 0], offsets[..., 1]) < config.conflict_radius
        for row in np.flatnonzero(close.any(axis=1)).tolist():
            other = others[candidates[row]]
            s_other, lat_other = lane.local_coordinates(other.position)
            if s_other + offset < s_ego and abs(lat_other) < lane.width_at(s_other) / 2:
                continue
            first = int(np.argmax(close[row]))
            return float(max(0.0, travel[first] - config.conflict_margin))
        return None


def route_prediction(vehicle: Any, network: Any, times: np.ndarray) -> np.ndarray | None:
    """(len(times), 2) positions of `vehicle` driving on at its current speed along its planned
    lanes (a background vehicle's `route`: its lane, then the roads after it, the same lane id
    where the road has it); past the plan's end, straight on from its last lane's end. None for
    a vehicle without a plan (a staged or parked one)."""
    route = getattr(vehicle, "route", None)
    lane_index = getattr(vehicle, "lane_index", None)
    if not route or lane_index is None:
        return None
    lane = network.get_lane(lane_index)
    pieces = [(lane, -float(lane.local_coordinates(vehicle.position)[0]))]
    covered = pieces[0][0].length + pieces[0][1]
    roads = [(a, b) for a, b, _ in route]
    after = roads.index(lane_index[:2]) + 1 if lane_index[:2] in roads else len(roads)
    for start, end, lane_id in route[after:]:
        lanes = network.graph[start][end]
        chosen = lane_index[2] if lane_index[2] < len(lanes) else (lane_id or 0)
        pieces.append((lanes[min(chosen, len(lanes) - 1)], covered))
        covered += pieces[-1][0].length
    travel = max(float(vehicle.speed), 0.0) * times
    return np.array([position_along(pieces, d) for d in travel])


def _piece_at(pieces: list, distance: float) -> tuple:
    for lane, offset in pieces:
        if distance - offset <= lane.length:
            return lane, distance - offset
    lane, offset = pieces[-1]
    return lane, distance - offset


def heading_along(pieces: list, distance: float) -> float:
    """Lane heading at `distance` metres (in the pieces' frame) along the route."""
    lane, s = _piece_at(pieces, distance)
    return float(lane.heading_at(s))


def position_along(pieces: list, distance: float) -> np.ndarray:
    lane, s = _piece_at(pieces, distance)
    return lane.position(s, 0.0)


class UniformRandomPolicy:
    """Independent uniform actions in [-1, 1]^2, seeded per episode.

    The textbook random policy: it leaves the road within a few seconds, so on its own it shows
    little beyond the first second of an episode (see ExplorationPolicy).
    """

    name = "uniform_random"

    def __init__(self) -> None:
        self._rng = np.random.default_rng(0)

    def reset(self, env: DrivingEnv, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray, env: DrivingEnv) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=2)


@dataclass(frozen=True)
class ExplorationConfig:
    """Random exploration around the expert: correlated noise plus sustained random manoeuvres.

    Pure uniform actions leave the road within 1.5-4.5 s and teach nothing about recovering.
    This policy drives like the expert under Ornstein-Uhlenbeck noise and, at random moments,
    hands control to a random constant action held for a random time (a swerve, a hard brake,
    a burst of throttle) before the expert takes over again. Episodes then contain near-misses,
    collisions, off-road exits and recoveries while still covering useful distance.

    Each episode draws an intensity k from `intensity_levels`: its manoeuvres start k times as
    often and steer up to sqrt(k) times as hard. Mild episodes stay close to the expert, wild
    ones leave the road early, so even short (175-step) episodes carry the −100 tail. Measured on
    town03, 175-step episodes, 30 seeds each at 20 and 60 vehicles: off-road 13 % with levels
    (1, 2, 4) against 3 % with a single level 1, distance 60-63 m against 70-72 m (expert 78 m).
    """

    noise_scale: float = 0.2
    """Stationary standard deviation of the OU noise added to the expert's action."""
    noise_theta: float = 0.15
    """OU mean reversion per step (correlation time ~ 1/theta steps)."""
    burst_rate: float = 0.02
    """Probability per step of starting a random manoeuvre."""
    burst_steps: tuple[int, int] = (3, 16)
    """Range of a manoeuvre's length in steps (0.3-1.5 s at 10 Hz)."""
    burst_steer_max: float = 0.35
    """Largest steering action of a manoeuvre (full lock for a second always leaves the road)."""
    intensity_levels: tuple[float, ...] = (1.0, 2.0, 4.0)
    """Per-episode intensities k, drawn uniformly: burst rate × k, steering bound × sqrt(k)."""


class ExplorationPolicy:
    """The expert under correlated noise and random sustained manoeuvres (see ExplorationConfig)."""

    name = "random"

    def __init__(
        self, config: ExplorationConfig | None = None, expert: ExpertPolicy | None = None
    ) -> None:
        self.config = config or ExplorationConfig()
        self.expert = expert or ExpertPolicy()
        self._rng = np.random.default_rng(0)
        self._noise = np.zeros(2)
        self._burst_left = 0
        self._burst_action = np.zeros(2)
        self._intensity = 1.0

    def reset(self, env: DrivingEnv, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._noise = np.zeros(2)
        self._burst_left = 0
        self._intensity = float(self._rng.choice(self.config.intensity_levels))
        self.expert.reset(env, seed)

    def act(self, observation: np.ndarray, env: DrivingEnv) -> np.ndarray:
        config = self.config
        expert_action = self.expert.act(observation, env)
        if self._burst_left == 0 and self._rng.random() < config.burst_rate * self._intensity:
            self._burst_left = int(self._rng.integers(config.burst_steps[0], config.burst_steps[1]))
            steer_max = min(1.0, config.burst_steer_max * float(np.sqrt(self._intensity)))
            self._burst_action = np.array(
                [self._rng.uniform(-1.0, 1.0), self._rng.uniform(-steer_max, steer_max)]
            )
        if self._burst_left > 0:
            self._burst_left -= 1
            return self._burst_action.copy()
        sigma = config.noise_scale * np.sqrt(2 * config.noise_theta)
        self._noise += -config.noise_theta * self._noise + sigma * self._rng.standard_normal(2)
        return np.clip(expert_action + self._noise, -1.0, 1.0)


class StoppedPolicy:
    """Brakes to a standstill at once and stays there, wheels straight: a reference row.

    The most cautious driver there is. In a world that does not punish caution it is never hit
    from behind; success (no collision or off-road in the horizon) is then the share of
    episodes where nobody runs into it from the side, and its return shows the stop penalty.
    """

    name = "stopped"

    def reset(self, env: DrivingEnv, seed: int) -> None:
        del env, seed

    def act(self, observation: np.ndarray, env: DrivingEnv) -> np.ndarray:
        del observation, env
        return np.array([-1.0, 0.0])


class RoutePredictingExpert(ExpertPolicy):
    """The expert predicting other vehicles along their planned lanes (ExpertConfig.prediction
    "route"): a reference row to measure that prediction against the straight-line one."""

    name = "expert_route"

    def __init__(self, config: ExpertConfig | None = None) -> None:
        super().__init__(dataclasses.replace(config or ExpertConfig(), prediction="route"))


POLICIES = {"expert": ExpertPolicy, "random": ExplorationPolicy, "uniform": UniformRandomPolicy,
            "stopped": StoppedPolicy, "expert_route": RoutePredictingExpert}
"""Policies by name, as the CLI and the collectors refer to them."""


def make_policy(name: str) -> DrivingPolicy:
    """A fresh policy by name; ValueError naming the field for unknown names."""
    if name not in POLICIES:
        raise ValueError(f"policy: unknown policy {name!r}; choose one of {sorted(POLICIES)}")
    return POLICIES[name]()
