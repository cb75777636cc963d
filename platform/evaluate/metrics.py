"""Aggregates of evaluation rows: means with 95 % bootstrap intervals, IQM, across seeds.

One row per episode (see episode.py). Per group (method, map, vehicles) every metric gets its
mean and a percentile bootstrap interval over episodes (seeded, so a report is reproducible).
When rows carry several training seeds (`train_seed`), `across_seeds` summarises the per-seed
means instead: the mean over seeds with a bootstrap interval over seeds, and the interquartile
mean (rliable's IQM) of the episode returns pooled over seeds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import polars as pl

from didrive.algorithms.didrive import STEERING
from didrive.data.schema import END_CAUSES, UNTYPED

METRICS: tuple[str, ...] = (
    "success",
    "return",
    "distance",
    "collision",
    "offroad",
    "mean_lateral_deviation",
    "ttc_below_2_5_rate",
    "high_risk_throttle_mean",
    "risk_gate_activation",
    "risk_attention_alignment",
    *STEERING,
    "latency_ms_median",
)
"""Aggregated quantities; booleans become rates (success rate = mean of `success`)."""
GROUP: tuple[str, ...] = ("method", "map", "vehicles")
BOOTSTRAP_SAMPLES = 2000
CONFIDENCE = 0.95


def bootstrap_ci(
    values: np.ndarray, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean; NaNs dropped; (nan, nan) when empty."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return math.nan, math.nan
    if len(values) == 1:
        return float(values[0]), float(values[0])
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(samples, len(values)))].mean(axis=1)
    tail = (1 - CONFIDENCE) / 2 * 100
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(low), float(high)


def seed_means(values: np.ndarray, groups: np.ndarray) -> list[np.ndarray]:
    """The finite values of each group (training seed), groups in sorted order, empty ones
    dropped."""
    values = np.asarray(values, dtype=np.float64)
    groups = np.asarray(groups)
    out = []
    for group in np.unique(groups):
        chosen = values[groups == group]
        chosen = chosen[np.isfinite(chosen)]
        if len(chosen):
            out.append(chosen)
    return out


def mean_of_seed_means(values: np.ndarray, groups: np.ndarray) -> float:
    """Each training seed's mean over its episodes, averaged over seeds (every seed weighs
    the same, however many episodes it ran)."""
    per_seed = seed_means(values, groups)
    return float(np.mean([v.mean() for v in per_seed])) if per_seed else math.nan


def seeded_bootstrap_ci(
    values: np.ndarray, groups: np.ndarray, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float]:
    """Percentile interval of `mean_of_seed_means` by a two-level bootstrap: draw training
    seeds with replacement, then episodes with replacement within each drawn seed. The
    interval carries both the seed-to-seed and the episode-to-episode variance; with one
    seed it is the episode bootstrap (`bootstrap_ci`)."""
    per_seed = seed_means(values, groups)
    if not per_seed:
        return math.nan, math.nan
    if len(per_seed) == 1:
        return bootstrap_ci(per_seed[0], seed, samples)
    rng = np.random.default_rng(seed)
    count = len(per_seed)
    # draws[b, j]: the seed in slot j of resample b; each slot resamples its episodes afresh
    draws = rng.integers(0, count, size=(samples, count))
    totals = np.zeros(samples)
    for slot in range(count):
        for index, episodes in enumerate(per_seed):
            chosen = draws[:, slot] == index
            if chosen.any():
                picks = rng.integers(0, len(episodes), size=(int(chosen.sum()), len(episodes)))
                totals[chosen] += episodes[picks].mean(axis=1)
    tail = (1 - CONFIDENCE) / 2 * 100
    low, high = np.percentile(totals / count, [tail, 100 - tail])
    return float(low), float(high)


def seeded_stats(values: np.ndarray, groups: np.ndarray, seed: int = 0) -> dict[str, float]:
    """{mean, ci_low, ci_high, n (episodes), seeds} of `seeded_bootstrap_ci`."""
    per_seed = seed_means(values, groups)
    low, high = seeded_bootstrap_ci(values, groups, seed)
    return {"mean": mean_of_seed_means(values, groups), "ci_low": low, "ci_high": high,
            "n": int(sum(len(v) for v in per_seed)), "seeds": len(per_seed)}


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (robust to a few outlier episodes)."""
    values = np.sort(np.asarray(values, dtype=np.float64)[np.isfinite(values)])
    if len(values) == 0:
        return math.nan
    cut = len(values) // 4
    middle = values[cut : len(values) - cut] if len(values) - 2 * cut > 0 else values
    return float(middle.mean())


def _stats(values: np.ndarray, seed: int) -> dict[str, float]:
    finite = values[np.isfinite(values)]
    low, high = bootstrap_ci(values, seed)
    return {
        "mean": float(finite.mean()) if len(finite) else math.nan,
        "ci_low": low,
        "ci_high": high,
        "n": len(finite),
    }


def summarize(rows: pl.DataFrame, by: Sequence[str] = GROUP, seed: int = 0) -> list[dict[str, Any]]:
    """One summary per group: {group keys, episodes, <metric>: {mean, ci_low, ci_high, n}}."""
    out = []
    for keys, group in rows.sort(list(by)).group_by(list(by), maintain_order=True):
        entry: dict[str, Any] = dict(zip(by, keys, strict=True))
        entry["episodes"] = group.height
        for metric in METRICS:
            if metric in group.columns:
                entry[metric] = _stats(group[metric].cast(pl.Float64).to_numpy(), seed)
        entry["return_iqm"] = iqm(group["return"].to_numpy())
        out.append(entry)
    return out


def across_seeds(rows: pl.DataFrame, seed: int = 0) -> list[dict[str, Any]]:
    """Per (method, map, vehicles): the mean over training seeds of each seed's mean."""
    if "train_seed" not in rows.columns:
        raise ValueError("rows carry no train_seed column: evaluate several seeds first")
    per_seed = rows.group_by([*GROUP, "train_seed"]).agg(
        [pl.col(m).cast(pl.Float64).mean() for m in METRICS if m in rows.columns]
    )
    out = []
    for keys, group in per_seed.sort(list(GROUP)).group_by(list(GROUP), maintain_order=True):
        entry: dict[str, Any] = dict(zip(GROUP, keys, strict=True))
        entry["seeds"] = group.height
        for metric in METRICS:
            if metric in group.columns:
                entry[metric] = _stats(group[metric].to_numpy(), seed)
        pooled = rows.filter(
            pl.all_horizontal([pl.col(k) == v for k, v in zip(GROUP, keys, strict=True)])
        )
        entry["return_iqm"] = iqm(pooled["return"].to_numpy())
        out.append(entry)
    return out


PAIR_KEYS: tuple[str, ...] = ("map", "vehicles", "episode_id", "seed")
"""What identifies one episode across methods: the same keys are the same world seed."""
SEED_KEY = "train_seed"


def paired_difference(
    rows: pl.DataFrame, reference: pl.DataFrame, metrics: Sequence[str] = ("success", "return"),
    by: Sequence[str] = ("map", "vehicles"), seed: int = 0,
) -> list[dict[str, Any]]:
    """Per group: the mean of `rows` minus `reference` over the episodes both ran (paired by
    PAIR_KEYS, and by training seed where both carry several), with a bootstrap interval over
    those differences (`seeded_stats`: over seeds, then episodes). An interval that excludes 0
    is a difference these episodes resolve; pairing removes the episode-to-episode variance
    that two independent means would carry."""
    seeded = all(SEED_KEY in frame.columns and frame[SEED_KEY].drop_nulls().n_unique() > 1
                 for frame in (rows, reference))
    keys = [*PAIR_KEYS, SEED_KEY] if seeded else list(PAIR_KEYS)
    left = rows.select([*keys, *metrics])
    right = reference.select([*keys, *metrics])
    joined = left.join(right, on=keys, how="inner", suffix="_reference")
    if joined.height == 0:
        raise ValueError("paired_difference: no episode in common (different evaluation "
                         "seeds, maps or densities?)")
    out = []
    for group_keys, group in joined.sort(list(by)).group_by(list(by), maintain_order=True):
        entry: dict[str, Any] = dict(zip(by, group_keys, strict=True))
        entry["pairs"] = group.height
        for metric in metrics:
            diff = (group[metric].cast(pl.Float64)
                    - group[f"{metric}_reference"].cast(pl.Float64)).to_numpy()
            entry[metric] = (seeded_stats(diff, group[SEED_KEY].to_numpy(), seed) if seeded
                             else _stats(diff, seed))
        out.append(entry)
    return out


def end_causes(rows: pl.DataFrame, by: Sequence[str] = ("method", "map")) -> pl.DataFrame:
    """Per group: episodes, and the share of them each cause ended (`world/collisions.py`;
    "none": ran to the end). Rows written before causes were recorded count as "untyped"."""
    causes = rows["end_cause"] if "end_cause" in rows.columns else None
    typed = rows.with_columns(
        end_cause=pl.lit(UNTYPED) if causes is None else causes.fill_null(UNTYPED))
    present = set(typed["end_cause"].unique().to_list())
    order = [*END_CAUSES, *sorted(present - set(END_CAUSES))]  # untyped (old rows) at the end
    return (
        typed.group_by(list(by))
        .agg(pl.len().alias("episodes"),
             *[(pl.col("end_cause") == cause).mean().alias(cause) for cause in order])
        .sort(list(by))
    )
