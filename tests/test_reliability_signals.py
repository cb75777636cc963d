"""SIGTERM on a tracked command ends its MLflow run KILLED, with and without Ray in the process.

Real subprocesses, real signals, a real SQLite store.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mlflow import MlflowClient

SLEEPER = """\
import sys, time
from didrive.platform.tracking import TrackingConfig, tracked_run
with tracked_run(TrackingConfig(sys.argv[1], "sig"), "train", "sleeper") as run:
    print(run.run_id, flush=True)
    time.sleep(120)
"""


def test_sigterm_on_a_tracked_command_ends_its_run_killed(tmp_path: Path) -> None:
    """No Ray in this process: the tracked run's own SIGTERM handler unwinds it."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    process = subprocess.Popen([sys.executable, "-c", SLEEPER, uri], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    assert process.stdout is not None
    run_id = process.stdout.readline().strip()
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode != 0 and "Terminated" in err
    assert MlflowClient(tracking_uri=uri).get_run(run_id).info.status == "KILLED"


def ray_started(pid: int) -> bool:
    """Whether `pid` has child processes (ray.init starts the GCS and the raylet as children)."""
    try:
        return bool(Path(f"/proc/{pid}/task/{pid}/children").read_text().split())
    except OSError:
        return False


def test_sigterm_on_evaluate_after_ray_init_ends_its_run_killed(tmp_path: Path) -> None:
    """`didrive evaluate` opens its run, then `ray.init` replaces the SIGTERM handler with its
    own `sys.exit(SIGTERM)`: the run still ends KILLED and the command exits non-zero."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    command = [sys.executable, "-m", "didrive.platform.cli", "evaluate", "--policy", "expert",
               "--map", "town03", "--vehicles", "60", "--episodes", "200", "--max-steps", "1000",
               "--workers", "1", "--no-progress", "--out", str(tmp_path / "ev"),
               "--tracking-uri", uri, "--experiment", "sig"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    process = subprocess.Popen(command, env=env, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 180
        while not ray_started(process.pid):
            assert process.poll() is None and time.time() < deadline, "Ray never started"
            time.sleep(0.2)
        time.sleep(8)  # ray.init has returned and the evaluator actor is running episodes
        assert process.poll() is None, "the evaluation ended before it could be interrupted"
        process.send_signal(signal.SIGTERM)
        process.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode != 0
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("sig")
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.info.status == "KILLED"
    assert not (tmp_path / "ev" / "summary.json").exists()


def test_sigterm_on_the_pipeline_leaves_no_run_running(tmp_path: Path) -> None:
    """SIGTERM while the pipeline's training tasks run: the parent and the stages' runs (in Ray
    tasks the driver then kills) end KILLED, none is left RUNNING, and the command fails."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    command = [sys.executable, "-m", "didrive.platform.cli", "pipeline", "--preset", "smoke",
               "--out", str(tmp_path / "pipe"), "--tracking-uri", uri, "--experiment", "sig"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    process = subprocess.Popen(command, env=env, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    client = MlflowClient(tracking_uri=uri)

    def training_runs() -> list:  # type: ignore[type-arg]
        experiment = client.get_experiment_by_name("sig")
        if experiment is None:
            return []
        return client.search_runs([experiment.experiment_id],
                                  filter_string="tags.kind = 'train'")

    try:
        deadline = time.time() + 240
        while not any(r.info.status == "RUNNING" for r in training_runs()):
            if process.poll() is not None:  # ended before training: say how
                assert process.stderr is not None
                raise AssertionError(f"the pipeline exited {process.returncode} before any "
                                     f"training run started: {process.stderr.read()[-3000:]}")
            assert time.time() < deadline, "no training run started"
            time.sleep(0.1)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=120)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode != 0, err[-2000:]
    runs = client.search_runs([client.get_experiment_by_name("sig").experiment_id])
    assert not [r.info.run_name for r in runs if r.info.status == "RUNNING"]
    (parent,) = [r for r in runs if r.data.tags["kind"] == "pipeline"]
    assert parent.info.status == "KILLED"
    assert any(r.info.status == "KILLED" and r.data.tags.get("interrupted")
               for r in runs if r.data.tags["kind"] == "train")


BLOCKED_IN_RAY = """\
import os, signal, threading, time
import ray
from didrive.platform.raycluster import init_ray
from didrive.platform.tracking import run_status, sigterm_raises

@ray.remote
def sleep() -> None:
    time.sleep(120)

with sigterm_raises():
    init_ray(None, 1)
    ref = sleep.remote()
    threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGTERM)).start()
    try:
        ray.get(ref)
    except BaseException as error:
        print(type(error).__name__, run_status(error), flush=True)
"""


def test_sigterm_while_the_driver_blocks_in_ray_get_reads_as_killed(tmp_path: Path) -> None:
    """The signal lands inside ray.get, where Ray would turn ray.init's `sys.exit(SIGTERM)` into
    SystemExit(1), a crash; init_ray keeps the caller's handler, so it stays an interruption."""
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    done = subprocess.run([sys.executable, "-c", BLOCKED_IN_RAY], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=180)
    # Ray re-raises the handler's Terminated as a plain KeyboardInterrupt
    assert done.stdout.split() == ["KeyboardInterrupt", "KILLED"], (
        done.stdout + done.stderr[-2000:])
