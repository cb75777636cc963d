"""`didrive report`: the paper's tables and figures, regenerated from stored results only.

Inputs are evaluation directories (`episodes.parquet` + `summary.json` from `didrive evaluate`)
and, for learning curves, training run directories (`metrics.jsonl`). Nothing is re-run and
nothing is invented: a cell without measured episodes reads "—" and the table says so.

- Table 1 (training map town03) and Table 2 (unseen map town05): the seven methods × 20/40/60
  vehicles × SR / average reward / average distance, the best value per column in bold.
  DiDrive's row is the full model (ablation row E).
- Table 3: ablation rows A–E (DiDrive checkpoints, row from their config flags), same columns.
- Figures: learning curves (eval/return, eval/lateral_deviation over updates), the CMCM panel
  (risk gate activation, risk attention alignment, collision, success: full vs w/o CMCM) and
  the RGSE panel (TTC < 2.5 s rate, high-risk throttle mean, collision, success: full vs
  w/o RGSE), and a side-by-side episode video of two checkpoints on the same seed.

With several training seeds per method, a cell is the mean over seeds of each seed's mean.

Compute (every report): per evaluated method, its updates, training and evaluation CPU seconds
and matmul GFLOP per update and in total (`platform/compute.py` says how each is computed;
docs/notes/study.md), also under "compute" in aggregates.json.

Power: every cell states n (episodes × seeds); every paired difference against DiDrive states
its minimum detectable difference at 80 % power, two-sided alpha 0.05, from its own variance
(`metrics.TwoLevelVariance`), and is bold only where it excludes 0 on at least
`metrics.MIN_EFFECTIVE_PAIRS` effective pairs; a comparison on fewer is marked † and the report
says why. A column's best is bold only where every cell of the column has that many episodes.
`--detect-success` / `--detect-return` add the pairs each comparison would need.

A scenario suite's results (`didrive evaluate --suite`, rows with a `family`) are reported per
(family, map) cell and over the whole suite instead of per (map, vehicles): the interval table
(pass rate = success), what ended the instances and the aggregates; Tables 1-3, the panels and
the comparison figure are about random episodes at densities and are not drawn for them.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import polars as pl
import yaml

from didrive.algorithms.registry import ALGORITHM_NAMES, declared_diagnostics
from didrive.data.atomic import json_safe
from didrive.platform.ablation import FULL_MODEL, ROWS, row_of
from didrive.platform.compute import (
    MethodCompute,
    compute_section,
    compute_table,
    metrics_lines,
)
from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME
from didrive.platform.evaluate.metrics import (
    BRANCH_KEY,
    DEFAULT_POWER,
    MIN_EFFECTIVE_PAIRS,
    PowerSpec,
    across_seeds,
    bootstrap_ci,
    canonical_order,
    end_causes,
    mean_of_seed_means,
    paired_difference,
    pairs_needed,
    seeded_stats,
    seeds_needed,
    significant,
    summarize,
)
from didrive.platform.paper import comparison_titles, paper_rates, ranking_lines

METHODS: dict[str, str] = {
    "iql": "IQL",
    "cql": "CQL",
    "optidice": "ODICE (OptiDICE)",
    "td3_bc": "TD3-BC",
    "qgpo": "QGPO",
    "diffusion_ql": "Diffusion-QL",
    "didrive": "DiDrive",
}
"""Table rows in the paper's order, with display names."""
COLUMNS: tuple[tuple[str, str], ...] = (
    ("distance", "Avg. Dist (m)"),
    ("return", "Avg. Reward"),
    ("success", "SR"),
)
MISSING = "—"
METRIC_LABELS: dict[str, str] = {
    "success": "success rate",
    "return": "episode return",
    "distance": "distance [m]",
    "collision": "collision rate",
    "offroad": "off-road rate",
    "ttc_below_2_5_rate": "share of steps with TTC < 2.5 s",
    "conflict_ttc_below_2_5_rate": "share of steps with conflict TTC < 2.5 s",
    "collision_warned_front": "collisions warned by TTC < 2.5 s in the 3 s before",
    "collision_warned_conflict": "collisions warned by conflict TTC < 2.5 s in the 3 s before",
    "warning_lead_front": "seconds from the TTC warning to the collision",
    "warning_lead_conflict": "seconds from the conflict TTC warning to the collision",
    "high_risk_throttle_mean": "throttle in high-risk states",
    "risk_gate_activation": "risk gate activation",
    "risk_attention_alignment": "risk attention alignment",
}
"""Display names of the metrics in tables and figures."""
INTERVAL_METRICS: tuple[str, ...] = ("success", "return", "distance", "collision", "offroad")
"""The columns of the interval tables and the paired differences."""
REFERENCE = "didrive"
"""The table key every other method is compared with, pair by pair."""
SUITE_KEY = "family"
"""The column a scenario suite's rows carry (evaluate/suite.py)."""
WHOLE_SUITE = "all"
"""The family and map of the pooled cell: every instance of the suite."""


def is_suite(rows: pl.DataFrame) -> bool:
    return SUITE_KEY in rows.columns


def cell_keys(rows: pl.DataFrame) -> tuple[str, str]:
    """What a table cell is: (family, map) for a suite's rows, else (map, vehicles)."""
    return (SUITE_KEY, "map") if is_suite(rows) else ("map", "vehicles")


def with_whole_suite(rows: pl.DataFrame) -> pl.DataFrame:
    """A suite's rows, and again as one pooled cell (family and map WHOLE_SUITE: its instances
    pair on their suite-wide episode ids); other rows unchanged."""
    if not is_suite(rows):
        return rows
    pooled = rows.with_columns(pl.lit(WHOLE_SUITE).alias(SUITE_KEY), pl.lit(WHOLE_SUITE)
                               .alias("map"))
    return pl.concat([rows, pooled], how="diagonal_relaxed")


def cell_title(keys: tuple[str, str], values: Sequence[Any]) -> str:
    if keys[0] != SUITE_KEY:
        return f"{values[0]}, {values[1]} vehicles"
    return "the whole suite" if values[0] == WHOLE_SUITE else f"{values[0]}, {values[1]}"


def display_name(key: str) -> str:
    """A table key as a row name: the method's, 'DiDrive row X' for an ablation row, or
    'Diffusion-QL (cpu)' for a method's other evaluation (label `diffusion_ql-cpu`)."""
    if key in METHODS:
        return METHODS[key]
    if key.startswith("didrive[") and key.endswith("]"):
        return f"DiDrive row {key[8:-1]}"
    algorithm, _, variant = key.partition("-")
    if variant and algorithm in METHODS:  # another evaluation of the method: its label's tail
        return f"{METHODS[algorithm]} ({variant})"
    return key


WORLD_POLICY_KEYS: tuple[str, ...] = ("expert", "stopped", "random", "uniform")
"""Reference rows' table keys (world policies), after the methods in the palette."""


def method_colour(key: str) -> str:
    """The one colour of a table key in every figure: the paper's methods, the ablation rows
    and the world policies each hold a fixed place in matplotlib's tab20 palette; any other
    key takes a place drawn from its name (crc32), the same in every report."""
    fixed = [*METHODS, *(f"didrive[{row}]" for row in ROWS if row != FULL_MODEL),
             *WORLD_POLICY_KEYS]
    index = fixed.index(key) if key in fixed else zlib.crc32(key.encode()) % 20
    return f"tab20:{index}"


def _rgb(colour: str) -> Any:
    """`method_colour`'s name as a matplotlib colour."""
    palette, index = colour.split(":")
    return matplotlib.colormaps[palette](int(index))


def run_table_key(run: Path) -> str:
    """The table key of a training run directory, from its config.yaml (an ablation row's
    DiDrive is `didrive[X]`); its directory name where the config does not say."""
    path = Path(run) / "config.yaml"
    try:
        facts = yaml.safe_load(path.read_text())
        algo = str(facts["train"]["algo"])
        row = row_of(facts["algorithm"]) if algo == "didrive" else None
    except (OSError, KeyError, TypeError, ValueError):
        return Path(run).name
    return algo if row in (None, FULL_MODEL) else f"didrive[{row}]"


def ordered_keys(rows: pl.DataFrame) -> list[str]:
    """The table keys present: the paper's method order, then ablation rows, then others."""
    present = set(rows["table_key"].unique().to_list())
    order = [*METHODS, *(f"didrive[{row}]" for row in ROWS if row != FULL_MODEL)]
    variants = sorted(k for k in present - set(order) if k.partition("-")[0] in METHODS)
    order += variants  # a method's other evaluations after the paper's rows
    return [k for k in order if k in present] + sorted(present - set(order))


def load_results(paths: Sequence[Path]) -> pl.DataFrame:
    """All episode rows of the given evaluation directories, with a `table_key` column: the
    evaluation's label (`method`), so that two evaluations of one algorithm are two rows (study
    v2's Diffusion-QL at 24,000 updates and `diffusion_ql-cpu` at 6,500), except for DiDrive,
    whose key is its ablation row's (`didrive`, `didrive[A]`, …) whatever the label."""
    frames = []
    for path in paths:
        path = Path(path)
        episodes, summary = path / EPISODES_NAME, path / SUMMARY_NAME
        if not episodes.is_file() or not summary.is_file():
            raise ValueError(f"{path}: not an evaluation directory ({EPISODES_NAME} and "
                             f"{SUMMARY_NAME} expected)")
        frames.append(pl.read_parquet(episodes).with_columns(pl.lit(str(path)).alias("source")))
    if not frames:
        raise ValueError("report: no results given")
    if len({BRANCH_KEY in frame.columns for frame in frames}) > 1:  # they would not pair
        raise ValueError("report: some results are branched (evaluate --branches), some whole "
                         "episodes; report them separately")
    if len({SUITE_KEY in frame.columns for frame in frames}) > 1:
        raise ValueError("report: some results are a scenario suite's (evaluate --suite), some "
                         "random episodes; report them separately")
    rows = pl.concat(frames, how="diagonal_relaxed")
    label = (pl.coalesce(pl.col("method"), pl.col("algorithm")) if "method" in rows.columns
             else pl.col("algorithm"))
    key = (
        pl.when(pl.col("algorithm") != "didrive")
        .then(label)
        .when(pl.col("ablation_row") == FULL_MODEL)
        .then(pl.lit("didrive"))
        .otherwise(pl.concat_str(pl.lit("didrive["), pl.col("ablation_row").fill_null("?"),
                                 pl.lit("]")))
    )
    return rows.with_columns(key.alias("table_key"))


@dataclass(frozen=True)
class Cell:
    mean: float
    episodes: int
    """Over all its seeds."""
    seeds: int

    @property
    def n(self) -> str:
        """'episodes × seeds' (episodes per seed where every seed ran as many)."""
        per_seed, left = divmod(self.episodes, max(self.seeds, 1))
        return f"{per_seed} × {self.seeds}" if not left else f"{self.episodes} / {self.seeds}"


def _mean(values: pl.Series) -> float:
    """The mean as a float; NaN where there is nothing to average (no rows, all null)."""
    value = values.cast(pl.Float64).mean()
    return float(value) if isinstance(value, int | float) else math.nan


def cells(rows: pl.DataFrame, group: str, map_name: str) -> dict[tuple[str, int, str], Cell]:
    """(group value, vehicles, metric) -> Cell; the mean over training seeds of seed means."""
    subset = rows.filter(pl.col("map") == map_name)
    out: dict[tuple[str, int, str], Cell] = {}
    if subset.is_empty():
        return out
    seed = pl.col("train_seed").fill_null(-1)
    per_seed = subset.with_columns(seed.alias("_seed")).group_by(group, "vehicles", "_seed").agg(
        pl.len().alias("n"), *[pl.col(m).cast(pl.Float64).mean() for m, _ in COLUMNS]
    )
    for (value, vehicles), frame in per_seed.group_by(group, "vehicles"):
        for metric, _ in COLUMNS:
            mean = _mean(frame[metric])
            if not math.isnan(mean):  # all null: not measured, so the table shows MISSING
                out[(str(value), int(vehicles), metric)] = Cell(
                    mean, int(frame["n"].sum()), frame.height
                )
    return out


@dataclass(frozen=True)
class Table:
    title: str
    rows: tuple[tuple[str, str], ...]
    """(key, display name) per table row."""
    densities: tuple[int, ...]
    cells: dict[tuple[str, int, str], Cell]

    def column(self, vehicles: int, metric: str) -> list[Cell]:
        return [c for (k, v, m), c in self.cells.items() if v == vehicles and m == metric
                and k in dict(self.rows)]

    def enough(self, vehicles: int, metric: str) -> bool:
        """Every measured cell of the column has at least MIN_EFFECTIVE_PAIRS episodes: only
        then is its best value marked (a best of two-episode cells is not a result)."""
        return all(c.episodes >= MIN_EFFECTIVE_PAIRS for c in self.column(vehicles, metric))

    def best(self, vehicles: int, metric: str) -> float:
        values = [c.mean for c in self.column(vehicles, metric)]
        return max(values) if values else math.nan

    def text(self, key: str, vehicles: int, metric: str) -> tuple[str, bool]:
        cell = self.cells.get((key, vehicles, metric))
        if cell is None:
            return MISSING, False
        text = f"{cell.mean:.0%}" if metric == "success" else (
            f"{cell.mean:.2f}" if metric == "return" else f"{cell.mean:.0f}")
        return text, self.enough(vehicles, metric) and cell.mean == self.best(vehicles, metric)

    def n(self, key: str, vehicles: int) -> str:
        """The row's n at this density (its columns share their episodes); blank where its
        cells say they were not measured."""
        found = [self.cells[(key, vehicles, m)] for m, _ in COLUMNS
                 if (key, vehicles, m) in self.cells]
        return found[0].n if found else ""

    @property
    def has_missing(self) -> bool:
        return any((k, v, m) not in self.cells for k, _ in self.rows for v in self.densities
                   for m, _ in COLUMNS)

    def markdown(self) -> str:
        header = ["Method"] + [f"{name} @{v}" for v in self.densities
                               for name in (*(name for _, name in COLUMNS), "n")]
        lines = [f"**{self.title}**", "", "| " + " | ".join(header) + " |",
                 "|" + "---|" * len(header)]
        for key, name in self.rows:
            values = []
            for v in self.densities:
                for metric, _ in COLUMNS:
                    text, bold = self.text(key, v, metric)
                    values.append(f"**{text}**" if bold else text)
                values.append(self.n(key, v))
            lines.append(f"| {name} | " + " | ".join(values) + " |")
        lines.append("")
        lines.append(self._footer())
        return "\n".join(lines) + "\n"

    def latex(self) -> str:
        spec = "l" + "cccc" * len(self.densities)
        groups = " & ".join(
            rf"\multicolumn{{4}}{{c}}{{{v} vehicles}}" for v in self.densities
        )
        names = " & ".join(name.replace("%", r"\%") for _ in self.densities
                           for name in (*(name for _, name in COLUMNS), "n"))
        lines = [rf"% {self.title}", rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
                 rf"Method & {groups} \\", rf" & {names} \\", r"\midrule"]
        for key, name in self.rows:
            values = []
            for v in self.densities:
                for metric, _ in COLUMNS:
                    text, bold = self.text(key, v, metric)
                    text = text.replace("%", r"\%").replace(MISSING, "--")
                    values.append(rf"\textbf{{{text}}}" if bold else text)
                values.append(self.n(key, v).replace("×", r"$\times$"))
            lines.append(f"{name} & " + " & ".join(values) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}", f"% {self._footer()}"]
        return "\n".join(lines) + "\n"

    def _footer(self) -> str:
        counts = sorted({(c.episodes, c.seeds) for c in self.cells.values()})
        measured = ", ".join(f"{e} episodes / {s} seed(s)" for e, s in counts) or "nothing"
        note = f" {MISSING}: not measured." if self.has_missing else ""
        few = sorted({v for (_, v, m) in self.cells if not self.enough(v, m)})
        bold = (f" Nothing bold at {'/'.join(map(str, few))} vehicles: a cell there has fewer "
                f"than {MIN_EFFECTIVE_PAIRS} episodes, too few for its best to be a result "
                "(see the paired differences)." if few else
                " Bold: the best of its column (not a test: see the paired differences).")
        return f"Cells measured over: {measured}; n: episodes × seeds.{note}{bold}"


def paper_tables(rows: pl.DataFrame, densities: Sequence[int] = (20, 40, 60)) -> dict[str, Table]:
    densities = tuple(densities)
    methods = tuple(METHODS.items())
    ablation = tuple((f"didrive[{row}]" if row != FULL_MODEL else "didrive", row) for row in ROWS)
    return {
        "table1_town03": Table("Table 1: training map (town03)", methods, densities,
                               cells(rows, "table_key", "town03")),
        "table2_town05": Table("Table 2: unseen map (town05)", methods, densities,
                               cells(rows, "table_key", "town05")),
        "table3_ablation": Table("Table 3: ablation rows A-E (town03)", ablation, densities,
                                 cells(rows, "table_key", "town03")),
    }


RATES: tuple[str, ...] = ("success", "collision", "offroad")
"""Metrics shown in % (their differences in points)."""


def _format(metric: str, value: float) -> str:
    if math.isnan(value):
        return MISSING
    if metric in RATES:
        return f"{100 * value:.0f}"
    return f"{value:.0f}"


def _interval(metric: str, stats: dict[str, float], signed: bool = False) -> str:
    """'mean [low, high]' in the metric's display units, signed for a difference."""
    mean = _format(metric, stats["mean"])
    if mean == MISSING:
        return MISSING
    if signed and not mean.startswith("-"):
        mean = "+" + mean
    low, high = _format(metric, stats["ci_low"]), _format(metric, stats["ci_high"])
    return f"{mean} [{low}, {high}]"


def _difference(metric: str, stats: dict[str, Any]) -> str:
    """A paired difference: bold where `significant`, † where too few pairs to mean anything."""
    text = _interval(metric, stats, signed=True)
    if text == MISSING:
        return text
    if significant(stats):
        return f"**{text}**"
    return text if stats["trusted"] else f"{text} †"


def _pairs(entry: dict[str, Any]) -> str:
    """A comparison's 'pairs × seeds' (its seeds: those the differences were paired over)."""
    stats = next(value for value in entry.values() if isinstance(value, dict))
    seeds = int(stats.get("seeds", 1))
    per_seed, left = divmod(int(entry["pairs"]), seeds)
    return f"{per_seed} × {seeds}" if not left else f"{entry['pairs']} / {seeds}"


def untrusted_reason(key: str, entry: dict[str, Any], metrics: Sequence[str]) -> str:
    """Why a comparison's intervals of `metrics` are not results, in words, naming any that
    excludes 0."""
    parts = []
    for metric in metrics:
        stats = entry[metric]
        effective = stats["effective_pairs"]
        if math.isnan(effective):
            parts.append(f"{METRIC_LABELS[metric]}: too few pairs to estimate a variance")
        elif stats["design_effect"] > 1.5:
            parts.append(f"{METRIC_LABELS[metric]}: the training seeds disagree (SD "
                         f"{_format(metric, stats['sd_seeds'])} between seeds against "
                         f"{_format(metric, stats['sd'])} per episode), a design effect of "
                         f"{stats['design_effect']:.1f}, so {entry['pairs']} pairs weigh as "
                         f"{effective:.0f} independent ones")
        else:
            parts.append(f"{METRIC_LABELS[metric]}: {effective:.0f} effective pairs")
    excluding = [f"Δ {METRIC_LABELS[m]} {_interval(m, entry[m], signed=True)}" for m in metrics
                 if entry[m]["ci_low"] > 0 or entry[m]["ci_high"] < 0]
    shown = f" Not bold although it excludes 0: {'; '.join(excluding)}." if excluding else ""
    seeds = int(entry[metrics[0]].get("seeds", 1))
    return (f"† {display_name(key)} ({entry['pairs']} pairs, {seeds} training "
            f"seed{'s' if seeds > 1 else ''}): {'; '.join(parts)}. "
            f"Fewer than {MIN_EFFECTIVE_PAIRS} effective pairs is not a result: a 95 % "
            "bootstrap interval on so few covers the true difference far less often than 95 % "
            "(about 60 % on 2 pairs, 90 % on 10), and the variance behind the MDD is itself a "
            f"guess.{shown}")


def cell_stats(rows: pl.DataFrame, metric: str, seed: int = 0) -> dict[str, float]:
    """A cell's `seeded_stats`: mean over training seeds of seed means, two-level interval."""

    seeds = rows["train_seed"].fill_null(-1).to_numpy()
    return seeded_stats(rows[metric].cast(pl.Float64).to_numpy(), seeds, seed)


def seed_mean(rows: pl.DataFrame, metric: str) -> float:
    """A cell's mean over training seeds of seed means (`cell_stats`'s mean, no interval)."""
    seeds = rows["train_seed"].fill_null(-1).to_numpy()
    return mean_of_seed_means(rows[metric].cast(pl.Float64).to_numpy(), seeds)


DELTA_METRICS: tuple[str, ...] = ("success", "return")
"""The paired differences shown in the interval tables (aggregates.json has all of
INTERVAL_METRICS)."""


def interval_tables(rows: pl.DataFrame) -> str:
    """Per map and density: every method's metrics with 95 % intervals (over training seeds
    and episodes) and n, and its paired difference against DiDrive on the same episodes and
    seeds with its minimum detectable difference; a difference is bold only where it excludes
    0 on enough pairs (`metrics.significant`)."""

    methods = ordered_keys(rows)
    names = [METRIC_LABELS[m] for m in INTERVAL_METRICS]
    spec = DEFAULT_POWER
    lines = ["## Intervals and paired differences", "",
             "Rates in %; mean [95 % bootstrap interval], the interval over training seeds and "
             "episodes within them; n: episodes × training seeds. Δ: the method minus DiDrive "
             "on the same episodes and training seeds (— where they share none), over "
             "'pairs × seeds'. MDD: the smallest true difference that comparison detects with "
             f"{spec.power * 100:.0f} % power at two-sided α {spec.alpha:g}, from its own "
             "variance: "
             "(z_(1-α/2) + z_power) · sqrt(sd_seeds² / S + sd² / (S m)), sd the SD of the "
             "per-episode differences within seeds, sd_seeds the SD between seeds (0 with one "
             "seed), S seeds of m pairs (success in points). **Bold**: an interval that "
             f"excludes 0 on at least {MIN_EFFECTIVE_PAIRS} effective pairs (pairs / design "
             "effect of the seeds); †: fewer, not a result, never bold (why: below each "
             "table).", ""]
    keys = cell_keys(rows)
    for values, cell in canonical_order(with_whole_suite(rows), keys).group_by(
            list(keys), maintain_order=True):
        reference = cell.filter(pl.col("table_key") == REFERENCE)
        lines += [f"**{cell_title(keys, values)}**", "",
                  "| Method | n | " + " | ".join(names) + " | pairs | Δ success vs DiDrive "
                  "| MDD success | Δ return vs DiDrive | MDD return |",
                  "|" + "---|" * (len(names) + 7)]
        reasons = []
        for key in methods:
            subset = cell.filter(pl.col("table_key") == key)
            if subset.is_empty():
                continue
            stats = {m: cell_stats(subset, m) for m in INTERVAL_METRICS}
            seeds = stats["success"]["seeds"]
            counts = Cell(math.nan, int(stats["success"]["n"]), int(seeds)).n
            values = [_interval(m, stats[m]) for m in INTERVAL_METRICS]
            deltas = [MISSING] * 5  # DiDrive itself, or no episode in common with it
            if key != REFERENCE and not reference.is_empty():
                try:
                    (entry,) = paired_difference(subset, reference, DELTA_METRICS, spec=spec)
                except ValueError:
                    entry = None
                if entry is not None:
                    deltas = [_pairs(entry)]
                    for metric in DELTA_METRICS:
                        deltas += [_difference(metric, entry[metric]),
                                   _format(metric, entry[metric]["mdd"])]
                    few = [m for m in DELTA_METRICS if not entry[m]["trusted"]]
                    if few:
                        reasons.append(untrusted_reason(key, entry, few))
            lines.append(f"| {display_name(key)} | {counts} | " + " | ".join(values + deltas)
                         + " |")
        lines += ["", *(f"{reason}\n" for reason in reasons)] if reasons else [""]
    return "\n".join(lines)


def _needed(target: float, stats: dict[str, Any], spec: PowerSpec) -> str:
    """'m × S' pairs at the comparison's own seed count, or why there is no such m."""
    seeds = int(stats.get("seeds", 1))
    if math.isnan(stats["sd"]):
        return MISSING
    if stats["sd"] == 0 and stats["sd_seeds"] == 0:
        return "no variance in these pairs"
    needed = pairs_needed(target, stats["sd"], stats["sd_seeds"], seeds, spec)
    if needed is None:
        return f"none at {seeds} seeds: at least {seeds_needed(target, stats['sd_seeds'], spec)}"
    return f"{needed:,} × {seeds}"


def _sd(value: float) -> str:
    """An SD in its metric's units: 3 significant digits, whole numbers from 100 on."""
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"


DETECT_NAME = "detect.md"
"""The pairs-needed section alone (`--detect-*`), also in tables.md."""


def detect_lines(rows: pl.DataFrame, targets: Mapping[str, float],
                 spec: PowerSpec = DEFAULT_POWER) -> list[str]:
    """Per comparison against DiDrive: the pairs per seed (per cell) at which each target
    difference becomes its MDD (`metrics.pairs_needed`), from the comparison's own variance
    components, at its own number of training seeds."""
    metrics = tuple(targets)
    header = " | ".join(f"Δ {m} {_format(m, d)}{' pts' if m in RATES else ''}: sd, pairs"
                        for m, d in targets.items())
    lines = ["## Pairs needed to detect a difference", "",
             "Paired episodes per training seed and cell at which each difference is the "
             f"minimum detectable one ({spec.power * 100:.0f} % power, two-sided α "
             f"{spec.alpha:g}), "
             "from each comparison's observed variance (sd within seeds / between seeds) at "
             "its own number of seeds: m = sd² / (S (Δ / z)² - sd_seeds²), z = "
             f"{spec.z:.3f}. A variance from few pairs is itself uncertain.", "",
             f"| {' | '.join(k.capitalize() for k in cell_keys(rows))} | Method | pairs now | "
             f"{header} |",
             "|" + "---|" * (4 + len(metrics))]
    paired = paired_against_reference(rows, metrics)
    if not paired:
        return [*lines[:2], "No comparison against DiDrive: no DiDrive rows, or none paired.", ""]
    for entry in paired:
        cells = []
        for metric, target in targets.items():
            stats = entry[metric]
            seeds_sd = f" / {_sd(stats['sd_seeds'])}" if stats.get("seeds", 1) > 1 else ""
            cells.append(f"{_sd(stats['sd'])}{seeds_sd}: {_needed(target, stats, spec)}")
        lines.append(f"| {' | '.join(str(entry[k]) for k in cell_keys(rows))} | "
                     f"{display_name(str(entry['method']))} | {_pairs(entry)} | "
                     + " | ".join(cells) + " |")
    return [*lines, ""]


def end_cause_table(rows: pl.DataFrame) -> pl.DataFrame:
    """Per method (table key) and map: episodes and the share each cause ended."""

    return end_causes(rows.with_columns(pl.col("table_key").alias("method")))


PAPER_VEHICLES = 60
"""The paper's column a report's ranking is read against: its complex scenario, the density
the studies evaluate at."""


def against_paper_section(rows: pl.DataFrame) -> str:
    """Whether this report's methods come in the paper's order (`didrive.platform.paper`):
    per map, the methods of Tables 1 and 2 and the ablation rows of Table 3 present here, each
    with its mean over training seeds (of seed means) beside the paper's success rate at
    PAPER_VEHICLES; "" where no comparison has two methods in common."""
    suite = is_suite(rows)
    metric = "suite pass rate" if suite else f"success at {PAPER_VEHICLES} vehicles"
    lines = []
    for title, map_name, ablation in comparison_titles(sorted(set(rows["map"].to_list()))):
        cell = rows.filter(pl.col("map") == map_name)
        if not suite:
            cell = cell.filter(pl.col("vehicles") == PAPER_VEHICLES)
        ours = {key: seed_mean(cell.filter(pl.col("table_key") == key), "success")
                for key in set(cell["table_key"].to_list())}
        names = {key: display_name(key) for key in ours}
        lines += ranking_lines(title, paper_rates(map_name, PAPER_VEHICLES, ablation), ours,
                               names, metric)
    if not lines:
        return ""
    return "\n".join([
        "## Against the paper's Tables 1–3", "",
        f"The paper's success rate at {PAPER_VEHICLES} vehicles (100 episodes; platform/paper.py "
        f"transcribes it) beside ours ({metric}, the mean over training seeds). The metrics "
        "differ, so only the order reads across; a pair's order here is a point estimate, "
        "resolved only where its paired difference above (or a pre-registered test) says so.",
        "", *lines])


def end_cause_tables(rows: pl.DataFrame) -> str:
    """Per map: what ended each method's episodes, in % (world/collisions.py names them)."""
    table = end_cause_table(rows)
    causes = [c for c in table.columns if c not in ("method", "map", "episodes")]
    lines = ["## What ended the episodes", "",
             "Share of episodes in %: none = ran to the horizon; hit_from_behind = another "
             "vehicle drove into the ego's rear; ran_into_leader = the ego drove into the "
             "vehicle ahead; lane_change_ego / lane_change_other = a side swipe while that "
             "vehicle moved sideways; crossing = headings more than 20° apart (merge, "
             "roundabout entry, crossing); untyped = rows written before causes were "
             "recorded.", ""]
    order = {key: i for i, key in enumerate(ordered_keys(rows))}
    for (map_name,), cell in table.group_by(["map"], maintain_order=True):
        lines += [f"**{map_name}**", "", "| Method | episodes | " + " | ".join(causes) + " |",
                  "|" + "---|" * (len(causes) + 2)]
        for entry in sorted(cell.iter_rows(named=True), key=lambda e: order[e["method"]]):
            shares = " | ".join(f"{100 * entry[c]:.0f}" for c in causes)
            lines.append(f"| {display_name(entry['method'])} | {entry['episodes']} | {shares} |")
        lines.append("")
    return "\n".join(lines)


def paired_against_reference(rows: pl.DataFrame, metrics: Sequence[str] = INTERVAL_METRICS
                             ) -> list[dict[str, Any]]:
    """Every method's paired difference against DiDrive per cell (`cell_keys`: map and vehicles,
    or a suite's family and map, and the whole suite), with its power (aggregates.json)."""

    rows = with_whole_suite(rows)
    reference = rows.filter(pl.col("table_key") == REFERENCE)
    if reference.is_empty():
        return []
    out: list[dict[str, Any]] = []
    for key in ordered_keys(rows):
        subset = rows.filter(pl.col("table_key") == key)
        if key == REFERENCE:
            continue
        try:
            entries = paired_difference(subset, reference, metrics, by=cell_keys(rows))
        except ValueError:
            continue  # no episode in common: not a paired comparison
        out += [{"method": key, "reference": REFERENCE, **entry} for entry in entries]
    return out


def write_aggregates(rows: pl.DataFrame, out: Path,
                     compute: Sequence[MethodCompute] = ()) -> Path:
    """Every cell's metrics with 95 % bootstrap intervals: over episodes, and over training
    seeds where a method was evaluated with more than one (`aggregates.json`); the Compute
    table's rows (`compute_of`) under "compute", a missing figure null."""

    keyed = rows.with_columns(pl.col("table_key").alias("method"))
    diagnostics = [name for algorithm in rows["algorithm"].drop_nulls().unique().sort()
                   if algorithm in ALGORITHM_NAMES for name in declared_diagnostics(algorithm)]
    document: dict[str, object] = {
        "over_episodes": summarize(with_whole_suite(keyed), by=("method", *cell_keys(rows)),
                                   diagnostics=diagnostics)}
    seeded = keyed.filter(pl.col("train_seed").is_not_null())
    several = seeded.group_by("method").agg(pl.col("train_seed").n_unique().alias("seeds"))
    methods = several.filter(pl.col("seeds") > 1)["method"].to_list()
    if methods:
        document["over_seeds"] = across_seeds(seeded.filter(pl.col("method").is_in(methods)))
    spec = DEFAULT_POWER
    document["paired_vs_didrive"] = paired_against_reference(rows)
    document["power"] = {
        "alpha": spec.alpha, "power": spec.power, "z": spec.z,
        "min_effective_pairs": MIN_EFFECTIVE_PAIRS,
        "mdd": "(z_(1-alpha/2) + z_power) * sqrt(sd_seeds^2 / S + sd^2 / S^2 * sum_s 1/m_s)",
        "trusted": f"effective pairs = pairs / design effect >= {MIN_EFFECTIVE_PAIRS}",
    }
    document["end_causes"] = end_cause_table(rows).to_dicts()
    document["compute"] = [asdict(entry) for entry in compute]
    path = out / "aggregates.json"
    path.write_text(json.dumps(json_safe(document), indent=2))
    return path


def compute_of(results: Sequence[Path], rows: pl.DataFrame, runs: Sequence[Path]
               ) -> tuple[list[MethodCompute], list[str]]:
    """The Compute table (`platform/compute.py`) of these evaluations in table order (the
    paper's methods, ablation rows, others; labels of one key by updates), with the reasons for
    its missing cells."""
    pairs = [(json.loads((Path(path) / SUMMARY_NAME).read_text()),
              rows.filter(pl.col("source") == str(Path(path)))) for path in results]
    table, problems = compute_table(pairs, runs)
    keys = dict(rows.select("method", "table_key").unique().iter_rows())
    order = {key: i for i, key in enumerate(ordered_keys(rows))}
    table.sort(key=lambda entry: (order.get(keys.get(entry.label, ""), len(order)),
                                  entry.updates, entry.label))
    return table, problems


def _read_curve(run: Path) -> list[dict[str, float]]:
    path = Path(run) / "metrics.jsonl"
    if not path.is_file():
        raise ValueError(f"{run}: no metrics.jsonl (not a training run directory)")
    return [x for x in metrics_lines(path) if "eval/return" in x]


def learning_curves(run_dirs: Sequence[Path], out: Path) -> Path | None:
    """Total reward and lane deviation of periodic evaluation over training updates. Runs of
    the same method (the same directory name, one per training seed) make one curve: the mean
    over seeds, with a band of the 95 % bootstrap interval over seeds where there are two or
    more."""
    matplotlib.use("Agg")

    by_method: dict[str, list[list[dict[str, float]]]] = {}
    keys: dict[str, str] = {}
    for run in run_dirs:
        points = _read_curve(Path(run))
        if points:
            by_method.setdefault(Path(run).name, []).append(points)
            keys.setdefault(Path(run).name, run_table_key(Path(run)))
    if not by_method:
        return None
    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    panels = (("eval/return", "return"), ("eval/lateral_deviation", "mean |lateral offset| [m]"))
    for label, seeds in by_method.items():
        steps = sorted(set.intersection(*(set(p["step"] for p in pts) for pts in seeds)))
        name = f"{display_name(label)} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})"
        for axis, (metric, _) in zip(axes, panels, strict=True):
            values = np.array([[next(p[metric] for p in pts if p["step"] == step)
                                for step in steps] for pts in seeds], dtype=np.float64)
            colour = _rgb(method_colour(keys[label]))
            axis.plot(steps, np.nanmean(values, axis=0), marker="o", label=name, color=colour)
            if len(seeds) > 1:
                bands = [bootstrap_ci(values[:, i]) for i in range(len(steps))]
                axis.fill_between(steps, [b[0] for b in bands], [b[1] for b in bands],
                                  color=colour, alpha=0.2)
    axes[0].set(title="total reward (periodic evaluation)", xlabel="update", ylabel="return")
    axes[1].set(title="lane deviation", xlabel="update", ylabel=panels[1][1])
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    path = out / "learning_curves.png"
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


PANELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "cmcm": ("C", ("risk_gate_activation", "risk_attention_alignment", "collision", "success")),
    "rgse": ("D", ("ttc_below_2_5_rate", "high_risk_throttle_mean", "collision", "success")),
}
"""Panel -> (the 'w/o module' ablation row compared with the full model, its four metrics)."""


def _bars(axis: Any, rows: pl.DataFrame, keys: Sequence[str], metric: str) -> None:
    """One bar per table key: the cell mean with its 95 % interval as an error bar; a key
    without measured rows reads 'not measured'."""
    labels, heights, lows, highs = [], [], [], []
    for key in keys:
        subset = rows.filter(pl.col("table_key") == key)
        nothing = {"mean": math.nan, "ci_low": math.nan, "ci_high": math.nan}
        stats = cell_stats(subset, metric) if not subset.is_empty() else nothing
        measured = not math.isnan(stats["mean"])
        labels.append(display_name(key) if measured else f"{display_name(key)}\n(not measured)")
        mean = stats["mean"] if measured else 0.0
        heights.append(mean)
        lows.append(mean - stats["ci_low"] if measured else 0.0)
        highs.append(stats["ci_high"] - mean if measured else 0.0)
    axis.bar(labels, heights, yerr=[lows, highs], capsize=4,
             color=[_rgb(method_colour(key)) for key in keys])
    axis.set_title(METRIC_LABELS.get(metric, metric), fontsize=9)
    axis.tick_params(axis="x", labelrotation=30, labelsize=7)


def diagnostic_panels(rows: pl.DataFrame, out: Path, vehicles: int = 60) -> list[Path]:
    """The paper's CMCM and RGSE analysis figures (complex scenario by default), each bar
    with its 95 % interval."""
    matplotlib.use("Agg")

    paths = []
    data = rows.filter((pl.col("map") == "town03") & (pl.col("vehicles") == vehicles))
    for name, (without, metrics) in PANELS.items():
        figure, axes = plt.subplots(1, 4, figsize=(13, 3.6))
        for axis, metric in zip(axes, metrics, strict=True):
            _bars(axis, data, ("didrive", f"didrive[{without}]"), metric)
        figure.suptitle(f"{name.upper()} analysis, town03, {vehicles} vehicles (full model "
                        f"against w/o {name.upper()}, row {without}; 95 % intervals)")
        figure.tight_layout()
        path = out / f"{name}_panel.png"
        figure.savefig(path, dpi=100)
        plt.close(figure)
        paths.append(path)
    return paths


def comparison_figure(rows: pl.DataFrame, out: Path) -> Path | None:
    """Success rate, return and off-road rate of every method on each map at the densest
    traffic measured, with 95 % intervals over training seeds and episodes."""
    matplotlib.use("Agg")

    if rows.is_empty():
        return None
    vehicles = max(int(v) for v in rows["vehicles"].to_list())
    maps = sorted(rows["map"].unique().to_list())
    keys = ordered_keys(rows)
    metrics = ("success", "return", "offroad")
    figure, axes = plt.subplots(len(maps), len(metrics), figsize=(14, 3.8 * len(maps)),
                                squeeze=False)
    for row, map_name in enumerate(maps):
        data = rows.filter((pl.col("map") == map_name) & (pl.col("vehicles") == vehicles))
        for column, metric in enumerate(metrics):
            axis = axes[row][column]
            _bars(axis, data, keys, metric)
            axis.set_title(f"{map_name}: {METRIC_LABELS[metric]}", fontsize=9)
    seeds = rows["train_seed"].n_unique()
    figure.suptitle(f"{vehicles} vehicles; mean over {seeds} training seed(s), 95 % intervals")
    figure.tight_layout()
    path = out / "comparison.png"
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def write_report(
    results: Sequence[Path],
    out: Path,
    runs: Sequence[Path] = (),
    panel_vehicles: int = 60,
    detect: Mapping[str, float] | None = None,
) -> list[Path]:
    """Tables (Markdown + LaTeX) and figures under `out`; returns the files written. `detect`
    (metric -> difference, success as a rate) adds the pairs each comparison would need."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = load_results(results)
    densities = tuple(sorted(set(rows["vehicles"].to_list()) | {20, 40, 60}))
    written = []
    markdown = []
    tables = {} if is_suite(rows) else paper_tables(rows, densities)
    for name, table in tables.items():
        (out / f"{name}.tex").write_text(table.latex())
        written.append(out / f"{name}.tex")
        markdown.append(table.markdown())
    markdown.append(interval_tables(rows))
    markdown.append(end_cause_tables(rows))
    against = against_paper_section(rows)
    if against:
        markdown.append(against)
    compute, problems = compute_of(results, rows, runs)
    markdown.append(compute_section(compute, problems, display_name))
    if detect:
        section = "\n".join(detect_lines(rows, detect))
        markdown.append(section)
        (out / DETECT_NAME).write_text(section)
        written.append(out / DETECT_NAME)
    (out / "tables.md").write_text("\n".join(markdown))
    written.append(out / "tables.md")
    written.append(write_aggregates(rows, out, compute))
    curve = learning_curves(runs, out)
    if curve is not None:
        written.append(curve)
    if is_suite(rows):
        return written
    written += diagnostic_panels(rows, out, panel_vehicles)
    comparison = comparison_figure(rows, out)
    if comparison is not None:
        written.append(comparison)
    return written
