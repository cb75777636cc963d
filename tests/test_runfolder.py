"""The one run-folder policy (platform/runfolder.py) that train, evaluate, collect and the writing
benches share: what each mode does with an occupied folder, and how a plan mismatch is named.
The commands' own tests (test_resume, test_reliability_eval, test_collect) show each of them
applying it to its files."""

from __future__ import annotations

from pathlib import Path

import pytest

from didrive.platform.collect.driver import PlanMismatchError
from didrive.platform.evaluate.driver import EvalDirError
from didrive.platform.runfolder import (
    EXISTING_MODES,
    RunFolderError,
    check_existing,
    check_same_plan,
    claim,
)
from didrive.platform.train import RunDirError


def test_every_command_raises_the_one_error() -> None:
    assert RunDirError is EvalDirError is PlanMismatchError is RunFolderError
    assert issubclass(RunFolderError, ValueError)  # the CLI's one-line refusal


@pytest.mark.parametrize("existing", EXISTING_MODES)
def test_an_empty_or_missing_folder_is_fresh_in_every_mode(tmp_path: Path, existing: str
                                                           ) -> None:
    assert claim(tmp_path / "missing", existing, None, "train", "a run") == "fresh"
    assert claim(tmp_path, existing, None, "train", "a run") == "fresh"


def test_an_occupied_folder_is_refused_overwritten_or_resumed(tmp_path: Path) -> None:
    with pytest.raises(RunFolderError, match=rf"^evaluate: {tmp_path} already holds an "
                       r"evaluation \(summary.json\); pass --resume to finish it or "
                       r"--overwrite to start over$"):
        claim(tmp_path, "refuse", "summary.json", "evaluate", "an evaluation")
    assert claim(tmp_path, "overwrite", "summary.json", "evaluate", "an evaluation") == (
        "overwrite")
    assert claim(tmp_path, "resume", "summary.json", "evaluate", "an evaluation") == "resume"


@pytest.mark.parametrize("existing", EXISTING_MODES)
def test_a_file_in_the_way_is_refused_in_every_mode(tmp_path: Path, existing: str) -> None:
    path = tmp_path / "out"
    path.write_text("not a folder")
    with pytest.raises(RunFolderError, match="is a file, not a directory"):
        claim(path, existing, None, "collect", "a dataset")


def test_an_unknown_mode_is_refused_naming_the_modes(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="existing: one of refuse, resume, overwrite, got 'keep'"):
        check_existing("keep")
    with pytest.raises(ValueError, match="got 'keep'"):
        claim(tmp_path, "keep", None, "train", "a run")


def test_a_plan_mismatch_names_every_differing_field(tmp_path: Path) -> None:
    recorded = {"seed": 5, "lockstep": 2, "maps": ["town03"], "kept": 1}
    check_same_plan(tmp_path, "an evaluation", recorded, dict(recorded))
    check_same_plan(tmp_path, "an evaluation", recorded, {**recorded, "new_field": None})
    with pytest.raises(RunFolderError, match=r"holds an evaluation with lockstep = 2, this one "
                       r"has 4; seed = 5, this one has 6; resume with the same settings, or "
                       r"start over with --overwrite$"):
        check_same_plan(tmp_path, "an evaluation", recorded, {**recorded, "seed": 6,
                                                               "lockstep": 4})
    with pytest.raises(RunFolderError, match=r"risk_ttc = 'conflict', this one has '\(unset\)'"):
        check_same_plan(tmp_path, "an evaluation", {**recorded, "risk_ttc": "conflict"}, recorded)


def test_a_long_mismatch_names_three_fields_and_counts_the_rest(tmp_path: Path) -> None:
    recorded = {f"field_{i}": i for i in range(6)}
    with pytest.raises(RunFolderError, match=r"field_2 = 2, this one has 12; and 3 more; "):
        check_same_plan(tmp_path, "a run", recorded, {k: v + 10 for k, v in recorded.items()})
