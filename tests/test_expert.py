"""The expert drives the training map cleanly at every density (short CI version).

The full check, >= 20 complete episodes per density, is `didrive bench expert`.
"""

from __future__ import annotations

import pytest

from didrive.platform.world.config import WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import ExpertPolicy
from didrive.platform.world.rollout import run_episode


@pytest.mark.slow
@pytest.mark.parametrize("vehicles", [20, 40, 60])
def test_expert_drives_town03_without_incident(vehicles: int) -> None:
    env = DrivingEnv(WorldConfig(map="town03", vehicles=vehicles))
    summaries = [run_episode(env, ExpertPolicy(), seed=500 + k, max_steps=400) for k in range(3)]
    for summary in summaries:
        assert not summary.crashed and not summary.offroad, summary
        assert summary.distance > 400 * 0.1 * 3.0, summary  # keeps moving: > 3 m/s on average
        assert summary.mean_lateral_deviation < 0.5, summary
        assert summary.episode_return > 400 * 3.0, summary
