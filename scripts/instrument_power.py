"""What each evaluation instrument resolves, and what it costs: the paired success difference of
two methods on random episodes, on a scenario suite and on branch points, each with its interval,
its per-pair SD, its minimum detectable difference (80 % power, two-sided 0.05) and the actor
minutes it took, beside the actor minutes random episodes would need for the same MDD.

    python scripts/instrument_power.py --actors 2 --out docs/results/instruments.json \\
        "E-vs-A:episodes=RUN/eval/didrive,RUN/eval/didrive-A" \\
        "E-vs-A:suite=SUITE/didrive,SUITE/didrive-A" \\
        "E-vs-A:branches=BRANCHES/didrive,BRANCHES/didrive-A"

Each argument is COMPARISON:INSTRUMENT=DIR,REFERENCE_DIR (evaluation folders written by
`didrive evaluate` / the pipeline). A difference is DIR minus REFERENCE_DIR, paired by
`metrics.paired_difference` (episode keys; branch points by start step too). An instrument's
cost is the wall seconds of both evaluations times `--actors` (the Ray evaluator actors each
ran on, one CPU each). The random-episode cost for the suite's MDD scales the episodes'
measured cost per pair by the pairs that MDD needs there (`metrics.pairs_needed`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import polars as pl

from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME
from didrive.platform.evaluate.metrics import DEFAULT_POWER, paired_difference, pairs_needed


@dataclass(frozen=True)
class Measured:
    comparison: str
    instrument: str
    pairs: int
    difference: float
    ci_low: float
    ci_high: float
    sd: float
    mdd: float
    actor_minutes: float
    episodes_minutes_for_same_mdd: float | None
    """Actor minutes random episodes would need for this MDD (None for the episodes row)."""


def _load(folder: Path) -> tuple[pl.DataFrame, float]:
    summary = json.loads((folder / SUMMARY_NAME).read_text())
    return pl.read_parquet(folder / EPISODES_NAME), float(summary["seconds"])


def measure(comparison: str, instrument: str, folders: tuple[Path, Path], actors: int
            ) -> Measured:
    (rows, seconds), (reference, reference_seconds) = (_load(f) for f in folders)
    pooled = [frame.with_columns(pl.lit("all").alias("cell")) for frame in (rows, reference)]
    (entry,) = paired_difference(pooled[0], pooled[1], ("success",), by=("cell",))
    stats = entry["success"]
    return Measured(comparison, instrument, entry["pairs"], stats["mean"], stats["ci_low"],
                    stats["ci_high"], stats["sd"], stats["mdd"],
                    (seconds + reference_seconds) * actors / 60, None)


def with_episode_cost(measured: list[Measured]) -> list[Measured]:
    """Each instrument's MDD priced on the same comparison's random episodes."""
    episodes = {m.comparison: m for m in measured if m.instrument == "episodes"}
    out = []
    for m in measured:
        base = episodes.get(m.comparison)
        cost = None
        if base is not None and m.instrument != "episodes" and math.isfinite(m.mdd) and m.mdd > 0:
            needed = pairs_needed(m.mdd, base.sd, spec=DEFAULT_POWER)
            cost = None if needed is None else base.actor_minutes / base.pairs * needed
        out.append(Measured(**{**asdict(m), "episodes_minutes_for_same_mdd": cost}))
    return out


def _parse(argument: str) -> tuple[str, str, tuple[Path, Path]]:
    try:
        comparison, rest = argument.split(":", 1)
        instrument, dirs = rest.split("=", 1)
        first, second = dirs.split(",")
    except ValueError:
        raise SystemExit(f"instrument_power: expected COMPARISON:INSTRUMENT=DIR,REFERENCE_DIR, "
                         f"got {argument!r}") from None
    folders = (Path(first), Path(second))
    for folder in folders:
        if not (folder / SUMMARY_NAME).is_file():
            raise SystemExit(f"instrument_power: {folder} is not an evaluation folder "
                             f"({SUMMARY_NAME} missing)")
    return comparison, instrument, folders


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pairs", nargs="+", metavar="COMPARISON:INSTRUMENT=DIR,REFERENCE_DIR")
    parser.add_argument("--actors", type=int, default=2, help="evaluator actors per evaluation")
    parser.add_argument("--out", type=Path, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    measured = with_episode_cost([measure(*_parse(a), args.actors) for a in args.pairs])
    print(f"{'comparison':<14} {'instrument':<10} {'pairs':>5} {'diff':>6} {'95% CI':>15} "
          f"{'sd':>5} {'MDD':>5} {'actor min':>9} {'episodes, same MDD':>18}")
    for m in measured:
        same = "" if m.episodes_minutes_for_same_mdd is None else (
            f"{m.episodes_minutes_for_same_mdd:.0f} min")
        interval = f"[{m.ci_low:+.2f}, {m.ci_high:+.2f}]"
        print(f"{m.comparison:<14} {m.instrument:<10} {m.pairs:>5} {m.difference:>+6.2f} "
              f"{interval:>15} {m.sd:>5.2f} {m.mdd:>5.2f} {m.actor_minutes:>9.1f} {same:>18}")
    if args.out is not None:
        args.out.write_text(json.dumps([asdict(m) for m in measured], indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
