"""Study v2's power statement (docs/results/study-v2/PLAN.md, "Sizes"): the minimum detectable
difference of each pre-registered test at the plan's sizes, from the per-pair SDs that the
evidence run measured on the suite (seed 0, 100 instances per cell).

    .venv/bin/python scripts/study_v2_power.py docs/results/evidence/run2-suite100/suite \\
        --out docs/results/study-v2/power.json

SUITE holds `didrive`, `didrive-A` and `diffusion_ql` suite evaluations of one training seed,
paired as the tests pair them (`hypotheses.paired_values`). For each test: the per-pair SD
(H1: row E - row A over all cells; H2: DiDrive - Diffusion-QL over all cells; H3: the
difference in differences town03 - town05 on the merge cell, whose instances on the two maps
are different scenes, so its per-instance SD is the root of the two cells' variances), the
between-seed SD assumed (SD_SEEDS; sqrt 2 of it for H3's difference of two differences) and
the MDD (80 % power) at two-sided alpha 0.05 and at Holm's strictest level, alpha / TESTS
(`metrics.minimum_detectable_difference`).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl

from didrive.platform.evaluate.driver import EPISODES_NAME
from didrive.platform.evaluate.metrics import (
    SEED_KEY,
    PowerSpec,
    minimum_detectable_difference,
)
from didrive.platform.hypotheses import STUDY_V2, paired_values

SEEDS = 5
INSTANCES = 28
"""Per cell and seed (platform/pipeline.py STUDY_V2_INSTANCES)."""
CELLS = 4
SD_SEEDS = 0.05
TESTS = 4
"""H1, H2 at equal updates, H2 at equal CPU seconds, H3: Holm over the four."""


def suite_rows(suite: Path, labels: Sequence[str]) -> pl.DataFrame:
    """The evaluations' rows, labelled by their folder and with training seed 0 where a row
    carries none (one seed)."""
    frames = [pl.read_parquet(suite / label / EPISODES_NAME).with_columns(
        pl.lit(label).alias("method"), pl.col(SEED_KEY).fill_null(0)) for label in labels]
    return pl.concat(frames, how="diagonal_relaxed")


def sd(values: np.ndarray) -> float:
    return float(pl.Series(values).std(ddof=1))  # type: ignore[arg-type]


def mdd(variance: float, alpha: float) -> float:
    return minimum_detectable_difference(variance, PowerSpec(alpha=alpha))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("suite", type=Path)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    h1, h2u, _, h3 = STUDY_V2
    rows_all = suite_rows(args.suite, ("didrive", "didrive-A", "diffusion_ql"))
    merge = replace(h3, maps=None)  # each map's merge cell on its own
    merge_sd = {m: sd(paired_values(rows_all.filter(pl.col("map") == m), merge)[0])
                for m in h3.maps or ()}
    pairs = INSTANCES * CELLS
    tests = {
        "H1 (E - A)": (sd(paired_values(rows_all, h1)[0]), SD_SEEDS, pairs),
        "H2 (DiDrive - Diffusion-QL), equal updates and equal CPU": (
            sd(paired_values(rows_all, h2u)[0]), SD_SEEDS, pairs),
        "H3 (drop town03 -> town05 on the merge, DiDrive - Diffusion-QL)": (
            math.hypot(*merge_sd.values()), math.sqrt(2) * SD_SEEDS, INSTANCES),
    }
    rows = []
    for name, (per_pair, between, n) in tests.items():
        variance = between**2 / SEEDS + per_pair**2 / (SEEDS * n)
        rows.append({"test": name, "sd": per_pair, "sd_seeds": between, "pairs_per_seed": n,
                     "seeds": SEEDS, "mdd_alpha_0.05": mdd(variance, 0.05),
                     f"mdd_alpha_0.05/{TESTS}": mdd(variance, 0.05 / TESTS)})
    print("| test | per-pair SD | between-seed SD | pairs per seed | MDD at 0.05 | "
          f"MDD at 0.05/{TESTS} |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['test']} | {row['sd']:.2f} | {row['sd_seeds']:.3f} | "
              f"{row['pairs_per_seed']} | {100 * row['mdd_alpha_0.05']:.1f} points | "
              f"{100 * row[f'mdd_alpha_0.05/{TESTS}']:.1f} points |")
    print("merge cell SDs of DiDrive - Diffusion-QL: "
          + ", ".join(f"{m} {v:.2f}" for m, v in merge_sd.items()))
    if args.out:
        args.out.write_text(json.dumps({"seeds": SEEDS, "instances_per_cell": INSTANCES,
                                        "tests": rows, "merge_sd": merge_sd}, indent=2) + "\n")


if __name__ == "__main__":
    main()
