"""Heavy-tailed data as a setting: collection that draws background target speeds from a wider
range and stages a share of its episodes from the suite's families, while a dataset planned
without them records, resumes and reads exactly as before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from didrive.data.shards import read_index
from didrive.data.stats import RANDOM_SCENE, dataset_stats
from didrive.data.validate import validate_dataset
from didrive.platform.collect.plan import (
    COLLECTION_INSTANCES,
    CollectConfig,
    make_plan,
    manifest_config,
)
from didrive.platform.collect.recorder import collect_in_process
from didrive.platform.world.config import WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.scenarios import suite_specs

HEAVY = CollectConfig(map="town05", densities=(10,), episodes=4, shard_episodes=2, max_steps=250,
                      seed=5, expert_fraction=0.5, scenario_fraction=0.5,
                      background_speeds=(2.0, 12.0))


def test_a_plan_without_the_settings_records_as_before() -> None:
    """No heavy-tail key in the manifest or the world of a plain plan, so a dataset collected
    before the settings existed resumes (its recorded plan is compared key by key)."""
    plain = CollectConfig(map="town03", densities=(5,), episodes=4, max_steps=20)
    recorded = manifest_config(plain)
    assert not {"background_speeds", "scenario_fraction", "scenario_suite"} & set(recorded)
    assert "background_speeds" not in recorded["world"]
    assert "prediction" not in recorded["expert"] and "expert_prediction" not in recorded
    assert all(e.scenario is None for e in make_plan(plain).episodes)
    assert CollectConfig.from_dict(HEAVY.to_dict()) == HEAVY


def test_staged_episodes_are_an_exact_share_of_instances_no_evaluation_runs() -> None:
    plan = make_plan(CollectConfig(**{**HEAVY.to_dict(), "episodes": 40,
                                      "background_speeds": (2.0, 12.0)}))
    staged = [e for e in plan.episodes if e.scenario is not None]
    assert len(staged) == 20
    assert {e.scenario.family for e in staged} == {"merge_at_line", "crossing_at_line"}
    assert all(e.seed == e.scenario.seed and e.scenario.instance >= COLLECTION_INSTANCES
               for e in staged)
    evaluated = {spec.seed for spec in suite_specs("safety-v2", 100)}
    assert not evaluated & {e.seed for e in staged}
    assert make_plan(HEAVY) == make_plan(HEAVY)  # a pure function of the config


def test_the_background_speed_range_reaches_every_background_vehicle() -> None:
    env = DrivingEnv(WorldConfig(map="town03", vehicles=20, background_speeds=(10.0, 12.0)))
    env.reset(seed=3)
    speeds = [v.target_speed for v in env.road.vehicles if v is not env.ego]
    assert len(speeds) == 20 and all(10.0 <= s <= 12.0 for s in speeds)
    default = DrivingEnv(WorldConfig(map="town03", vehicles=20))
    default.reset(seed=3)
    assert max(v.target_speed for v in default.road.vehicles if v is not default.ego) <= 6.5


@pytest.fixture(scope="module")
def heavy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return collect_in_process(HEAVY, tmp_path_factory.mktemp("heavy") / "data")


def test_a_heavy_tailed_dataset_records_its_staged_episodes(heavy: Path) -> None:
    """The shards hold each staged episode under its spec's seed and family, no longer than
    its horizon; the dataset validates; `data stats` gives the risk rates per scene."""
    plan = {e.episode_id: e for e in make_plan(HEAVY).episodes}
    index = {}
    for shard in sorted(heavy.glob("shard-*.h5")):
        rows = read_index(shard)
        for i, episode_id in enumerate(rows["episode_id"]):
            index[int(episode_id)] = {k: rows[k][i] for k in ("seed", "scenario", "length")}
    assert sorted(index) == sorted(plan)
    for episode_id, row in index.items():
        planned = plan[episode_id]
        family = "" if planned.scenario is None else planned.scenario.family
        assert (int(row["seed"]), row["scenario"]) == (planned.seed, family)
        if planned.scenario is not None:
            assert int(row["length"]) <= planned.scenario.horizon
    validate_dataset(heavy)
    scenes = set(dataset_stats(heavy).scene_rates["scene"])
    assert scenes == {RANDOM_SCENE, "merge_at_line", "crossing_at_line", "all"}


def test_a_heavy_tailed_dataset_replays_exactly(heavy: Path, tmp_path: Path) -> None:
    again = collect_in_process(HEAVY, tmp_path / "again")
    for shard in sorted(heavy.glob("shard-*.h5")):
        first, second = read_index(shard), read_index(again / shard.name)
        for key, values in first.items():
            floats = values.dtype.kind == "f"  # NaN impacts where nothing was hit
            assert np.array_equal(values, second[key], equal_nan=floats), key


def test_the_route_predicting_expert_is_a_recorded_collection_setting() -> None:
    from didrive.platform.collect.recorder import ShardCollector

    route = CollectConfig(map="town03", densities=(5,), episodes=4, max_steps=20,
                          expert_prediction="route")
    assert manifest_config(route)["expert"]["prediction"] == "route"
    collector = ShardCollector()
    assert collector.policy("expert", route).config.prediction == "route"
    plain = CollectConfig(map="town03", densities=(5,), episodes=4, max_steps=20)
    assert collector.policy("expert", plain).config.prediction == "straight"
    with pytest.raises(ValueError, match="--expert-prediction"):
        CollectConfig(expert_prediction="curved")
