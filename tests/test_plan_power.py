"""What a plan says about power and about the converged study (issue 28, item 5).

Every pipeline plan states the minimum detectable paired success difference of its evaluation
(per cell, over all pairs, over several training seeds) from the stated variances; the paper
preset's plan also sizes the converged study from row A's committed convergence curve (stage 1
at the curve's best epochs on the preset's dataset) and prices it on every target at its best
data-parallel width. The figures here are worked by hand from the same inputs.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from didrive.platform import plan, power
from didrive.platform.cli import main
from didrive.platform.convergence import load_curve
from didrive.platform.pipeline import preset, with_behaviour_updates

REPO = Path(__file__).resolve().parents[1]
CURVE = REPO / "docs" / "results" / "study-v2" / "convergence"
Z = 1.959964 + 0.841621  # two-sided alpha 0.05, 80 % power


def test_the_paper_plan_states_what_its_evaluation_can_detect() -> None:
    built = plan.pipeline_plan(preset("paper"))
    text = "\n".join(power.power_lines(built, None, 0))
    per_cell = 100 * Z * 0.665 / math.sqrt(100)  # 100 episodes per cell, SD 0.665 per pair
    over_all = 100 * Z * 0.665 / math.sqrt(600)  # 2 maps x 3 densities
    assert f"MDD {per_cell:.1f} points per cell, {over_all:.1f} over all 600 pairs" in text
    five = 100 * Z * math.sqrt(0.03**2 / 5 + 0.665**2 / (5 * 600))
    assert f"{five:.1f} /" in text.split("seeds: ")[1]
    # the suite at the same decisions: 600,000 per method over one instance of every cell
    instances = 6 * 100 * 1000 // plan.suite_decisions("safety-v2", 1)
    assert f"the safety-v2 suite at the same decisions (at most), {instances:,} per cell" in text


def test_the_study_v2_plan_states_the_power_its_preregistration_states() -> None:
    built = plan.pipeline_plan(preset("study-v2"))
    lines = power.power_lines(built, "safety-v2", 28)
    registered = json.loads((REPO / "docs/results/study-v2/power.json").read_text())
    h2 = next(t for t in registered["tests"] if t["test"].startswith("H2"))
    assert power.seeded_mdd(power.SUITE_VARIANCE, 112, 5) == pytest.approx(
        h2["mdd_alpha_0.05"], abs=0.002)
    assert "28 per cell x 4 cells" in lines[1] and "random episodes" not in "".join(lines)


def test_the_committed_curve_reads_back_as_its_readme_states_it() -> None:
    curve = load_curve(CURVE)
    assert curve.best_step == 16_000 and curve.scored == (4_000, 16_000, 64_000)
    assert curve.heldout_window == (17_000, 20_000)  # the README's 0.0106 window
    assert curve.batch == 256 and curve.train_transitions == round(116_780 * 0.9)
    assert curve.epochs == pytest.approx(16_000 * 256 / 105_102)
    assert curve.updates_at_equal_epochs(105_102, 256) == 16_000


@pytest.mark.parametrize("missing", ["dataset.json", "curve.json", "train/metrics.jsonl"])
def test_a_curve_folder_missing_a_file_is_one_line_naming_it(tmp_path: Path,
                                                             missing: str) -> None:
    folder = tmp_path / "curve"
    shutil.copytree(CURVE, folder, ignore=shutil.ignore_patterns("suite", "branches"))
    (folder / missing).unlink()
    with pytest.raises(ValueError, match=missing.split("/")[-1]):
        load_curve(folder)


def test_behaviour_updates_move_stage_1_and_keep_stage_2() -> None:
    paper = preset("paper")
    changed = {m.label: m for m in with_behaviour_updates(paper, 41_863).methods}
    assert changed["didrive"].steps == 41_863 + 950_000
    assert changed["didrive"].overrides["pretrain_steps"] == 41_863
    assert changed["didrive-A"].steps == 41_863  # no 3DICE: every update a behaviour update
    assert changed["iql"] == next(m for m in paper.methods if m.label == "iql")


def test_the_converged_study_is_priced_at_each_targets_best_data_parallel_width() -> None:
    paper = preset("paper")
    figures = plan.built_in_figures()
    targets = [plan.Target("2 cores", 2, 2), plan.Target("16 nodes", 256, 256)]
    lines, payload = plan.converged_lines(paper, plan.pipeline_plan(paper, figures),
                                          load_curve(CURVE), targets)
    transitions = round(plan.pipeline_plan(paper).collect.steps_expected * 0.9)
    updates = round(16_000 * 256 / 105_102 * transitions / 1024)
    assert payload["behaviour_updates"] == updates
    walls = {w["target"]: w for w in payload["walls"]}
    converged = with_behaviour_updates(paper, updates)
    plain = plan.wall_time(plan.pipeline_plan(converged, figures), targets[1]).total
    assert walls["16 nodes"]["seconds"] <= plain
    assert walls["16 nodes"]["data_parallel"] > 1  # one-CPU runs leave 16 nodes idle
    assert walls["16 nodes"]["seconds"] < 24 * 3600  # the paper's scale in a day
    assert "An extrapolation at equal epochs" in "\n".join(lines)


def test_the_plan_command_prints_both_and_leaves_the_curve_out_where_there_is_none(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert main(["pipeline", "--preset", "paper", "--plan", "--nodes", "16",
                 "--curve", str(CURVE)]) == 0
    out = capsys.readouterr().out
    assert "power (a paired success difference" in out and "the converged study" in out
    assert main(["pipeline", "--preset", "paper", "--plan", "--nodes", "16",
                 "--curve", str(tmp_path / "none")]) == 0
    out = capsys.readouterr().out
    assert "power (" in out and "the converged study" not in out
