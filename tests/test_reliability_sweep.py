"""Run states tell the truth: the default store, crashed trials, SIGTERM, a changed plan.

Tiny TD3-BC sweeps on the shared driving dataset, on a real local Ray and a real SQLite MLflow
store; the fault tests run the sweep as a subprocess and kill a real process.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from mlflow import MlflowClient

from didrive.platform.cli import main

SWEEP = """\
name: tiny
algo: td3_bc
data: {{path: ds}}
train: {{steps: {steps}, log_every: 10, eval_every: {eval_every}, eval_episodes: 1,
        eval_max_steps: 10}}
overrides: {{td3_bc: {{batch_size: 32}}}}
max_failures: 1
grid: {{seed: {seeds}}}
"""


def write_sweep(directory: Path, dataset: Path, steps: int = 20, eval_every: int = 20,
                seeds: str = "[0, 1]") -> Path:
    """sweep.yaml in `directory`, with the dataset copied to `directory/ds` (a relative path)."""
    shutil.copytree(dataset, directory / "ds", dirs_exist_ok=True)
    path = directory / "sweep.yaml"
    path.write_text(SWEEP.format(steps=steps, eval_every=eval_every, seeds=seeds))
    return path


def runs(uri: str, kind: str | None = None) -> list:  # type: ignore[type-arg]
    client = MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name("didrive")
    if found is None:
        return []
    every = client.search_runs([found.experiment_id], order_by=["attribute.start_time ASC"])
    return [r for r in every if kind is None or r.data.tags.get("kind") == kind]


def wait_for(condition: Callable[[], bool], process: subprocess.Popen, seconds: float) -> None:
    deadline = time.time() + seconds
    while not condition():
        assert process.poll() is None, "the sweep ended before the fault could be injected"
        assert time.time() < deadline, f"not reached within {seconds} s"
        time.sleep(0.3)


def start_sweep(directory: Path, uri: str) -> subprocess.Popen:
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "MLFLOW_TRACKING_URI": uri}
    return subprocess.Popen(
        [sys.executable, "-m", "didrive.platform.cli", "sweep", "sweep.yaml", "--out", "out",
         "--max-concurrent", "1"],
        cwd=directory, env=env, start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )


def kill_group(process: subprocess.Popen) -> None:
    """SIGKILL what is left of the driver's session (its local Ray) once the test is done."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)


def kill_the_trial_once(directory: Path, uri: str, ready: Callable[[], bool]) -> list:  # type: ignore[type-arg]
    """Run the sweep in `directory`, SIGKILL its (one) trial's process once `ready()`, let
    Tune retry it; returns the train runs, the killed one first."""
    driver = start_sweep(directory, uri)
    try:
        wait_for(ready, driver, 300)
        (victim,) = runs(uri, "train")
        os.kill(int(victim.data.tags["pid"]), signal.SIGKILL)
        _, err = driver.communicate(timeout=300)
        assert driver.returncode == 0, err[-3000:]
    finally:
        kill_group(driver)
    found = runs(uri, "train")
    assert found[0].info.run_id == victim.info.run_id
    return found


def test_default_store_is_the_one_in_the_working_directory(
    driving_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """No MLFLOW_TRACKING_URI, no --tracking-uri, a relative dataset path: the parent and every
    trial (each in its own Tune working directory) land in ./mlflow.db. Then a resume with a
    changed grid is refused naming the field."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    monkeypatch.chdir(tmp_path)
    write_sweep(tmp_path, driving_dataset)
    assert main(["sweep", "sweep.yaml", "--out", "out"]) == 0, capsys.readouterr().err
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    (parent,) = runs(uri, "sweep")
    children = runs(uri, "train")
    assert parent.info.status == "FINISHED"
    assert len(children) == 2
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in children)
    assert all(r.info.status == "FINISHED" and "eval/return" in r.data.metrics for r in children)
    assert not list((tmp_path / "out").rglob("mlflow.db"))

    capsys.readouterr()
    write_sweep(tmp_path, driving_dataset, seeds="[0, 1, 2]")
    assert main(["sweep", "sweep.yaml", "--out", "out", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "grid.seed = [0, 1]" in err and "[0, 1, 2]" in err, err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_a_killed_trial_process_is_failed_and_its_retry_finishes(
    driving_dataset: Path, tmp_path: Path
) -> None:
    """The trial's process dies by SIGKILL (as under the OOM killer): its run ends FAILED, not
    FINISHED with stopped_early, and Tune's retry is a new run that finishes."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    write_sweep(tmp_path, driving_dataset, steps=1500, eval_every=500, seeds="[0]")

    def training() -> bool:
        return any(r.info.status == "RUNNING" and r.data.metrics for r in runs(uri, "train"))

    first, retry = kill_the_trial_once(tmp_path, uri, training)
    assert first.info.status == "FAILED" and first.data.tags["failure"].startswith("retried")
    assert retry.info.status == "FINISHED"
    assert first.data.tags["trial_id"] == retry.data.tags["trial_id"]
    assert "stopped_early" not in first.data.tags and "stopped_early" not in retry.data.tags
    (parent,) = runs(uri, "sweep")
    assert parent.info.status == "FINISHED"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_signal_on_the_sweep_driver_ends_its_runs_killed(
    driving_dataset: Path, tmp_path: Path, signum: signal.Signals
) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    write_sweep(tmp_path, driving_dataset, steps=100_000, eval_every=50_000, seeds="[0]")
    driver = start_sweep(tmp_path, uri)
    try:
        wait_for(lambda: any(r.info.status == "RUNNING" for r in runs(uri, "train")), driver,
                 240)
        driver.send_signal(signum)
        driver.communicate(timeout=120)
        assert driver.returncode != 0
    finally:
        kill_group(driver)
    statuses = {r.data.tags["kind"]: r.info.status for r in runs(uri)}
    assert statuses == {"sweep": "KILLED", "train": "KILLED"}
