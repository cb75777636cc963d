"""Schema-conforming synthetic episodes, for tests and format benchmarks (no simulator needed).

Values are random but consistent the way the world's are: `next_observations` is the next row,
the last step carries the only terminal/timeout flag, a crash or off-road step earns the −100
penalty, and the index row agrees with the arrays.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from didrive.data.layout import OBS_DIM
from didrive.data.schema import (
    INFO_ARRAYS,
    NONE,
    OFFROAD,
    RAN_INTO_LEADER,
    ROOT_ARRAYS,
    EpisodeMeta,
    EpisodeRecord,
)

Ending = Literal["timeout", "collision", "offroad"]
PENALTY = -100.0


def synthetic_episode(
    episode_id: int,
    length: int,
    *,
    policy: str = "expert",
    end: Ending = "timeout",
    map_name: str = "town03",
    vehicles: int = 20,
    seed: int | None = None,
) -> EpisodeRecord:
    """One episode of `length` steps ending as `end`; deterministic in (episode_id, seed)."""
    rng = np.random.default_rng(episode_id if seed is None else seed)
    states = rng.normal(size=(length + 1, OBS_DIM)).astype(np.float32)
    rewards = rng.uniform(0.0, 5.0, size=length).astype(np.float32)
    terminals = np.zeros(length, dtype=bool)
    timeouts = np.zeros(length, dtype=bool)
    crashed = np.zeros(length, dtype=bool)
    offroad = np.zeros(length, dtype=bool)
    infos = {
        name: np.zeros((length, *shape), dtype=dtype)
        for name, (dtype, shape) in INFO_ARRAYS.items()
    }
    if end == "timeout":
        timeouts[-1] = True
    else:
        terminals[-1] = True
        (crashed if end == "collision" else offroad)[-1] = True
        rewards[-1] = PENALTY
        infos["r_collision" if end == "collision" else "r_offroad"][-1] = PENALTY
    infos["crashed"], infos["offroad"] = crashed, offroad
    infos["speed"] = rng.uniform(0.0, 8.0, size=length).astype(np.float32)
    infos["progress"] = np.cumsum(infos["speed"] * 0.1, dtype=np.float32)
    arrays = {
        "observations": states[:-1],
        "actions": rng.uniform(-1.0, 1.0, size=(length, 2)).astype(np.float32),
        "rewards": rewards,
        "terminals": terminals,
        "timeouts": timeouts,
        "next_observations": states[1:],
    }
    assert set(arrays) == set(ROOT_ARRAYS)
    meta = EpisodeMeta(
        episode_id=episode_id,
        seed=int(rng.integers(2**31)),
        policy=policy,
        map=map_name,
        vehicles=vehicles,
        length=length,
        episode_return=float(rewards.astype(np.float64).sum()),
        success=end == "timeout",
        collision=end == "collision",
        offroad=end == "offroad",
        distance=float(infos["progress"][-1]),
        **_end_cause(end),
    )
    return EpisodeRecord(meta=meta, arrays=arrays, infos=infos)


def _end_cause(end: Ending) -> dict[str, object]:
    """The index's end-cause fields for a synthetic ending (a collision: a rear-end at 4 m/s)."""
    if end == "collision":
        return {"end_cause": RAN_INTO_LEADER, "impact_dx": 5.0, "impact_dy": 0.0,
                "impact_heading": 0.0, "impact_ego_speed": 4.0, "impact_other_speed": 1.0}
    return {"end_cause": NONE if end == "timeout" else OFFROAD}
