"""Ray Tune sweeps from YAML: grids, search, MLflow parent/children, kill-and-resume, reruns."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow import MlflowClient

from didrive.platform.cli import main
from didrive.platform.sweep import SweepError, load_sweep

REPO = Path(__file__).resolve().parents[1]
SWEEPS = REPO / "sweeps"


def _children(uri: str, experiment: str, parent: str | None = None) -> list:  # type: ignore[type-arg]
    client = MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return []
    runs = client.search_runs([found.experiment_id])
    return [r for r in runs if r.data.tags.get("kind") == "train"
            and (parent is None or r.data.tags.get("mlflow.parentRunId") == parent)]


@pytest.mark.parametrize("name", ["ablation", "baselines", "3dice"])
def test_every_sweep_file_validates_in_both_sizes(name: str) -> None:
    full, smoke = load_sweep(SWEEPS / f"{name}.yaml"), load_sweep(SWEEPS / f"{name}.yaml", "smoke")
    assert len(smoke.trials()) <= len(full.trials())
    if name == "ablation":
        assert len(full.trials()) == 5 * 3 * 3  # rows A-E x densities x seeds
    if name == "baselines":
        assert {p["algo"] for p in full.trials()} == {
            "iql", "cql", "optidice", "td3_bc", "qgpo", "diffusion_ql", "didrive"}
    if name == "3dice":
        assert set(full.search) == {"eta", "c_clip", "lambda_v", "lambda_var", "lambda_mean",
                                    "alpha", "guidance_scale", "selection"}


def test_a_sweep_folder_is_claimed_by_the_run_folder_policy(tmp_path: Path) -> None:
    """Before Ray starts: a folder holding a sweep is refused without --resume, and resumed
    only with the plan it was started with (the differing fields named)."""
    import json

    from didrive.platform.runfolder import RunFolderError
    from didrive.platform.sweep import SWEEP_STATE, run_sweep, sweep_plan
    from didrive.platform.tracking import TrackingConfig

    smoke = load_sweep(SWEEPS / "ablation.yaml", "smoke")
    root = tmp_path / smoke.name
    root.mkdir()
    (root / SWEEP_STATE).write_text(json.dumps({"sweep": smoke.name, "plan": sweep_plan(smoke)}))
    tracking = TrackingConfig(enabled=False)
    with pytest.raises(RunFolderError, match=r"already holds sweep 'ablation' \(sweep.json\); "
                       "pass --resume"):
        run_sweep(smoke, tmp_path, tracking)
    full = load_sweep(SWEEPS / "ablation.yaml", "full")
    with pytest.raises(RunFolderError, match=r"--resume: .* holds sweep 'ablation' of another "
                       r"sweep file or --size with data\.collect\.densities = \[20\], this "
                       r"one has \[20, 40, 60\];.* or use another --out$"):
        run_sweep(full, tmp_path, tracking, resume=True)


def test_bad_sweep_files_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\ndata: {path: /nope}\ntrain: {steps: 10, eval_every: 5}\n"
                   "grid: {row: [Z]}\n")
    with pytest.raises(SweepError, match="unknown ablation row 'Z'"):
        load_sweep(bad)
    bad.write_text("name: x\ndata: {path: /nope}\ntrain: {steps: 10}\n")
    with pytest.raises(SweepError, match="eval_every must be set"):
        load_sweep(bad)
    bad.write_text("name: x\ndata: {path: /nope}\ntrain: {steps: 10, eval_every: 5}\n"
                   "overrides: {didrive: {etaa: 0.9}}\n")
    with pytest.raises(SweepError, match="etaa"):
        load_sweep(bad)
    bad.write_text("name: x\nmetric: suite/pass_rate\ndata: {path: /nope}\n"
                   "train: {steps: 10, eval_every: 5}\n")
    with pytest.raises(SweepError, match=r"metric 'suite/pass_rate' needs train\.eval_suite"):
        load_sweep(bad)
    with pytest.raises(SweepError, match="no size 'huge'"):
        load_sweep(SWEEPS / "ablation.yaml", "huge")
    bad.write_text("name: x\ndata: {path: /nope}\n"
                   "train: {steps: 10, eval_every: 5, precision: float16}\n")
    with pytest.raises(SweepError, match=r"train\.precision: must be one of float32, bfloat16"):
        load_sweep(bad)
    bad.write_text("name: x\ndata: {path: /nope}\n"
                   "train: {steps: 10, eval_every: 5, precision: bfloat16}\n")
    assert load_sweep(bad).train["precision"] == "bfloat16"


def test_smoke_ablation_sweep_logs_children_and_reruns(tmp_path: Path, capsys) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    common = ["--tracking-uri", uri, "--experiment", "sw"]
    code = main(["sweep", str(SWEEPS / "ablation.yaml"), "--size", "smoke", "--out",
                 str(tmp_path / "out"), *common])
    assert code == 0, capsys.readouterr().err
    assert "2/2 trials finished" in capsys.readouterr().out
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("sw")
    (parent,) = [r for r in client.search_runs([experiment.experiment_id])
                 if r.data.tags["kind"] == "sweep"]
    assert parent.info.status == "FINISHED" and "best/suite/pass_rate" in parent.data.metrics
    trials = _children(uri, "sw", parent.info.run_id)
    assert sorted(r.data.tags["ablation_row"] for r in trials) == ["A", "E"]
    names = {r.data.tags["ablation_row"]: r.info.run_name for r in trials}
    assert "row=A" in names["A"] and "row=E" in names["E"]  # told apart in the compare view
    assert all(r.info.status == "FINISHED" and r.data.tags["ray_node_id"] for r in trials)
    assert all("eval/return" in r.data.metrics for r in trials)  # random episodes, logged
    assert all(0 <= r.data.metrics["suite/pass_rate"] <= 1  # the metric it ranked on, its SE
               and "suite/pass_rate_se" in r.data.metrics for r in trials)
    row_a = next(r for r in trials if r.data.tags["ablation_row"] == "A")
    assert row_a.data.params["algorithm.dice_enabled"] == "False"

    # Rerun one logged run from its config, and one slice of the sweep.
    assert main(["rerun", row_a.info.run_id, "--out", str(tmp_path / "re"), *common]) == 0
    rerun = [r for r in _children(uri, "sw") if r.data.tags.get("rerun_of") == row_a.info.run_id]
    assert len(rerun) == 1 and rerun[0].info.status == "FINISHED"
    # The same settings; only where it writes and how it treats that directory differ (a trial
    # continues its own earlier attempt, a rerun refuses a directory that holds a run).
    differ = ("train.out", "train.existing")
    assert rerun[0].data.params == row_a.data.params | {k: rerun[0].data.params[k]
                                                        for k in differ}
    assert main(["rerun", "--sweep", str(SWEEPS / "ablation.yaml"), "--size", "smoke", "--only",
                 "row=E", "--out", str(tmp_path / "slice"), *common]) == 0
    sliced = [r for r in _children(uri, "sw") if r.data.tags.get("sweep") == "ablation-rerun-rowE"]
    assert [r.data.tags["ablation_row"] for r in sliced] == ["E"]


def test_a_killed_driver_is_resumed_without_redoing_finished_trials(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = [sys.executable, "-m", "didrive.platform.cli", "sweep",
            str(SWEEPS / "baselines.yaml"), "--size", "smoke", "--out", str(tmp_path / "out"),
            "--max-concurrent", "1", "--tracking-uri", uri, "--experiment", "kill"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    driver = subprocess.Popen(args, env=env, start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:
            if any(r.info.status == "FINISHED" for r in _children(uri, "kill")):
                break
            assert driver.poll() is None, "the sweep ended before it could be interrupted"
            time.sleep(0.5)
        else:
            pytest.fail("no trial finished within 240 s")
        time.sleep(3)  # let Tune save its experiment state (TUNE_GLOBAL_CHECKPOINT_S=2)
    finally:
        os.killpg(driver.pid, signal.SIGKILL)  # the driver and the local Ray it started
        driver.wait(timeout=30)
    first = [r.data.tags["trial"] for r in _children(uri, "kill") if r.info.status == "FINISHED"]
    assert len(first) == 1
    resumed = subprocess.run([*args, "--resume"], env=env, capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    runs = _children(uri, "kill")
    finished = [r.data.tags["trial"] for r in runs if r.info.status == "FINISHED"]
    assert sorted(set(finished)) == sorted(finished) and len(finished) == 2
    assert finished.count(first[0]) == 1  # the finished trial was not redone
    assert all(r.info.status in ("FINISHED", "FAILED") for r in runs)
