"""MLflow tracking, read back from the real store through MlflowClient."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from mlflow import MlflowClient

from didrive.algorithms.base import NonFiniteLossError
from didrive.algorithms.registry import make_config
from didrive.platform.cli import main
from didrive.platform.launch import train_tracked
from didrive.platform.tracking import TrackingConfig, resolve_tracking_uri, tracked_run
from didrive.platform.train import TrainConfig


def _runs(uri: str, experiment: str) -> list:  # type: ignore[type-arg]
    client = MlflowClient(tracking_uri=uri)
    found = client.get_experiment_by_name(experiment)
    assert found is not None
    return client.search_runs([found.experiment_id], order_by=["attribute.start_time ASC"])


def test_uri_resolution(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    assert resolve_tracking_uri("http://127.0.0.1:5000") == "http://127.0.0.1:5000"
    monkeypatch.chdir(tmp_path)
    # A relative SQLite path means the file in this directory, from every process it reaches.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///elsewhere.db")
    assert resolve_tracking_uri() == f"sqlite:///{tmp_path / 'elsewhere.db'}"
    assert resolve_tracking_uri("sqlite:///sub/x.db") == f"sqlite:///{tmp_path / 'sub/x.db'}"
    assert resolve_tracking_uri("sqlite:////abs/x.db") == "sqlite:////abs/x.db"
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    assert resolve_tracking_uri() == f"sqlite:///{tmp_path / 'mlflow.db'}"
    shipped = TrackingConfig().resolved()
    monkeypatch.chdir(tmp_path.parent)
    assert shipped.resolved_uri() == f"sqlite:///{tmp_path / 'mlflow.db'}"


@pytest.mark.parametrize("uri", ["/tmp/mlruns", "mlruns", "file:///tmp/mlruns"])
def test_a_file_store_uri_is_one_clear_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys, uri: str
) -> None:
    """A directory as tracking URI (MLflow's file store, refused by MLflow 3 from deep in its
    client) is refused at the boundary, from the flag and from the environment alike."""
    from didrive.platform.cli import main

    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    with pytest.raises(ValueError, match=r"MLFLOW_TRACKING_URI .* is a directory"):
        resolve_tracking_uri()
    code = main(["pipeline", "--preset", "smoke", "--out", str(tmp_path / "p"),
                 "--tracking-uri", uri])
    err = capsys.readouterr().err
    assert code == 2
    assert "--tracking-uri" in err and "sqlite:///" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow's own opt-out is honoured
    assert resolve_tracking_uri() == uri
    assert resolve_tracking_uri("databricks") == "databricks"


def test_train_run_params_metrics_tags_and_checkpoint(
    driving_dataset: Path, tmp_path: Path, mlflow_store: str
) -> None:
    out = tmp_path / "run"
    code = main(["train", "--algo", "td3_bc", "--data", str(driving_dataset), "--out", str(out),
                 "--steps", "30", "--log-every", "10", "--no-progress", "--experiment",
                 "t-train", "batch_size=32", "alpha=3.0"])
    assert code == 0
    (run,) = _runs(mlflow_store, "t-train")
    assert run.info.status == "FINISHED"
    assert run.data.params["algorithm.alpha"] == "3.0"
    assert run.data.params["algorithm.batch_size"] == "32"
    assert run.data.params["train.steps"] == "30"
    assert run.data.tags["kind"] == "train" and run.data.tags["algorithm"] == "td3_bc"
    assert len(run.data.tags["dataset_fingerprint"]) == 16
    assert run.data.tags["git_revision"]
    client = MlflowClient(tracking_uri=mlflow_store)
    history = client.get_metric_history(run.info.run_id, "critic_loss")
    assert [point.step for point in history] == [10, 20, 30]
    local = client.download_artifacts(run.info.run_id, "checkpoints/checkpoint.pt", str(tmp_path))
    payload = torch.load(local, weights_only=True)
    assert payload["algorithm"] == "td3_bc" and payload["step"] == 30


def test_failed_training_is_a_failed_run(
    driving_dataset: Path, tmp_path: Path, mlflow_store: str
) -> None:
    def poison(step, algorithm, line):  # type: ignore[no-untyped-def]
        if step == 10:
            with torch.no_grad():
                for parameter in algorithm.trainable_parameters():
                    parameter.fill_(float("nan"))

    config = TrainConfig(algo="td3_bc", data=str(driving_dataset), out=str(tmp_path / "run"),
                         steps=30, log_every=10, progress=False)
    tracking = TrackingConfig(mlflow_store, "t-failed")
    with pytest.raises(NonFiniteLossError):
        train_tracked(config, make_config("td3_bc", {"batch_size": 32}), tracking, hooks=[poison])
    (run,) = _runs(mlflow_store, "t-failed")
    assert run.info.status == "FAILED"


def test_parent_and_child_runs(mlflow_store: str) -> None:
    parent_config = TrackingConfig(mlflow_store, "t-sweep")
    with tracked_run(parent_config, "sweep", "sweep") as parent:
        child = TrackingConfig(mlflow_store, "t-sweep", parent_run_id=parent.run_id)
        with tracked_run(child, "train", "trial-0", {"eta": 0.9}) as trial:
            trial.log_metrics({"eval/return": 1.0}, step=1)
        with pytest.raises(KeyboardInterrupt), tracked_run(child, "train", "trial-1"):
            raise KeyboardInterrupt
    runs = {r.info.run_name: r for r in _runs(mlflow_store, "t-sweep")}
    assert runs["sweep"].info.status == "FINISHED"
    assert runs["trial-0"].info.status == "FINISHED"
    assert runs["trial-1"].info.status == "KILLED"  # Ctrl-C: killed, not a failure of its own
    for name in ("trial-0", "trial-1"):
        assert runs[name].data.tags["mlflow.parentRunId"] == parent.run_id


def test_the_line_a_hook_stops_training_at_is_already_in_mlflow(
    driving_dataset: Path, tmp_path: Path, mlflow_store: str
) -> None:
    """A caller's hook that does not return (Tune's ASHA stops a trial inside tune.report)
    comes after the MLflow hook: the metrics of the step it stopped at are logged."""

    class StoppedError(Exception):
        pass

    def stop(step, algorithm, line):  # type: ignore[no-untyped-def]
        if step == 20:
            raise StoppedError

    config = TrainConfig(algo="td3_bc", data=str(driving_dataset), out=str(tmp_path / "run"),
                         steps=30, log_every=10, progress=False)
    with pytest.raises(StoppedError):
        train_tracked(config, make_config("td3_bc", {"batch_size": 32}),
                      TrackingConfig(mlflow_store, "t-stopped"), hooks=[stop])
    (run,) = _runs(mlflow_store, "t-stopped")
    history = MlflowClient(mlflow_store).get_metric_history(run.info.run_id, "critic_loss")
    assert sorted(m.step for m in history) == [10, 20]


def test_experiments_open_on_their_runs_table(mlflow_store: str) -> None:
    """MLflow 3's UI shows an untagged experiment as a GenAI one (its "send your first trace"
    page); ours carry the model-development kind, set on older ones too."""
    from didrive.platform.tracking import EXPERIMENT_KIND

    client = MlflowClient(mlflow_store)
    older = client.create_experiment("t-older")  # as a run before this change made it
    for name in ("t-new", "t-older"):
        with tracked_run(TrackingConfig(mlflow_store, name), "train", "run"):
            pass
        tags = client.get_experiment_by_name(name).tags
        assert tags[EXPERIMENT_KIND[0]] == EXPERIMENT_KIND[1]
    assert client.get_experiment(older).tags[EXPERIMENT_KIND[0]] == "custom_model_development"


def test_the_dashboard_line_names_the_store_and_the_runs_table(mlflow_store: str) -> None:
    from didrive.platform.tracking import dashboard_line

    tracking = TrackingConfig(mlflow_store, "t-dashboard")
    assert "has no runs yet" in dashboard_line(tracking)
    with tracked_run(tracking, "train", "run"):
        pass
    experiment = MlflowClient(mlflow_store).get_experiment_by_name("t-dashboard")
    line = dashboard_line(tracking)
    assert f"--backend-store-uri {mlflow_store}" in line
    assert line.endswith(f"http://127.0.0.1:5000/#/experiments/{experiment.experiment_id}/runs")
