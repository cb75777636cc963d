"""Configuration of the driving world, validated at the boundary."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

MAP_NAMES: tuple[str, ...] = ("town03", "town05")
"""town03: training map (roundabout + junctions); town05: unseen map (grid with a crossing)."""
TRAFFIC_MODELS: tuple[str, ...] = ("v1", "v2")
"""Background traffic: v2 brakes for the ego behind an overlapping background vehicle;
v1 is the world of the v1 study (docs/results/study), where such a ghost hid the ego from the
follower (see traffic.TownVehicle.neighbours). v1 exists only to reproduce that study."""
MAX_BACKGROUND_SPEED = 15.0
"""Highest background target speed a world may ask for [m/s] (3x the ego's desired 5 m/s; the
town roads' curves are not driven faster)."""


@dataclass(frozen=True)
class RewardConfig:
    """The paper's reward constants: r_speed + r_lane + r_smooth + r_stop + r_collision + r_offroad.

    ``v_des`` is 5 m/s at a 10 Hz policy: a clean step then earns at most 5, a 1000-step episode
    about 4,000-5,000 over roughly 500 m, and one -100 event costs as much as 20 steps of ideal
    driving, which is the proportion of the paper's CARLA runs (about 4-5 per step, returns near
    5,000, -100 collision/off-road penalties).
    """

    v_des: float = 5.0
    """Desired speed [m/s]: r_speed = v below it, -(v - v_des) above it."""
    smooth_coef: float = 0.5
    """r_smooth = -smooth_coef * |a_lat|, a_lat in m/s^2."""
    stop_penalty: float = -1.0
    stop_front_gap: float = 10.0
    """r_stop applies when the front gap exceeds this [m] ..."""
    stop_speed: float = 0.1
    """... and the ego is slower than this [m/s]."""
    collision_penalty: float = -100.0
    offroad_penalty: float = -100.0


@dataclass(frozen=True)
class WorldConfig:
    """One driving world: a map, a traffic density and the sensing/episode constants."""

    map: str = "town03"
    """Road network: 'town03' (training) or 'town05' (unseen)."""
    vehicles: int = 40
    """Background vehicles, constant over the episode (the paper uses 20, 40, 60)."""
    max_steps: int = 1000
    """Truncation horizon in policy steps."""
    policy_frequency: int = 10
    """Decisions per second [Hz]."""
    simulation_frequency: int = 10
    """Simulation steps per second [Hz]; an integer multiple of policy_frequency."""
    traffic: str = "v2"
    """Background traffic model (TRAFFIC_MODELS); v1 only reproduces the v1 study."""
    background_speeds: tuple[float, float] | None = None
    """Range [m/s] the background vehicles' target speeds are drawn from, uniformly, in a random
    scene (None: traffic.TownVehicle.TARGET_SPEED_RANGE, 4-6.5 m/s, traffic at about the ego's
    own pace, as every dataset before 2026-12-24 had). A wider range gives closing and slow
    traffic, the risky transitions a heavy-tailed dataset needs."""
    fast: bool = True
    """Use the indexed road and vectorised sensors (bit-identical to the stock simulator)."""
    lidar_range: float = 50.0
    """LiDAR maximum range [m]."""
    front_range: float = 100.0
    """Cap of the front gap d_front [m] (also its value without a front vehicle)."""
    vehicle_range: float = 50.0
    """Sensing radius for the nearest-vehicle block [m]; absent slots read (range, 0, 0, 0)."""
    waypoint_spacing: float = 3.0
    """Distance between route waypoints [m]."""
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        validate_world_config(self)

    @property
    def dt(self) -> float:
        return 1.0 / self.policy_frequency

    def to_dict(self) -> dict:
        """The fields; `background_speeds` only where set, so that a world of before it existed
        records (and fingerprints) as it did."""
        values = asdict(self)
        if values["background_speeds"] is None:
            del values["background_speeds"]
        return values

    @classmethod
    def from_dict(cls, values: dict) -> WorldConfig:
        values = dict(values)
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"WorldConfig: unknown field(s) {sorted(unknown)}")
        if values.get("background_speeds") is not None:
            values["background_speeds"] = tuple(values["background_speeds"])
        reward = values.pop("reward", None)
        if isinstance(reward, dict):
            values["reward"] = RewardConfig(**reward)
        elif reward is not None:
            values["reward"] = reward
        return cls(**values)


def _require(condition: bool, field_name: str, message: str) -> None:
    if not condition:
        raise ValueError(f"WorldConfig.{field_name}: {message}")


def validate_world_config(config: WorldConfig) -> None:
    """Raise ValueError naming the offending field."""
    _require(
        config.map in MAP_NAMES, "map", f"unknown map {config.map!r}; choose one of {MAP_NAMES}"
    )
    _require(config.traffic in TRAFFIC_MODELS, "traffic",
             f"unknown traffic model {config.traffic!r}; choose one of {TRAFFIC_MODELS}")
    _require(
        isinstance(config.vehicles, int) and not isinstance(config.vehicles, bool),
        "vehicles",
        f"must be an integer, got {config.vehicles!r}",
    )
    _require(config.vehicles > 0, "vehicles", f"must be > 0, got {config.vehicles}")
    _require(config.vehicles <= 120, "vehicles", f"at most 120 fit the maps, got {config.vehicles}")
    _require(config.max_steps > 0, "max_steps", f"must be > 0, got {config.max_steps}")
    speeds = config.background_speeds
    if speeds is not None:
        _require(len(speeds) == 2 and all(math.isfinite(v) for v in speeds)
                 and 0 < speeds[0] <= speeds[1] <= MAX_BACKGROUND_SPEED, "background_speeds",
                 f"a range LOW,HIGH with 0 < LOW <= HIGH <= {MAX_BACKGROUND_SPEED:g} m/s, got "
                 f"{speeds!r}")
    _require(config.policy_frequency > 0, "policy_frequency", "must be > 0")
    _require(
        config.simulation_frequency >= config.policy_frequency
        and config.simulation_frequency % config.policy_frequency == 0,
        "simulation_frequency",
        "must be an integer multiple of policy_frequency "
        f"({config.simulation_frequency} vs {config.policy_frequency})",
    )
    for name in ("lidar_range", "front_range", "vehicle_range", "waypoint_spacing"):
        value = getattr(config, name)
        _require(math.isfinite(value) and value > 0, name, f"must be finite and > 0, got {value}")
    _require(config.reward.v_des > 0, "reward.v_des", "must be > 0")
