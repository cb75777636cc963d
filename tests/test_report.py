"""`didrive report`: tables and figures from stored results only; missing cells say so."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import polars as pl
import pytest

from didrive.algorithms.registry import make_config
from didrive.platform.cli import main
from didrive.platform.evaluate.driver import EvalConfig, PolicySource, finish
from didrive.platform.evaluate.episode import evaluate_in_process
from didrive.platform.train import TrainConfig, train

PLAN = EvalConfig(maps=("town03",), densities=(20,), episodes=2, seed=1, max_steps=30)


@pytest.fixture(scope="module")
def results(driving_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two methods trained briefly and evaluated (in-process, then stored like `evaluate`)."""
    root = tmp_path_factory.mktemp("report")
    out = {}
    for algo in ("td3_bc", "iql"):
        run = TrainConfig(algo=algo, data=str(driving_dataset), out=str(root / f"run_{algo}"),
                          steps=20, log_every=10, eval_every=10, eval_episodes=1,
                          eval_vehicles=20, eval_max_steps=20, progress=False)
        checkpoint = train(run, make_config(algo, {"batch_size": 32})).checkpoint
        source = PolicySource.from_checkpoint(checkpoint)  # type: ignore[arg-type]
        rows = evaluate_in_process(source.build(), source.label, PLAN).to_dicts()
        finish(source, PLAN, rows, 1.0, [], root / f"eval_{algo}")
        out[algo] = root / f"eval_{algo}"
        out[f"run_{algo}"] = root / f"run_{algo}"
        out[f"ckpt_{algo}"] = checkpoint  # type: ignore[assignment]
    return out


def test_tables_show_measured_cells_bold_best_and_dashes(results: dict[str, Path],
                                                         tmp_path: Path, capsys) -> None:
    code = main(["report", str(results["td3_bc"]), str(results["iql"]), "--out",
                 str(tmp_path / "r"), "--runs", str(results["run_td3_bc"]),
                 str(results["run_iql"]), "--panel-vehicles", "20"])
    assert code == 0
    tables = (tmp_path / "r" / "tables.md").read_text()
    table1 = tables.split("**Table 2")[0]
    td3_line = next(line for line in table1.splitlines() if line.startswith("| TD3-BC"))
    iql_line = next(line for line in table1.splitlines() if line.startswith("| IQL"))
    cql_line = next(line for line in table1.splitlines() if line.startswith("| CQL"))
    # 20 vehicles measured, 40/60 not: 3 measured cells and n + 6 missing cells, blank n.
    assert td3_line.count("—") == 6 and iql_line.count("—") == 6
    assert cql_line.count("—") == 9 and cql_line.count("|  |") == 3
    assert "| 2 × 1 |" in td3_line and "| 2 × 1 |" in iql_line  # n: episodes × seeds
    # two-episode cells: no best is marked, and the footer says why
    assert "**" not in td3_line + iql_line
    assert "Nothing bold at 20 vehicles: a cell there has fewer than 30 episodes" in table1
    assert "not measured" in table1
    assert "Cells measured over: 2 episodes / 1 seed(s)" in table1
    table2 = tables.split("**Table 2")[1].split("**Table 3")[0]
    assert sum(line.count("—") for line in table2.splitlines() if line.startswith("| ")) == 7 * 9
    latex = (tmp_path / "r" / "table1_town03.tex").read_text()
    assert r"\textbf" not in latex and r"\begin{tabular}" in latex
    assert r"2 $\times$ 1" in latex
    import json

    aggregates = json.loads((tmp_path / "r" / "aggregates.json").read_text())
    assert {a["method"] for a in aggregates["over_episodes"]} == {"td3_bc", "iql"}
    assert "over_seeds" not in aggregates  # one training seed each
    causes = {(c["method"], c["map"]): c for c in aggregates["end_causes"]}
    assert set(causes) == {("td3_bc", "town03"), ("iql", "town03")}
    for entry in causes.values():  # every episode has exactly one cause
        assert entry["episodes"] == 2
        assert sum(v for k, v in entry.items() if k not in ("method", "map", "episodes")) == 1.0
    section = tables.split("## What ended the episodes")[1]
    assert "| TD3-BC | 2 |" in section and "hit_from_behind" in section
    for name in ("learning_curves.png", "cmcm_panel.png", "rgse_panel.png"):
        assert (tmp_path / "r" / name).stat().st_size > 1000
    assert "wrote" in capsys.readouterr().out


def test_seeds_evaluated_apart_merge_into_one_set_of_tables(results: dict[str, Path],
                                                            tmp_path: Path) -> None:
    """Per-seed results of separate sittings (here: each method's episodes again as training
    seed 1, returns shifted) give one table over seeds, intervals over seeds and episodes, and
    the paired difference of each method against DiDrive's seeds on the same episodes."""
    import json

    import polars as pl

    from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME

    def as_seed(source: Path, target: Path, seed: int, shift: float, **columns: str) -> Path:
        target.mkdir(parents=True)
        rows = pl.read_parquet(source / EPISODES_NAME).with_columns(
            pl.lit(seed, dtype=pl.Int64).alias("train_seed"), pl.col("return") + shift,
            *(pl.lit(v).alias(k) for k, v in columns.items()))
        rows.write_parquet(target / EPISODES_NAME)
        (target / SUMMARY_NAME).write_text((source / SUMMARY_NAME).read_text())
        return target

    dirs = []
    for seed, shift in ((0, 0.0), (1, 100.0)):
        dirs.append(as_seed(results["td3_bc"], tmp_path / f"s{seed}" / "td3_bc", seed, shift))
        dirs.append(as_seed(results["iql"], tmp_path / f"s{seed}" / "didrive", seed, 0.0,
                            algorithm="didrive", ablation_row="E"))
    assert main(["report", *map(str, dirs), "--out", str(tmp_path / "r"),
                 "--panel-vehicles", "20"]) == 0
    tables = (tmp_path / "r" / "tables.md").read_text()
    table1 = tables.split("**Table 2")[0]
    assert "Cells measured over: 4 episodes / 2 seed(s)" in table1
    intervals = tables.split("## Intervals and paired differences")[1]
    td3 = next(line for line in intervals.splitlines() if line.startswith("| TD3-BC"))
    assert "| 2 × 2 |" in td3
    aggregates = json.loads((tmp_path / "r" / "aggregates.json").read_text())
    (paired,) = [p for p in aggregates["paired_vs_didrive"] if p["method"] == "td3_bc"]
    assert paired["pairs"] == 4 and paired["return"]["seeds"] == 2
    own = pl.concat([pl.read_parquet(d / EPISODES_NAME) for d in dirs[0::2]])
    ref = pl.concat([pl.read_parquet(d / EPISODES_NAME) for d in dirs[1::2]])
    expected = (own.group_by("train_seed").agg(pl.col("return").mean()).sort("train_seed")
                ["return"] - ref.group_by("train_seed").agg(pl.col("return").mean())
                .sort("train_seed")["return"]).mean()
    assert paired["return"]["mean"] == pytest.approx(expected)
    assert {a["method"] for a in aggregates["over_seeds"]} == {"td3_bc", "didrive"}
    assert (tmp_path / "r" / "comparison.png").stat().st_size > 1000


def test_two_evaluations_of_one_algorithm_are_two_rows(results: dict[str, Path],
                                                      tmp_path: Path) -> None:
    """Study v2 evaluates Diffusion-QL at 24,000 updates (label `diffusion_ql`) and at 6,500
    (`diffusion_ql-cpu`): two rows, never one pooled over both checkpoints."""
    from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME
    from didrive.platform.report import display_name, load_results, ordered_keys

    early = tmp_path / "td3_bc-early"
    early.mkdir()
    rows = pl.read_parquet(results["td3_bc"] / EPISODES_NAME)
    rows.with_columns(pl.lit("td3_bc-early").alias("method")).write_parquet(early / EPISODES_NAME)
    (early / SUMMARY_NAME).write_text((results["td3_bc"] / SUMMARY_NAME).read_text())
    loaded = load_results([results["td3_bc"], early, results["iql"]])
    assert ordered_keys(loaded) == ["iql", "td3_bc", "td3_bc-early"]
    assert loaded.filter(pl.col("table_key") == "td3_bc").height == rows.height
    assert display_name("td3_bc-early") == "TD3-BC (early)"
    assert display_name("diffusion_ql-cpu") == "Diffusion-QL (cpu)"
    assert main(["report", str(results["td3_bc"]), str(early), "--out", str(tmp_path / "r"),
                 "--panel-vehicles", "20"]) == 0
    intervals = (tmp_path / "r" / "tables.md").read_text().split(
        "## Intervals and paired differences")[1]
    lines = [line for line in intervals.splitlines()
             if line.startswith("| TD3-BC") and " × " in line]  # the interval rows
    assert [line.split(" |")[0] for line in lines] == ["| TD3-BC", "| TD3-BC (early)"]
    assert all("| 2 × 1 |" in line for line in lines)


def test_side_by_side_video_of_two_checkpoints(results: dict[str, Path], tmp_path: Path) -> None:
    code = main(["report", str(results["td3_bc"]), "--out", str(tmp_path / "r"), "--video",
                 str(results["ckpt_td3_bc"]), str(results["ckpt_iql"]), "--video-steps", "6",
                 "--video-vehicles", "20"])
    assert code == 0
    from PIL import Image

    (gif,) = (tmp_path / "r").glob("side_by_side_*.gif")
    with Image.open(gif) as image:
        assert image.n_frames >= 3
        assert image.size[0] == 2 * image.size[1] or image.size[0] > image.size[1]


def test_report_refuses_a_directory_that_is_not_results(tmp_path: Path, capsys) -> None:
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "not an evaluation directory" in capsys.readouterr().err


def test_a_metric_with_no_values_is_a_missing_cell_not_a_crash() -> None:
    import polars as pl

    from didrive.platform.report import cells

    rows = pl.DataFrame({
        "method": ["iql", "iql", "cql"], "map": ["town03"] * 3, "vehicles": [20, 20, 20],
        "train_seed": [0, 0, 0], "distance": [10.0, 20.0, None],
        "return": [1.0, 3.0, None], "success": [1.0, 0.0, None],
    }, schema_overrides={"distance": pl.Float64, "return": pl.Float64, "success": pl.Float64})
    found = cells(rows, "method", "town03")
    assert found[("iql", 20, "distance")].mean == 15.0
    assert found[("iql", 20, "return")].mean == 2.0
    assert not any(key[0] == "cql" for key in found)  # all null: shown as MISSING


def test_a_method_with_no_episode_in_common_with_didrive_has_no_paired_difference() -> None:
    import polars as pl

    from didrive.platform.report import interval_tables

    rows = pl.DataFrame({
        "table_key": ["didrive", "iql"], "map": ["town03"] * 2, "vehicles": [60, 60],
        "episode_id": [0, 0], "seed": [1, 2], "train_seed": [0, 0], "success": [1.0, 0.0],
        "return": [1.0, 2.0], "distance": [1.0, 1.0], "collision": [0.0, 1.0],
        "offroad": [0.0, 0.0]})
    table = interval_tables(rows)
    iql = next(line for line in table.splitlines() if line.startswith("| IQL"))
    assert iql.endswith("| — | — |") and "100 [100, 100]" in iql  # its collisions, in %


def as_didrive(source: Path, target: Path, shifts: tuple[float, ...]) -> Path:
    """`source`'s episodes relabelled as DiDrive (row E), episode i's return moved by
    shifts[i]."""
    from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME

    target.mkdir(parents=True)
    rows = pl.read_parquet(source / EPISODES_NAME).sort("episode_id")
    rows = rows.with_columns(pl.col("return") + pl.Series(shifts),
                             algorithm=pl.lit("didrive"), ablation_row=pl.lit("E"))
    rows.write_parquet(target / EPISODES_NAME)
    (target / SUMMARY_NAME).write_text((source / SUMMARY_NAME).read_text())
    return target


def test_a_report_on_too_few_episodes_bolds_nothing_and_says_why(
        results: dict[str, Path], tmp_path: Path, capsys) -> None:
    """The README's main job: 2 episodes per cell, return differences of -122 and -164 (the
    README's `Δ return -143 [-164, -122]`, an interval that excludes 0). Nothing is bold
    anywhere in the tables, the difference is marked † and the report says, in words, why it
    is not a result; the comparison states its MDD; --detect-return prints the pairs it would
    need, by the formula."""
    import json

    didrive = as_didrive(results["td3_bc"], tmp_path / "didrive", (122.0, 164.0))
    assert main(["report", str(results["td3_bc"]), str(didrive), "--out", str(tmp_path / "r"),
                 "--panel-vehicles", "20", "--detect-success", "0.10",
                 "--detect-return", "20"]) == 0
    tables = (tmp_path / "r" / "tables.md").read_text()
    rows = [line for line in tables.splitlines() if line.startswith("| ")]
    assert rows and not any("**" in line for line in rows)
    intervals = tables.split("## Intervals and paired differences")[1].split("## What ended")[0]
    td3 = next(line for line in intervals.splitlines() if line.startswith("| TD3-BC"))
    assert "| 2 × 1 |" in td3 and "-143 [-164, -122] †" in td3
    reason = next(line for line in intervals.splitlines() if line.startswith("† TD3-BC"))
    assert "fewer than 30 effective pairs is not a result" in reason.lower()
    assert "Not bold although it excludes 0: Δ episode return -143 [-164, -122]" in reason
    # MDD = (z_0.975 + z_0.8) sd / sqrt(2), sd = 42 / sqrt(2) = 29.7: 59
    z = 1.959964 + 0.841621
    sd = 42 / 2**0.5
    assert td3.split("|")[-2].strip() == f"{z * sd / 2**0.5:.0f}" == "59"
    aggregates = json.loads((tmp_path / "r" / "aggregates.json").read_text())
    (paired,) = aggregates["paired_vs_didrive"]
    assert paired["return"]["mdd"] == pytest.approx(z * sd / 2**0.5, rel=1e-5)
    assert not paired["return"]["trusted"] and paired["return"]["effective_pairs"] == 2
    assert aggregates["power"]["min_effective_pairs"] == 30
    printed = capsys.readouterr().out
    assert "## Pairs needed to detect a difference" in printed
    detect = next(line for line in printed.splitlines() if line.startswith("| town03 | 20"))
    # 20 return units: n = ceil((z sd / 20)²) = ceil(17.3) = 18
    assert detect.endswith(f"| {sd:.3g}: 18 × 1 |") and math.ceil((z * sd / 20) ** 2) == 18


def synthetic(pairs: int, effect: float, seeds: int = 1, seed_shift: float = 0.0
              ) -> pl.DataFrame:
    """IQL and DiDrive on the same `pairs` episodes per training seed: success 0.5 + effect
    against 0.5, returns N(0, 100) shifted by `seed_shift` × seed for IQL."""
    import numpy as np
    import polars as pl

    rng = np.random.default_rng(7)
    frames = []
    for key, rate in (("iql", 0.5 + effect), ("didrive", 0.5)):
        for train_seed in range(seeds):
            frames.append(pl.DataFrame({
                "table_key": key, "map": "town03", "vehicles": 60, "episode_id": range(pairs),
                "seed": range(pairs), "train_seed": train_seed,
                "success": (rng.random(pairs) < rate).astype(float),
                "return": rng.normal(seed_shift * train_seed if key == "iql" else 0, 100, pairs),
                "distance": 1.0, "collision": 0.0, "offroad": 0.0}))
    return pl.concat(frames)


def test_enough_pairs_with_a_real_difference_are_bold() -> None:
    """400 pairs, a true 25-point success difference: bold, no †, an MDD of about 2.8 SD /
    sqrt(400) beside it; the same comparison on 6 pairs is not bold and says why."""
    from didrive.platform.report import detect_lines, interval_tables

    table = interval_tables(synthetic(400, 0.25))
    iql = next(line for line in table.splitlines() if line.startswith("| IQL"))
    cells = [c.strip() for c in iql.split("|")]
    assert cells[8] == "400 × 1"
    assert cells[9].startswith("**+") and "†" not in iql  # Δ success, bold
    assert 8 <= int(cells[10]) <= 11  # MDD in points: 2.8 · ~0.7 / 20 ≈ 10
    assert "† IQL" not in table
    (line,) = [x for x in detect_lines(synthetic(400, 0.25), {"return": 10.0})
               if x.startswith("| town03")]  # return alone: 2.8² · 141² / 10² ≈ 1,560 pairs
    assert line.startswith("| town03 | 60 | IQL | 400 × 1 |")
    needed = int(line.split(": ")[-1].split(" × ")[0].replace(",", ""))
    assert 1300 < needed < 1800
    few = interval_tables(synthetic(6, 0.25))
    iql = next(line for line in few.splitlines() if line.startswith("| IQL"))
    assert "**" not in iql and "†" in iql
    assert "† IQL (6 pairs, 1 training seed): success rate: 6 effective pairs" in few


def test_seeds_that_disagree_are_not_a_result_however_many_pairs() -> None:
    """3 seeds × 200 pairs whose return differences move by 300 per seed: the seeded interval
    excludes 0 but the design effect leaves fewer than 30 effective pairs; the reason names
    the seeds."""
    from didrive.platform.report import interval_tables

    table = interval_tables(synthetic(200, 0.0, seeds=3, seed_shift=300.0))
    iql = next(line for line in table.splitlines() if line.startswith("| IQL"))
    assert "| 200 × 3 |" in iql and "**" not in iql
    reason = next(line for line in table.splitlines() if line.startswith("† IQL"))
    assert "episode return: the training seeds disagree" in reason


def test_a_method_keeps_its_colour_in_every_figure(tmp_path: Path) -> None:
    """IQL is drawn in one colour whichever methods stand beside it, in the bars and in the
    learning curves (a run directory's key comes from its config, an ablation row's too)."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import yaml

    from didrive.platform.report import _bars, _rgb, learning_curves, method_colour, run_table_key

    rows = pl.DataFrame({"table_key": ["didrive", "iql", "cql"], "success": [1.0, 0.0, 1.0],
                         "train_seed": [0, 0, 0]})

    def bar_colours(keys: tuple[str, ...]) -> dict[str, tuple[float, ...]]:
        figure, axis = plt.subplots()
        _bars(axis, rows, keys, "success")
        colours = {key: tuple(patch.get_facecolor()) for key, patch in
                   zip(keys, axis.patches, strict=True)}
        plt.close(figure)
        return colours

    alone, beside = bar_colours(("iql",)), bar_colours(("didrive", "cql", "iql"))
    assert alone["iql"] == beside["iql"] != beside["didrive"]
    assert len(set(beside.values())) == 3
    runs = []
    for name, algo, dice in (("iql", "iql", True), ("didrive-A", "didrive", False)):
        run = tmp_path / name
        run.mkdir()
        algorithm = {"dice_enabled": dice} if algo == "didrive" else {}
        (run / "config.yaml").write_text(yaml.safe_dump({"train": {"algo": algo},
                                                         "algorithm": algorithm}))
        (run / "metrics.jsonl").write_text(json.dumps(
            {"step": 10, "eval/return": 1.0, "eval/lateral_deviation": 0.1}) + "\n")
        runs.append(run)
    assert run_table_key(runs[1]) == "didrive[A]"
    drawn: list[Any] = []
    original = plt.Axes.plot

    def spy(self: Any, *args: Any, **kwargs: Any) -> Any:
        drawn.append((kwargs.get("label"), kwargs.get("color")))
        return original(self, *args, **kwargs)

    plt.Axes.plot = spy  # type: ignore[method-assign]
    try:
        assert learning_curves(runs, tmp_path) is not None
    finally:
        plt.Axes.plot = original  # type: ignore[method-assign]
    iql = {colour for label, colour in drawn if label.startswith("IQL")}
    assert iql == {_rgb(method_colour("iql"))}
    assert tuple(_rgb(method_colour("iql"))) == alone["iql"]
