"""The scenario suite: staged instances replay bit for bit from their seed, the pass rule bites
(a stopped ego fails, the expert beats the exploration policy on every family), bad specs are
refused with a clear error, and a staged episode survives snapshot / restore."""

from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest

from didrive.data.schema import NONE
from didrive.platform.cli import main
from didrive.platform.evaluate.suite import make_suite_env, pass_rates, run_instance, run_suite
from didrive.platform.world import scenarios
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import ExpertPolicy, ExplorationPolicy, StoppedPolicy
from didrive.platform.world.traffic import ScriptedVehicle

CELLS = [(family, map_name) for family, spec in scenarios.FAMILIES.items()
         for map_name in spec.maps]


def _actions(steps: int, seed: int) -> np.ndarray:
    """A fixed, mildly noisy action sequence (throttle-biased, small steering)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.4, 0.7, steps), rng.uniform(-0.08, 0.08, steps)])


def _trace(env: DrivingEnv, spec: scenarios.ScenarioSpec, steps: int) -> list[tuple]:
    observation, info = env.reset(options={"scenario": spec})
    trace = [(observation.tobytes(), 0.0, _info_bits(info))]
    for action in _actions(steps, spec.seed):
        observation, reward, terminated, truncated, info = env.step(action)
        trace.append((observation.tobytes(), reward, _info_bits(info)))
        if terminated or truncated:
            break
    return trace


def _info_bits(info: dict) -> tuple:
    return tuple((key, np.asarray(value).tobytes() if not isinstance(value, str) else value)
                 for key, value in sorted(info.items()))


@pytest.mark.parametrize(("family", "map_name"), CELLS)
def test_an_instance_replays_bit_for_bit_from_its_seed(family: str, map_name: str) -> None:
    """The spec is a pure function of (family, map, instance); staging it twice, on a fresh env
    and on one that ran another episode in between, gives the same observations, rewards and
    info at every step of a fixed action sequence (fast simulator)."""
    spec = scenarios.build_instance(family, map_name, 3)
    assert spec == scenarios.build_instance(family, map_name, 3)
    assert spec != scenarios.build_instance(family, map_name, 4)
    first = _trace(make_suite_env(map_name), spec, 60)
    env = make_suite_env(map_name)
    env.reset(seed=7)
    env.step([1.0, 0.3])
    second = _trace(env, spec, 60)
    assert len(first) > 10  # an at-the-line ego under throttle meets the stream early
    assert first == second


def test_a_staged_instance_replays_on_stock_highway_env_and_equals_the_fast_simulator() -> None:
    spec = scenarios.build_instance("crossing", "town05", 1)
    stock = _trace(make_suite_env("town05", fast=False), spec, 40)
    assert stock == _trace(make_suite_env("town05", fast=False), spec, 40)
    assert stock == _trace(make_suite_env("town05", fast=True), spec, 40)


def test_staging_places_the_spec_and_fixes_the_route() -> None:
    spec = scenarios.build_instance("roundabout", "town03", 0)
    env = make_suite_env("town03")
    env.reset(options={"scenario": spec})
    lane = env.network.get_lane(spec.route[0])
    assert np.allclose(env.ego.position, lane.position(spec.ego_position, 0.0))
    assert env.ego.speed == spec.ego_speed
    assert [index[:2] for index in env.route.route[: len(spec.route)]] == [
        index[:2] for index in spec.route]
    assert len(env.road.vehicles) == 1 + len(spec.vehicles) + spec.background
    assert env.max_episode_steps == spec.horizon
    clear_of = scenarios.conflict_position(spec, env.network)
    background = env.road.vehicles[1 + len(spec.vehicles):]
    assert min(np.linalg.norm(v.position - clear_of) for v in background) >= (
        spec.background_clearance)


def test_a_staged_episode_ends_at_the_specs_horizon() -> None:
    spec = dataclasses.replace(scenarios.build_instance("stopped_vehicle", "town05", 0),
                               horizon=12)
    row = run_instance(make_suite_env("town05"), StoppedPolicy(), spec)
    assert row.steps == 12


def test_a_reset_without_options_ignores_a_previous_scenario() -> None:
    """After a staged episode, a plain reset is the world's ordinary episode again (the same as
    on an env that never staged anything)."""
    env = make_suite_env("town03")
    env.reset(options={"scenario": scenarios.build_instance("merge", "town03", 0)})
    staged_then_plain, info = env.reset(seed=5)
    plain, _ = make_suite_env("town03").reset(seed=5)
    assert staged_then_plain.tobytes() == plain.tobytes()
    assert env.scenario is None and "scenario_cleared" not in info
    assert env.max_episode_steps == env.world.max_steps


def test_a_stopped_ego_does_not_pass() -> None:
    """StoppedPolicy brakes at once: nobody hits it, but it never clears the conflict."""
    rows = run_suite(StoppedPolicy, [scenarios.build_instance("stopped_vehicle", "town03", i)
                                     for i in range(2)])
    for row in rows:
        assert not row.cleared and not row.passed
        assert row.end_cause == NONE
        assert row.time_to_failure == pytest.approx(row.steps * 0.1)


AT_LINE_CELLS = [(family, map_name) for family, map_name in CELLS if family.endswith("_at_line")]
JUNCTION_LINE_CELLS = [(family, map_name) for family, map_name in AT_LINE_CELLS
                       if family != "queue_at_line"]


@pytest.mark.parametrize(("family", "map_name"), JUNCTION_LINE_CELLS)
def test_an_at_line_instance_starts_still_clear_of_the_stream(family: str, map_name: str) -> None:
    """The ego stands still, short of the conflict, its front corners at least the least
    clearance outside the stream cars' bodies' path, and its centre more than 3 m from the
    stream's lanes (outside their neighbour search: they never see it, so never yield)."""
    least = min(scenarios.LINE_CLEARANCE[0], scenarios.LINE_MERGE_CLEARANCE[0])
    env = make_suite_env(map_name)
    for instance in range(3):
        spec = scenarios.build_instance(family, map_name, instance)
        env.reset(options={"scenario": spec})
        assert env.ego.speed == 0.0 and spec.ego_position < spec.conflict_at
        assert len(spec.vehicles) >= 2
        corners = [env.ego.position + env.ego.direction * env.ego.LENGTH / 2
                   + side * np.array([-env.ego.direction[1], env.ego.direction[0]])
                   for side in (-1.0, 1.0)]
        for staged in spec.vehicles:
            lane = env.network.get_lane(staged.lane)
            for corner in corners:
                s, lateral = lane.local_coordinates(corner)
                if 0.0 <= s <= lane.length:
                    assert abs(lateral) >= 1.0 + least - 0.1
            s, lateral = lane.local_coordinates(env.ego.position)
            if 0.0 <= s <= lane.length:
                assert abs(lateral) > 3.0


@pytest.mark.parametrize("map_name", scenarios.FAMILIES["queue_at_line"].maps)
def test_a_queued_ego_starts_still_just_behind_a_stopped_car_and_a_lapse_runs_into_it(
        map_name: str) -> None:
    """The queue at the line: the ego stands QUEUE_GAP (bumper to bumper) behind a stopped car
    in its own lane; half throttle from the start runs into it within two seconds (20 steps),
    typed a rear-end of the ego's own making."""
    env = make_suite_env(map_name)
    low, high = scenarios.QUEUE_GAP
    for instance in range(3):
        spec = scenarios.build_instance("queue_at_line", map_name, instance)
        env.reset(options={"scenario": spec})
        (stopped,) = [v for v in env.road.vehicles if isinstance(v, ScriptedVehicle)]
        assert env.ego.speed == 0.0 and stopped.speed == 0.0
        assert stopped.lane_index == env.ego.lane_index
        gap = float(np.linalg.norm(stopped.position - env.ego.position)) - env.ego.LENGTH
        assert low - 0.01 <= gap <= high + 0.01
        steps, terminated, info = 0, False, {}
        while not terminated and steps < 25:
            _, _, terminated, _, info = env.step([0.5, 0.0])
            steps += 1
        assert terminated and steps <= 20, (instance, steps)
        assert info["end_cause"] == "ran_into_leader"


def test_a_roundabout_platoon_longer_than_its_lane_starts_on_the_lane_before() -> None:
    specs = [scenarios.build_instance("roundabout_at_line", "town03", i) for i in range(6)]
    upstream = [v for spec in specs for v in spec.vehicles if v.lane[:2] == ("rb_n", "rb_w")]
    assert upstream and all(v.roads[0] == ("rb_w", "rb_s") for v in upstream)


@pytest.mark.parametrize(("family", "map_name"), AT_LINE_CELLS)
def test_a_stopped_ego_at_the_line_is_not_hit_and_does_not_pass(family: str, map_name: str
                                                                ) -> None:
    """The outcome depends on the policy: standing at the line is safe but never clears."""
    row = run_instance(make_suite_env(map_name), StoppedPolicy(),
                       scenarios.build_instance(family, map_name, 0))
    assert row.end_cause == NONE and not row.cleared and not row.passed


def test_the_pass_rule() -> None:
    assert scenarios.judge(NONE, cleared=True, steps=150, dt=0.1).passed
    assert math.isnan(scenarios.judge(NONE, cleared=True, steps=150, dt=0.1).time_to_failure)
    crashed = scenarios.judge("ran_into_leader", cleared=True, steps=42, dt=0.1)
    assert not crashed.passed and crashed.time_to_failure == pytest.approx(4.2)
    short = scenarios.judge(NONE, cleared=False, steps=150, dt=0.1)
    assert not short.passed and short.time_to_failure == pytest.approx(15.0)


EXPERT_BEATS_EXPLORATION: list[tuple[str, str, tuple[int, ...]]] = [
    ("merge", "town03", tuple(range(5))), ("roundabout", "town03", (1,)),
    ("crossing", "town05", (4,)), ("braking_leader", "town05", (5,)), ("cut_in", "town03", (0,)),
    ("stopped_vehicle", "town03", (0,)), ("merge_at_line", "town03", (0, 1)),
    ("roundabout_at_line", "town03", (0, 1)), ("crossing_at_line", "town05", (2, 3)),
    ("queue_at_line", "town05", (6, 10)),
]
"""(family, map, instances) per family: a few instances of the calibration (docs/notes/suite.md,
20 per cell) where the exploration policy fails at least once and the expert passes more (the
first merge fails the expert on instances 3 and 4, so it keeps its five). A regression check,
not the calibration: it fails when the expert stops passing them or the family stops depending
on the policy."""


@pytest.mark.parametrize(("family", "map_name", "instances"), EXPERT_BEATS_EXPLORATION)
def test_the_expert_passes_more_instances_than_the_exploration_policy(
        family: str, map_name: str, instances: tuple[int, ...]) -> None:
    specs = [scenarios.build_instance(family, map_name, i) for i in instances]
    rates = {rate.policy: rate.pass_rate
             for rate in pass_rates(run_suite(ExpertPolicy, specs)
                                    + run_suite(ExplorationPolicy, specs))}
    assert rates["expert"] > rates["random"], rates


def test_every_family_has_an_expert_versus_exploration_check() -> None:
    assert {family for family, _, _ in EXPERT_BEATS_EXPLORATION} == set(scenarios.FAMILIES)


@pytest.mark.parametrize(("change", "message"), [
    ({"family": "rally"}, "ScenarioSpec.family: unknown family 'rally'"),
    ({"family": "crossing", "map": "town03"}, "ScenarioSpec.map: family 'crossing' runs on"),
    ({"horizon": -5}, "ScenarioSpec.horizon: must be an integer > 0"),
    ({"background": -1}, "ScenarioSpec.background"),
    ({"background_speeds": (6.0, 2.0)}, "ScenarioSpec.background_speeds"),
    ({"clear_at": 0.0}, "ScenarioSpec.clear_at: must lie ahead"),
])
def test_a_spec_with_a_bad_field_is_refused_naming_it(change: dict, message: str) -> None:
    spec = scenarios.build_instance("merge", "town05", 0)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        dataclasses.replace(spec, **change)


def test_staging_refuses_what_does_not_fit_the_env() -> None:
    env = make_suite_env("town03")
    spec = scenarios.build_instance("merge", "town05", 0)
    with pytest.raises(ValueError, match="a town05 scenario, this env's map is town03"):
        env.reset(options={"scenario": spec})
    town03 = scenarios.build_instance("merge", "town03", 0)
    with pytest.raises(ValueError, match="seed: a staged scenario carries its own seed"):
        env.reset(seed=1, options={"scenario": town03})
    with pytest.raises(ValueError, match=r"options: unknown key\(s\) \['stage'\]"):
        env.reset(options={"stage": town03})
    broken = dataclasses.replace(town03, route=(town03.route[0], ("rb_s", "rb_e", 0)))
    with pytest.raises(ValueError, match=r"ScenarioSpec.route\[1\]: road rb_s->rb_e does not"):
        env.reset(options={"scenario": broken})
    with pytest.raises(ValueError, match="map: family 'roundabout' runs on"):
        scenarios.build_instance("roundabout", "town05", 0)


def test_a_staged_episode_survives_snapshot_and_restore() -> None:
    """Snapshot mid-way through a staged instance (scripted vehicles, their clocks, the latched
    clear flag and the horizon included), run on, restore after a plain reset elsewhere: the
    rest replays bit for bit."""
    spec = scenarios.build_instance("braking_leader", "town03", 2)
    env = make_suite_env("town03")
    policy = ExplorationPolicy()
    observation, _ = env.reset(options={"scenario": spec})
    policy.reset(env, spec.seed)
    for _ in range(25):
        observation, *_ = env.step(policy.act(observation, env))
    snapshot, branch = env.snapshot(), copy.deepcopy(policy)

    def rest(run_policy: ExplorationPolicy) -> list[tuple]:
        out, observation, done = [], env.last_observation, False
        while not done:
            observation, reward, terminated, truncated, info = env.step(
                run_policy.act(observation, env))
            out.append((observation.tobytes(), reward, info["scenario_cleared"]))
            done = terminated or truncated
        return out

    first = rest(copy.deepcopy(branch))
    env.reset(seed=3)
    env.restore(snapshot)
    assert env.scenario == spec and env.max_episode_steps == spec.horizon
    second = rest(copy.deepcopy(branch))
    assert first == second
    assert 25 + len(first) <= spec.horizon


def test_the_suites_cover_their_families_where_they_apply() -> None:
    v1, v2 = scenarios.suite_cells("safety-v1"), scenarios.suite_cells("safety-v2")
    v3 = scenarios.suite_cells("safety-v3")
    assert ("crossing", "town05") in v1.cells and ("crossing", "town03") not in v1.cells
    assert ("roundabout", "town03") in v1.cells and ("roundabout", "town05") not in v1.cells
    assert {family for family, _ in v1.cells + v3.cells} == set(scenarios.FAMILIES)
    assert not set(v1.cells) & set(v3.cells)
    assert v3.cells[: len(v2.cells)] == v2.cells  # v2's instances are v3's, seed for seed
    assert {family for family, _ in v3.cells[len(v2.cells):]} == {"queue_at_line"}
    assert scenarios.DEFAULT_SUITE == "safety-v2"  # study v2's, pre-registered
    specs = scenarios.suite_specs("safety-v2", instances=2)
    assert len(specs) == 2 * len(v2.cells)
    assert len({spec.seed for spec in specs}) == len(specs)
    with pytest.raises(ValueError, match="suite: unknown suite 'nope'"):
        scenarios.suite_specs("nope")


def test_bench_suite_json_reports_each_cell(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "suite", "--instances", "1", "--family", "roundabout_at_line",
                 "--json"]) == 0
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert payload["suite"] == scenarios.DEFAULT_SUITE
    cells = {(cell["family"], cell["map"]): cell for cell in payload["cells"]}
    assert set(cells) == {("roundabout_at_line", "town03")}
    for cell in cells.values():
        assert cell["instances"] == 1
        assert 0.0 <= cell["expert_pass_rate"] <= 1.0 and 0.0 <= cell["random_pass_rate"] <= 1.0
    assert "rows" not in payload
