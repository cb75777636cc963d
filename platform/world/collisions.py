"""What ended an episode: the collision typed from the geometry at impact, or off-road.

highway-env only says `crashed`. Typed causes tell a policy's own failures (it ran into a leader,
swerved into a neighbour, entered a crossing stream) from failures the world inflicted on it
(hit from behind while slower). The type is read at the simulation frame where the ego first
overlaps another vehicle, before highway-env's impact push moves them apart:

- the other vehicle's centre in the ego's frame (`dx` ahead, `dy` to the left) and its heading
  relative to the ego's;
- headings more than CROSSING_ANGLE apart: a crossing, merge or roundabout-entry conflict;
- otherwise the boxes touch end to end when |dx| / LENGTH >= |dy| / WIDTH (the overlap is
  deeper across than along), so the other is the ego's leader (dx > 0) or its follower
  (dx < 0); else they touch side to side, a swipe, charged to whichever vehicle was moving
  sideways toward the other faster (lateral speed relative to its own lane).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from highway_env.road.road import Road
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.kinematics import Vehicle

from didrive.data.schema import (  # the names, stored in datasets, are the data format's
    CROSSING,
    HIT_FROM_BEHIND,
    LANE_CHANGE_EGO,
    LANE_CHANGE_OTHER,
    NONE,
    OFFROAD,
    RAN_INTO_LEADER,
)

CROSSING_ANGLE = math.radians(20.0)
"""Headings further apart than this at impact make a crossing/merge conflict, not a
same-direction one: the maps' lane changes stay within a few degrees of the lane at these
speeds, while their merges and roundabout entries meet at 25 degrees or more."""


@dataclass(frozen=True)
class EndCause:
    """What ended an episode, with the other vehicle's state at impact (NaN without one)."""

    cause: str = NONE
    dx: float = math.nan
    """Other vehicle's centre ahead of the ego's, in the ego's frame [m]."""
    dy: float = math.nan
    """Other vehicle's centre to the ego's left, in the ego's frame [m]."""
    heading: float = math.nan
    """Other vehicle's heading minus the ego's, wrapped to (-pi, pi] [rad]."""
    ego_speed: float = math.nan
    """[m/s]"""
    other_speed: float = math.nan
    """[m/s]"""

    @property
    def recorded(self) -> bool:
        """Whether something ended the episode (a cause other than NONE)."""
        return self.cause != NONE

    def info(self) -> dict[str, float | str]:
        """The `info` entries of the env's step: end_cause, impact_dx, ... impact_other_speed."""
        values = asdict(self)
        return {"end_cause": values.pop("cause"), **{f"impact_{k}": v for k, v in values.items()}}


IMPACT_KEYS: tuple[str, ...] = tuple(EndCause().info())
"""The `info` keys an EndCause fills (end_cause first)."""


def collision_partner(ego: Vehicle, road: Road) -> Vehicle | None:
    """The crashed vehicle nearest the ego (highway-env marks both sides of a collision)."""
    partners = [v for v in road.vehicles if v is not ego and getattr(v, "crashed", False)]
    partners += [o for o in road.objects if getattr(o, "crashed", False)]
    if not partners:
        return None
    return min(partners, key=lambda v: float(((v.position - ego.position) ** 2).sum()))


def classify_collision(ego: Vehicle, other: Vehicle) -> EndCause:
    """The collision's type from the two vehicles' poses and speeds at impact (module doc)."""
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    ox, oy = (other.position - ego.position).tolist()
    dx, dy = ox * c + oy * s, -ox * s + oy * c
    heading = float(wrap_to_pi(other.heading - ego.heading))
    if abs(heading) > CROSSING_ANGLE:
        cause = CROSSING
    elif abs(dx) / ego.LENGTH >= abs(dy) / ego.WIDTH:
        cause = RAN_INTO_LEADER if dx > 0 else HIT_FROM_BEHIND
    else:
        side = 1.0 if dy > 0 else -1.0
        ego_toward = side * lateral_speed(ego)
        other_toward = -side * lateral_speed(other)
        cause = LANE_CHANGE_EGO if ego_toward >= other_toward else LANE_CHANGE_OTHER
    return EndCause(
        cause, dx, dy, heading, float(ego.speed), float(getattr(other, "speed", 0.0))
    )


def lateral_speed(vehicle: Vehicle) -> float:
    """Speed across the vehicle's closest lane, positive to the lane's left [m/s]."""
    lane = getattr(vehicle, "lane", None)
    speed = float(getattr(vehicle, "speed", 0.0))
    if lane is None:
        return 0.0
    longitudinal, _ = lane.local_coordinates(vehicle.position)
    return speed * math.sin(float(wrap_to_pi(vehicle.heading - lane.heading_at(longitudinal))))


def collision_cause(ego: Vehicle, road: Road) -> EndCause:
    """The type of the collision the ego is in (`ego.crashed`)."""
    other = collision_partner(ego, road)
    if other is None:  # highway-env flags both sides of every collision
        raise RuntimeError("the ego crashed, but no other vehicle or object is marked crashed")
    return classify_collision(ego, other)


def offroad_cause(ego_speed: float) -> EndCause:
    """The ego left the road (farther than half a lane width from every lane centre)."""
    return EndCause(OFFROAD, ego_speed=ego_speed)
