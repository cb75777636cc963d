"""The paper's Tables 1–3 as transcribed, and a report's ranking read against them."""

from __future__ import annotations

import polars as pl

from didrive.algorithms.registry import ALGORITHM_NAMES
from didrive.platform.paper import (
    PAPER_ABLATION_SUCCESS,
    PAPER_SUCCESS,
    pair_orders,
    paper_rates,
    ranking_lines,
)
from didrive.platform.report import against_paper_section


def test_the_transcription_covers_every_method_and_row_and_agrees_with_itself() -> None:
    for map_name in ("town03", "town05"):
        assert sorted(PAPER_SUCCESS[map_name]) == [20, 40, 60]
        for rates in PAPER_SUCCESS[map_name].values():
            assert set(rates) == set(ALGORITHM_NAMES) and all(0 < r < 1 for r in rates.values())
    # Table 3's row E repeats Table 1's town03 DiDrive at 20 and 60 vehicles
    for vehicles in (20, 60):
        assert PAPER_ABLATION_SUCCESS[vehicles]["didrive"] == PAPER_SUCCESS["town03"][vehicles][
            "didrive"]
    assert paper_rates("town05", 60, ablation=True) == {}  # Table 3 is town03's
    assert paper_rates("town03", 60, ablation=False)["iql"] == 0.33


def test_pairs_are_read_in_the_papers_order() -> None:
    paper = {"a": 0.9, "b": 0.8, "c": 0.7, "d": 0.1}
    ours = {"a": 0.5, "b": 0.6, "c": 0.4}  # d: not in this report
    agree, disagree, level = pair_orders(paper, ours)
    assert agree == [("a", "c"), ("b", "c")] and disagree == [("a", "b")] and level == []
    assert pair_orders({"a": 0.5, "b": 0.5}, {"a": 0.1, "b": 0.2})[2] == [("a", "b")]
    lines = ranking_lines("T", paper, ours, {"a": "A", "b": "B"}, "pass")
    assert lines[4:7] == ["| A | 90 | 1 | 50.0 | 2 |", "| B | 80 | 2 | 60.0 | 1 |",
                          "| c | 70 | 3 | 40.0 | 3 |"]
    assert "Pairs ordered as in the paper: 2 of 3; the other way: 1" in lines[8]
    assert lines[9] == "The paper's order that ours reverses: A > B."
    assert ranking_lines("T", paper, {"a": 0.5}, {}, "pass") == []  # nothing to order


def test_a_suite_report_ranks_its_methods_per_map_against_tables_1_to_3() -> None:
    def rows(key: str, map_name: str, passes: list[int]) -> pl.DataFrame:
        return pl.DataFrame({"table_key": key, "map": map_name, "family": "merge_at_line",
                             "success": passes, "train_seed": [0, 0, 1, 1]})

    frame = pl.concat([
        rows("didrive", "town03", [1, 1, 0, 1]), rows("iql", "town03", [1, 1, 1, 1]),
        rows("didrive[A]", "town03", [1, 0, 0, 0]),
        rows("didrive", "town05", [1, 0, 0, 0]), rows("cql", "town05", [1, 1, 0, 0]),
        rows("expert", "town05", [1, 1, 1, 1]),  # not in the paper: left out
    ])
    text = against_paper_section(frame)
    assert "**Table 1 (town03)**" in text and "**Table 2 (town05)**" in text
    table1 = text.split("**Table 1 (town03)**")[1].split("**Table 2")[0]
    assert "| DiDrive | 85 | 1 | 75.0 | 2 |" in table1 and "| IQL | 33 | 2 | 100.0 | 1 |" in table1
    assert "reverses: DiDrive > IQL" in table1
    ablation = text.split("**Table 3 (ablation, town03)**")[1]
    assert "| DiDrive | 85 | 1 | 75.0 | 1 |" in ablation
    assert "| DiDrive row A | 44 | 2 | 25.0 | 2 |" in ablation
    assert "expert" not in text
    assert against_paper_section(rows("expert", "town03", [1, 1, 1, 1])) == ""
