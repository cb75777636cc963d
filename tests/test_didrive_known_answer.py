"""DiDrive's known answer on states of the driving world (issue 18): a slower leader close ahead.

The states are real 307-dim Town03 observations (`DrivingEnv`, 20 vehicles). After a reset the
ego drives at 2.5-4.5 m/s with no background vehicle within 25 m. A leader is then put on the
ego's route with a bumper gap of 3-7 m: half of them a stopped car, the rest a slow TownVehicle
at 0.5-1.5 m/s. The ego coasts one or three steps, so the leader shows in d_front, Δv, the
LiDAR and the vehicles block. In each state the data holds "brake" (longitudinal -0.8) and
"drive on" (+0.8) equally often, both with steer 0 and noise 0.05. A behaviour model therefore
learns a 50/50 mix, and only the values tell the two apart.

What comes from the world, and what is made explicit:
- Every observation comes from the world.
- Brake rows: one real step of a deep copy of the env gives the reward, the next observation
  and the done flag. The reward is about the speed term (2.3-4.0 before scaling), and the
  step is never terminal.
- Drive-on rows: a deep copy of the env holds that action until it crashes into the leader
  (4-18 steps). The row's reward is the discounted return Σ γ^k r_k of
  those steps, the paper's -100 collision penalty included (-56 to -89 before scaling); its
  next observation is the crash; the row is terminal. This is the one made-explicit part.
  One 0.1 s step cannot tell the two actions apart, because highway-env moves a vehicle at
  its old speed and only then changes the speed. So "drive on" is a held option, and the
  world computes its outcome.
- The answer is checked in the world, not assumed. A state is kept only if holding the
  nominal brake is safe for 1.2 s and driving on crashes (in training states: every noisy
  copy). Measured: 78 of 80 constructed states are kept (46 training, 32 evaluation); 75
  of 80 with the construction's seed 1.
Rewards are scaled as the platform scales them (`REWARD_SCALE`).

The agent: small widths, 400 behaviour and 200 3DICE updates. Its measured brake shares
(longitudinal < 0) are in the tests' docstrings.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from highway_env.vehicle.kinematics import Vehicle

from didrive.algorithms.base import Spec
from didrive.algorithms.config import with_overrides
from didrive.algorithms.didrive import Config, DiDrive
from didrive.algorithms.replay import Transitions
from didrive.platform.train import TrainConfig
from didrive.platform.world.config import WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import heading_along, position_along
from didrive.platform.world.traffic import TownVehicle

REWARD_SCALE = TrainConfig.reward_scale
"""The platform's reward scale (`didrive train`'s default), so that Q has the size it has in
training: a crash costs -100 · REWARD_SCALE."""
GAMMA = Config().gamma
"""Discount of the drive-on option's return: DiDrive's own γ."""
BRAKE, DRIVE_ON = -0.8, 0.8
"""Longitudinal actions of the two behaviours (steer 0 for both)."""
ACTION_NOISE = 0.05
ACTION_COPIES = 2
"""Noisy copies of each behaviour per training state."""
LEADER_GAP = (3.0, 7.0)
"""Bumper gap to the leader [m]. Braking at -0.8 (4.8 m/s²) stops within 2.6 m from 4.5 m/s."""
LEADER_SPEED = (0.5, 1.5)
"""Speed of a moving leader [m/s]."""
STOPPED_SHARE = 0.5
"""Share of stopped leaders."""
COAST_STEPS = (1, 3)
"""Steps at action (0, 0) after the leader is placed: the decision states of one reset."""
SAFE_STEPS = 12
"""The nominal brake must stay clear of any crash for this many steps (1.2 s; a stop from
4.5 m/s takes 0.94 s)."""
CRASH_STEPS = 30
"""Driving on must crash within this many steps."""
STD_FLOOR = 1.0
"""Normalisation floor, one unit (m, m/s). With a few dozen states, most LiDAR rays read their
50 m range in every training state. With the platform's floor of 1e-3, a fresh state whose ray
hits something read up to 2.5e4 standard deviations out; with 1.0, at most 33."""
TRAIN_SEEDS = range(24)
EVAL_SEEDS = range(1000, 1016)

AGENT = {
    "rhdif.width": 32, "rhdif.hidden": 64, "rhdif.blocks": 1, "rhdif.time_dim": 16,
    "rgse.risk_hidden": 16, "cmcm.heads": 2,
    "critic.hidden": [64, 64], "value.hidden": [64, 64], "guidance.net.hidden": [64, 64],
    "guidance.time_dim": 16, "batch_size": 128, "pretrain_steps": 400,
    "behaviour_lr": 1e-3, "value_lr": 1e-3, "critic_lr": 1e-3, "guidance_lr": 1e-3,
    "eta": 0.9, "tau": 0.05,
}
"""Small widths (as tests/test_didrive.py's SMALL). The paper's 16 critics and 32 candidates.
The faster rates, η and τ are the bandit test's short-run settings. α stays at its default."""
DICE_STEPS = 200


@dataclass(frozen=True)
class LeaderTask:
    transitions: Transitions
    spec: Spec
    eval_observations: torch.Tensor
    """Fresh decision states (other reset seeds, same construction)."""
    kept_share: float
    """Share of the constructed states in which the world confirmed the known answer."""


def _leader_ahead(env: DrivingEnv, seed: int, rng: np.random.Generator) -> None:
    """Reset and put a leader on the ego's route a few metres ahead.

    The leader is a slow TownVehicle (IDM, no lane changes) or a stopped car. The stopped car
    is a kinematic Vehicle without a driver, because IDM at target speed 0 creeps at 0.3 m/s
    every other step.
    """
    env.reset(seed=seed)
    ahead = float(rng.uniform(*LEADER_GAP)) + TownVehicle.LENGTH  # centre to centre
    pieces = env.route_pieces(2 * ahead)
    position, heading = position_along(pieces, ahead), heading_along(pieces, ahead)
    if rng.random() < STOPPED_SHARE:
        leader = Vehicle(env.road, position, heading, speed=0.0)
        leader.check_collisions = False  # as background traffic: only the ego checks
    else:
        speed = float(rng.uniform(*LEADER_SPEED))
        leader = TownVehicle(env.road, position, heading, speed=speed, target_speed=speed,
                             enable_lane_change=False)
    env.road.vehicles.append(leader)


def _decision_states(
    env: DrivingEnv, seeds: range, rng: np.random.Generator
) -> Iterator[np.ndarray]:
    """For every seed, the observation at each of COAST_STEPS after `_leader_ahead`. `env` is in
    that state when the observation is yielded."""
    for reset_seed in seeds:
        _leader_ahead(env, reset_seed, rng)
        for coast in range(1, max(COAST_STEPS) + 1):
            obs, _, terminated, _, _ = env.step(np.zeros(2))
            if terminated:
                break
            if coast in COAST_STEPS:
                yield obs


@dataclass(frozen=True)
class Outcome:
    discounted_return: float
    observation: np.ndarray
    terminal: bool
    crashed: bool


def _hold(env: DrivingEnv, action: np.ndarray, steps: int) -> Outcome:
    """Hold `action` on a deep copy of `env` until it terminates or `steps` pass."""
    env = copy.deepcopy(env)
    total = 0.0
    for k in range(steps):
        obs, reward, terminated, _, info = env.step(action)
        total += GAMMA**k * reward
        if terminated:
            break
    return Outcome(total, obs, terminated, bool(info["crashed"]))


def _brake_is_safe(env: DrivingEnv) -> bool:
    return not _hold(env, np.array([BRAKE, 0.0]), SAFE_STEPS).terminal


def _driving_on_crashes(env: DrivingEnv) -> bool:
    return _hold(env, np.array([DRIVE_ON, 0.0]), CRASH_STEPS).crashed


def slower_leader_task(seed: int = 0) -> LeaderTask:
    """Training rows from the decision states of TRAIN_SEEDS: ACTION_COPIES noisy copies of each
    behaviour, with outcomes from the world. Evaluation observations from those of EVAL_SEEDS."""
    env = DrivingEnv(WorldConfig(map="town03", vehicles=20, max_steps=200))
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "done")}
    tried = 0
    for obs in _decision_states(env, TRAIN_SEEDS, rng):
        tried += 1
        if not _brake_is_safe(env):
            continue
        state_rows, crashes = [], []
        for longitudinal, horizon in ((BRAKE, 1), (DRIVE_ON, CRASH_STEPS)):
            for _ in range(ACTION_COPIES):
                action = np.array([longitudinal, 0.0]) + ACTION_NOISE * rng.standard_normal(2)
                action = np.clip(action, -1.0, 1.0)
                out = _hold(env, action, horizon)
                state_rows.append((obs, action, out.discounted_return, out.observation,
                                   float(out.terminal)))
                if longitudinal == DRIVE_ON:
                    crashes.append(out.crashed)
        if all(crashes):
            for row in state_rows:
                for key, value in zip(rows, row, strict=True):
                    rows[key].append(value)
    kept = len(rows["obs"]) // (2 * ACTION_COPIES)
    eval_obs = []
    for obs in _decision_states(env, EVAL_SEEDS, rng):
        tried += 1
        if _brake_is_safe(env) and _driving_on_crashes(env):
            eval_obs.append(obs)
    kept += len(eval_obs)
    arrays = {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}
    transitions = Transitions.from_arrays(arrays["obs"], arrays["act"], arrays["rew"],
                                          arrays["next"], arrays["done"],
                                          reward_scale=REWARD_SCALE)
    spec = Spec.from_arrays(arrays["obs"], arrays["act"], std_floor=STD_FLOOR)
    return LeaderTask(transitions, spec, torch.as_tensor(np.asarray(eval_obs)), kept / tried)


def brake_share(actions: torch.Tensor) -> float:
    return float((actions[:, 0] < 0).float().mean())


def train_agent(task: LeaderTask, seed: int = 0) -> DiDrive:
    """Stage 1 (behaviour pretraining), then DICE_STEPS 3DICE updates."""
    config = with_overrides(Config(), AGENT)
    agent = DiDrive(config, task.spec, seed=seed)
    for _ in range(config.pretrain_steps + DICE_STEPS):
        agent.update(task.transitions.sample(config.batch_size, agent.generator))
    return agent


@pytest.fixture(scope="module")
def leader() -> dict[str, object]:
    task = slower_leader_task()
    return {"task": task, "agent": train_agent(task)}


def test_the_world_confirms_the_known_answer(leader: dict) -> None:
    """Braking is safe and driving on crashes in almost every constructed state. The data mixes
    the two behaviours 50/50: crashes are terminal, brake steps are not."""
    task = leader["task"]
    assert task.kept_share >= 0.9
    data = task.transitions
    brake = data.actions[:, 0] < 0
    assert brake.float().mean().item() == 0.5
    assert bool((data.dones[~brake] == 1).all()) and bool((data.dones[brake] == 0).all())
    assert data.rewards[brake].min() > 0 > data.rewards[~brake].max()
    assert len(task.eval_observations) >= 24


def test_didrive_brakes_for_the_leader(leader: dict) -> None:
    """The behaviour model alone (guidance off, all candidates) brakes in about half of its
    samples. The guided candidates lean to braking, DiDrive's decision by the paper's rule (the
    argmax of the critics' mean Q over 32 guided candidates) brakes in at least 90 % of the
    fresh states, and one guided sample (selection "first", the default) clearly more often
    than the behaviour model.

    Measured brake shares, behaviour / guided candidates / act, agent seeds 0-2 (this test
    uses seed 0), at the defaults (α 0.05 relative, 32 guidance action copies): 0.41 / 0.83 /
    1.00, 0.47 / 0.90 / 1.00, 0.52 / 0.73 / 1.00; one guided sample (selection "first")
    0.78 / 0.88 / 0.78, the "lcb" rule 1.00 each. Steering diagnostics on these states:
    guidance shift 0.39-0.75, Q gain 0.9-2.3, candidate w ESS / N 0.34-0.45
    (docs/notes/didrive.md, "Calibration"). With α 0.5 in Q units and the plain guidance
    input (as at 2d853c5) the guided candidates braked in 0.76-0.85. With both guidance and
    selection off, the next test's share is about one half.
    """
    agent, obs = leader["agent"], leader["task"].eval_observations
    behaviour = brake_share(agent.sample_actions(obs, 0.0, select=False))
    assert 0.3 <= behaviour <= 0.7, behaviour
    guided = brake_share(agent.sample_actions(obs, agent.config.guidance_scale, select=False))
    assert guided >= behaviour + 0.15, (guided, behaviour)
    shipped = agent.config
    try:
        agent.config = replace(shipped, selection="mean")
        chosen = brake_share(agent.act(obs))
        agent.config = replace(shipped, selection="first")
        first = brake_share(agent.act(obs.repeat(4, 1)))
    finally:
        agent.config = shipped
    assert chosen >= 0.9, chosen
    assert first >= behaviour + 0.15, (first, behaviour)


def test_without_guidance_and_selection_the_decision_is_a_coin_flip(leader: dict) -> None:
    """Guidance scale 0 and one candidate (nothing to select from): `act` is one behaviour
    sample and brakes in about half of the decisions, so the test above fails when 3DICE's
    guidance and selection are off. Eight decisions per fresh state.

    Measured, agent seeds 0-4: 0.42, 0.47, 0.54, 0.48, 0.60.
    """
    agent, obs = leader["agent"], leader["task"].eval_observations
    shipped = agent.config
    agent.config = replace(shipped, guidance_scale=0.0, candidates=1)
    try:
        share = brake_share(agent.act(obs.repeat(8, 1)))
    finally:
        agent.config = shipped
    assert 0.3 <= share <= 0.7, share
