"""What an evaluation can detect: minimum detectable differences and the episodes a target
difference needs, from stated variances (`sweeps/variances.json`) or from measured results.

`didrive pipeline --plan` states its preset's power (`power_lines`) and sizes the evaluation to a
`--detect-*` difference (`size_evaluation`, `sizing_lines`); `didrive report` reads the same
arithmetic (`evaluate.metrics`: minimum_detectable_difference, pairs_needed, seeds_needed).
"""

from __future__ import annotations

import functools
import importlib.resources
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from didrive.platform.plan import Plan, cell_horizons, suite_decisions
from didrive.platform.world.scenarios import DEFAULT_SUITE

# Lazy so that `--plan` stays light (docs/notes/architecture-imports.md): polars (metrics,
# report).

VARIANCES_FORMAT = "didrive-variances"


@dataclass(frozen=True)
class PairedVariance:
    """The SDs of one metric's paired difference against DiDrive that a sizing rests on."""

    metric: str
    sd: float
    """Per episode, within a training seed."""
    sd_seeds: float
    """Between training seeds."""
    source: str


@functools.cache
def stated_variances() -> dict[str, Any]:
    """`sweeps/variances.json` (package data), checked."""
    path = Path(str(importlib.resources.files("didrive.sweeps") / "variances.json"))
    raw = json.loads(path.read_text())
    if raw.get("format") != VARIANCES_FORMAT or not isinstance(raw.get("variances"), dict):
        raise ValueError(f"{path}: not a {VARIANCES_FORMAT} file")
    return dict(raw["variances"])


def loaded_variance(key: str, metric: str) -> PairedVariance:
    entry = stated_variances()[key]
    return PairedVariance(metric, float(entry["sd"]), float(entry["sd_seeds"]),
                          str(entry["source"]))


NOTES_VARIANCE: dict[str, PairedVariance] = {
    metric: loaded_variance(f"episodes/{metric}", metric) for metric in ("success", "return")}
"""Default variances for `size_evaluation` (random episodes), as the notes state them."""
SIZING_SEEDS: tuple[int, ...] = (1, 3, 5, 10)
"""Training-seed counts a sizing is printed for."""


@dataclass(frozen=True)
class Sizing:
    """Episodes per cell (method, map, density) at which a paired difference of `difference`
    is the minimum detectable one (metrics.pairs_needed)."""

    difference: float
    variance: PairedVariance
    checkpoints: int
    """One training seed's checkpoints, the seed level not counted (what one pipeline run
    compares)."""
    per_seeds: tuple[tuple[int, int | None], ...]
    """(seeds S, episodes per seed and cell; None: S seeds cannot, see `fewest_seeds`)."""
    fewest_seeds: int
    current_episodes: int
    current_mdd: float
    """The MDD of one seed's checkpoints at the preset's episodes per cell."""


def size_evaluation(difference: float, variance: PairedVariance, current_episodes: int,
                    seeds: Sequence[int] = SIZING_SEEDS) -> Sizing:
    """The episodes per cell for `difference` at each seed count, by metrics.pairs_needed."""
    from didrive.platform.evaluate.metrics import (
        minimum_detectable_difference,
        pairs_needed,
        seeds_needed,
    )

    checkpoints = pairs_needed(difference, variance.sd)
    assert checkpoints is not None  # one seed, no seed level: always reachable
    return Sizing(
        difference, variance, checkpoints,
        tuple((count, pairs_needed(difference, variance.sd, variance.sd_seeds, count))
              for count in seeds),
        seeds_needed(difference, variance.sd_seeds), current_episodes,
        minimum_detectable_difference(variance.sd**2 / max(current_episodes, 1)))


def variance_from_results(paths: Sequence[Path], metric: str) -> PairedVariance:
    """The pooled SDs of `metric`'s paired differences against DiDrive over every comparison
    in the given evaluation directories (metrics.pooled_components)."""
    from didrive.platform.evaluate.metrics import pooled_components
    from didrive.platform.report import load_results, paired_against_reference

    comparisons = [entry[metric] for entry in
                   paired_against_reference(load_results(paths), (metric,))]
    if not comparisons:
        raise ValueError("--detect-from: no paired comparison against DiDrive in "
                         f"{', '.join(map(str, paths))} (DiDrive and another method on the "
                         "same episodes are needed)")
    sd, sd_seeds = pooled_components(comparisons)
    pairs = sum(int(c["n"]) for c in comparisons)
    return PairedVariance(metric, sd, sd_seeds, f"{len(comparisons)} comparisons, {pairs} pairs "
                          f"in {len(paths)} evaluation directories")


def _amount(metric: str, value: float) -> str:
    return f"{100 * value:.3g} points" if metric == "success" else f"{value:,.4g}"


def sizing_lines(sizing: Sizing, evaluate_hours: Callable[[int], str] | None = None
                 ) -> list[str]:
    """The sizing as lines; `evaluate_hours(episodes)`: the evaluate stage's CPU-hours at
    that many episodes per cell."""
    metric = sizing.variance.metric
    seeded = ", ".join(f"{count} x {needed:,}" if needed is not None else
                       f"{count} x none (seeds: at least {sizing.fewest_seeds})"
                       for count, needed in sizing.per_seeds)
    cost = (f"; the evaluate stage at that many: {evaluate_hours(sizing.checkpoints)}"
            if evaluate_hours else "")
    return [f"evaluation sizing: a paired {metric} difference against DiDrive of "
            f"{_amount(metric, sizing.difference)}, at 80 % power, two-sided alpha 0.05",
            f"  variance: SD {sizing.variance.sd:.4g} per episode, {sizing.variance.sd_seeds:.3g}"
            f" between training seeds; from {sizing.variance.source}",
            f"  episodes per cell: {sizing.checkpoints:,} for one seed's checkpoints (the seed "
            f"level not counted){cost}",
            f"  over training seeds (seeds x episodes per seed and cell): {seeded}",
            f"  the preset's {sizing.current_episodes} per cell detect "
            f"{_amount(metric, sizing.current_mdd)} (one seed's checkpoints)", ""]


SUITE_VARIANCE = loaded_variance("suite/success", "success")
"""The paired pass-rate variance of a suite evaluation."""
POWER_SEEDS: tuple[int, ...] = (3, 5, 10)


def seeded_mdd(variance: PairedVariance, pairs: int, seeds: int = 1) -> float:
    """The MDD of a paired mean over `seeds` training seeds of `pairs` pairs each: z ·
    sqrt(sd_seeds² / S + sd² / (S m)); one seed: the seed level not counted (what one run
    compares)."""
    from didrive.platform.evaluate.metrics import minimum_detectable_difference

    between = variance.sd_seeds**2 / seeds if seeds > 1 else 0.0
    return minimum_detectable_difference(between + variance.sd**2 / (seeds * max(pairs, 1)))


def _power_line(what: str, per_cell: int, cells: int, variance: PairedVariance) -> list[str]:
    pairs = per_cell * cells
    seeded = " / ".join(f"{100 * seeded_mdd(variance, pairs, s):.1f}" for s in POWER_SEEDS)
    return [f"  {what}, {per_cell:,} per cell x {cells} cells: MDD "
            f"{100 * seeded_mdd(variance, per_cell):.1f} points per cell, "
            f"{100 * seeded_mdd(variance, pairs):.1f} over all {pairs:,} pairs of one training "
            f"seed; over {' / '.join(map(str, POWER_SEEDS))} seeds: {seeded}",
            f"    variance: SD {variance.sd:.3g} per pair, {variance.sd_seeds:.3g} between "
            f"training seeds; from {variance.source}"]


def power_lines(plan: Plan, suite: str | None, suite_instances: int) -> list[str]:
    """What the plan's evaluation can detect: the minimum detectable paired success difference
    against DiDrive per cell and over every pair, for one training seed and for several, from
    the stated variances (`--detect-from` measures others), and what the suite would detect
    at the same number of decisions where the plan evaluates on random episodes."""
    stage = plan.evaluate
    if stage is None:
        return []
    lines = ["power (a paired success difference against DiDrive, 80 % power, two-sided "
             "alpha 0.05):"]
    if stage.cell_name == "maps":
        lines += _power_line(f"random episodes of <= {stage.max_steps} steps", stage.episodes,
                             stage.cells, NOTES_VARIANCE["success"])
    if suite is not None:
        lines += _power_line(f"the {suite} suite", suite_instances, len(cell_horizons(suite)),
                             SUITE_VARIANCE)
    elif stage.cell_name == "maps":
        per_instance = suite_decisions(DEFAULT_SUITE, 1)  # one instance of every cell
        decisions = stage.cells * stage.episodes * stage.max_steps
        lines += _power_line(f"the {DEFAULT_SUITE} suite at the same decisions (at most)",
                             max(1, decisions // per_instance), len(cell_horizons(DEFAULT_SUITE)),
                             SUITE_VARIANCE)
    return [*lines, ""]


