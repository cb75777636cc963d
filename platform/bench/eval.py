"""`didrive bench eval`: evaluation episodes/min with 1 and with 2 Ray workers, side by side.

The policy is a checkpoint (`--checkpoint`) or, by default, DiDrive at the paper's settings
(15 denoising steps, 32 candidates, 16 critics) with freshly initialised weights: the cost of a
decision does not depend on what the weights learned, and the question is whether diffusion
inference dominates the simulator. Both runs evaluate the same episodes (paired seeds).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import polars as pl

from didrive.algorithms.base import Spec
from didrive.algorithms.checkpoint import save_checkpoint
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.data.layout import OBS_DIM
from didrive.platform.evaluate.driver import EvalConfig, PolicySource, evaluate


def default_checkpoint(directory: Path) -> Path:
    """An untrained paper-size DiDrive saved as a checkpoint (weights do not change timing)."""
    # the paper's decision: 32 guided candidates and the critics' argmax
    algorithm = make_algorithm("didrive", Spec(OBS_DIM, 2),
                               make_config("didrive", {"selection": "mean"}))
    return save_checkpoint(directory / "didrive-untrained.pt", algorithm, step=0)


def policy_share(rows: pl.DataFrame) -> float:
    """Share of (policy + simulator) time spent in the policy's decisions."""
    policy = float(rows["policy_seconds"].sum())
    return policy / max(policy + float(rows["sim_seconds"].sum()), 1e-9)


def run_eval_bench(
    checkpoint: Path | None = None,
    episodes: int = 16,
    max_steps: int = 200,
    vehicles: int = 40,
    seed: int = 0,
    lockstep: int = 4,
    overrides: tuple[str, ...] = (),
) -> dict[str, Any]:
    """`overrides`: acting changes of the policy's config (e.g. inference_dtype=bfloat16)."""
    config = EvalConfig(maps=("town03",), densities=(vehicles,), episodes=episodes, seed=seed,
                        max_steps=max_steps, lockstep=lockstep)
    groups = -(-episodes // lockstep)
    if groups < 2:
        raise ValueError(f"--episodes {episodes} with --lockstep {lockstep} is one group, one "
                         "worker's task: 2 workers cannot both work; give at least "
                         f"{2 * lockstep} episodes")
    with tempfile.TemporaryDirectory() as tmp:
        path = checkpoint or default_checkpoint(Path(tmp))
        source = PolicySource.from_checkpoint(Path(path), overrides=overrides)
        one = evaluate(source, config, workers=1)
        two = evaluate(source, config, workers=2)
    keys = ["map", "vehicles", "episode_id", "steps", "return"]
    paired = one.rows.select(keys).equals(two.rows.select(keys))
    return_gap = float((one.rows["return"] - two.rows["return"]).abs().max())
    scaling = two.episodes_per_minute / one.episodes_per_minute
    share = policy_share(pl.concat([one.rows, two.rows]))
    latency = float(pl.concat([one.rows, two.rows])["latency_ms_median"].median())
    lines = [
        f"policy {source.label} ({'given checkpoint' if checkpoint else 'untrained, paper size'})"
        f", {episodes} episodes x {max_steps} steps, town03 at {vehicles} vehicles, "
        f"{groups} lockstep groups of up to {lockstep}"
        + (f", overrides {' '.join(overrides)}" if overrides else ""),
        f"1 worker : {one.episodes_per_minute:.2f} episodes/min ({one.seconds:.1f} s)",
        f"2 workers: {two.episodes_per_minute:.2f} episodes/min ({two.seconds:.1f} s)",
        f"scaling {scaling:.2f}x (target >= 1.7 on 2 cores); same rows in both runs: {paired}"
        + ("" if paired else f" (largest return difference {return_gap:.3g})"),
        f"policy share of episode time {share:.0%}; median decision {latency:.1f} ms",
    ]
    return {
        "lines": lines,
        "episodes_per_min_1": one.episodes_per_minute,
        "episodes_per_min_2": two.episodes_per_minute,
        "decisions_per_s_1": float(one.rows["steps"].sum()) / one.seconds,
        "decisions_per_s_2": float(two.rows["steps"].sum()) / two.seconds,
        "mean_episode_steps": float(one.rows["steps"].mean()),
        "scaling": scaling,
        "policy_time_share": share,
        "decision_ms_median": latency,
        "paired_rows_identical": paired,
        "paired_return_gap": return_gap,
        "episodes": episodes,
        "max_steps": max_steps,
        "lockstep": lockstep,
        "overrides": list(overrides),
    }
