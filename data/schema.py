"""The offline dataset's schema: what one episode holds and how shards lay it out.

Shards are HDF5 files with D4RL-compatible root arrays plus per-step info signals and a
per-episode index; this module is the single description both the writer and the validator use.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields

import numpy as np

from didrive.data.layout import OBS_DIM

SCHEMA_VERSION = 1
ACTION_DIM = 2

ROOT_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "observations": ("float32", (OBS_DIM,)),
    "actions": ("float32", (ACTION_DIM,)),
    "rewards": ("float32", ()),
    "terminals": ("bool", ()),
    "timeouts": ("bool", ()),
    "next_observations": ("float32", (OBS_DIM,)),
}
"""D4RL root arrays: name -> (dtype, per-step shape). Rows are steps in episode order."""

INFO_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "r_speed": ("float32", ()),
    "r_lane": ("float32", ()),
    "r_smooth": ("float32", ()),
    "r_stop": ("float32", ()),
    "r_collision": ("float32", ()),
    "r_offroad": ("float32", ()),
    "speed": ("float32", ()),
    "lateral_deviation": ("float32", ()),
    "heading_error": ("float32", ()),
    "accel_lat": ("float32", ()),
    "ttc": ("float32", ()),
    "d_front": ("float32", ()),
    "delta_v": ("float32", ()),
    "throttle": ("float32", ()),
    "steer": ("float32", ()),
    "min_lidar": ("float32", ()),
    "progress": ("float32", ()),
    "crashed": ("bool", ()),
    "offroad": ("bool", ()),
    "risk_inputs": ("float32", (4,)),
}
"""Per-step signals under `infos/`, named as the env's `info` keys (after the step)."""

POLICY_NAMES: tuple[str, ...] = ("expert", "random")
"""Behaviour policies, stored in the episode index as their position in this tuple."""

NONE = "none"
"""Ran to the horizon (or is still running)."""
HIT_FROM_BEHIND = "hit_from_behind"
RAN_INTO_LEADER = "ran_into_leader"
LANE_CHANGE_EGO = "lane_change_ego"
"""A side swipe while the ego moved sideways toward the other faster than it toward the ego."""
LANE_CHANGE_OTHER = "lane_change_other"
CROSSING = "crossing"
"""Headings far apart at impact: a crossing, merge or roundabout-entry conflict."""
OFFROAD = "offroad"
END_CAUSES: tuple[str, ...] = (
    NONE, HIT_FROM_BEHIND, RAN_INTO_LEADER, LANE_CHANGE_EGO, LANE_CHANGE_OTHER, CROSSING, OFFROAD,
)
"""What can end an episode, as the world types it (didrive.platform.world.collisions)."""
UNTYPED = "untyped"
"""Only in shards written before causes were recorded; never produced by the world."""


@dataclass(frozen=True)
class EpisodeMeta:
    """One row of the per-episode index (`episodes/` group, one array per field)."""

    episode_id: int
    seed: int
    policy: str
    map: str
    vehicles: int
    length: int
    episode_return: float
    success: bool
    collision: bool
    offroad: bool
    distance: float
    end_cause: str = UNTYPED
    """What ended the episode: one of END_CAUSES, or UNTYPED in shards written before causes
    were recorded."""
    impact_dx: float = math.nan
    """The other vehicle's centre ahead of the ego's at impact, ego frame [m]; NaN without one."""
    impact_dy: float = math.nan
    impact_heading: float = math.nan
    impact_ego_speed: float = math.nan
    impact_other_speed: float = math.nan
    scenario: str = ""
    """The scenario family of a staged episode (collection's `scenario_fraction`), "" for a
    random scene."""


OPTIONAL_EPISODE_FIELDS: dict[str, object] = {
    f.name: f.default for f in fields(EpisodeMeta) if f.default is not MISSING
}
"""Index fields added since the format's first shards (2026-12-23: what ended the episode;
2026-12-24: the staged scenario), and what a shard written before reads as: such a dataset
stays readable, its episodes untyped and unstaged."""

EPISODE_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(EpisodeMeta))

EPISODE_DTYPES: dict[str, str] = {
    "episode_id": "int64",
    "seed": "int64",
    "policy": "uint8",  # position in POLICY_NAMES
    "map": "S",  # fixed-length ASCII bytes, as wide as the longest name in the shard
    "vehicles": "int32",
    "length": "int64",
    "episode_return": "float64",
    "success": "bool",
    "collision": "bool",
    "offroad": "bool",
    "distance": "float64",
    "end_cause": "S",  # ASCII bytes, like map
    "impact_dx": "float64",
    "impact_dy": "float64",
    "impact_heading": "float64",
    "impact_ego_speed": "float64",
    "impact_other_speed": "float64",
    "scenario": "S",  # ASCII bytes, like map
}
"""On-disk dtype of each `episodes/<field>` array."""

EPISODE_START = "start"
"""`episodes/start`: the episode's first row in the shard's root arrays (int64)."""

assert tuple(EPISODE_DTYPES) == EPISODE_FIELDS
assert set(OPTIONAL_EPISODE_FIELDS) <= set(EPISODE_FIELDS)


@dataclass
class EpisodeRecord:
    """Everything one collected episode contributes to a shard."""

    meta: EpisodeMeta
    arrays: dict[str, np.ndarray]
    """ROOT_ARRAYS names -> (length, *shape) arrays."""
    infos: dict[str, np.ndarray]
    """INFO_ARRAYS names -> (length, *shape) arrays."""

    def check(self) -> None:
        """ValueError naming the first array whose name, dtype or shape is off."""
        for group, spec, values in (
            ("arrays", ROOT_ARRAYS, self.arrays),
            ("infos", INFO_ARRAYS, self.infos),
        ):
            missing = set(spec) - set(values)
            if missing:
                raise ValueError(
                    f"episode {self.meta.episode_id}: {group} missing {sorted(missing)}"
                )
            for name, (dtype, shape) in spec.items():
                array = values[name]
                expected = (self.meta.length, *shape)
                if array.shape != expected or array.dtype != np.dtype(dtype):
                    raise ValueError(
                        f"episode {self.meta.episode_id}: {group}/{name} is "
                        f"{array.dtype}{array.shape}, expected {dtype}{expected}"
                    )
        if self.meta.policy not in POLICY_NAMES:
            raise ValueError(f"episode {self.meta.episode_id}: unknown policy {self.meta.policy!r}")
