"""Branched evaluation on the Ray evaluator actors and the CLI (`didrive evaluate --branches`):
rows equal the in-process runner's; an interrupted run resumes to the unbroken run's rows; a
resume with other branch settings is refused in one line; two methods evaluated in two calls
branch from identical states and pair on every (episode, start_step), in `didrive report`
too; bad branch flags are refused without a traceback."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pytest
import ray

from didrive.platform.cli import main
from didrive.platform.evaluate.branches import (
    BranchConfig,
    BranchRows,
    evaluate_branches_in_process,
)
from didrive.platform.evaluate.driver import (
    EPISODES_NAME,
    PARTIAL_DIR,
    PLAN_NAME,
    SUMMARY_NAME,
    EvalConfig,
    EvalDirError,
    PolicySource,
    evaluate,
)
from didrive.platform.raycluster import init_ray
from didrive.platform.world.policies import make_policy

PLAN = EvalConfig(maps=("town03",), densities=(20,), episodes=2, seed=29, max_steps=60,
                  lockstep=1)
"""Two short episodes, one per work group."""
BRANCHES = BranchConfig(reference="uniform", before_failure=(1.0, 2.0), random_points=2,
                        horizon=15)
"""The uniform random reference leaves the road within 60 steps, so there are points before a
failure as well as random ones."""
TIMING = ("latency_ms_mean", "latency_ms_median", "latency_ms_p95", "episode_seconds",
          "sim_seconds", "policy_seconds", "pid")
POINT_STATE = ("map", "vehicles", "episode_id", "seed", "start_step", "point",
               "reference_steps", "start_progress", "start_observation_sha256")
"""What identifies a branch point and the reference's state there."""


def cli_plan(out: Path, policy: str = "stopped", *extra: str, horizon: int = 15,
             branches: bool = True, tracked: bool = False) -> list[str]:
    """PLAN (and BRANCHES, unless `branches` is False) on the command line, untracked unless
    `tracked`."""
    branch = ["--branches", "--branch-reference", "uniform", "--branch-before", "1,2",
              "--branch-random", "2", "--branch-horizon", str(horizon)] if branches else []
    tracking = [] if tracked else ["--no-tracking"]
    return ["evaluate", "--policy", policy, "--map", "town03", "--vehicles", "20",
            "--episodes", "2", "--seed", "29", "--max-steps", "60", "--lockstep", "1",
            "--workers", "1", *branch, "--out", str(out), *tracking, "--no-progress",
            *extra]


@pytest.fixture(scope="module", autouse=True)
def local_ray() -> Iterator[None]:
    """One local Ray for the module, which every evaluation here joins instead of starting
    its own (an actor start is seconds on this machine; a Ray start more)."""
    started = init_ray(None, 2)
    yield
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def stopped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The plan's branches for the stopped policy, by the CLI, unbroken."""
    out = tmp_path_factory.mktemp("stopped") / "ev"
    assert main(cli_plan(out)) == 0
    return out


def comparable(rows: pl.DataFrame) -> pl.DataFrame:
    return rows.drop([c for c in TIMING if c in rows.columns])


def test_the_cli_writes_the_in_process_branch_rows_and_records_the_plan(stopped: Path) -> None:
    """`didrive evaluate --branches` on one actor: the in-process runner's rows, in plan order,
    with every point kind; summary.json records the kind and the branch settings."""
    rows = pl.read_parquet(stopped / EPISODES_NAME)
    expected = evaluate_branches_in_process(make_policy("stopped"), "stopped", PLAN, BRANCHES)
    assert comparable(rows).drop("algorithm", "ablation_row", "train_seed").equals(
        comparable(expected))
    assert {p.split("_")[0] for p in rows["point"]} == {"before", "random"}
    assert rows.select("episode_id", "start_step").rows() == sorted(
        rows.select("episode_id", "start_step").rows())
    summary = json.loads((stopped / SUMMARY_NAME).read_text())
    assert summary["rows"] == "branches" and summary["episodes"] == rows.height
    assert summary["plan"]["branches.reference"] == "uniform"
    assert summary["plan"]["branches.before_failure"] == [1.0, 2.0]
    assert summary["plan"]["branches.horizon"] == 15
    assert not (stopped / PARTIAL_DIR).exists()


def test_an_interrupted_branch_evaluation_resumes_to_the_unbroken_rows(
        stopped: Path, tmp_path: Path) -> None:
    """Interrupted (Ctrl-C) once the first group is on disk: partial/ holds that group and
    the plan; --resume runs only the other group and writes the unbroken run's rows."""
    source, kind, out = PolicySource.from_world_policy("stopped"), BranchRows(BRANCHES), tmp_path

    def interrupt(done: int, total: int) -> None:
        if done == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate(source, PLAN, workers=1, out=out, kind=kind, progress=interrupt)
    assert len(list((out / PARTIAL_DIR).glob("*.parquet"))) == 1
    assert json.loads((out / PARTIAL_DIR / PLAN_NAME).read_text())["branches.random_points"] == 2
    first = pl.read_parquet(next((out / PARTIAL_DIR).glob("*.parquet")))
    result = evaluate(source, PLAN, workers=1, out=out, kind=kind, existing="resume")
    assert result.kept == first.height > 0
    assert comparable(pl.read_parquet(out / EPISODES_NAME)).equals(
        comparable(pl.read_parquet(stopped / EPISODES_NAME)))
    assert result.rows.filter(pl.col("episode_id") == 0)["pid"].to_list() == first["pid"].to_list()


def test_an_actor_killed_mid_branch_is_replaced_and_its_rows_are_the_same(
        stopped: Path, tmp_path: Path) -> None:
    """The actor dies (os._exit) 5 decisions into a branch of episode 1: Ray restarts it with
    the same row kind and retries the group; the rows equal the unbroken run's."""
    from didrive.platform.evaluate.driver import EvalFault
    from didrive.platform.faults import inject

    marker = tmp_path / "died"
    fault = EvalFault(episode_id=1, after_steps=5, marker=str(marker))
    with inject(fault):
        result = evaluate(PolicySource.from_world_policy("stopped"), PLAN, workers=1,
                          out=tmp_path / "ev", kind=BranchRows(BRANCHES))
    assert len(marker.read_text().splitlines()) == 1
    assert comparable(result.rows).equals(comparable(pl.read_parquet(stopped / EPISODES_NAME)))


def test_a_resume_with_other_branch_settings_or_rows_is_refused(stopped: Path, capsys) -> None:
    """The stored plan names the branch setting that differs; an episode evaluation into a
    branch evaluation's folder is refused too; nothing is run or written."""
    before = (stopped / EPISODES_NAME).read_bytes()
    assert main(cli_plan(stopped, "stopped", "--resume", horizon=20)) == 2
    err = capsys.readouterr().err
    assert "branches.horizon = 15, this one has 20" in err and "Traceback" not in err
    assert main(cli_plan(stopped, "stopped", "--resume", branches=False)) == 2
    assert "holds an evaluation with branches." in capsys.readouterr().err
    with pytest.raises(EvalDirError, match=r"branches\.reference = 'uniform', this one has "
                       "'expert'"):
        evaluate(PolicySource.from_world_policy("stopped"), PLAN, out=stopped,
                 kind=BranchRows(BranchConfig(reference="expert", before_failure=(1.0, 2.0),
                                              random_points=2, horizon=15)))
    assert (stopped / EPISODES_NAME).read_bytes() == before


def test_two_methods_in_two_calls_branch_from_identical_states_and_pair(
        stopped: Path, tmp_path: Path, mlflow_store: str) -> None:
    """The expert, evaluated in another call, has the stopped policy's points exactly, with the
    reference's progress and observation digest there; the rows pair one to one. Its MLflow
    run records the branch settings and the rows' kind beside the evaluation's artifacts."""
    from mlflow import MlflowClient

    from didrive.platform.evaluate.metrics import paired_difference

    assert main(cli_plan(tmp_path / "expert", "expert", "--experiment", "branches-ray",
                         tracked=True)) == 0
    client = MlflowClient(tracking_uri=mlflow_store)
    (run,) = client.search_runs([client.get_experiment_by_name("branches-ray").experiment_id])
    assert run.info.status == "FINISHED" and run.data.tags["rows"] == "branches"
    assert run.data.params["eval.branches.horizon"] == "15"
    assert run.data.params["eval.branches.reference"] == "uniform"
    assert {a.path for a in client.list_artifacts(run.info.run_id, "evaluation")} >= {
        f"evaluation/{EPISODES_NAME}", f"evaluation/{SUMMARY_NAME}"}
    expert = pl.read_parquet(tmp_path / "expert" / EPISODES_NAME)
    still = pl.read_parquet(stopped / EPISODES_NAME)
    assert expert.select(POINT_STATE).equals(still.select(POINT_STATE))
    assert expert["start_observation_sha256"].n_unique() == expert.height  # distinct states
    assert not expert["distance"].equals(still["distance"])  # the methods drove differently
    (paired,) = paired_difference(expert, still, ("success", "distance"))
    assert paired["pairs"] == expert.height


def test_report_pairs_two_branch_evaluations(stopped: Path, tmp_path: Path) -> None:
    """A (small, untrained) DiDrive checkpoint and the stopped policy, branched in two calls:
    `didrive report` pairs them point by point, with the comparison's power statement."""
    from didrive.algorithms.checkpoint import save_checkpoint
    from didrive.algorithms.registry import Spec, make_algorithm, make_config
    from didrive.data.layout import OBS_DIM

    small = {"critics": 2, "candidates": 4, "rhdif.hidden": 32, "rhdif.width": 16,
             "guidance.net.hidden": [16], "critic.hidden": [16], "value.hidden": [16]}
    algorithm = make_algorithm("didrive", Spec(OBS_DIM, 2), make_config("didrive", {}, small))
    checkpoint = save_checkpoint(tmp_path / "didrive.pt", algorithm, step=1)
    didrive = tmp_path / "didrive"
    arguments = cli_plan(didrive)
    arguments[1:3] = ["--checkpoint", str(checkpoint)]
    assert main([*arguments, "--device", "cpu", "diffusion.sampler=ddim",
                 "diffusion.sample_steps=3"]) == 0
    assert main(["report", str(stopped), str(didrive), "--out", str(tmp_path / "report"),
                 "--panel-vehicles", "20"]) == 0
    rows = pl.read_parquet(stopped / EPISODES_NAME)
    aggregates = json.loads((tmp_path / "report" / "aggregates.json").read_text())
    (entry,) = aggregates["paired_vs_didrive"]
    assert entry["method"] == "stopped" and entry["pairs"] == rows.height
    assert entry["success"]["mdd"] is not None and entry["success"]["trusted"] is False
    tables = (tmp_path / "report" / "tables.md").read_text()
    line = next(x for x in tables.splitlines() if x.startswith("| stopped"))
    assert f"| {rows.height} × 1 |" in line
    assert "† stopped" in tables  # too few pairs: said in words


@pytest.mark.parametrize(("flags", "message"), [
    (["--branch-before", "1,x"], "--branch-before: comma-separated seconds"),
    (["--branch-before", "-1"], "--branch-before: seconds must be > 0"),
    (["--branch-horizon", "0"], "--branch-horizon: must be >= 1"),
    (["--branch-reference", "nobody"], "--branch-reference: unknown policy 'nobody'"),
    (["--branch-before", "none", "--branch-random", "0"], "no branch points"),
])
def test_bad_branch_flags_are_refused_in_one_line(flags: list[str], message: str,
                                                  tmp_path: Path, capsys) -> None:
    assert main([*cli_plan(tmp_path / "ev"), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ev").exists()


def test_branch_flags_without_branches_and_bad_numbers_are_refused(tmp_path: Path,
                                                                   capsys) -> None:
    plain = ["evaluate", "--policy", "expert", "--out", str(tmp_path / "ev"), "--no-tracking"]
    assert main([*plain, "--branch-horizon", "20"]) == 2
    assert "--branch-horizon: only with --branches" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([*plain, "--branches", "--branch-random", "x"])
    assert exit_info.value.code == 2
    assert "--branch-random: invalid int value: 'x'" in capsys.readouterr().err


def test_report_refuses_branch_and_episode_results_together(stopped: Path, tmp_path: Path,
                                                            capsys) -> None:
    """Branch rows and whole-episode rows do not pair (and mean different things): one line."""
    from didrive.platform.evaluate.driver import finish
    from didrive.platform.evaluate.episode import evaluate_in_process

    source = PolicySource.from_world_policy("expert")
    rows = evaluate_in_process(source.build(), source.label, PLAN).to_dicts()
    finish(source, PLAN, rows, 1.0, [], tmp_path / "episodes")
    assert main(["report", str(stopped), str(tmp_path / "episodes"), "--out",
                 str(tmp_path / "report")]) == 2
    err = capsys.readouterr().err
    assert "some results are branched" in err and "Traceback" not in err
