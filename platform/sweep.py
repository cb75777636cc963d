"""Ray Tune sweeps from YAML files: grids (ablation rows, baselines) and 3DICE searches.

A sweep file names the data, the training settings, per-algorithm config overrides, a grid
and/or a search space, the metric, and named sizes (`smoke` for tests) that override any of
it. Each trial is one `train_tracked` run: an MLflow child of the sweep's parent run, tagged
with the sweep, the trial, its grid values and the Ray node it ran on. The Tune metric is the
periodic closed-loop evaluation (`eval/return` by default), reported at every evaluation, so
ASHA can stop poor 3DICE settings early.

Fault tolerance: a failed trial is retried (`FailureConfig(max_failures)`); a driver killed
mid-sweep is continued with `resume=True` (Tune's experiment state: finished trials are not
redone; trial runs the killed driver left RUNNING in MLflow are marked FAILED), and only for the
plan recorded in `sweep.json` (a changed sweep file is refused, naming the field).

Run states: a trial process that dies (crash, out of memory, its node lost) cannot end its own
MLflow run, so the driver's `TrialRunStates` callback ends it FAILED when Tune reports the
failure; only a trial the scheduler (ASHA) stopped ends FINISHED with `stopped_early`. Ctrl-C or
SIGTERM on the driver ends the parent and the running trials' runs KILLED. The tracking URI and
the dataset path are made absolute in the driver, before anything is shipped to a trial.

Grid keys with a meaning of their own: `algo`, `row` (ablation row, see platform/ablation.py),
`seed`, `map` and `vehicles` (where the periodic evaluation drives). Any other key is a dotted
algorithm config field (`eta`, `rgse.enabled`, ...).
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from didrive.algorithms.config import flatten
from didrive.data.atomic import write_json_atomic
from didrive.platform.ablation import ROWS
from didrive.platform.ablation import overrides as ablation_overrides
from didrive.platform.jobs import STALL_SECONDS, exit_when_stalled
from didrive.platform.runfolder import check_same_plan, claim
from didrive.platform.tracking import (
    TrackedRun,
    TrackingConfig,
    end_running_children,
    ending_run,
    run_status,
    tracked_run,
)

# Lazy so that loading or planning a sweep stays light (docs/notes/architecture-imports.md): torch
# (train, launch, registry), ray and Ray Tune, mlflow, highway-env (collect).

SPECIAL_KEYS = ("algo", "row", "seed", "map", "vehicles")
SET_BY_TRIAL = ("algo", "data", "out", "seed", "progress", "existing", "eval_map",
                "eval_vehicles")
"""TrainConfig fields each trial sets itself (from its grid point and the sweep's folders); a
sweep file's `train:` may set any other TrainConfig field (`train_fields`)."""


def train_fields() -> tuple[str, ...]:
    from didrive.platform.train import TrainConfig

    return tuple(f.name for f in fields(TrainConfig) if f.name not in SET_BY_TRIAL)


SWEEP_STATE = "sweep.json"


class SweepError(ValueError):
    """A sweep file that cannot run, with the file and the problem named."""


@dataclass(frozen=True)
class AshaConfig:
    """A sweep file's `scheduler: {asha: {...}}`: Ray Tune's ASHAScheduler on
    `training_iteration` (one per periodic evaluation report), one bracket. The defaults are
    ASHAScheduler's own, passed to it explicitly, so the run and `--plan` read this one
    definition."""

    max_t: int = 100
    """The report at which every trial still running ends."""
    grace_period: int = 1
    """The first rung: no trial is stopped before this report."""
    reduction_factor: float = 4
    """Rungs at grace_period · rf^k; each rung keeps the best 1/rf of the trials reaching it."""

    def __post_init__(self) -> None:
        if not 0 < self.grace_period <= self.max_t or not self.reduction_factor > 1:
            raise ValueError("asha: needs 0 < grace_period <= max_t and reduction_factor > 1, "
                             f"got {self}")

    def rungs(self) -> list[float]:
        """The reports where ASHA compares trials, ascending: grace_period · rf^k for k below
        int(log_rf(max_t / grace_period)) + 1 (Ray's `_Bracket`, one bracket)."""
        count = int(math.log(self.max_t / self.grace_period) / math.log(self.reduction_factor)
                    + 1)
        return [self.grace_period * self.reduction_factor**k for k in range(count)]


def asha_config(sweep: Sweep) -> AshaConfig | None:
    """The sweep's ASHA settings (None: no scheduler); SweepError for any other scheduler or
    an unknown or invalid setting."""
    if not sweep.scheduler:
        return None
    if not isinstance(sweep.scheduler, dict) or set(sweep.scheduler) != {"asha"}:
        raise SweepError(f"{sweep.path}: scheduler: only `asha:` is supported")
    options = sweep.scheduler["asha"] or {}
    if not isinstance(options, dict):
        raise SweepError(f"{sweep.path}: scheduler.asha: expected a mapping of settings, got "
                         f"{options!r}")
    unknown = sorted(set(options) - {f.name for f in fields(AshaConfig)})
    if unknown:
        raise SweepError(f"{sweep.path}: scheduler.asha: unknown setting(s) "
                         f"{', '.join(unknown)} (max_t, grace_period, reduction_factor)")
    try:
        return AshaConfig(**options)
    except ValueError as error:
        raise SweepError(f"{sweep.path}: scheduler.{error}") from None
    except TypeError:
        raise SweepError(f"{sweep.path}: scheduler.asha: the settings must be numbers, got "
                         f"{options}") from None


@dataclass(frozen=True)
class Sweep:
    name: str
    path: Path
    metric: str
    mode: str
    algo: str
    data: dict[str, Any]
    train: dict[str, Any]
    overrides: dict[str, dict[str, Any]]
    grid: dict[str, list[Any]]
    search: dict[str, dict[str, list[Any]]]
    num_samples: int
    searcher: str
    scheduler: dict[str, Any] | None
    max_failures: int
    gpus_per_trial: float = 1.0
    """GPUs each trial asks Ray for when `train.device` is cuda (a fraction shares one)."""
    stall_timeout: float = STALL_SECONDS
    """A trial whose run directory does not change for this long ends its process, and Tune
    retries it from its checkpoint (`jobs.exit_when_stalled`)."""
    raw: dict[str, Any] = field(repr=False, default_factory=dict)

    def trials(self) -> list[dict[str, Any]]:
        """Grid points (each a dict of grid values), in grid order (search: one empty point)."""
        keys = list(self.grid)
        return [dict(zip(keys, values, strict=True))
                for values in itertools.product(*(self.grid[k] for k in keys))]


def trial_resources(sweep: Sweep) -> dict[str, float]:
    """What each trial asks Ray for: the CPUs of its torch threads (`train.threads`, one by
    default), and `gpus_per_trial` GPUs when it trains on CUDA (Ray then shows the trial only
    its GPUs, as cuda:0 and up)."""
    cpus = int(sweep.train.get("threads", 1))
    device = str(sweep.train.get("device", "auto")).strip().lower()
    if device.startswith("cuda"):
        return {"cpu": cpus, "gpu": sweep.gpus_per_trial}
    return {"cpu": cpus}


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict) and key != "grid":
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_sweep(path: Path, size: str | None = None) -> Sweep:
    """Read and validate a sweep file (with a named size applied)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as error:
        raise SweepError(f"{path}: {error.strerror or error}") from None
    except yaml.YAMLError as error:
        raise SweepError(f"{path}: not valid YAML ({error})") from None
    if not isinstance(raw, dict):
        raise SweepError(f"{path}: expected a mapping")
    sizes = raw.pop("sizes", {}) or {}
    if size is not None and size != "full":
        if size not in sizes:
            raise SweepError(f"{path}: no size {size!r}; sizes: full, {', '.join(sizes)}")
        raw = _merge(raw, sizes[size])
    known = {"name", "description", "metric", "mode", "algo", "data", "train", "overrides",
             "grid", "search", "num_samples", "searcher", "scheduler", "max_failures",
             "gpus_per_trial", "stall_timeout"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise SweepError(f"{path}: unknown key(s) {', '.join(unknown)}")
    sweep = Sweep(
        name=str(raw.get("name") or path.stem),
        path=path,
        metric=str(raw.get("metric", "eval/return")),
        mode=str(raw.get("mode", "max")),
        algo=str(raw.get("algo", "didrive")),
        data=dict(raw.get("data") or {}),
        train=dict(raw.get("train") or {}),
        overrides={k: dict(v or {}) for k, v in (raw.get("overrides") or {}).items()},
        grid={k: list(v) if isinstance(v, list) else [v]
              for k, v in (raw.get("grid") or {}).items()},
        search=dict(raw.get("search") or {}),
        num_samples=int(raw.get("num_samples", 1)),
        searcher=str(raw.get("searcher", "random")),
        scheduler=raw.get("scheduler"),
        max_failures=int(raw.get("max_failures", 1)),
        gpus_per_trial=float(raw.get("gpus_per_trial", 1.0)),
        stall_timeout=float(raw.get("stall_timeout", STALL_SECONDS)),
        raw=raw,
    )
    _validate(sweep)
    return sweep


def _validate(sweep: Sweep) -> None:
    from didrive.algorithms.base import check_precision
    from didrive.algorithms.devices import check_device_name
    from didrive.algorithms.registry import ALGORITHM_NAMES

    where = str(sweep.path)
    if sweep.mode not in ("max", "min"):
        raise SweepError(f"{where}: mode must be max or min, got {sweep.mode!r}")
    if sweep.searcher not in ("random", "optuna"):
        raise SweepError(f"{where}: searcher must be random or optuna, got {sweep.searcher!r}")
    if not sweep.train.get("eval_every"):
        raise SweepError(f"{where}: train.eval_every must be set: trials report the metric "
                         f"{sweep.metric!r} from periodic evaluation")
    if sweep.metric.startswith("suite/") and not sweep.train.get("eval_suite"):
        raise SweepError(f"{where}: metric {sweep.metric!r} needs train.eval_suite (the "
                         "scenario suite the periodic evaluation scores)")
    unknown = sorted(set(sweep.train) - set(train_fields()))
    if unknown:
        raise SweepError(f"{where}: train: unknown field(s) {', '.join(unknown)}")
    if "precision" in sweep.train:
        try:
            check_precision(sweep.train["precision"])
        except ValueError as error:
            raise SweepError(f"{where}: train.{error}") from None
    try:
        check_device_name(str(sweep.train.get("device", "auto")))
    except ValueError as error:
        raise SweepError(f"{where}: train.{error.args[0].lstrip('-')}") from None
    if not sweep.stall_timeout > 0:
        raise SweepError(f"{where}: stall_timeout must be > 0 seconds, got "
                         f"{sweep.stall_timeout}")
    if not 0 < sweep.gpus_per_trial <= 8:
        raise SweepError(f"{where}: gpus_per_trial must be in (0, 8], got {sweep.gpus_per_trial}")
    threads = sweep.train.get("threads", 1)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise SweepError(f"{where}: train.threads must be an integer >= 1 (each trial's torch "
                         f"threads and Ray CPUs), got {threads!r}")
    if sweep.train.get("data_parallel", 1) != 1:
        # a trial's Ray Train workers would need their own CPUs beside the trial's, and Tune's
        # reports from inside rank 0 are untested: refused until both are built and tested
        raise SweepError(f"{where}: train.data_parallel: sweeps run each trial in one process "
                         f"(got {sweep.train['data_parallel']!r}); use train.threads, or "
                         "didrive train --data-parallel N for one run")
    if not isinstance(sweep.train.get("compile", False), bool):
        raise SweepError(f"{where}: train.compile must be true or false, "
                         f"got {sweep.train['compile']!r}")
    if "path" not in sweep.data and "collect" not in sweep.data:
        raise SweepError(f"{where}: data needs `path:` (a dataset) or `collect:` (settings)")
    asha_config(sweep)
    if sweep.searcher == "optuna" and any(len(v) > 1 for v in sweep.grid.values()):
        raise SweepError(f"{where}: Optuna cannot search a grid; use searcher: random for grids")
    for key, spec in sweep.search.items():
        if not (isinstance(spec, dict) and len(spec) == 1
                and next(iter(spec)) in ("uniform", "loguniform", "choice")):
            raise SweepError(f"{where}: search.{key}: expected {{uniform|loguniform|choice: "
                             "[...]}}")
    for algo in {sweep.algo, *sweep.grid.get("algo", [])}:
        if algo not in ALGORITHM_NAMES:
            raise SweepError(f"{where}: unknown algorithm {algo!r}")
    for row in sweep.grid.get("row", []):
        if row not in ROWS:
            raise SweepError(f"{where}: grid.row: unknown ablation row {row!r}")
    for point in sweep.trials():  # every grid point must give a valid algorithm config
        try:
            algorithm_config(sweep, point, {key: _example(spec)
                                            for key, spec in sweep.search.items()})
        except ValueError as error:
            raise SweepError(f"{where}: trial {point}: {error}") from None


def _example(spec: dict[str, list[Any]]) -> Any:
    ((_kind, values),) = spec.items()
    return values[0]


def algorithm_config(sweep: Sweep, point: Mapping[str, Any], sampled: Mapping[str, Any]) -> Any:
    """The resolved algorithm config of one trial: overrides, ablation row, grid, search."""
    from didrive.algorithms.registry import make_config

    algo = str(point.get("algo", sweep.algo))
    dotted: dict[str, Any] = dict(sweep.overrides.get(algo, {}))
    if "row" in point:
        dotted.update(ablation_overrides(str(point["row"])))
    dotted.update({k: v for k, v in point.items() if k not in SPECIAL_KEYS})
    dotted.update(sampled)
    return make_config(algo, {}, dotted)


def _tune_space(sweep: Sweep) -> dict[str, Any]:
    from ray import tune

    space: dict[str, Any] = {key: tune.grid_search(values) if len(values) > 1 else values[0]
                             for key, values in sweep.grid.items()}
    for key, spec in sweep.search.items():
        (kind, values), = spec.items()
        space[key] = {"uniform": lambda v: tune.uniform(*v),
                      "loguniform": lambda v: tune.loguniform(*v),
                      "choice": lambda v: tune.choice(v)}[kind](values)
    return space


def run_trial(params: dict[str, Any], sweep: Sweep, dataset: str, root: str,
              tracking: TrackingConfig) -> None:
    """One Tune trial: a tracked training run reporting the metric at each evaluation."""
    import ray
    from ray import tune

    from didrive.platform.launch import train_tracked
    from didrive.platform.train import TrainConfig, continuing

    point = {k: params[k] for k in sweep.grid if k in params}
    sampled = {k: params[k] for k in sweep.search if k in params}
    context = tune.get_context()
    trial = context.get_trial_name()
    out = Path(root) / "trials" / trial
    restored = tune.get_checkpoint()  # a retried or resumed trial's last reported checkpoint
    if restored is not None:
        with restored.as_directory() as folder:
            restore_trial_checkpoint(Path(folder), out)
    train = TrainConfig(
        algo=str(point.get("algo", sweep.algo)), data=dataset, out=str(out),
        seed=int(point.get("seed", 0)), progress=False, existing=continuing(out),
        eval_map=str(point.get("map", "town03")), eval_vehicles=int(point.get("vehicles", 40)),
        **sweep.train,
    )

    reported = [latest_step(out)]

    def report(step: int, algorithm: Any, line: dict[str, float]) -> None:
        del algorithm
        if sweep.metric not in line:
            return
        newest = latest_step(out)
        if newest <= reported[0]:
            tune.report({**line, "step": step})
            return
        reported[0] = newest
        with tempfile.TemporaryDirectory() as folder:  # Tune copies it to its storage
            tune.report({**line, "step": step},
                        checkpoint=tune.Checkpoint.from_directory(
                            trial_checkpoint(out, newest, Path(folder))))

    tags = {"sweep": sweep.name, "trial": trial, "trial_id": context.get_trial_id(),
            "ray_node_id": ray.get_runtime_context().get_node_id(), "pid": os.getpid(),
            **{f"grid.{k}": v for k, v in point.items()}}
    if "row" in point:
        tags["ablation_row"] = point["row"]
    # tune.report may not return (ASHA stops the trial there), so the line must reach MLflow
    # first: train_tracked runs its MLflow hook before these hooks.
    with exit_when_stalled(out, sweep.stall_timeout):  # Tune waits on a hung trial forever
        train_tracked(train, algorithm_config(sweep, point, sampled), tracking,
                      hooks=[report], tags=tags, name=trial_run_name(sweep, point, sampled))


def trial_run_name(sweep: Sweep, point: Mapping[str, Any], sampled: Mapping[str, Any]) -> str:
    """A trial's MLflow run name: the sweep, then its grid point and searched values
    (`row=E seed=0 eta=0.3`), so that trials tell apart in the dashboard's compare view."""
    values = {**point, **sampled}
    shown = " ".join(f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}"
                     for key, value in values.items())
    return f"{sweep.name} {shown}".strip()


def latest_step(out: Path) -> int:
    """The newest step checkpoint of a trial's run directory (0: none)."""
    from didrive.platform.train import step_checkpoints

    found = step_checkpoints(out)
    return found[-1][0] if found else 0


def trial_checkpoint(out: Path, step: int, folder: Path) -> Path:
    """A Tune checkpoint of a trial: its step checkpoint and the metrics lines so far, all a
    resume needs (`didrive train`'s own format, so the trial resumes through `--resume`)."""
    from didrive.platform.train import METRICS_NAME

    shutil.copy2(out / "checkpoints" / f"step_{step}.pt", folder / f"step_{step}.pt")
    shutil.copy2(out / METRICS_NAME, folder / METRICS_NAME)
    return folder


def restore_trial_checkpoint(folder: Path, out: Path) -> int:
    """Put a Tune checkpoint's step file and metrics back into the trial's run directory
    where they are newer than what it holds (a retry on another node finds none of its own),
    so that the training resumes from it; returns the step restored (0: nothing newer)."""
    from didrive.platform.train import METRICS_NAME

    steps = sorted(int(p.stem[5:]) for p in folder.glob("step_*.pt") if p.stem[5:].isdigit())
    if not steps or steps[-1] <= latest_step(out):
        return 0
    step = steps[-1]
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    shutil.copy2(folder / f"step_{step}.pt", out / "checkpoints" / f"step_{step}.pt")
    shutil.copy2(folder / METRICS_NAME, out / METRICS_NAME)
    return step


@dataclass
class SweepResult:
    name: str
    trials: int
    finished: int
    best: dict[str, Any]
    parent_run_id: str
    out: Path


def run_sweep(
    sweep: Sweep,
    out: Path,
    tracking: TrackingConfig,
    *,
    address: str | None = None,
    resume: bool = False,
    max_concurrent: int | None = None,
) -> SweepResult:
    """Run (or with `resume`, continue) a sweep; results under out/<name>/."""
    import ray
    from ray import tune

    from didrive.platform.raycluster import check_cpus_fit, init_ray

    root = (Path(out) / sweep.name).resolve()
    root.mkdir(parents=True, exist_ok=True)
    state_path = root / SWEEP_STATE
    state = _read_state(state_path)
    if resume and not state:
        raise SweepError(f"--resume: {root} holds no sweep to continue")
    # the run-folder policy (runfolder.py); a sweep has no --overwrite: Tune's own state
    # beside the trials' folders is not one file to delete
    claim(root, "resume" if resume else "refuse", SWEEP_STATE if state else None, "sweep",
          f"sweep {sweep.name!r}")
    if resume:
        check_plan(state, sweep, state_path)
    tracking = tracking.resolved()  # trials run in Tune's per-trial working directories
    # Tune saves its experiment state on a timer ("auto": rarely, for cheap trials); a driver
    # killed between saves would redo trials that had finished. Save at most every 2 s.
    os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", "2")
    # Tune's own Ctrl-C handler stops the trials and returns from fit() as if the sweep were
    # done; without it Ctrl-C raises here like SIGTERM, and the runs end KILLED.
    os.environ.setdefault("TUNE_DISABLE_SIGINT_HANDLER", "1")
    started_ray = init_ray(address, os.cpu_count() or 1)
    try:
        check_cpus_fit(int(trial_resources(sweep)["cpu"]), "train.threads")
        dataset = _dataset(sweep, root)
        parent_tracking = TrackingConfig(tracking.uri, tracking.experiment)
        with sweep_parent_run(parent_tracking, sweep, state, state_path) as parent:
            child = TrackingConfig(tracking.uri, tracking.experiment, parent.run_id)
            if resume:
                end_running_children(child, parent.run_id, "FAILED", "interrupted",
                                      "driver killed; trial rerun on resume")
            trainable = tune.with_resources(
                tune.with_parameters(run_trial, sweep=sweep, dataset=str(dataset),
                                     root=str(root), tracking=child),
                trial_resources(sweep),
            )
            experiment = root / "tune"
            if resume and tune.Tuner.can_restore(str(experiment)):
                tuner = tune.Tuner.restore(str(experiment), trainable, resume_errored=True)
            else:
                tuner = tune.Tuner(
                    trainable,
                    param_space=_tune_space(sweep),
                    tune_config=tune.TuneConfig(
                        metric=sweep.metric, mode=sweep.mode, num_samples=sweep.num_samples,
                        search_alg=_searcher(sweep), scheduler=_scheduler(sweep),
                        max_concurrent_trials=max_concurrent,
                    ),
                    run_config=tune.RunConfig(
                        name="tune", storage_path=str(root),
                        failure_config=tune.FailureConfig(max_failures=sweep.max_failures),
                        checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
                        callbacks=[trial_run_states(child, bool(sweep.scheduler))],
                        verbose=0,
                    ),
                )
            try:
                grid = tuner.fit()
            except BaseException as error:
                end_running_children(child, parent.run_id, run_status(error), "interrupted",
                                      f"the sweep's driver stopped: {type(error).__name__}")
                raise
            end_running_children(child, parent.run_id, "FAILED", "lost",
                                  "the trial ended without ending its run")
            trials = [grid[index] for index in range(len(grid))]  # ResultGrid is not typed iterable
            finished = [r for r in trials if r.error is None and r.metrics]
            best = _best(grid, sweep)
            parent.log_metrics({"trials": len(grid), "finished_trials": len(finished),
                                **({f"best/{sweep.metric}": best["metric"]} if best else {})},
                               step=0)
            results = write_json_atomic(root / "results.json", {"best": best, "trials": [
                {"config": r.config, "metric": (r.metrics or {}).get(sweep.metric),
                 "error": str(r.error) if r.error else None} for r in trials]}, indent=2,
                default=str)
            parent.log_artifact(results)
            if best:
                parent.set_tags({"best_config": json.dumps(best["config"], default=str)})
    finally:
        if started_ray:
            ray.shutdown()
    return SweepResult(sweep.name, len(grid), len(finished), best, parent.run_id, root)


def _best(grid: Any, sweep: Sweep) -> dict[str, Any]:
    try:
        result = grid.get_best_result(metric=sweep.metric, mode=sweep.mode)
    except (RuntimeError, ValueError):
        return {}
    if result.metrics is None or sweep.metric not in result.metrics:
        return {}
    return {"config": result.config, "metric": float(result.metrics[sweep.metric])}


def _searcher(sweep: Sweep) -> Any:
    if sweep.searcher == "optuna":
        from ray.tune.search.optuna import OptunaSearch

        return OptunaSearch()
    return None


def _scheduler(sweep: Sweep) -> Any:
    asha = asha_config(sweep)
    if asha is None:
        return None
    from ray.tune.schedulers import ASHAScheduler

    return ASHAScheduler(time_attr="training_iteration", **asdict(asha))


def _dataset(sweep: Sweep, root: Path) -> Path:
    """The sweep's dataset as an absolute path (relative: to the working directory here)."""
    if "path" in sweep.data:
        path = Path(sweep.data["path"]).resolve()
        if not path.exists():
            raise SweepError(f"{sweep.path}: data.path {path} does not exist")
        return path
    from didrive.platform.collect import CollectConfig, RunOptions, collect

    target = root / "dataset"
    config = CollectConfig.from_dict(dict(sweep.data["collect"]))
    existing = "resume" if (target / "manifest.json").exists() else "refuse"
    collect(config, target, RunOptions(workers=min(2, os.cpu_count() or 1), existing=existing,
                                       progress=False))
    return target


@contextmanager
def sweep_parent_run(
    tracking: TrackingConfig, sweep: Sweep, state: dict[str, Any], state_path: Path
) -> Iterator[TrackedRun]:
    """The sweep's parent run: a new one (recorded in sweep.json), or on resume the recorded one
    re-opened. Either way it ends with the status of how the sweep ended (`ending_run`)."""
    from mlflow import MlflowClient

    if not state.get("parent_run_id"):
        params = flatten({"sweep": {k: v for k, v in sweep.raw.items() if k != "description"}})
        tags = {"sweep": sweep.name, "sweep_file": str(sweep.path)}
        with tracked_run(tracking, "sweep", f"sweep-{sweep.name}", params, tags) as run:
            write_json_atomic(state_path, {"parent_run_id": run.run_id, "sweep": sweep.name,
                                           "plan": sweep_plan(sweep)}, indent=1, sort_keys=True)
            yield run
        return
    client = MlflowClient(tracking_uri=tracking.resolved_uri())
    recorded = client.get_run(state["parent_run_id"])
    client.update_run(recorded.info.run_id, status="RUNNING")
    handle = TrackedRun(client, recorded.info.run_id, recorded.info.experiment_id)
    with ending_run(handle):
        yield handle


def sweep_plan(sweep: Sweep) -> dict[str, Any]:
    """What a resume must continue: the sweep file with its size applied (no description), and
    the dataset path made absolute."""
    plan = {k: copy.deepcopy(v) for k, v in sweep.raw.items() if k != "description"}
    if "path" in sweep.data:
        plan["data"] = {**plan.get("data", {}), "path": str(Path(sweep.data["path"]).resolve())}
    return json.loads(json.dumps(plan, default=str))


def _read_state(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        state = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise SweepError(f"{path}: unreadable sweep state ({error})") from None
    if not isinstance(state, dict):
        raise SweepError(f"{path}: sweep state must be a JSON object")
    return state


def check_plan(state: dict[str, Any], sweep: Sweep, state_path: Path) -> None:
    """RunFolderError naming the fields where this sweep differs from the recorded plan
    (runfolder.check_same_plan). A sweep.json from before plans were recorded has nothing to
    compare and is continued."""
    if "plan" in state:
        check_same_plan(state_path.parent, f"sweep {sweep.name!r} of another sweep file or "
                        "--size", flatten(state["plan"]), flatten(sweep_plan(sweep)),
                        otherwise="use another --out")


def trial_run_states(tracking: TrackingConfig, scheduled: bool) -> Any:
    """A Tune callback (run in the driver) that ends the MLflow runs a trial process could not
    end itself, with the status of what happened to it.

    A trial that errored or whose process died (out of memory, its node lost) is FAILED, also
    when Tune retries it (the retry is a new run). A trial Tune completed while its run is still
    RUNNING was stopped from outside: by the scheduler (`scheduled`: FINISHED, stopped_early),
    otherwise FAILED. A trial that ends by itself has already ended its run.
    """
    from ray import tune

    class TrialRunStates(tune.Callback):
        def on_trial_recover(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            self._end(trial, "FAILED", "failure", f"retried: {_trial_error(trial)}")

        def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            self._end(trial, "FAILED", "failure", _trial_error(trial))

        def on_trial_complete(
            self, iteration: int, trials: list, trial: Any, **info: Any
        ) -> None:
            if scheduled:
                self._end(trial, "FINISHED", "stopped_early", "true")
            else:
                self._end(trial, "FAILED", "failure", "stopped from outside the trial")

        def _end(self, trial: Any, status: str, tag: str, note: str) -> None:
            assert tracking.parent_run_id is not None
            end_running_children(tracking, tracking.parent_run_id, status, tag, note,
                                  {"trial_id": trial.trial_id})

    return TrialRunStates()


def _trial_error(trial: Any) -> str:
    """The first line of Tune's record of a trial's error ('unknown error' without one)."""
    path = getattr(trial, "error_file", None)
    try:
        text = Path(path).read_text() if path else ""
    except OSError:
        text = ""
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1][:500] if lines else "unknown error"
