"""The pipeline's training jobs under a bounded wait: a job that hangs is cancelled (its worker
killed) and resumed from its latest checkpoint; one that hangs on every attempt stops the stage
with the job named. Real Ray tasks, real training, a real MLflow store."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import ray
from mlflow import MlflowClient

from didrive.platform.faults import inject
from didrive.platform.jobs import Job, JobWatch, StalledJobError, TrainFault, mark_started
from didrive.platform.pipeline import Method, _train_all, preset
from didrive.platform.raycluster import init_ray
from didrive.platform.tracking import TrackingConfig, tracked_run
from didrive.platform.train import CHECKPOINT_NAME, METRICS_NAME


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    init_ray(None, 1)
    yield
    ray.shutdown()


HANG_S = 600.0
"""How long the injected hang lasts: the run must end well before it."""


def train_hanging_once(config: Any, dataset: Path, tmp_path: Path, at_step: int
                       ) -> tuple[dict[str, Path], list[Any]]:
    """`_train_all(config)` with its td3_bc job hung once at its metrics line of `at_step`,
    under a 20 s stall bound (it leaves a retried task time to start and load its data on a
    loaded 2-core host), in a parent MLflow run: the checkpoints and the parent's child runs,
    oldest first, once it was seen to be cancelled and rerun."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    marker = tmp_path / "hung"
    # a watch that missed the hang would wait the 600 s out: the timing below then fails (a
    # caught hang ends in 60-170 s, the longest on a 2-core host under load ~8)
    fault = TrainFault("td3_bc", at_step=at_step, marker=str(marker), hang_seconds=HANG_S)
    said: list[str] = []
    with tracked_run(TrackingConfig(uri, "jobs"), "pipeline", "parent") as parent:
        tracking = TrackingConfig(uri, "jobs", parent_run_id=parent.run_id)
        started = time.monotonic()
        with inject(fault):
            done = _train_all(config, dataset, tmp_path / "train", tracking, said.append,
                              stall_seconds=20.0)
        elapsed = time.monotonic() - started
    assert marker.read_text().split() == [str(at_step)]  # it hung once
    assert elapsed < HANG_S, "the hung attempt was waited out"
    assert any("no progress for" in line and "cancelled attempt 1" in line for line in said)
    runs = MlflowClient(tracking_uri=uri).search_runs(
        [parent.experiment_id], f"tags.mlflow.parentRunId = '{parent.run_id}'",
        order_by=["attributes.start_time ASC"])
    assert [(r.info.status, r.data.tags["attempt"]) for r in runs] == [("FAILED", "1"),
                                                                        ("FINISHED", "2")]
    assert "no progress for" in runs[0].data.tags["stalled"]
    return done, runs


def test_a_hung_training_job_is_cancelled_and_resumes_from_its_checkpoint(
    local_ray: None, driving_dataset: Path, tmp_path: Path
) -> None:
    # step checkpoints every 30; the hang comes at the line of step 100
    steps = 300
    config = replace(preset("smoke"), log_every=10,
                     methods=(Method("td3_bc", "td3_bc", {"batch_size": 32}, steps=steps),))
    done, runs = train_hanging_once(config, driving_dataset, tmp_path, at_step=100)
    run_dir = tmp_path / "train" / "td3_bc"
    assert done == {"td3_bc": run_dir / CHECKPOINT_NAME}
    lines = [json.loads(line) for line in (run_dir / METRICS_NAME).read_text().splitlines()]
    assert [line["step"] for line in lines] == list(range(10, steps + 1, 10))  # each once
    assert runs[1].data.tags["resumed_from_step"] == "90"  # not from update 0


@ray.remote(num_cpus=1)
def _silent_task(run_dir: str, attempt: int) -> None:
    mark_started(Path(run_dir), attempt)
    time.sleep(60)  # a watch that missed it gets None back, and pytest.raises fails


def test_a_job_that_hangs_on_every_attempt_stops_the_stage_naming_it(
    local_ray: None, tmp_path: Path
) -> None:
    stalls: list[int] = []
    job = Job("cql", tmp_path / "cql", lambda attempt: _silent_task.remote(str(tmp_path / "cql"),
                                                                          attempt))
    watch = JobWatch(stall_seconds=2.0, attempts=2, say=lambda line: None,
                     on_stall=lambda job, attempt, why: stalls.append(attempt))
    with pytest.raises(StalledJobError, match=r"training cql: no progress for \d+ s on each of "
                                              r"2 attempts"):
        watch.run([job])
    assert stalls == [1, 2]


def test_stall_bound_is_checked() -> None:
    with pytest.raises(ValueError, match="--stall-timeout: must be > 0"):
        JobWatch(stall_seconds=0)


GUARDED = """\
import sys, time
from pathlib import Path
from didrive.platform.jobs import exit_when_stalled
run_dir = Path(sys.argv[1])
run_dir.mkdir(exist_ok=True)
with exit_when_stalled(run_dir, 2.0):
    for step in range(int(sys.argv[2])):  # a line a second: progress
        (run_dir / "metrics.jsonl").write_text(f"{step}\\n" * (step + 1))
        time.sleep(0.5)
    time.sleep(60)  # then a hang
print("finished")
"""


@pytest.mark.parametrize("lines", [0, 8])
def test_a_process_that_stops_writing_ends_itself_for_a_retry(tmp_path: Path, lines: int) -> None:
    """What a Tune trial runs under: silent for the bound, the process ends with STALLED_EXIT
    (Tune then retries it); while it writes, the watchdog leaves it alone."""
    import subprocess
    import sys

    from didrive.platform.jobs import STALLED_EXIT

    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", GUARDED, str(tmp_path / "run"), str(lines)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == STALLED_EXIT, done.stderr[-2000:]
    assert "no progress for" in done.stderr and "finished" not in done.stdout
    assert 2.0 + lines * 0.5 <= time.monotonic() - started < 30  # not before the bound
