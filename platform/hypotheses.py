"""A study's pre-registered tests (docs/results/study-v2/PLAN.md), computed once the planned
seeds are all in.

Each hypothesis is a paired difference of suite pass rates, method minus reference, paired by
(family, map, instance, training seed), or a difference of two such differences across maps
(the unseen map's drop), paired by (instance, training seed). Its estimate is the mean over
seeds of each seed's mean; its interval and p-value come from one two-level bootstrap (seeds,
then instances within seeds: `metrics.seeded_bootstrap_means`), the p-value being twice the
share of resampled means beyond 0. Holm–Bonferroni controls the family-wise error over the
study's hypotheses: sorted by p, the k-th smallest (from 0) is rejected at α / (m − k) as long
as every smaller one was.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import polars as pl

from didrive.platform.evaluate.metrics import (
    SEED_KEY,
    bootstrap_p,
    mean_of_seed_means,
    percentile_interval,
    power_fields,
    seed_means,
    seeded_bootstrap_means,
    two_level_variance,
)

INSTANCE_KEYS = ("family", "map", "instance")
FAMILY_ALPHA = 0.05


@dataclass(frozen=True)
class Hypothesis:
    name: str
    claim: str
    method: str
    """Evaluation label of the method (its rows' `method`)."""
    reference: str
    family: str | None = None
    """Only this family's cells (None: every cell of the suite)."""
    maps: tuple[str, str] | None = None
    """A difference in differences: (method − reference) on maps[0] minus on maps[1], the
    instances of the two maps paired by their index (different scenes, the same number)."""


STUDY_V2: tuple[Hypothesis, ...] = (
    Hypothesis("H1", "row E and row A differ in the suite's pass rate", "didrive", "didrive-A"),
    Hypothesis("H2u", "DiDrive and Diffusion-QL differ, equal updates (24,000 each)",
               "didrive", "diffusion_ql"),
    Hypothesis("H2c", "DiDrive and Diffusion-QL differ, equal CPU seconds (Diffusion-QL at "
               "6,500)", "didrive", "diffusion_ql-cpu"),
    Hypothesis("H3", "the merge's drop from town03 to town05 differs between DiDrive and "
               "Diffusion-QL", "didrive", "diffusion_ql", family="merge_at_line",
               maps=("town03", "town05")),
)
PREREGISTERED: dict[str, tuple[tuple[Hypothesis, ...], int]] = {"study-v2": (STUDY_V2, 5)}
"""Per study preset: its hypotheses and the training seeds the plan fixed (no test is read
before they are all in: the plan's stopping rule)."""


def paired_values(rows: pl.DataFrame, hypothesis: Hypothesis) -> tuple[np.ndarray, np.ndarray]:
    """The hypothesis's per-pair values and their training seeds, from every seed's rows."""
    keys = [*INSTANCE_KEYS, SEED_KEY]
    frames = {}
    for label in (hypothesis.method, hypothesis.reference):
        frame = rows.filter(pl.col("method") == label)
        if hypothesis.family is not None:
            frame = frame.filter(pl.col("family") == hypothesis.family)
        if frame.height == 0:
            raise ValueError(f"{hypothesis.name}: no rows of {label!r}"
                             + (f" on {hypothesis.family}" if hypothesis.family else ""))
        frames[label] = frame.select([*keys, pl.col("success").cast(pl.Float64)])
    joined = frames[hypothesis.method].join(frames[hypothesis.reference], on=keys,
                                            suffix="_reference")
    pairs = joined.with_columns(
        (pl.col("success") - pl.col("success_reference")).alias("difference"))
    if hypothesis.maps is not None:
        first, second = (pairs.filter(pl.col("map") == m).select(
            "instance", SEED_KEY, "difference") for m in hypothesis.maps)
        pairs = first.join(second, on=["instance", SEED_KEY], suffix="_second").with_columns(
            (pl.col("difference") - pl.col("difference_second")).alias("difference"))
    if pairs.height == 0:
        raise ValueError(f"{hypothesis.name}: {hypothesis.method} and {hypothesis.reference} "
                         "share no instance")
    return pairs["difference"].to_numpy(), pairs[SEED_KEY].to_numpy()


def evaluate_hypothesis(rows: pl.DataFrame, hypothesis: Hypothesis, seed: int = 0
                    ) -> dict[str, Any]:
    values, seeds = paired_values(rows, hypothesis)
    per_seed = seed_means(values, seeds)
    means = seeded_bootstrap_means(per_seed, seed)
    low, high = percentile_interval(means)
    return {**asdict(hypothesis), "estimate": mean_of_seed_means(values, seeds),
            "ci_low": low, "ci_high": high, "p": bootstrap_p(means),
            "pairs": len(values), **power_fields(two_level_variance(values, seeds))}


def holm(p_values: Sequence[float], alpha: float = FAMILY_ALPHA) -> list[dict[str, Any]]:
    """Holm's step-down sequence: per test (in the given order) its threshold α / (m − k) at
    its rank k by p, whether it is rejected (it and every smaller p under their thresholds),
    and its adjusted p-value max_(j ≤ k) min(1, (m − j) p_(j))."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    out: list[dict[str, Any]] = [{} for _ in range(m)]
    still, adjusted = True, 0.0
    for rank, index in enumerate(order):
        threshold = alpha / (m - rank)
        still = still and p_values[index] <= threshold
        adjusted = max(adjusted, min(1.0, (m - rank) * p_values[index]))
        out[index] = {"rank": rank + 1, "threshold": threshold, "rejected": still,
                      "p_holm": adjusted}
    return out


def run_tests(rows: pl.DataFrame, hypotheses: Sequence[Hypothesis],
              alpha: float = FAMILY_ALPHA) -> list[dict[str, Any]]:
    """Every hypothesis tested on `rows` (all seeds' suite rows), with Holm's decisions."""
    tests = [evaluate_hypothesis(rows, hypothesis) for hypothesis in hypotheses]
    for test, decision in zip(tests, holm([t["p"] for t in tests], alpha), strict=True):
        test.update(decision)
    return tests


def tests_markdown(tests: Sequence[Mapping[str, Any]], seeds: int) -> str:
    lines = [f"# The pre-registered tests ({seeds} training seeds; Holm over {len(tests)} at "
             f"family-wise α {FAMILY_ALPHA})", "",
             "| test | claim | estimate (points) | 95 % interval | p | Holm threshold | "
             "rejected | pairs | per-pair SD | MDD |", "|---|---|---|---|---|---|---|---|---|---|"]
    for t in tests:
        lines.append(
            f"| {t['name']} | {t['claim']} | {100 * t['estimate']:+.1f} | "
            f"[{100 * t['ci_low']:+.1f}, {100 * t['ci_high']:+.1f}] | {t['p']:.4f} | "
            f"{t['threshold']:.4f} | {'**yes**' if t['rejected'] else 'no'} | {t['pairs']} | "
            f"{t['sd']:.2f} | {100 * t['mdd']:.1f} |")
    lines += ["", "Estimate: method − reference (H3: the difference of that difference between "
              "the two maps), the mean over seeds of each seed's mean; interval and p from one "
              "two-level bootstrap (2,000 resamples, seed 0); MDD at 80 % power, two-sided "
              "0.05 (platform/hypotheses.py)."]
    return "\n".join(lines) + "\n"
