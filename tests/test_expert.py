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


def test_route_prediction_follows_a_curved_lane_where_a_straight_line_leaves_it() -> None:
    """A background vehicle on the roundabout (a circular lane): predicted along its planned
    lanes it stays on the road for 4 s; at constant velocity it departs from that path by
    metres."""
    import numpy as np
    from highway_env.road.lane import CircularLane

    from didrive.platform.world.policies import ExpertConfig, route_prediction

    env = DrivingEnv(WorldConfig(map="town03", vehicles=60))
    env.reset(seed=2)
    times = np.arange(0.25, 4.01, 0.25)
    curving = [v for v in env.road.vehicles if v is not env.ego and v.speed > 3.0
               and isinstance(env.network.get_lane(v.lane_index), CircularLane)]
    assert curving, "no vehicle on the roundabout at this seed"

    def off_road(points: np.ndarray) -> float:
        """The largest distance of a point from the nearest lane's centre line [m]."""
        worst = 0.0
        for point in points:
            lane = env.network.get_lane(env.network.get_closest_lane_index(point))
            worst = max(worst, abs(lane.local_coordinates(point)[1]))
        return worst

    vehicle = curving[0]
    along = route_prediction(vehicle, env.network, times)
    straight = vehicle.position + vehicle.velocity * times[:, None]
    assert along is not None and off_road(along) < 0.5
    departs = float(np.max(np.hypot(*(straight - along).T)))
    assert departs > 3.0, departs  # the straight line's error after 4 s on this curve
    with pytest.raises(ValueError, match="prediction: one of"):
        ExpertConfig(prediction="curved")


def test_the_route_predicting_expert_is_a_world_policy_of_its_own() -> None:
    from didrive.platform.world.policies import make_policy

    policy = make_policy("expert_route")
    assert policy.name == "expert_route" and policy.config.prediction == "route"
    assert make_policy("expert").config.prediction == "straight"
