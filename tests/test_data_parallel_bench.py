"""`didrive bench data-parallel` (issue 30's evidence): its in-process sides and its refusals.

The Ray Train side (2 workers) runs the same `_timed_updates` through `distributed.run_workers`,
which tests/test_data_parallel.py covers; here only the sides that need no Ray (plain lane)."""

from __future__ import annotations

from pathlib import Path

import pytest

from didrive.platform.bench.train import data_parallel_bench, data_parallel_report
from didrive.platform.cli import main


def test_the_one_process_sides_time_stage_two_and_report_ratios(driving_dataset: Path) -> None:
    rows = data_parallel_bench(driving_dataset, batch_size=32, steps=1, warmup=1,
                               sides=((1, 1), (1, 2)))
    assert [(row["workers"], row["threads"]) for row in rows] == [(1, 1), (1, 2)]
    assert all(row["updates_per_s"] > 0 and row["all_reduce_share"] == 0 for row in rows)
    report = data_parallel_report(rows, 32, 1)
    assert report["sides"][0]["ratio"] == 1.0
    ratio = rows[1]["updates_per_s"] / rows[0]["updates_per_s"]
    assert report["sides"][1]["ratio"] == pytest.approx(ratio)
    assert "batch 32" in report["lines"][0]
    assert report["lines"][2].startswith("  1 worker(s) x 2 thread(s):")
    assert "no all-reduce" in report["lines"][2]


@pytest.mark.parametrize(("extra", "message"), [
    (["--batch-size", "3"], "--batch-size 3 does not divide into 2 workers"),
    (["--steps", "0"], "need steps >= 1"),
])
def test_bad_settings_are_one_line_before_any_work(
    extra: list[str], message: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    # a --data that does not exist: the refusal comes before the dataset is opened
    assert main(["bench", "data-parallel", "--data", str(tmp_path / "none"), *extra]) == 2
    assert message in capsys.readouterr().err
