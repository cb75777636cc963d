"""The evaluator reads whatever diagnostics an algorithm declares (`Algorithm.diagnostics`), and
nothing of one algorithm's names is built into it."""

from __future__ import annotations

import math

import numpy as np
import polars as pl

from didrive.algorithms.didrive import STEERING
from didrive.algorithms.registry import ALGORITHM_NAMES, declared_diagnostics
from didrive.data.layout import MODALITIES
from didrive.platform.evaluate.episode import EvalEpisode, run_eval_episode
from didrive.platform.evaluate.metrics import METRICS, summarize
from didrive.platform.world.config import WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import StoppedPolicy


class ProbedPolicy(StoppedPolicy):
    """A stopped ego that declares one diagnostic of its own, `probe`, reading 1, 2, 3, ...,
    and (`with_rgse`) RGSE's gate and CMCM's modality weights as DiDrive reports them."""

    diagnostics = ("probe",)

    def __init__(self, with_rgse: bool = True) -> None:
        super().__init__()
        self.calls, self.with_rgse = 0, with_rgse

    def diagnose(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        del observation
        self.calls += 1
        rgse = {"risk_gate_activation": np.float64(0.25),
                "modality_risk_weights": np.full(len(MODALITIES), 1 / len(MODALITIES))}
        return {**(rgse if self.with_rgse else {}), "probe": np.float64(self.calls)}


def test_a_declared_diagnostic_becomes_a_row_column_and_a_summary_entry() -> None:
    env = DrivingEnv(WorldConfig(map="town03", vehicles=5, max_steps=6))
    episode = EvalEpisode("town03", 5, 0, 11)
    row = run_eval_episode(env, ProbedPolicy(), episode, "probed")
    assert row["probe"] == np.mean([1, 2, 3, 4, 5, 6])
    plain = run_eval_episode(env, StoppedPolicy(), episode, "stopped")
    assert not set(STEERING) & set(plain) and "probe" not in plain
    (entry,) = summarize(pl.DataFrame([row]), diagnostics=("probe",))
    assert entry["probe"]["mean"] == 3.5
    assert row["risk_gate_activation"] == 0.25


def test_a_policy_without_didrives_modules_reports_only_its_own_diagnostics() -> None:
    """No gate or modality weights in its diagnostics (another algorithm's `diagnose`): the
    row has its own columns and NaN for the RGSE / CMCM ones, no KeyError."""
    env = DrivingEnv(WorldConfig(map="town03", vehicles=5, max_steps=6))
    row = run_eval_episode(env, ProbedPolicy(with_rgse=False), EvalEpisode("town03", 5, 0, 11),
                           "probed")
    assert row["probe"] == np.mean([1, 2, 3, 4, 5, 6])
    assert math.isnan(row["risk_gate_activation"]) and math.isnan(row["risk_attention_alignment"])


def test_only_didrive_declares_diagnostics_and_the_metrics_name_none() -> None:
    declared = {name: declared_diagnostics(name) for name in ALGORITHM_NAMES}
    assert declared["didrive"] == STEERING
    assert all(not names for name, names in declared.items() if name != "didrive")
    assert not set(STEERING) & set(METRICS)
