"""The supervisor on a real local Ray: an attempt that hangs past its deadline is ended (its actor
killed and replaced, or its task cancelled) and the item rerun; a worker killed under an item
loses nothing and duplicates nothing; an item that fails every attempt is given up with its
attempts; restarts are not counted among the attempts; actors that cannot start stop the run.
Each item's faults are planned by (item, attempt), so no test depends on timing but the hang."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import ray
import ray.cloudpickle

from didrive.platform.raycluster import init_ray
from didrive.platform.supervisor import (
    Actors,
    After,
    Failure,
    Retry,
    StartError,
    Supervisor,
)

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
"""Ray's workers cannot import this module (tests/ is not on their path): `act` and the test
actor travel by value."""

ITEMS = ["a", "b", "c", "d"]
Faults = dict[tuple[str, int], str]
"""(item, attempt) -> "hang" (sleep an hour), "exit" (os._exit), "raise" or "kill" (sleep an
hour, and the test kills the actor with ray.kill once the item runs)."""


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    started = init_ray(None, 2)
    yield
    if started:
        ray.shutdown()


def act(item: str, attempt: int, faults: Faults, marker: str) -> tuple[str, int, int]:
    """An item's work: its planned fault, else (item, attempt, pid)."""
    fault = faults.get((item, attempt))
    if fault in ("hang", "exit", "kill"):
        with open(marker, "a") as log:
            log.write(f"{os.getpid()} {fault} {item} {attempt}\n")
        if fault != "exit":
            time.sleep(3600.0)
        os._exit(1)
    if fault == "raise":
        raise ValueError(f"{item} refuses on attempt {attempt}")
    return item, attempt, os.getpid()


@ray.remote(num_cpus=0, max_restarts=0, max_task_retries=0)
class Worker:
    def ready(self, fail: bool = False) -> int:
        if fail:
            raise RuntimeError("cannot start")
        return os.getpid()

    def run(self, item: str, attempt: int, faults: Faults, marker: str) -> tuple[str, int, int]:
        return act(item, attempt, faults, marker)


task = ray.remote(num_cpus=0, max_retries=0)(act)


@dataclass
class Recorder:
    """A driver's part (`supervisor.Work`) that records everything it hears."""

    faults: Faults
    marker: str
    timeout: float = 60.0
    results: list[tuple[str, int, int]] = field(default_factory=list)
    failures: list[Failure[str]] = field(default_factory=list)
    to_kill: list[Any] = field(default_factory=list)

    def submit(self, actor: Any, item: str, attempt: int) -> Any:
        if actor is None:
            return task.remote(item, attempt, self.faults, self.marker)
        if self.faults.get((item, attempt)) == "kill":
            self.to_kill.append(actor)
        return actor.run.remote(item, attempt, self.faults, self.marker)

    def deadline(self, item: str, attempt: int, now: float) -> After:
        return After(self.timeout, now)

    def done(self, item: str, result: tuple[str, int, int]) -> None:
        self.results.append(result)

    def failed(self, failure: Failure[str]) -> None:
        self.failures.append(failure)

    def waited(self, running: list[str]) -> None:
        if self.to_kill and Path(self.marker).exists():  # the item runs: kill its actor now
            ray.kill(self.to_kill.pop(), no_restart=True)


def pool(count: int = 2, fail: bool = False, start_timeout: float = 60.0) -> Actors:
    return Actors(count, Worker.remote, lambda actor: actor.ready.remote(fail), start_timeout)


def summary(failures: list[Failure[str]]) -> list[tuple[Any, ...]]:
    return [(f.item, f.attempt, f.cause, f.restart, f.final) for f in failures]


def finished(recorder: Recorder) -> list[str]:
    return sorted(item for item, _, _ in recorder.results)


def fired(marker: Path) -> list[list[str]]:
    return [line.split() for line in marker.read_text().splitlines()]


def wait_dead(pid: int, limit: float = 15.0) -> bool:
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError):
            return True
        if state == "Z":
            return True
        time.sleep(0.1)
    return False


@pytest.mark.parametrize("actors", [True, False], ids=["actor", "task"])
def test_an_attempt_past_its_deadline_is_ended_and_the_item_rerun_once(
    local_ray: None, tmp_path: Path, actors: bool
) -> None:
    marker = tmp_path / "fired"
    # 15 s: longer than a task worker takes to start on a loaded 2-core host
    recorder = Recorder({("b", 1): "hang"}, str(marker), timeout=15.0)
    started = time.monotonic()
    Supervisor(recorder, Retry(), pool() if actors else None, wait_s=0.2).run(ITEMS)
    assert time.monotonic() - started < 60, "the hang was waited out"
    assert finished(recorder) == ITEMS  # each once
    assert summary(recorder.failures) == [("b", 1, "expired", False, False)]
    assert recorder.failures[0].why == "no result after 15 s"
    ((hung_pid, *_),) = fired(marker)
    assert wait_dead(int(hung_pid)), "the hung worker was not killed"
    (rerun,) = [r for r in recorder.results if r[0] == "b"]
    assert rerun[1] == 2 and rerun[2] != int(hung_pid)


@pytest.mark.parametrize("fault, restarts", [("exit", 0), ("kill", 0), ("exit", 1)])
def test_an_actor_killed_under_an_item_loses_and_duplicates_nothing(
    local_ray: None, tmp_path: Path, fault: str, restarts: int
) -> None:
    recorder = Recorder({("c", 1): fault}, str(tmp_path / "fired"))
    supervisor = Supervisor(recorder, Retry(restarts=restarts), pool(), wait_s=0.2)
    supervisor.run(ITEMS)
    assert finished(recorder) == ITEMS
    # with a restart left the death is a restart, else a failed attempt; the item is rerun
    assert summary(recorder.failures) == [("c", 1, "died", restarts > 0, False)]
    assert recorder.failures[0].why.startswith("ActorDiedError")
    assert [r[1] for r in recorder.results if r[0] == "c"] == [2]


def test_an_item_that_fails_every_attempt_is_given_up_with_its_attempts(
    local_ray: None, tmp_path: Path
) -> None:
    """Raising three times: three failed attempts, the last final; the other items finish.
    Dying on each attempt with one restart: the first death is a restart, then two failed
    attempts, so the item is given up on its third submission."""
    raising = Recorder({("b", n): "raise" for n in (1, 2, 3)}, str(tmp_path / "raise"))
    Supervisor(raising, Retry(attempts=3), pool(), wait_s=0.2).run(ITEMS)
    assert finished(raising) == ["a", "c", "d"]
    assert summary(raising.failures) == [("b", 1, "raised", False, False),
                                         ("b", 2, "raised", False, False),
                                         ("b", 3, "raised", False, True)]
    assert raising.failures[-1].why == "b refuses on attempt 3"

    dying = Recorder({("a", n): "exit" for n in (1, 2, 3)}, str(tmp_path / "exit"))
    Supervisor(dying, Retry(attempts=2, restarts=1), pool(), wait_s=0.2).run(ITEMS)
    assert finished(dying) == ["b", "c", "d"]
    assert summary(dying.failures) == [("a", 1, "died", True, False),
                                       ("a", 2, "died", False, False),
                                       ("a", 3, "died", False, True)]
    assert len(fired(tmp_path / "exit")) == 3


def test_an_error_that_would_raise_again_is_given_up_at_once(
    local_ray: None, tmp_path: Path
) -> None:
    recorder = Recorder({("d", 1): "raise"}, str(tmp_path / "fired"))
    Supervisor(recorder, Retry(raised=False), None, wait_s=0.2).run(ITEMS)
    assert finished(recorder) == ["a", "b", "c"]
    assert summary(recorder.failures) == [("d", 1, "raised", False, True)]


def test_actors_that_cannot_start_stop_the_run_after_the_start_budget(
    local_ray: None, tmp_path: Path
) -> None:
    recorder = Recorder({}, str(tmp_path / "fired"))
    with pytest.raises(StartError, match="failed to start 3 times; last: cannot start"):
        Supervisor(recorder, Retry(starts=3), pool(fail=True), wait_s=0.2).run(ITEMS)
    assert [(f.item, f.attempt, f.cause, f.final) for f in recorder.failures] == [
        (None, 1, "raised", False), (None, 2, "raised", False), (None, 3, "raised", True)]
    assert recorder.results == []

    slow = Recorder({}, str(tmp_path / "fired"))
    with pytest.raises(StartError, match=r"not ready after 0\.001 s") as raised:
        Supervisor(slow, Retry(), pool(start_timeout=1e-3), wait_s=0.2).run(ITEMS)
    assert raised.value.failure.cause == "expired"


def test_the_retry_policy_is_checked() -> None:
    with pytest.raises(ValueError, match="retry: attempts"):
        Retry(attempts=0)
    with pytest.raises(ValueError, match="retry: attempts"):
        Retry(restarts=-1)
