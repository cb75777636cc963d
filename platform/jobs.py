"""Training jobs as Ray tasks, waited on with a bound: a job that stops making progress is
cancelled and submitted again.

A job has started once its task wrote `task.json` into its run directory (first thing, before
the dataset loads). From then on it makes progress by writing there: a metrics line, a step
checkpoint, the final checkpoint. A started job that changes nothing there for
`stall_seconds` is taken as hung (a deadlocked process, a stuck file-system mount): its task
is cancelled with `force=True`, which kills its worker process; its MLflow run, which that
process can no longer end, ends FAILED tagged `stalled`; and it is submitted again, resuming
from its latest step checkpoint (`train.continuing`). A job that stalls `attempts` times stops
the stage with `StalledJobError`, naming it. A job not started yet (waiting for a CPU or a node) is
not judged. A job whose worker or node dies is submitted again the same way, the first
`restarts` times as a restart (not an attempt); a job whose code raises stops the stage with
its error. `JobWatch` is the supervisor's work for jobs (`platform/supervisor.py`, task mode):
the tasks are submitted with `max_retries=0`, so that retry policy is the only one.

The clock is the driver's: a change is timed when the driver sees it, so the nodes' clocks and
the storage's timestamps need not agree with the driver's.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from didrive.data.atomic import write_text_atomic

if TYPE_CHECKING:
    from didrive.platform.supervisor import Failure

# Lazy (docs/notes/architecture-imports.md): ray (and the supervisor, which imports it), which the
# stall watch of a training process does not need.

STARTED_NAME = "task.json"
"""Written by a job's task as it starts: attempt, host, process id, time."""
STALL_SECONDS = 1800.0
"""Default bound on a started job's silence: several times the longest silence of a healthy job
(a logging interval plus a curve evaluation), measured in docs/notes/reliability.md."""
STALL_ATTEMPTS = 3
"""Attempts per job, the first included, before a stall stops the stage."""
RESTARTS = 1
"""Deaths of a job's worker (or node) rerun as restarts, not counted among its attempts."""


class StalledJobError(RuntimeError):
    """A training job made no progress within its bound on every attempt."""


@dataclass
class Job:
    """One training job: `submit(attempt)` starts its task (attempt 1 first) and returns the
    task's ObjectRef, whose value is the job's result."""

    label: str
    run_dir: Path
    submit: Callable[[int], Any]


@dataclass
class Silence:
    """How long a run directory has gone unchanged (`activity`), timed by this process's
    clock from the first look."""

    run_dir: Path
    seen: tuple[int, int] | None = None
    since: float = 0.0

    def seconds(self, now: float) -> float:
        current = activity(self.run_dir)
        if current != self.seen:
            self.seen, self.since = current, now
        return now - self.since


@dataclass
class Stall:
    """An attempt's deadline (`supervisor.Deadline`): hung once started and silent for
    `seconds`."""

    run_dir: Path
    attempt: int
    seconds: float
    silence: Silence

    def overdue(self, now: float) -> str | None:
        if started_attempt(self.run_dir) != self.attempt:
            return None  # queued, or the task of an earlier attempt is still being killed
        silent = self.silence.seconds(now)
        return f"no progress for {silent:.0f} s" if silent > self.seconds else None


def mark_started(run_dir: Path, attempt: int) -> None:
    """The task's first act: `task.json` says this attempt runs, where and since when."""
    run_dir.mkdir(parents=True, exist_ok=True)
    facts = {"attempt": attempt, "host": socket.gethostname(), "pid": os.getpid(),
             "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    write_text_atomic(run_dir / STARTED_NAME, json.dumps(facts) + "\n")


def started_attempt(run_dir: Path) -> int | None:
    """The attempt `task.json` names (None: no task of this job has started)."""
    try:
        return int(json.loads((run_dir / STARTED_NAME).read_text())["attempt"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def activity(run_dir: Path) -> tuple[int, int]:
    """(newest mtime in ns, total size) of the files in the run directory and one level below
    (`checkpoints/`): any metrics line or checkpoint written changes it."""
    newest, size = 0, 0
    for folder in (run_dir, run_dir / "checkpoints"):
        try:
            entries = list(os.scandir(folder))
        except OSError:
            continue
        for entry in entries:
            try:
                if entry.is_file():
                    stat = entry.stat()
                    newest, size = max(newest, stat.st_mtime_ns), size + stat.st_size
            except OSError:
                continue  # replaced while we looked (an atomic write)
    return newest, size


@dataclass
class JobWatch:
    """Waits on jobs' tasks; see the module docstring. `on_stall(job, attempt, why)` runs for
    each cancelled attempt (the pipeline ends its MLflow run there); `report(labels)` runs every
    `report_seconds` with the unfinished jobs."""

    stall_seconds: float = STALL_SECONDS
    attempts: int = STALL_ATTEMPTS
    report_seconds: float = 60.0
    say: Callable[[str], None] = print
    on_stall: Callable[[Job, int, str], None] = lambda job, attempt, why: None
    report: Callable[[list[str]], None] = lambda labels: None
    clock: Callable[[], float] = time.monotonic
    restarts: int = RESTARTS
    results: dict[str, Any] = field(default_factory=dict, init=False)
    last_report: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if not self.stall_seconds > 0:
            raise ValueError(f"--stall-timeout: must be > 0 seconds, got {self.stall_seconds!r}")
        if self.attempts < 1:
            raise ValueError(f"stall attempts: must be >= 1, got {self.attempts}")

    def run(self, jobs: Sequence[Job]) -> dict[str, Any]:
        """Every job's result, by label."""
        from didrive.platform.supervisor import Retry, Supervisor

        self.results, self.last_report = {}, self.clock()
        retry = Retry(attempts=self.attempts, restarts=self.restarts, raised=False)
        poll = min(self.report_seconds, self.stall_seconds / 4)
        Supervisor(self, retry, wait_s=poll, clock=self.clock).run(jobs)
        return self.results

    def submit(self, actor: None, job: Job, attempt: int) -> Any:
        return job.submit(attempt)

    def deadline(self, job: Job, attempt: int, now: float) -> Stall:
        return Stall(job.run_dir, attempt, self.stall_seconds, Silence(job.run_dir))

    def done(self, job: Job, result: Any) -> None:
        self.results[job.label] = result
        self.say(f"trained {job.label}: {result}")

    def waited(self, running: list[Job]) -> None:
        if running and self.clock() - self.last_report >= self.report_seconds:
            self.report(sorted(job.label for job in running))
            self.last_report = self.clock()

    def failed(self, failure: Failure[Job]) -> None:
        """A stall ends its MLflow run and reruns the job, or stops the stage after `attempts`;
        an error the job raised stops it at once."""
        job, attempt, why = failure.item, failure.attempt, failure.why
        assert job is not None  # no actors, no starts
        if failure.cause == "expired":
            self.on_stall(job, attempt, why)
        if failure.final and failure.error is not None:
            raise failure.error
        if failure.final:
            raise StalledJobError(
                f"training {job.label}: {why} on each of {attempt} attempts (run "
                f"directory {job.run_dir}); its checkpoints are kept: rerun the same command "
                "to continue")
        what = "cancelled" if failure.cause == "expired" else "lost"
        self.say(f"training {job.label}: {why}; {what} attempt {attempt}, resuming it from its "
                 "latest checkpoint")


STALLED_EXIT = 75
"""Exit status of a process `exit_when_stalled` ended (EX_TEMPFAIL: try again)."""


@contextmanager
def exit_when_stalled(run_dir: Path, stall_seconds: float = STALL_SECONDS) -> Iterator[None]:
    """For a process whose supervisor waits on it without a bound (a Tune trial: Tune waits on
    its actor as long as it lives): a watchdog thread ends the process with STALLED_EXIT when
    the run directory has not changed for `stall_seconds`, so that the supervisor's retry
    (the sweep's `max_failures`) continues from the latest checkpoint. It exits with
    `os._exit`: a hung main thread would never see an exception."""
    if not stall_seconds > 0:
        raise ValueError(f"stall_timeout: must be > 0 seconds, got {stall_seconds!r}")
    stop = threading.Event()

    silence = Silence(run_dir)
    silence.seconds(time.monotonic())

    def watch() -> None:
        while not stop.wait(min(30.0, stall_seconds / 4)):
            silent = silence.seconds(time.monotonic())
            if silent > stall_seconds:
                print(f"didrive: {run_dir}: no progress for {silent:.0f} s; ending this "
                      "process so that it is retried from its latest checkpoint",
                      file=sys.stderr, flush=True)
                os._exit(STALLED_EXIT)

    watcher = threading.Thread(target=watch, name="stall-watch", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        stop.set()
        watcher.join()


@dataclass(frozen=True)
class TrainFault:
    """Test hook (`faults.inject`): the job `label`'s task hangs (sleeps `hang_seconds`) at its
    first metrics line at or past `at_step`, the first `times` times (counted as lines appended
    to `marker`)."""

    label: str
    at_step: int
    marker: str
    times: int = 1
    hang_seconds: float = 3600.0

    def hook(self) -> Callable[[int, Any, dict[str, float]], None]:
        def hang(step: int, algorithm: Any, line: dict[str, float]) -> None:
            del algorithm, line
            marker = Path(self.marker)
            fired = len(marker.read_text().splitlines()) if marker.exists() else 0
            if step >= self.at_step and fired < self.times:
                with open(marker, "a") as log:
                    log.write(f"{step}\n")
                time.sleep(self.hang_seconds)

        return hang
