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
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from didrive.platform.ablation import FULL_MODEL, ROWS
from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME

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


def load_results(paths: Sequence[Path]) -> pl.DataFrame:
    """All episode rows of the given evaluation directories, with a `table_key` column."""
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
    rows = pl.concat(frames, how="diagonal_relaxed")
    key = (
        pl.when(pl.col("algorithm") != "didrive")
        .then(pl.col("algorithm"))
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
    seeds: int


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

    def best(self, vehicles: int, metric: str) -> float:
        values = [c.mean for (k, v, m), c in self.cells.items() if v == vehicles and m == metric
                  and k in dict(self.rows)]
        return max(values) if values else math.nan

    def text(self, key: str, vehicles: int, metric: str) -> tuple[str, bool]:
        cell = self.cells.get((key, vehicles, metric))
        if cell is None:
            return MISSING, False
        text = f"{cell.mean:.0%}" if metric == "success" else (
            f"{cell.mean:.2f}" if metric == "return" else f"{cell.mean:.0f}")
        return text, cell.mean == self.best(vehicles, metric)

    @property
    def has_missing(self) -> bool:
        return any((k, v, m) not in self.cells for k, _ in self.rows for v in self.densities
                   for m, _ in COLUMNS)

    def markdown(self) -> str:
        header = ["Method"] + [f"{name} @{v}" for v in self.densities for _, name in COLUMNS]
        lines = [f"**{self.title}**", "", "| " + " | ".join(header) + " |",
                 "|" + "---|" * len(header)]
        for key, name in self.rows:
            values = []
            for v in self.densities:
                for metric, _ in COLUMNS:
                    text, bold = self.text(key, v, metric)
                    values.append(f"**{text}**" if bold else text)
            lines.append(f"| {name} | " + " | ".join(values) + " |")
        lines.append("")
        lines.append(self._footer())
        return "\n".join(lines) + "\n"

    def latex(self) -> str:
        spec = "l" + "ccc" * len(self.densities)
        groups = " & ".join(
            rf"\multicolumn{{3}}{{c}}{{{v} vehicles}}" for v in self.densities
        )
        names = " & ".join(name.replace("%", r"\%") for _ in self.densities for _, name in COLUMNS)
        lines = [rf"% {self.title}", rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
                 rf"Method & {groups} \\", rf" & {names} \\", r"\midrule"]
        for key, name in self.rows:
            values = []
            for v in self.densities:
                for metric, _ in COLUMNS:
                    text, bold = self.text(key, v, metric)
                    text = text.replace("%", r"\%").replace(MISSING, "--")
                    values.append(rf"\textbf{{{text}}}" if bold else text)
            lines.append(f"{name} & " + " & ".join(values) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}", f"% {self._footer()}"]
        return "\n".join(lines) + "\n"

    def _footer(self) -> str:
        counts = sorted({(c.episodes, c.seeds) for c in self.cells.values()})
        measured = ", ".join(f"{e} episodes / {s} seed(s)" for e, s in counts) or "nothing"
        note = f" {MISSING}: not measured." if self.has_missing else ""
        return f"Cells measured over: {measured}.{note}"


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


def write_aggregates(rows: pl.DataFrame, out: Path) -> Path:
    """Every cell's metrics with 95 % bootstrap intervals: over episodes, and over training
    seeds where a method was evaluated with more than one (`aggregates.json`)."""
    from didrive.platform.evaluate.driver import json_safe
    from didrive.platform.evaluate.metrics import across_seeds, summarize

    keyed = rows.with_columns(pl.col("table_key").alias("method"))
    document: dict[str, object] = {"over_episodes": summarize(keyed)}
    seeded = keyed.filter(pl.col("train_seed").is_not_null())
    several = seeded.group_by("method").agg(pl.col("train_seed").n_unique().alias("seeds"))
    methods = several.filter(pl.col("seeds") > 1)["method"].to_list()
    if methods:
        document["over_seeds"] = across_seeds(seeded.filter(pl.col("method").is_in(methods)))
    path = out / "aggregates.json"
    path.write_text(json.dumps(json_safe(document), indent=2))
    return path


def learning_curves(run_dirs: Sequence[Path], out: Path) -> Path | None:
    """Total reward and lane deviation of periodic evaluation over training updates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = []
    for run in run_dirs:
        path = Path(run) / "metrics.jsonl"
        if not path.is_file():
            raise ValueError(f"{run}: no metrics.jsonl (not a training run directory)")
        lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        points = [x for x in lines if "eval/return" in x]
        if points:
            curves.append((Path(run).name, points))
    if not curves:
        return None
    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, points in curves:
        steps = [p["step"] for p in points]
        axes[0].plot(steps, [p["eval/return"] for p in points], marker="o", label=label)
        axes[1].plot(steps, [p["eval/lateral_deviation"] for p in points], marker="o", label=label)
    axes[0].set(title="total reward (periodic evaluation)", xlabel="update", ylabel="return")
    axes[1].set(title="lane deviation", xlabel="update", ylabel="mean |lateral offset| [m]")
    axes[0].legend()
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


def diagnostic_panels(rows: pl.DataFrame, out: Path, vehicles: int = 60) -> list[Path]:
    """The paper's CMCM and RGSE analysis figures (complex scenario by default)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, (without, metrics) in PANELS.items():
        variants = {"full model": "didrive", f"w/o {name.upper()}": f"didrive[{without}]"}
        data = rows.filter((pl.col("map") == "town03") & (pl.col("vehicles") == vehicles))
        figure, axes = plt.subplots(1, 4, figsize=(13, 3.2))
        for axis, metric in zip(axes, metrics, strict=True):
            heights, labels = [], []
            for label, key in variants.items():
                subset = data.filter(pl.col("table_key") == key)
                value = _mean(subset[metric])
                heights.append(0.0 if math.isnan(value) else value)
                labels.append(label if not math.isnan(value) else f"{label}\n(not measured)")
            axis.bar(labels, heights, color=["tab:blue", "tab:orange"])
            axis.set_title(metric.replace("_", " "))
        figure.suptitle(f"{name.upper()} analysis, town03, {vehicles} vehicles")
        figure.tight_layout()
        path = out / f"{name}_panel.png"
        figure.savefig(path, dpi=100)
        plt.close(figure)
        paths.append(path)
    return paths


def write_report(
    results: Sequence[Path],
    out: Path,
    runs: Sequence[Path] = (),
    panel_vehicles: int = 60,
) -> list[Path]:
    """Tables (Markdown + LaTeX) and figures under `out`; returns the files written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = load_results(results)
    densities = tuple(sorted(set(rows["vehicles"].to_list()) | {20, 40, 60}))
    written = []
    markdown = []
    for name, table in paper_tables(rows, densities).items():
        (out / f"{name}.tex").write_text(table.latex())
        written.append(out / f"{name}.tex")
        markdown.append(table.markdown())
    (out / "tables.md").write_text("\n".join(markdown))
    written.append(out / "tables.md")
    written.append(write_aggregates(rows, out))
    curve = learning_curves(runs, out)
    if curve is not None:
        written.append(curve)
    written += diagnostic_panels(rows, out, panel_vehicles)
    return written
