"""A pipeline run trains a data-parallel method (issue 30): `didrive pipeline --data-parallel
td3_bc=2` on a tiny preset (the smoke preset on the session's small dataset, TD3-BC alone, a
local Ray with 2 CPUs) ends with TD3-BC's checkpoint equal, within test_data_parallel's
tolerance, to one process's `train` on the whole batch (same seed, same data, same settings);
its run is one MLflow child run with each log step once; the same command rerun keeps it; bad
settings are one line before any work; a hung attempt is cancelled and resumed."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
from mlflow import MlflowClient
from test_data_parallel import (  # noqa: F401  (local_ray: the module's Ray, 2 CPUs)
    TOLERANCE,
    _largest_difference,
    local_ray,
)

from didrive.algorithms.registry import make_config
from didrive.platform import pipeline
from didrive.platform.cli import main
from didrive.platform.collect import CollectConfig
from didrive.platform.pipeline import Method, method_train_config
from didrive.platform.train import train

WORKERS, BATCH, STEPS = 2, 16, 20
DATASET = CollectConfig(episodes=10, densities=(20,), shard_episodes=5, max_steps=80, seed=3)
"""The plan of the `driving_dataset` fixture (tests/conftest.py): with it the pipeline's
collect stage finds the copied dataset complete and keeps it."""
METHOD = Method("td3_bc", "td3_bc", {"batch_size": BATCH}, steps=STEPS)


def _tiny() -> pipeline.PipelinePreset:
    """The smoke preset cut to TD3-BC on the fixture's dataset, one episode of 5 steps."""
    return replace(pipeline.preset("smoke"), name="dp-tiny", collect=DATASET, methods=(METHOD,),
                   eval_maps=("town03",), eval_episodes=1, eval_max_steps=5, eval_suite=None,
                   log_every=5)


@pytest.fixture(scope="module", autouse=True)
def tiny_preset():  # type: ignore[no-untyped-def]
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(pipeline.PRESETS, "dp-tiny", _tiny)
        yield


def _args(out: Path, data_parallel: str, experiment: str) -> list[str]:
    return ["pipeline", "--preset", "dp-tiny", "--out", str(out), "--data-parallel",
            data_parallel, "--experiment", experiment, "--workers", "1"]


@pytest.fixture(scope="module")
def piped(driving_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dp-pipeline") / "pipe"
    shutil.copytree(driving_dataset, out / "dataset")
    assert main(_args(out, f"td3_bc={WORKERS}", "dp-pipe")) == 0
    return out


def test_the_pipeline_trains_a_data_parallel_method_as_one_process_on_the_whole_batch(
    piped: Path, tmp_path: Path
) -> None:
    run = piped / "train" / "td3_bc"
    config = pipeline.with_data_parallel(_tiny(), f"td3_bc={WORKERS}")
    (method,) = config.methods
    one = method_train_config(method, str(piped / "dataset"), str(tmp_path / "one"), config)
    assert one.data_parallel == WORKERS
    train(replace(one, data_parallel=1), make_config("td3_bc", {}, method.overrides))
    difference = _largest_difference(tmp_path / "one", run)
    assert difference <= TOLERANCE, f"weights differ by {difference}"

    assert (run / "ray_train").is_dir()  # trained by Ray Train's workers
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == [5, 10, 15, 20]  # one file, written once
    assert json.loads((run / "task.json").read_text())["attempt"] == 1  # by rank 0
    client = MlflowClient()  # the session's store (conftest)
    experiment = client.get_experiment_by_name("dp-pipe")
    assert experiment is not None
    runs = client.search_runs([experiment.experiment_id])
    (parent,) = [r for r in runs if r.data.tags["kind"] == "pipeline"]
    (trained,) = [r for r in runs if r.data.tags["kind"] == "train"]  # one MLflow run
    assert trained.data.tags["mlflow.parentRunId"] == parent.info.run_id
    assert trained.data.tags["method"] == "td3_bc" and trained.data.tags["attempt"] == "1"
    assert trained.data.params["train.data_parallel"] == str(WORKERS)
    assert all(r.info.status == "FINISHED" for r in runs)
    history = client.get_metric_history(trained.info.run_id, "updates_per_s")
    assert [point.step for point in history] == [5, 10, 15, 20]  # logged by rank 0 alone


def test_the_same_command_rerun_keeps_the_finished_data_parallel_run(piped: Path) -> None:
    final = piped / "train" / "td3_bc" / "checkpoint.pt"
    before = final.stat().st_mtime_ns
    assert main(_args(piped, f"td3_bc={WORKERS}", "dp-pipe")) == 0
    assert final.stat().st_mtime_ns == before
    assert f"[2/4] train td3_bc: kept {final}" in (piped / "pipeline.log").read_text()
    client = MlflowClient()
    experiment = client.get_experiment_by_name("dp-pipe")
    assert experiment is not None
    kinds = [r.data.tags["kind"] for r in client.search_runs([experiment.experiment_id])]
    assert kinds.count("train") == 1 and kinds.count("pipeline") == 2


@pytest.mark.parametrize(("spec", "message"), [
    ("td3_bc=3", "td3_bc: data-parallel: batch_size 16 does not divide into 3 workers"),
    ("td3_bc=4", "td3_bc: data-parallel: 4 workers × 1 threads need 4 CPUs; this Ray cluster "
                 "has room for 2"),
])
def test_a_bad_setting_is_one_line_before_any_work(
    spec: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pipe"
    assert main(_args(out, spec, "dp-bad")) == 2
    error = capsys.readouterr().err.strip()
    assert message in error and len(error.splitlines()) == 1, error
    assert not (out / "dataset").exists() and not (out / "train").exists()


def test_a_hung_data_parallel_job_is_cancelled_and_resumes_from_its_checkpoint(
    driving_dataset: Path, tmp_path: Path
) -> None:
    """Rank 0 hangs at the line of update 10 (step checkpoints every 3): the stall watch
    cancels the driver task (its Ray Train controller and workers die with it), attempt 2's
    driver frees the CPUs their placement group still held (else it would wait for them
    forever: `distributed.release_workers`) and continues from update 9, each line once."""
    from test_reliability_jobs import train_hanging_once

    steps = 30
    config = replace(_tiny(), methods=(replace(METHOD, steps=steps, data_parallel=WORKERS),))
    done, runs = train_hanging_once(config, driving_dataset, tmp_path, at_step=10)
    run = tmp_path / "train" / "td3_bc"
    assert done == {"td3_bc": run / "checkpoint.pt"}
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == list(range(5, steps + 1, 5))  # each once
    assert runs[1].data.tags["resumed_from_step"] == "9"
