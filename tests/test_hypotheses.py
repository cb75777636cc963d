"""The pre-registered tests (platform/hypotheses.py) on rows with known answers: the estimate,
a p-value that is small where the difference is large and 1 where there is none, a difference
in differences across maps, Holm's step-down sequence, and the stopping rule (no test before
the planned seeds are in)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from didrive.platform.evaluate.metrics import bootstrap_p
from didrive.platform.hypotheses import (
    STUDY_V2,
    Hypothesis,
    evaluate_hypothesis,
    holm,
    run_tests,
)

CELLS = (("merge_at_line", "town03"), ("roundabout_at_line", "town03"),
         ("merge_at_line", "town05"), ("crossing_at_line", "town05"))


def suite_rows(method: str, success: dict[tuple[str, str], np.ndarray], seeds: int = 5
               ) -> pl.DataFrame:
    """Rows of `method` on 28 instances per cell and seed; success[cell] is (seeds, 28)."""
    records = [{"method": method, "family": family, "map": map_name, "instance": 1000 + i,
                "train_seed": s, "success": bool(success[(family, map_name)][s, i])}
               for family, map_name in CELLS for s in range(seeds) for i in range(28)]
    return pl.DataFrame(records)


def constant(value: bool) -> dict[tuple[str, str], np.ndarray]:
    return {cell: np.full((5, 28), value) for cell in CELLS}


def coin(seed: int) -> dict[tuple[str, str], np.ndarray]:
    rng = np.random.default_rng(seed)
    return {cell: rng.random((5, 28)) < 0.5 for cell in CELLS}


def test_a_large_difference_is_found_and_none_is_not() -> None:
    reference = coin(1)
    rows = pl.concat([suite_rows("good", constant(True)), suite_rows("same", reference),
                      suite_rows("reference", reference)])
    found = evaluate_hypothesis(rows, Hypothesis("Ha", "good beats", "good", "reference"))
    share = float(np.mean([reference[c].mean() for c in CELLS]))
    assert found["estimate"] == pytest.approx(1 - share)
    assert found["p"] == pytest.approx(1 / 2000) and found["ci_low"] > 0.3
    assert found["pairs"] == 5 * 4 * 28 and found["seeds"] == 5
    none = evaluate_hypothesis(rows, Hypothesis("H0", "same", "same", "reference"))
    assert none["estimate"] == 0 and none["p"] == 1.0


def test_the_map_drop_is_a_difference_in_differences_paired_by_instance() -> None:
    """method − reference is +1 on town03's merge and 0 on town05's: a drop difference of +1,
    whatever the other cells do (they are left out)."""
    method = coin(2)
    method[("merge_at_line", "town03")] = np.ones((5, 28), bool)
    reference = coin(3)
    reference[("merge_at_line", "town03")] = np.zeros((5, 28), bool)
    reference[("merge_at_line", "town05")] = method[("merge_at_line", "town05")]
    rows = pl.concat([suite_rows("m", method), suite_rows("r", reference)])
    h3 = Hypothesis("H3", "drop", "m", "r", family="merge_at_line", maps=("town03", "town05"))
    result = evaluate_hypothesis(rows, h3)
    assert result["estimate"] == 1.0 and result["pairs"] == 5 * 28


def test_holm_steps_down_and_stops_at_the_first_failure() -> None:
    decisions = holm([0.01, 0.04, 0.03, 0.005])
    assert [d["rank"] for d in decisions] == [2, 4, 3, 1]
    assert [d["rejected"] for d in decisions] == [True, False, False, True]
    assert [d["threshold"] for d in decisions] == pytest.approx([0.05 / 3, 0.05, 0.05 / 2,
                                                                0.05 / 4])
    assert [d["p_holm"] for d in decisions] == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # a later small p is not rejected once an earlier rank failed
    assert [d["rejected"] for d in holm([0.001, 0.2, 0.002])] == [True, False, True]


def test_bootstrap_p_is_twice_the_far_tail() -> None:
    assert bootstrap_p(np.array([1.0, 2.0, 3.0, 4.0])) == 0.25  # at least 1 / resamples
    assert bootstrap_p(np.array([-1.0, 1.0, 2.0, 3.0])) == 0.5
    assert bootstrap_p(np.array([-1.0, 1.0])) == 1.0


def test_a_missing_method_is_named() -> None:
    rows = suite_rows("didrive", constant(True))
    with pytest.raises(ValueError, match="H1: no rows of 'didrive-A'"):
        run_tests(rows, STUDY_V2[:1])


def test_study_tests_wait_for_every_planned_seed(tmp_path: Path) -> None:
    """study-v2's tests with 4 of its 5 seeds exported: none, and a line saying why; with 5:
    tests.md and tests.json with all four hypotheses and Holm's decisions. v1: none."""
    from didrive.platform.study import PROVENANCE_NAME, preregistered_tests

    for seed in range(5):
        folder = tmp_path / f"seed{seed}"
        for label, success in (("didrive", constant(True)), ("didrive-A", coin(seed)),
                               ("diffusion_ql", coin(10 + seed)),
                               ("diffusion_ql-cpu", coin(20 + seed))):
            (folder / "eval" / label).mkdir(parents=True)
            suite_rows(label, success).filter(pl.col("train_seed") == seed).write_parquet(
                folder / "eval" / label / "episodes.parquet")
        (folder / PROVENANCE_NAME).write_text("{}")
    said: list[str] = []
    held = tmp_path / "seed4" / PROVENANCE_NAME
    held.rename(tmp_path / "held")
    assert preregistered_tests(tmp_path, "study-v2", said.append) == []
    assert "wait for all 5 seeds (4 exported)" in said[0]
    assert not (tmp_path / "report").exists()
    (tmp_path / "held").rename(held)
    written = preregistered_tests(tmp_path, "study-v2", said.append)
    assert [p.name for p in written] == ["tests.md", "tests.json"]
    tests = json.loads(written[1].read_text())["tests"]
    assert [t["name"] for t in tests] == ["H1", "H2u", "H2c", "H3"]
    assert all(t["rejected"] for t in tests[:3]) and tests[0]["seeds"] == 5
    assert "| H1 |" in written[0].read_text()
    assert preregistered_tests(tmp_path, "study", said.append) == []
