"""Dataset statistics with polars: what the mix holds and how heavy the reward's tail is.

Only the episode index, three per-step arrays (`rewards`, `infos/r_collision`,
`infos/r_offroad`) and the observations' vehicles block are read, in chunks. A "penalty event"
is a step whose collision or off-road term is non-zero (the −100 the reward adds); a "near miss"
a step whose conflict-aware TTC (`layout.conflict_ttc`, docs/notes/risk.md) is below
`layout.TTC_THRESHOLD`: the risky transitions 3DICE is built to reweight, counted whether or not
they end in a penalty.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from didrive.data.layout import TTC_THRESHOLD, conflict_ttc
from didrive.data.loader import shard_paths
from didrive.data.schema import EPISODE_FIELDS
from didrive.data.shards import open_shard, read_index, require

# Lazy (docs/notes/architecture-imports.md): matplotlib (+0.4 s), for the histogram only.

QUANTILES: tuple[float, ...] = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)


@dataclass(frozen=True, eq=False)
class DatasetStats:
    """Tables (polars DataFrames) and headline figures of one dataset."""

    path: Path
    episodes: pl.DataFrame
    """One row per episode: the index fields plus `penalty_events`."""
    step_rewards: pl.DataFrame
    """One row per step: `policy`, `reward`, `penalty_event`, `near_miss`."""
    by_policy: pl.DataFrame
    by_density: pl.DataFrame
    by_policy_density: pl.DataFrame
    distributions: pl.DataFrame
    """Per (quantity, policy): count, mean, std, min, q01 … q99, max."""
    heavy_tail: dict[str, float]
    risk_rates: pl.DataFrame
    """Per policy: penalty steps, near misses and collision / off-road endings per 1,000 steps."""
    scene_rates: pl.DataFrame
    """The same per scene: each staged scenario family, and RANDOM_SCENE."""
    end_causes: pl.DataFrame
    """Per (policy, end_cause): episodes, share of the policy's episodes, and the mean relative
    position and speeds at impact ("untyped": shards written before causes were recorded)."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "episodes": self.episodes.height,
            "steps": self.step_rewards.height,
            "by_policy": self.by_policy.to_dicts(),
            "by_density": self.by_density.to_dicts(),
            "by_policy_density": self.by_policy_density.to_dicts(),
            "distributions": self.distributions.to_dicts(),
            "heavy_tail": self.heavy_tail,
            "risk_rates": self.risk_rates.to_dicts(),
            "scene_rates": self.scene_rates.to_dicts(),
            "end_causes": self.end_causes.to_dicts(),
        }

    def to_text(self) -> str:
        return render_text(self)


def dataset_stats(path: Path) -> DatasetStats:
    """Statistics of a dataset directory or a single shard."""
    episodes, steps = _read(Path(path))
    return DatasetStats(
        path=Path(path),
        episodes=episodes,
        step_rewards=steps,
        by_policy=group_table(episodes, ["policy"]),
        by_density=group_table(episodes, ["vehicles"]),
        by_policy_density=group_table(episodes, ["policy", "vehicles"]),
        distributions=distribution_table(episodes, steps),
        heavy_tail=heavy_tail(episodes, steps),
        risk_rates=risk_rate_table(episodes, steps),
        scene_rates=risk_rate_table(episodes, steps, "scene"),
        end_causes=end_cause_table(episodes),
    )


def _read(path: Path) -> tuple[pl.DataFrame, pl.DataFrame]:
    frames, steps = [], []
    for shard in shard_paths(path):
        index = read_index(shard)
        with open_shard(shard) as file:
            rewards = require(file, "rewards", shard)[()]
            penalty = (require(file, "infos/r_collision", shard)[()] != 0) | (
                require(file, "infos/r_offroad", shard)[()] != 0
            )
        lengths = index["length"].astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        events = np.add.reduceat(penalty.astype(np.int64), starts) if len(rewards) else lengths * 0
        frame = pl.DataFrame({field: index[field].tolist() for field in EPISODE_FIELDS})
        scenes = [scenario or RANDOM_SCENE for scenario in frame["scenario"]]
        frames.append(frame.with_columns(penalty_events=pl.Series(events.tolist()),
                                         scene=pl.Series(scenes, dtype=pl.String)))
        steps.append(
            pl.DataFrame(
                {
                    "policy": np.repeat(index["policy"], lengths).tolist(),
                    "scene": np.repeat(np.asarray(scenes, dtype=object), lengths).tolist(),
                    "reward": rewards.astype(np.float64),
                    "penalty_event": penalty,
                    "near_miss": shard_conflict_ttcs(shard) < TTC_THRESHOLD,
                }
            )
        )
    return pl.concat(frames).sort("episode_id"), pl.concat(steps)


IMPACT_COLUMNS: tuple[str, ...] = (
    "impact_dx", "impact_dy", "impact_ego_speed", "impact_other_speed",
)


PER_STEPS = 1000
"""The risk rates' unit: per this many steps."""


RANDOM_SCENE = "random_scene"
"""The scene of an episode that started from a random scene (not a staged scenario)."""


def risk_rate_table(episodes: pl.DataFrame, steps: pl.DataFrame, by: str = "policy"
                    ) -> pl.DataFrame:
    """Per `by` value (policy, or scene) and overall: steps, then penalty steps, near-miss steps
    and episodes ending in a collision or off the road, each per 1,000 steps."""
    events = steps.group_by(by).agg(
        steps=pl.len(), penalty_steps=pl.col("penalty_event").sum(),
        near_miss_steps=pl.col("near_miss").sum())
    endings = episodes.group_by(by).agg(
        collisions=pl.col("collision").sum(), offroads=pl.col("offroad").sum())
    table = events.join(endings, on=by).sort(by)
    table = pl.concat([table, table.select(pl.lit("all").alias(by), pl.exclude(by).sum())],
                      how="vertical_relaxed")
    per = PER_STEPS / pl.col("steps")
    return table.select(
        by, "steps",
        penalty_steps_per_1000=pl.col("penalty_steps") * per,
        near_misses_per_1000=pl.col("near_miss_steps") * per,
        collisions_per_1000=pl.col("collisions") * per,
        offroads_per_1000=pl.col("offroads") * per,
    )


def end_cause_table(episodes: pl.DataFrame) -> pl.DataFrame:
    """What ended the episodes, per policy: counts, shares and the mean state at impact."""
    per_policy = episodes.group_by("policy").agg(pl.len().alias("policy_episodes"))
    return (
        episodes.group_by(["policy", "end_cause"])
        .agg(pl.len().alias("episodes"),
             *[pl.col(c).fill_nan(None).mean().alias(f"mean_{c}") for c in IMPACT_COLUMNS])
        .join(per_policy, on="policy")
        .with_columns(share=pl.col("episodes") / pl.col("policy_episodes"))
        .drop("policy_episodes")
        .sort(["policy", "end_cause"])
    )


def group_table(episodes: pl.DataFrame, keys: list[str]) -> pl.DataFrame:
    """Episodes, steps, shares and outcome rates per group."""
    total_episodes, total_steps = episodes.height, int(episodes["length"].sum())
    return (
        episodes.group_by(keys)
        .agg(
            episodes=pl.len(),
            steps=pl.col("length").sum(),
            mean_length=pl.col("length").mean(),
            mean_return=pl.col("episode_return").mean(),
            mean_distance=pl.col("distance").mean(),
            success_rate=pl.col("success").mean(),
            collision_rate=pl.col("collision").mean(),
            offroad_rate=pl.col("offroad").mean(),
        )
        .with_columns(
            episode_share=pl.col("episodes") / total_episodes,
            step_share=pl.col("steps") / total_steps,
        )
        .sort(keys)
    )


def _describe(values: np.ndarray) -> dict[str, float]:
    row = {
        "count": float(len(values)),
        "mean": float(values.mean()),
        "std": float(values.std()),
        "min": float(values.min()),
    }
    for q, value in zip(QUANTILES, np.quantile(values, QUANTILES), strict=True):
        row[f"q{round(q * 100):02d}"] = float(value)
    row["max"] = float(values.max())
    return row


def distribution_table(episodes: pl.DataFrame, steps: pl.DataFrame) -> pl.DataFrame:
    """Per-step reward and episode return distributions, overall and per policy."""
    rows = []
    for quantity, frame, column in (
        ("step_reward", steps, "reward"),
        ("episode_return", episodes, "episode_return"),
    ):
        groups = [("all", frame), *frame.sort("policy").group_by("policy", maintain_order=True)]
        for policy, part in groups:
            name = policy if isinstance(policy, str) else policy[0]
            values = part[column].to_numpy().astype(np.float64)
            rows.append({"quantity": quantity, "policy": name, **_describe(values)})
    return pl.DataFrame(rows)


def heavy_tail(episodes: pl.DataFrame, steps: pl.DataFrame) -> dict[str, float]:
    """Headline figures of the reward's tail."""
    rewards = steps["reward"].to_numpy()
    events = steps["penalty_event"].to_numpy()
    centred = rewards - rewards.mean()
    spread = rewards.std()
    skew = float((centred**3).mean() / spread**3) if spread > 0 else 0.0

    def share(column: str) -> float:
        return float(episodes[column].to_numpy().mean())

    near = steps["near_miss"].to_numpy()
    return {
        "penalty_event_steps": float(events.sum()),
        "penalty_event_step_share": float(events.mean()),
        "near_miss_steps": float(near.sum()),
        "near_miss_step_share": float(near.mean()),
        "collision_episode_share": share("collision"),
        "offroad_episode_share": share("offroad"),
        "success_episode_share": share("success"),
        "step_reward_min": float(rewards.min()),
        "step_reward_skew": skew,
        "negative_return_episode_share": float((episodes["episode_return"].to_numpy() < 0).mean()),
    }


def _fmt(value: Any) -> str:
    """Three decimals; tiny non-zero values (a heavy tail's shares) in scientific notation."""
    if isinstance(value, float):
        if value != 0 and abs(value) < 5e-3:
            return f"{value:.2e}"
        return f"{value:.3f}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def table_lines(frame: pl.DataFrame) -> list[str]:
    """A plain fixed-width rendering of a small table."""
    cells = [[_fmt(v) for v in row] for row in frame.rows()]
    widths = [
        max(len(name), *(len(row[i]) for row in cells)) if cells else len(name)
        for i, name in enumerate(frame.columns)
    ]
    lines = ["  ".join(name.rjust(w) for name, w in zip(frame.columns, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    return lines


def render_text(stats: DatasetStats) -> str:
    rates = ["episodes", "steps", "episode_share", "mean_return"]
    outcomes = ["success_rate", "collision_rate", "offroad_rate"]
    lines = [
        f"dataset {stats.path}: {stats.episodes.height} episodes, "
        f"{stats.step_rewards.height} steps",
        "",
        "per policy:",
        *table_lines(stats.by_policy.select(["policy", *rates, "step_share", *outcomes])),
        "",
        "per density (vehicles):",
        *table_lines(stats.by_density.select(["vehicles", *rates, *outcomes])),
        "",
        "per policy and density:",
        *table_lines(stats.by_policy_density.select(["policy", "vehicles", "episodes", *outcomes])),
        "",
        "distributions:",
        *table_lines(stats.distributions),
        "",
        "heavy tail:",
        *(f"  {key}: {_fmt(value)}" for key, value in stats.heavy_tail.items()),
        "",
        f"risk per {PER_STEPS:,} steps (near miss: conflict TTC < {TTC_THRESHOLD:g} s):",
        *table_lines(stats.risk_rates),
        *(["", "risk per scene (staged scenario families and random scenes):",
           *table_lines(stats.scene_rates)] if stats.scene_rates.height > 2 else []),
        "",
        "what ended the episodes (impact: the other vehicle in the ego's frame, speeds in m/s):",
        *table_lines(stats.end_causes),
    ]
    return "\n".join(lines)


def histogram_png(path: Path | DatasetStats, out: Path) -> Path:
    """PNG: per-step reward histogram (log counts) and episode returns per policy."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    stats = path if isinstance(path, DatasetStats) else dataset_stats(path)
    figure = Figure(figsize=(11, 4), layout="constrained")
    FigureCanvasAgg(figure)
    steps_axis, returns_axis = figure.subplots(1, 2)
    steps_axis.hist(stats.step_rewards["reward"].to_numpy(), bins=120, log=True, color="0.3")
    steps_axis.set(title="per-step reward", xlabel="reward", ylabel="steps (log scale)")
    returns = stats.episodes.select("policy", "episode_return")
    bins = np.histogram_bin_edges(returns["episode_return"].to_numpy(), bins=50)
    for (policy,), part in returns.sort("policy").group_by("policy", maintain_order=True):
        values = part["episode_return"].to_numpy()
        returns_axis.hist(values, bins=bins, alpha=0.6, label=f"{policy} ({len(values)})")
    returns_axis.set(title="episode return per policy", xlabel="return", ylabel="episodes")
    returns_axis.legend()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=100)
    return out


def conflict_ttcs(path: Path, chunk: int = 65536) -> np.ndarray:
    """The conflict TTC [s] of every stored step (`layout.conflict_ttc` of its observation), in
    manifest and step order, for a dataset directory or a single shard: what a near-miss count
    reads (TTC < 2.5 s, docs/notes/risk.md). Observations are read `chunk` rows at a time, so a
    shard is never held in memory whole."""
    parts = [shard_conflict_ttcs(shard, chunk) for shard in shard_paths(Path(path))]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.float32)


def shard_conflict_ttcs(shard: Path, chunk: int = 65536) -> np.ndarray:
    """`conflict_ttcs` of one shard."""
    if chunk < 1:
        raise ValueError(f"chunk: must be >= 1, got {chunk}")
    parts = []
    with open_shard(shard) as file:
        observations = require(file, "observations", shard)
        for start in range(0, len(observations), chunk):
            parts.append(conflict_ttc(observations[start : start + chunk]))
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.float32)
