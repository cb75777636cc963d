"""MLflow tracking of every collect, train, evaluate and sweep run.

The store is `sqlite:///mlflow.db` in the working directory unless `--tracking-uri` or the
standard `MLFLOW_TRACKING_URI` says otherwise (a server on a cluster's head node). A relative
SQLite path is made absolute against the working directory, and a driver ships
`TrackingConfig.resolved()` to its workers, so every process of a command (Tune runs each trial
in a working directory of its own) writes to the store of the directory the user ran it in.

Runs are created through `MlflowClient` (no global "active run"), so one process can hold a
sweep's parent run while trial runs come and go. Every run ends with a status that says what
happened (`run_status`): FINISHED, KILLED on Ctrl-C or SIGTERM (in the main thread the context
manager turns SIGTERM into `Terminated`, a KeyboardInterrupt, so `finally` blocks run), FAILED on
any other exception.

Layout for the dashboard's compare view: params are the flattened resolved configs
(`algorithm.alpha`, `train.steps`, …), tags carry the facts to filter by (kind, algorithm,
ablation_row, map, density, seed, dataset_fingerprint, git_revision, versions), and a quantity
has one metric name in every run (`critic_loss`, `eval/return`, `town03/40/success_rate`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from didrive.algorithms.config import flatten

# Lazy (docs/notes/architecture-imports.md): mlflow (+2.4 s) and provenance (+0.4 s: data.manifest
# and what it loads), which loading a sweep or building the CLI's parser load this module without.

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
DEFAULT_EXPERIMENT = "didrive"
PARAM_VALUE_LIMIT = 6000
"""MLflow's longest param value; longer values are cut (and say so)."""
BATCH = 100


@dataclass(frozen=True)
class TrackingConfig:
    """Where runs go. `uri=None`: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db in the cwd."""

    uri: str | None = None
    experiment: str = DEFAULT_EXPERIMENT
    parent_run_id: str | None = None
    enabled: bool = True

    def resolved_uri(self) -> str:
        return resolve_tracking_uri(self.uri)

    def resolved(self) -> TrackingConfig:
        """This config with the URI fixed here (absolute), to ship to processes that run in
        other working directories or see another environment."""
        return dataclasses.replace(self, uri=self.resolved_uri()) if self.enabled else self


def resolve_tracking_uri(cli_value: str | None = None) -> str:
    """--tracking-uri, then $MLFLOW_TRACKING_URI, then sqlite:///mlflow.db; a relative SQLite
    path is made absolute against the working directory.

    A plain directory (or file:) URI is refused here in one line: it selects MLflow's file
    store, which MLflow 3 refuses from deep inside its client unless MLFLOW_ALLOW_FILE_STORE
    is set.
    """
    if cli_value:
        return absolute_sqlite(_check_store(cli_value, "--tracking-uri"))
    if os.environ.get("MLFLOW_TRACKING_URI"):
        uri = _check_store(os.environ["MLFLOW_TRACKING_URI"], "MLFLOW_TRACKING_URI")
        return absolute_sqlite(uri)
    return absolute_sqlite(DEFAULT_TRACKING_URI)


def absolute_sqlite(uri: str) -> str:
    """`sqlite:///rel.db` -> `sqlite:////<cwd>/rel.db`; any other URI unchanged. MLflow reads a
    relative path against each process's own working directory."""
    if not uri.startswith("sqlite:///"):
        return uri
    path, separator, query = uri.removeprefix("sqlite:///").partition("?")
    if not path or path == ":memory:" or os.path.isabs(path):
        return uri
    return f"sqlite:///{os.path.abspath(path)}{separator}{query}"


BARE_SCHEMES = ("databricks", "databricks-uc", "uc")
"""MLflow tracking URIs that name a backend without `scheme://`."""


def _check_store(uri: str, source: str) -> str:
    file_store = uri.startswith("file:") or ("://" not in uri and uri not in BARE_SCHEMES)
    allowed = os.environ.get("MLFLOW_ALLOW_FILE_STORE", "").lower() in ("1", "true")
    if file_store and not allowed:
        path = Path(uri.removeprefix("file://").removeprefix("file:")).expanduser().resolve()
        raise ValueError(
            f"{source} {uri!r} is a directory (MLflow's file store, which MLflow 3 refuses); "
            f"use a database such as sqlite:///{path / 'mlflow.db'} or a server http://host:port"
        )
    return uri


def artifact_location(uri: str) -> str | None:
    """Artifacts of a SQLite store live beside the database file (absolute), not in a
    `./mlruns` relative to whichever process's working directory (Ray workers have their own).
    A server decides for itself (None)."""
    if uri.startswith("sqlite:///"):
        database = Path(uri.removeprefix("sqlite:///"))
        return (database.parent.resolve() / "mlartifacts").as_uri()
    return None


class TrackedRun:
    """One open MLflow run: metrics, params and artifacts go through the client."""

    def __init__(self, client: Any, run_id: str, experiment_id: str) -> None:
        self.client = client
        self.run_id = run_id
        self.experiment_id = experiment_id

    def log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(key, _param_value(value)) for key, value in params.items()]
        for start in range(0, len(items), BATCH):
            self.client.log_batch(self.run_id, params=items[start : start + BATCH])

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [
            Metric(_metric_name(key), float(value), now, int(step))
            for key, value in metrics.items()
            if isinstance(value, int | float) and math.isfinite(float(value))
        ]
        for start in range(0, len(items), BATCH):
            self.client.log_batch(self.run_id, metrics=items[start : start + BATCH])

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        from mlflow.entities import RunTag

        items = [RunTag(key, str(value)) for key, value in tags.items() if value is not None]
        for start in range(0, len(items), BATCH):
            self.client.log_batch(self.run_id, tags=items[start : start + BATCH])

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        if Path(path).is_file():
            self.client.log_artifact(self.run_id, str(path), artifact_path)

    def log_artifacts(self, directory: Path, artifact_path: str | None = None) -> None:
        if Path(directory).is_dir():
            self.client.log_artifacts(self.run_id, str(directory), artifact_path)


def _param_value(value: Any) -> str:
    text = str(list(value) if isinstance(value, tuple) else value)
    if len(text) > PARAM_VALUE_LIMIT:
        return text[: PARAM_VALUE_LIMIT - 20] + " …(truncated)"
    return text


def _metric_name(name: str) -> str:
    """MLflow allows letters, digits, _ - . / and spaces; anything else becomes '_'."""
    return "".join(c if c.isalnum() or c in "_-./ " else "_" for c in name)


EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
"""The experiment tag that makes MLflow 3's UI open an experiment on its runs table (training
runs) instead of the GenAI traces page it shows an untagged experiment."""


def experiment_for(client: Any, tracking: TrackingConfig) -> str:
    """The id of `tracking.experiment`, created where missing, and marked as a model
    development experiment (`EXPERIMENT_KIND`), also where an older run created it."""
    tag, kind = EXPERIMENT_KIND
    experiment = client.get_experiment_by_name(tracking.experiment)
    if experiment is None:
        return str(client.create_experiment(
            tracking.experiment, artifact_location=artifact_location(tracking.resolved_uri()),
            tags={tag: kind}))
    if experiment.tags.get(tag) is None:
        client.set_experiment_tag(experiment.experiment_id, tag, kind)
    return str(experiment.experiment_id)


UI_ADDRESS = "http://127.0.0.1:5000"
"""Where `mlflow ui` serves by default."""


def dashboard_line(tracking: TrackingConfig, ui: str = UI_ADDRESS) -> str:
    """How to see the runs: the `mlflow ui` command for this store and the URL of the
    experiment's runs table. MLflow 3.18 opens an experiment's page on its GenAI "traces" view
    whatever its tags say; `#/experiments/<id>/runs` is the runs table (tried in a browser
    while filing issue 29)."""
    from mlflow import MlflowClient

    uri = tracking.resolved_uri()
    experiment = MlflowClient(tracking_uri=uri).get_experiment_by_name(tracking.experiment)
    where = (f"{ui}/#/experiments/{experiment.experiment_id}/runs" if experiment is not None
             else f"{ui} (experiment {tracking.experiment!r} has no runs yet)")
    return f"dashboard: .venv/bin/mlflow ui --backend-store-uri {uri}  then open {where}"


@contextmanager
def tracked_run(
    tracking: TrackingConfig,
    kind: str,
    run_name: str,
    params: Mapping[str, Any] | None = None,
    tags: Mapping[str, Any] | None = None,
) -> Iterator[TrackedRun]:
    """Open a run (a child when `tracking.parent_run_id`), end it FINISHED or FAILED."""
    from mlflow import MlflowClient

    from didrive.platform.provenance import git_revision, package_versions

    client = MlflowClient(tracking_uri=tracking.resolved_uri())
    experiment_id = experiment_for(client, tracking)
    all_tags: dict[str, Any] = {
        "kind": kind,
        "git_revision": git_revision(),
        **{f"version.{name}": version for name, version in package_versions().items()},
        **(tags or {}),
    }
    if tracking.parent_run_id:
        all_tags["mlflow.parentRunId"] = tracking.parent_run_id
    run = client.create_run(
        experiment_id, tags={k: str(v) for k, v in all_tags.items() if v is not None},
        run_name=run_name,
    )
    handle = TrackedRun(client, run.info.run_id, experiment_id)
    with ending_run(handle):
        if params:
            handle.log_params(params)
        yield handle


@contextmanager
def ending_run(handle: TrackedRun) -> Iterator[None]:
    """End `handle`'s run when the block ends, with the status of how it ended (`run_status`);
    SIGTERM in the block raises `Terminated` (`sigterm_raises`)."""
    with sigterm_raises():
        status = "FAILED"
        try:
            yield
            status = "FINISHED"
        except BaseException as error:
            status = run_status(error)
            if isinstance(error, SystemExit) and status == "FINISHED":
                # Ray Tune stops a trial (ASHA) by raising SystemExit(0) from tune.report: the
                # run did what it was asked to, it just ended early.
                handle.set_tags({"stopped_early": "true"})
            raise
        finally:
            handle.client.set_terminated(handle.run_id, status=status)


class Terminated(KeyboardInterrupt):
    """SIGTERM inside a tracked run: unwinds like Ctrl-C, and the run ends KILLED."""


def run_status(error: BaseException | None) -> str:
    """The MLflow status of a run that ended with `error` (None: it returned)."""
    if error is None:
        return "FINISHED"
    if isinstance(error, KeyboardInterrupt):  # Ctrl-C, Terminated, ray.cancel
        return "KILLED"
    if isinstance(error, SystemExit):
        if error.code in (0, None):
            return "FINISHED"
        if error.code == signal.SIGTERM:  # ray.init's driver handler: sys.exit(signum)
            return "KILLED"
    return "FAILED"


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """SIGTERM raises Terminated for the duration of the block (main thread only: Python runs
    handlers there, and Tune runs trials in other threads). On exit the previous handler is back;
    if SIGTERM arrived and that handler is a function (Ray's worker and driver handlers exit the
    process), it is called too, so the process still ends the way it would have."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    received: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        del frame
        received.append(signum)
        raise Terminated(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        if received and callable(previous):
            previous(received[0], None)


def train_params(facts: Mapping[str, Any]) -> dict[str, Any]:
    """Flattened `train.*` and `algorithm.*` params from a run's config.yaml facts."""
    return flatten({"train": facts["train"], "algorithm": facts["algorithm"]})


def metrics_hook(run: TrackedRun) -> Any:
    """A training-loop hook that logs every metrics line (losses, eval/*) at its step."""

    def hook(step: int, algorithm: Any, line: dict[str, float]) -> None:
        del algorithm
        run.log_metrics(line, step)

    return hook


def summary_metrics(summary: list[dict[str, Any]]) -> dict[str, float]:
    """Evaluation summary -> `<map>/<vehicles>/<quantity>` metrics (means); a suite's
    `<map>/<family>/<quantity>`."""
    names = {"success": "success_rate", "return": "avg_reward", "distance": "avg_distance",
             "collision": "collision_rate", "offroad": "offroad_rate"}
    out: dict[str, float] = {}
    for entry in summary:
        prefix = f"{entry['map']}/{entry['family'] if 'family' in entry else entry['vehicles']}"
        for key, value in entry.items():
            if isinstance(value, dict) and "mean" in value and value["mean"] is not None:
                out[f"{prefix}/{names.get(key, key)}"] = float(value["mean"])
    return out


@contextmanager
def maybe_tracked_run(
    tracking: TrackingConfig | None,
    kind: str,
    run_name: str,
    params: Mapping[str, Any] | None = None,
    tags: Mapping[str, Any] | None = None,
) -> Iterator[TrackedRun | None]:
    """`tracked_run`, or None (untracked) when tracking is off."""
    if tracking is None or not tracking.enabled:
        yield None
        return
    with tracked_run(tracking, kind, run_name, params, tags) as run:
        yield run


def add_tracking_arguments(parser: Any) -> None:
    """--tracking-uri / --experiment / --no-tracking, the same on every tracked command."""
    parser.add_argument(
        "--tracking-uri",
        help="MLflow store (default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db here)",
    )
    parser.add_argument("--experiment", default=DEFAULT_EXPERIMENT, help="MLflow experiment")
    parser.add_argument("--no-tracking", action="store_true", help="do not log to MLflow")


def tracking_from_args(args: Any) -> TrackingConfig:
    return TrackingConfig(args.tracking_uri, args.experiment, enabled=not args.no_tracking)


def end_running_children(
    tracking: TrackingConfig, parent_run_id: str, status: str, tag: str, note: str,
    matching: Mapping[str, str] | None = None,
) -> int:
    """End every child run of a parent (those with the tags `matching`: one trial, one
    pipeline job) still RUNNING with `status`, tagged `tag=note`: the runs of processes that
    cannot end their own.

    A sweep on resume: trials the killed driver left behind (FAILED, interrupted); when fit()
    raises (Ctrl-C, SIGTERM): the trials about to be killed with the driver's Ray (KILLED);
    after fit(): runs no callback accounted for (FAILED, lost). A pipeline stopped by Ctrl-C or
    SIGTERM: its stages' runs in the Ray tasks it is about to kill; a pipeline job cancelled as
    stalled: its attempt's run (FAILED).
    """
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=tracking.resolved_uri())
    parent = client.get_run(parent_run_id)
    tags = "".join(f" and tags.{key} = '{value}'" for key, value in (matching or {}).items())
    running = client.search_runs(
        [parent.info.experiment_id],
        filter_string=f"tags.mlflow.parentRunId = '{parent_run_id}' and "
                      f"attributes.status = 'RUNNING'{tags}",
    )
    for run in running:
        client.set_tag(run.info.run_id, tag, note)
        client.set_terminated(run.info.run_id, status=status)
    return len(running)
