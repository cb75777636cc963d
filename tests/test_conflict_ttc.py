"""The conflict-aware TTC: the formula's cases, a staged crossing collision in the real world that
it warns of while the paper's front-vehicle TTC reads its cap, the warning share of evaluation
rows, the risk-metric setting, and RGSE's risk-input setting (issue 27, item 3)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from highway_env.road.lane import AbstractLane

from didrive.algorithms.base import Spec
from didrive.algorithms.checkpoint import load_checkpoint, save_checkpoint
from didrive.algorithms.config import ConfigError, with_overrides
from didrive.algorithms.didrive import Config, DiDrive
from didrive.algorithms.replay import Transitions
from didrive.algorithms.rhdif import RGSEConfig
from didrive.data.layout import (
    NEAREST_VEHICLES,
    OBS_BLOCKS,
    OBS_DIM,
    RISK_INPUTS,
    TTC_MAX,
    conflict_ttc,
)
from didrive.platform.evaluate.episode import EpisodeStats, EvalEpisode
from didrive.platform.evaluate.metrics import across_seeds, summarize
from didrive.platform.evaluate.risk import (
    TTC_THRESHOLD,
    step_risk,
    warning_lead,
)
from didrive.platform.world import traffic
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import make_policy

RANGE = 50.0
"""The world's vehicle_range: empty slots read (RANGE, 0, 0, 0)."""


def observation(*vehicles: tuple[float, float, float, float]) -> np.ndarray:
    """An observation whose vehicles block lists `vehicles` (dx, dy, dvx, dvy), the rest empty."""
    obs = np.zeros(OBS_DIM, dtype=np.float32)
    block = np.tile([RANGE, 0.0, 0.0, 0.0], NEAREST_VEHICLES)
    for k, vehicle in enumerate(vehicles):
        block[4 * k : 4 * k + 4] = vehicle
    obs[OBS_BLOCKS["vehicles"].slice] = block
    return obs


# -- the formula --------------------------------------------------------------------------------


def test_head_on_closing_enters_the_ellipse_one_car_length_out() -> None:
    # 30 m ahead, closing at 10 m/s: the ellipse's 5 m longitudinal semi-axis is reached at 2.5 s
    assert conflict_ttc(observation((30.0, 0.0, -10.0, 0.0))) == pytest.approx(2.5, abs=1e-5)


def test_a_perpendicular_crosser_timed_to_meet_the_ego_warns() -> None:
    # ego at 8 m/s, a crosser 20 m to the right and 20 m ahead driving left at 8 m/s: in the ego
    # frame it closes along the diagonal; the front TTC would read its cap (no leader)
    ttc = float(conflict_ttc(observation((20.0, -20.0, -8.0, 8.0))))
    assert 1.5 < ttc < TTC_THRESHOLD


def test_parallel_traffic_in_the_next_lane_and_diverging_vehicles_never_warn() -> None:
    next_lane_passing = (10.0, 4.0, -6.0, 0.0)  # 4 m to the left, overtaken at 6 m/s
    leaving = (8.0, 0.0, 3.0, 0.0)  # ahead, pulling away
    behind_falling_back = (-12.0, 0.0, -2.0, 0.0)
    for vehicle in (next_lane_passing, leaving, behind_falling_back):
        assert conflict_ttc(observation(vehicle)) == TTC_MAX


def test_empty_slots_never_warn_and_an_overlap_reads_zero() -> None:
    assert conflict_ttc(observation()) == TTC_MAX
    assert conflict_ttc(observation((2.0, 1.0, 1.0, 0.0))) == 0.0


def test_the_minimum_over_vehicles_and_any_batch_shape_in_numpy_and_torch() -> None:
    far, near = (60.0, 0.0, -10.0, 0.0), (15.0, 0.0, -5.0, 0.0)  # 5.5 s and 2 s
    batch = np.stack([observation(far), observation(far, near), observation()])
    expected = np.array([5.5, 2.0, TTC_MAX], dtype=np.float32)
    np.testing.assert_allclose(conflict_ttc(batch), expected, rtol=1e-5)
    np.testing.assert_allclose(conflict_ttc(torch.from_numpy(batch)).numpy(), expected, rtol=1e-5)
    assert conflict_ttc(batch.reshape(3, 1, OBS_DIM)).shape == (3, 1)
    with pytest.raises(ValueError, match="observations"):
        conflict_ttc(batch[:, :-1])
    with pytest.raises(ValueError, match="observations"):
        conflict_ttc(batch.tolist())


# -- a staged crossing collision in the real world ---------------------------------------------


def _crossing(lane_a: AbstractLane, lane_b: AbstractLane) -> tuple[float, float]:
    """(s on a, s on b) where the centre lines of two straight crossing lanes meet."""
    p, q = lane_a.position(0.0, 0.0), lane_b.position(0.0, 0.0)
    d, e = lane_a.direction, lane_b.direction
    s_a, s_b = np.linalg.solve(np.column_stack([d, -e]), q - p)
    return float(s_a), float(s_b)


def _staged_crossing(ahead: float = 25.0, speed: float = 8.0) -> DrivingEnv:
    """town05's central crossing: the ego on the east-west street `ahead` metres before it and
    one background vehicle on the north-south street as far before it at the same speed."""
    env = DrivingEnv(map="town05", vehicles=1, max_steps=200)
    env.reset(seed=0)
    ego_index, cross_index = ("ew_west", "ew_east", 0), ("ns_south", "ns_north", 0)
    ego_lane, cross_lane = env.network.get_lane(ego_index), env.network.get_lane(cross_index)
    s_ego, s_cross = _crossing(ego_lane, cross_lane)
    ego = env.ego
    ego.position = ego_lane.position(s_ego - ahead, 0.0)
    ego.heading = ego_lane.heading_at(s_ego - ahead)
    ego.speed = speed
    ego.on_state_update()
    crosser = traffic.TownVehicle(env.road, cross_lane.position(s_cross - ahead, 0.0),
                                  cross_lane.heading_at(s_cross - ahead), speed,
                                  target_lane_index=cross_index, target_speed=speed)
    crosser.enable_lane_change = False
    env.road.vehicles[:] = [ego, crosser]
    return env


def test_the_conflict_ttc_warns_of_a_staged_crossing_collision_the_front_ttc_misses() -> None:
    env = _staged_crossing()
    observation_now = env.step([0.0, 0.0])[0]  # the ego holds its speed and lane
    stats = EpisodeStats(EvalEpisode("town05", 1, 0, 0), env.world.reward.v_des, env.world.dt)
    info: dict = {}
    for _ in range(100):
        next_observation, reward, terminated, _, info = env.step([0.0, 0.0])
        stats.add(observation_now, reward, info, None)
        observation_now = next_observation
        if terminated:
            break
    assert info["crashed"], "the staged crossing must end in a collision"
    before = stats.front_ttcs[:-1]  # the impact's own state is no warning
    assert min(before) == TTC_MAX, "the front TTC sees no leader before the crosser is in lane"
    first = next(k for k, t in enumerate(stats.conflict_ttcs) if t < TTC_THRESHOLD)
    lead = (len(stats.conflict_ttcs) - first) * env.world.dt
    assert lead >= 1.0, f"the conflict TTC warned only {lead:.1f} s before the impact"
    row = stats.row("expert", "expert", 0.0, 1)
    assert row["collision"]
    assert (row["collision_warned_front"], row["collision_warned_conflict"]) == (0.0, 1.0)
    assert math.isnan(row["warning_lead_front"])
    assert row["warning_lead_conflict"] == pytest.approx(lead)
    assert row["ttc_below_2_5_rate"] == 0.0 < row["conflict_ttc_below_2_5_rate"]


# -- the warning share and the risk setting ---------------------------------------------------


def test_a_warning_counts_only_inside_the_window_and_before_the_impact() -> None:
    dt = 0.1
    quiet = [TTC_MAX] * 40
    assert math.isnan(warning_lead(quiet, dt))
    assert warning_lead([*quiet, 2.0, *[TTC_MAX] * 29], dt) == pytest.approx(3.0)  # 3.0 s before
    assert math.isnan(warning_lead([*quiet, 2.0, *[TTC_MAX] * 30], dt))  # 3.1 s before
    assert math.isnan(warning_lead([*quiet, 2.5], dt))  # not below the threshold
    assert warning_lead([*quiet, 1.0, TTC_MAX, 0.5], dt) == pytest.approx(0.3)  # the first one
    with pytest.raises(ValueError, match="dt"):
        warning_lead(quiet, 0.0)


def _row(collision: bool, warned_front: bool, warned_conflict: bool, seed: int = 0) -> dict:
    def warned(flag: bool) -> float:
        return float(flag) if collision else math.nan

    return {"method": "m", "map": "town05", "vehicles": 60, "return": 0.0, "train_seed": seed,
            "collision": collision, "collision_warned_front": warned(warned_front),
            "collision_warned_conflict": warned(warned_conflict)}


def test_the_warning_share_is_over_collision_episodes_only() -> None:
    # more than polars' 100 inferred rows without a collision before the first one
    rows = pl.DataFrame([_row(False, False, False)] * 120 + [_row(True, False, True)] * 3
                        + [_row(True, False, False)])
    (entry,) = summarize(rows)
    assert entry["collision"]["mean"] == pytest.approx(4 / 124)
    assert entry["collision_warned_front"]["mean"] == 0.0
    assert entry["collision_warned_conflict"]["mean"] == pytest.approx(0.75)
    assert entry["collision_warned_conflict"]["n"] == 4
    # over training seeds: each seed's share over its own collisions (seed 1: 1 of 2)
    seeded = pl.DataFrame([*rows.to_dicts(), _row(False, False, False, 1),
                           _row(True, False, True, 1), _row(True, False, False, 1)])
    (over_seeds,) = across_seeds(seeded)
    assert over_seeds["collision_warned_conflict"]["mean"] == pytest.approx((0.75 + 0.5) / 2)


def test_the_risk_setting_picks_the_ttc_of_the_high_risk_test() -> None:
    obs = observation((20.0, -20.0, -8.0, 8.0))  # a crosser about 2 s out, no leader
    info = {"speed": 5.0, "accel_lat": 0.0, "lateral_deviation": 0.1, "min_lidar": 30.0,
            "ttc": TTC_MAX, "d_front": 50.0}
    front, conflict = step_risk(obs, info, 5.0), step_risk(obs, info, 5.0, "conflict")
    assert (front.near_collision, front.high_risk) == (False, False)
    assert (conflict.near_collision, conflict.high_risk) == (True, True)
    assert front.conflict_ttc == conflict.conflict_ttc < TTC_THRESHOLD
    assert front.front_ttc == conflict.front_ttc == TTC_MAX
    with pytest.raises(ValueError, match="risk_ttc"):
        step_risk(obs, info, 5.0, "closest")
    with pytest.raises(ValueError, match="risk_ttc"):
        EpisodeStats(EvalEpisode("town05", 1, 0, 0), 5.0, 0.1, "closest")


# -- RGSE's risk input --------------------------------------------------------------------------

SMALL = {
    "rhdif.width": 32, "rhdif.hidden": 64, "rhdif.blocks": 1, "rhdif.time_dim": 16,
    "rgse.risk_hidden": 16, "cmcm.heads": 2, "critic.hidden": [32, 32], "value.hidden": [32, 32],
    "guidance.net.hidden": [32, 32], "guidance.time_dim": 16, "critics": 2, "candidates": 4,
    "batch_size": 32, "pretrain_steps": 1,
}
RISK_IN = "tokens.risk_mlp.0.weight"
"""The risk MLP's first layer in the denoiser's state dict: (risk inputs, hidden)."""


@pytest.fixture(scope="module")
def driving() -> Transitions:
    """Real observations: the exploration policy's first steps in town05 at 40 vehicles."""
    env = DrivingEnv(map="town05", vehicles=40, max_steps=80)
    policy = make_policy("random")
    obs, _ = env.reset(seed=0)
    policy.reset(env, 0)
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "done")}
    done = False
    while not done:
        action = np.clip(policy.act(obs, env), -1.0, 1.0)
        nxt, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, reward, nxt, float(terminated)), strict=True):
            rows[key].append(value)
        obs, done = nxt, terminated or truncated
    arrays = {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}
    return Transitions.from_arrays(arrays["obs"], arrays["act"], arrays["rew"] / 10.0,
                                   arrays["next"], arrays["done"], np.asarray([0]))


def _agent(driving: Transitions, **overrides: object) -> DiDrive:
    spec = Spec.from_arrays(driving.observations.numpy(), driving.actions.numpy())
    torch.manual_seed(0)
    return DiDrive(with_overrides(Config(), {**SMALL, **overrides}), spec)


def _shapes(agent: DiDrive) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in agent.nets["denoiser"].state_dict().items()}


def test_the_default_risk_input_is_the_papers_and_old_checkpoints_load(
    driving: Transitions, tmp_path: Path
) -> None:
    paper = _agent(driving)
    assert paper.config.rgse.risk_input == "paper"
    assert _shapes(paper)[RISK_IN][0] == len(RISK_INPUTS) == 4
    conflict = _agent(driving, **{"rgse.risk_input": "conflict_ttc"})
    changed = {k for k, shape in _shapes(paper).items() if _shapes(conflict)[k] != shape}
    assert set(_shapes(conflict)) == set(_shapes(paper)) and changed == {RISK_IN}
    # a checkpoint written before the setting existed: its stored config has no risk_input
    path = save_checkpoint(tmp_path / "old.pt", paper, step=1)
    payload = torch.load(path, weights_only=False)
    for name in ("risk_input", "ttc_scale"):
        del payload["config"]["rgse"][name]
    torch.save(payload, path)
    loaded = load_checkpoint(path).algorithm
    assert loaded.config.rgse == paper.config.rgse and loaded.config.rgse.risk_input == "paper"
    states = driving.observations[:4]
    torch.testing.assert_close(loaded.diagnose(states)["modality_risk_weights"],
                               paper.diagnose(states)["modality_risk_weights"])
    with pytest.raises(ConfigError, match="risk_input"):
        with_overrides(Config(), {"rgse.risk_input": "closest"})
    with pytest.raises(ValueError, match="ttc_scale"):
        RGSEConfig(ttc_scale=0.0)


@pytest.mark.parametrize("risk_input", ["paper", "conflict_ttc"])
def test_both_risk_inputs_build_and_train_one_step(driving: Transitions, risk_input: str) -> None:
    agent = _agent(driving, **{"rgse.risk_input": risk_input})
    denoiser = agent.nets["denoiser"]
    before = {n: p.detach().clone() for n, p in denoiser.named_parameters() if "risk_mlp" in n}
    losses = agent.update(driving.sample(32, agent.generator))
    assert losses and all(math.isfinite(v) for v in losses.values()), losses
    after = dict(denoiser.named_parameters())
    assert all(not torch.equal(before[n], after[n]) for n in before), "the risk MLP must learn"


@pytest.mark.parametrize("risk_input", ["paper", "conflict_ttc"])
def test_only_the_conflict_input_lets_a_crosser_move_the_risk_gate(
    driving: Transitions, risk_input: str
) -> None:
    agent = _agent(driving, **{"rgse.risk_input": risk_input})
    calm = torch.as_tensor(observation())  # nothing listed: the conflict TTC is at its cap
    crossing = torch.as_tensor(observation((20.0, -20.0, -8.0, 8.0)))  # ~2 s from a conflict
    gates = agent.diagnose(torch.stack([calm, crossing]))["risk_gate_activation"]
    assert bool(gates[0] != gates[1]) == (risk_input == "conflict_ttc")


def test_data_stats_reads_the_conflict_ttc_of_every_stored_step(driving_dataset) -> None:
    from didrive.data.loader import load_dataset
    from didrive.data.stats import conflict_ttcs

    observations = load_dataset(driving_dataset).observations
    ttcs = conflict_ttcs(driving_dataset, chunk=7)  # chunks that straddle nothing in particular
    assert ttcs.shape == (len(observations),)
    np.testing.assert_array_equal(ttcs, conflict_ttc(np.asarray(observations)))
    assert (ttcs < TTC_MAX).any(), "real traffic closes in on the ego somewhere"
