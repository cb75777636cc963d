"""Issue 26's re-score: each method of one study seed in the v1 world against the same seed
retrained and evaluated in the fixed (v2) world, as a Markdown table of success and what ended
the episodes, per map.

    python scripts/compare_worlds.py docs/results/study/seed0/eval \\
        docs/results/study-fixed-world/seed0/eval > docs/results/study-fixed-world/compare.md

Both folders hold one evaluation directory per method (`<method>/episodes.parquet`, as
`didrive study` exports them). The v1 rows carry no end cause (`untyped`); the v2 rows say
what ended each episode (world/collisions.py). The two are different training runs on
different datasets (the same seeds and settings), not paired episodes of one checkpoint, so a
difference here is the world's and the retraining's together.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import polars as pl

from didrive.data.schema import END_CAUSES, UNTYPED
from didrive.platform.evaluate.driver import EPISODES_NAME


def load(root: Path) -> pl.DataFrame:
    frames = []
    for folder in sorted(p for p in root.iterdir() if (p / EPISODES_NAME).is_file()):
        rows = pl.read_parquet(folder / EPISODES_NAME)
        causes = rows["end_cause"] if "end_cause" in rows.columns else None
        frames.append(rows.select(
            pl.lit(folder.name).alias("method"), "map", "success", "distance",
            (pl.lit(UNTYPED) if causes is None else pl.col("end_cause").fill_null(UNTYPED))
            .alias("end_cause")))
    if not frames:
        raise SystemExit(f"compare_worlds: no evaluation directories under {root}")
    return pl.concat(frames)


def table(v1: pl.DataFrame, v2: pl.DataFrame) -> list[str]:
    causes = [c for c in (*END_CAUSES, UNTYPED) if c != "none"]
    lines = ["| method | map | n v1 / v2 | success v1 → v2 | distance [m] v1 → v2 | "
             "v2: what ended the others |", "|---|---|---|---|---|---|"]
    for (method, map_name), fixed in v2.group_by("method", "map", maintain_order=True):
        old = v1.filter((pl.col("method") == method) & (pl.col("map") == map_name))
        failed = fixed.filter(~pl.col("success"))
        ended = [f"{c} {failed.filter(pl.col('end_cause') == c).height}" for c in causes
                 if failed.filter(pl.col("end_cause") == c).height]
        before = f"{old['success'].mean():.0%}" if old.height else "—"
        far = f"{old['distance'].mean():.0f}" if old.height else "—"
        lines.append(f"| {method} | {map_name} | {old.height} / {fixed.height} | {before} → "
                     f"{fixed['success'].mean():.0%} | {far} → {fixed['distance'].mean():.0f} | "
                     f"{', '.join(ended) or 'none'} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("v1", type=Path, help="the v1 world's seed evaluations")
    parser.add_argument("v2", type=Path, help="the fixed world's seed evaluations")
    args = parser.parse_args(argv)
    print("\n".join(table(load(args.v1), load(args.v2).sort("method", "map"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
