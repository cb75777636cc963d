"""Study v2's power statement (docs/results/study-v2/PLAN.md, "Sizes"): the minimum detectable
difference of each pre-registered test at the plan's sizes, from the per-pair SDs that the
evidence run measured on the suite (seed 0, 100 instances per cell).

    .venv/bin/python scripts/study_v2_power.py docs/results/evidence/run2-suite100/suite \\
        --out docs/results/study-v2/power.json

SUITE holds `didrive`, `didrive-A` and `diffusion_ql` suite evaluations of one training seed.
For each test: the per-pair SD (H1: row E - row A over all cells; H2: DiDrive - Diffusion-QL
over all cells; H3: the difference in differences town03 - town05 on the merge cell, whose
instances on the two maps are different scenes, so its per-instance SD is the root of the two
cells' variances), the between-seed SD assumed (SD_SEEDS; sqrt 2 of it for H3's difference of
two differences) and the MDD (80 % power) at two-sided alpha 0.05 and at Holm's strictest
level, alpha / TESTS (`metrics.minimum_detectable_difference`).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import polars as pl

from didrive.platform.evaluate.driver import EPISODES_NAME
from didrive.platform.evaluate.metrics import PowerSpec, minimum_detectable_difference

SEEDS = 5
INSTANCES = 28
"""Per cell and seed (platform/pipeline.py STUDY_V2_INSTANCES)."""
CELLS = 4
SD_SEEDS = 0.05
TESTS = 4
"""H1, H2 at equal updates, H2 at equal CPU seconds, H3: Holm over the four."""


def paired(suite: Path, method: str, reference: str) -> pl.DataFrame:
    """Pass(method) - pass(reference) per instance, with its family and map."""
    keys = ["family", "map", "instance"]
    left = pl.read_parquet(suite / method / EPISODES_NAME).select([*keys, "success"])
    right = pl.read_parquet(suite / reference / EPISODES_NAME).select([*keys, "success"])
    joined = left.join(right, on=keys, suffix="_reference")
    return joined.with_columns(
        (pl.col("success").cast(pl.Float64) - pl.col("success_reference").cast(pl.Float64))
        .alias("difference"))


def sd(values: pl.Series) -> float:
    return float(values.std(ddof=1))


def mdd(variance: float, alpha: float) -> float:
    return minimum_detectable_difference(variance, PowerSpec(alpha=alpha))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("suite", type=Path)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    e_vs_a = paired(args.suite, "didrive", "didrive-A")
    e_vs_dql = paired(args.suite, "didrive", "diffusion_ql")
    merge = e_vs_dql.filter(pl.col("family") == "merge_at_line")
    merge_sd = {m: sd(merge.filter(pl.col("map") == m)["difference"]) for m in ("town03", "town05")}
    pairs = INSTANCES * CELLS
    tests = {
        "H1 (E - A)": (sd(e_vs_a["difference"]), SD_SEEDS, pairs),
        "H2 (DiDrive - Diffusion-QL), equal updates and equal CPU": (
            sd(e_vs_dql["difference"]), SD_SEEDS, pairs),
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
