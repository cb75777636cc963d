"""`didrive bench flow`: background traffic alone on a map, its flow summarised.

Runs `traffic.populate_traffic`'s vehicles without an ego (one act and step per step) and says
whether the traffic keeps moving: mean speed, the slowest 100-step window (a jam), the share of
stopped vehicle-steps, the density around a random road point, off-road steps and the least
distance any one vehicle drove (one stuck for good). `--fast` runs it on the bit-identical
FastRoad.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from highway_env.road.road import Road, RoadNetwork

from didrive.platform.world import maps
from didrive.platform.world.fast_road import FastRoad, FastRoadNetwork
from didrive.platform.world.traffic import populate_traffic, start_slots


@dataclass(frozen=True)
class FlowStats:
    """What a traffic-only run measured."""

    map: str
    vehicles: int
    steps: int
    mean_speed: float
    """Mean speed over all vehicles and steps [m/s]."""
    min_window_speed: float
    """Lowest mean speed over any 100-step window [m/s]: a jam shows up here."""
    stopped_fraction: float
    """Share of vehicle-steps below 0.5 m/s."""
    within_100m: float
    """Mean number of vehicles within 100 m of a random point on the road."""
    offroad: int
    """Vehicle-steps off the road."""
    least_travelled: float
    """Shortest distance driven by any one vehicle [m]: a vehicle stuck for good shows up here."""
    final_count: int


def measure_flow(
    map_name: str,
    count: int,
    steps: int = 1000,
    seed: int = 0,
    dt: float = 0.1,
    road_cls: type[Road] = Road,
    network_cls: type[RoadNetwork] = RoadNetwork,
) -> FlowStats:
    """Run background traffic alone (one act/step per step) and summarise the flow."""
    rng = np.random.default_rng(seed)
    network = maps.build_network(map_name, network_cls=network_cls)
    road = road_cls(
        network=network,
        np_random=rng,
        record_history=False,
        neighbour_vehicles_connected_lanes=True,
    )
    vehicles = populate_traffic(road, count, rng)
    slots = start_slots(network)
    speeds = np.zeros((steps, len(vehicles)))
    nearby: list[int] = []
    offroad = 0
    for t in range(steps):
        road.act()
        road.step(dt)
        speeds[t] = [v.speed for v in vehicles]
        offroad += sum(not v.on_road for v in vehicles)
        if t % 10 == 0:
            point = slots.positions[int(rng.integers(len(slots.lanes)))]
            nearby.append(sum(int(np.linalg.norm(v.position - point) < 100.0) for v in vehicles))
    window = min(100, steps)
    windows = [speeds[i : i + window].mean() for i in range(0, steps - window + 1, window)]
    return FlowStats(
        map=map_name,
        vehicles=count,
        steps=steps,
        mean_speed=float(speeds.mean()),
        min_window_speed=float(min(windows)),
        stopped_fraction=float((speeds < 0.5).mean()),
        within_100m=float(np.mean(nearby)),
        offroad=int(offroad),
        least_travelled=float(speeds.sum(axis=0).min() * dt),
        final_count=len(road.vehicles),
    )


def run_flow_bench(maps_: list[str], vehicles: list[int], steps: int, seed: int, fast: bool
                   ) -> dict[str, Any]:
    """Every (map, count) measured; {"lines": one per run, "runs": their FlowStats}."""
    classes: dict[str, Any] = {}
    if fast:
        classes = {"road_cls": FastRoad, "network_cls": FastRoadNetwork}
    runs = [measure_flow(m, count, steps, seed, **classes) for m in maps_ for count in vehicles]
    lines = [f"{r.map} {r.vehicles} vehicles, {r.steps} steps: mean speed {r.mean_speed:.2f} m/s, "
             f"slowest window {r.min_window_speed:.2f}, stopped {r.stopped_fraction:.1%}, "
             f"{r.within_100m:.1f} within 100 m, off-road {r.offroad}, least travelled "
             f"{r.least_travelled:.0f} m" for r in runs]
    return {"lines": lines, "runs": [asdict(r) for r in runs]}
