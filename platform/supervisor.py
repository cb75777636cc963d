"""One supervisor for the platform's Ray work: collection shards, evaluation groups, training jobs.

A driver hands the supervisor its work items and a `Work` (how to submit an item, its deadline,
what to do with a result or a failure). With `Actors`, the items run on a pool of actors: each
actor is started with a ready call under a start deadline and is given one item at a time (a
pool may outlive one run: `Actors.given` are live actors of an earlier run, made ready by the
same call, and `Actors.keep` takes the healthy ones back at the end; evaluate's EvaluatorPool). With
no `Actors`, every item is a Ray task of its own, all submitted at once (Ray queues them on the
cluster's resources). The loop is one bounded `ray.wait` after another; after each, every result
that came is handed to the driver and every attempt past its deadline is ended: its actor is
killed (`ray.kill`) and replaced by a fresh one, or its task cancelled (`ray.cancel(force=True)`,
which kills the worker process). An actor or worker that dies under an item is replaced the same
way. The item then goes back to the front of the queue, or is given up (`Retry`).

Retry policy: ours, not Ray's. Every actor the drivers start has `max_restarts=0,
max_task_retries=0` and the training task `max_retries=0`: Ray restarts nothing and retries
nothing, and every retry is the supervisor's, counted per item. Why ours:

- A hung actor or task is invisible to Ray (it is alive), so the supervisor must kill and
  replace on a deadline anyway; Ray's restarts underneath were a second retry layer, whose
  attempts the drivers' counts and reports did not see.
- A restart by Ray reruns only the actor's constructor, not the supervisor's ready call (the
  evaluators' warm-up and compiled graphs, the collectors' worlds), so the retried item paid for
  them on the clock; a replacement started here is ready before it is given work.
- Ray warns about every restartable actor whose constructor takes an object-store argument
  (ray-project/ray#53727; each evaluator gets its policy that way), a warning printed by every
  evaluation while Ray's restarts were on.

The policy (`Retry`) has three parts. An item whose worker died is rerun as a *restart* the first
`restarts` times: a process killed now and then (the OOM killer, a lost node) is expected, so
such a rerun is not a failed attempt and the drivers do not list it among their failures (what
Ray's restarts gave them before). Every other failure is a *failed attempt*: an attempt past its
deadline, a death beyond the restarts, an error the item raised (rerun only if `raised`; an
evaluation's episode that raises would raise again). After `attempts` failed attempts the item is
given up: the driver hears it (`Failure.final`) and stops the run or reports the item, as is its
own business. Actor starts are budgeted apart (`starts`): past it the run stops with StartError.

Attempt numbers are the item's submissions, 1 first, restarts included, so a task that writes its
attempt (`jobs.mark_started`) and the driver's messages count the same way.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Literal, Protocol, TypeVar

import ray
from ray.exceptions import RayError, RayTaskError

Item = TypeVar("Item")
Cause = Literal["died", "expired", "raised"]
"""Why an attempt ended without a result: its worker died, it ran past its deadline (or an actor
was not ready in time), or the item's code raised."""


@dataclass(frozen=True)
class Retry:
    """The one retry policy (module docstring)."""

    attempts: int = 3
    """Failed attempts of one item before it is given up."""
    restarts: int = 0
    """Deaths of an item's worker rerun as restarts, not counted in `attempts`."""
    raised: bool = True
    """Whether an item whose code raised is run again (False: given up at once)."""
    starts: int = 1
    """Failed actor starts, in all, before the run stops with StartError."""

    def __post_init__(self) -> None:
        if self.attempts < 1 or self.restarts < 0 or self.starts < 1:
            raise ValueError(f"retry: attempts and starts must be >= 1 and restarts >= 0, "
                             f"got {self}")


@dataclass(frozen=True)
class Failure(Generic[Item]):
    """An attempt that ended without a result, as the driver hears of it."""

    item: Item | None
    """None: an actor's start failed."""
    attempt: int
    """The item's submission (1 first), or for a start the count of failed starts so far."""
    cause: Cause
    why: str
    """One line for the driver's messages."""
    error: BaseException | None = None
    restart: bool = False
    """The item is rerun as a restart (not a failed attempt)."""
    final: bool = False
    """The item is given up (or, for a start, the run stops)."""


class Deadline(Protocol):
    """When an attempt is taken as hung."""

    def overdue(self, now: float) -> str | None:
        """Why the attempt is hung at `now` (the supervisor's clock), or None while it is not."""
        ...


@dataclass(frozen=True)
class After:
    """A fixed bound from the submission: the attempt is hung `seconds` after `since`."""

    seconds: float
    since: float
    says: str = "no result after {:g} s"

    def overdue(self, now: float) -> str | None:
        return self.says.format(self.seconds) if now - self.since > self.seconds else None


class Work(Protocol[Item]):
    """What a driver tells the supervisor about its items. Any method may raise to stop the run
    (the supervisor then stops every actor and task of it)."""

    def submit(self, actor: Any, item: Item, attempt: int) -> Any:
        """Start `item` on `actor` (None without `Actors`); the ObjectRef of its result."""
        ...

    def deadline(self, item: Item, attempt: int, now: float) -> Deadline:
        """The bound of an attempt submitted at `now`."""
        ...

    def done(self, item: Item, result: Any) -> None:
        """An item's result (each item once)."""
        ...

    def failed(self, failure: Failure[Item]) -> None:
        """An attempt (or an actor's start) that ended without a result."""
        ...

    def waited(self, running: list[Item]) -> None:
        """After every wait, with the items running now (progress reports)."""
        ...


@dataclass(frozen=True)
class Actors:
    """The actor pool: `count` actors, each ready once `ready(actor)`'s ref has a value."""

    count: int
    new: Callable[[], Any]
    """A fresh actor (Ray's restarts off: max_restarts=0, max_task_retries=0)."""
    ready: Callable[[Any], Any]
    start_timeout: float
    """Seconds from an actor's creation (or, for a given one, its ready call) to its ready
    call's value."""
    given: tuple[Any, ...] = ()
    """Live actors to use before starting new ones (an earlier run's, kept by `keep`): each
    is made ready by the same call, under the same deadline, and replaced as a new one is."""
    keep: Callable[[list[Any]], None] | None = None
    """Where the run's healthy actors go when it ends (its idle ones and the given ones it did
    not need); None: killed with the rest."""


class StartError(RuntimeError):
    """Actors failed to start `Retry.starts` times; `failure` is the last."""

    def __init__(self, failure: Failure[Any]) -> None:
        super().__init__(f"actors failed to start {failure.attempt} times; last: {failure.why}")
        self.failure = failure


def error_line(error: BaseException) -> str:
    """The last line of an error's text (for a task's error, of the error it raised)."""
    text = str(getattr(error, "cause", None) or error).strip().splitlines()
    return text[-1] if text else type(error).__name__


def _ended(error: RayError) -> tuple[Cause, str]:
    if isinstance(error, RayTaskError):
        return "raised", error_line(error)
    return "died", f"{type(error).__name__}: {error_line(error)}"


@dataclass
class _Entry(Generic[Item]):
    item: Item
    attempt: int = 0
    failed: int = 0
    restarts: int = 0


@dataclass
class _Running(Generic[Item]):
    entry: _Entry[Item]
    actor: Any
    deadline: Deadline


class Supervisor(Generic[Item]):
    """Runs items to their results under `retry`; see the module docstring."""

    def __init__(self, work: Work[Item], retry: Retry, actors: Actors | None = None, *,
                 wait_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.work, self.retry, self.actors, self.wait_s, self.clock = (
            work, retry, actors, wait_s, clock)
        self.queue: deque[_Entry[Item]] = deque()
        """The next item first; a retried one goes back there."""
        self.running: dict[Any, _Running[Item]] = {}
        self.starting: dict[Any, tuple[Any, float]] = {}
        """ready ref -> (actor, deadline) of actors not ready yet."""
        self.idle: list[Any] = []
        self.idle_spare: list[Any] = []
        """Given actors this run does not need: handed back untouched."""
        self.start_failures = 0
        self.seconds = 0.0
        """From the first actors ready (or the first submission) to the last result."""

    def run(self, items: Sequence[Item]) -> None:
        """Every item to a result or given up; then every actor and task of the run stopped."""
        self.queue.extend(_Entry(item) for item in items)
        try:
            if self.actors is not None:
                wanted = min(self.actors.count, len(self.queue))
                given = list(self.actors.given)
                self.idle_spare = given[wanted:]
                for actor in given[:wanted]:
                    self._make_ready(actor)
                for _ in range(wanted - len(given[:wanted])):
                    self._start_actor()
            while self.starting:  # timing starts with ready actors
                self._step()
            started = self.clock()
            while self.queue or self.running:
                self._fill()
                self._step()
            self.seconds = self.clock() - started
        finally:
            self.stop()

    def stop(self) -> None:
        """Kill every actor of the run (but the healthy ones `Actors.keep` takes back) and
        cancel every task still running."""
        for ref, running in self.running.items():
            if running.actor is None:
                ray.cancel(ref, force=True)
        busy = [*(r.actor for r in self.running.values() if r.actor is not None),
                *(actor for actor, _ in self.starting.values())]
        healthy = [*self.idle, *self.idle_spare]
        keep = self.actors.keep if self.actors is not None else None
        if keep is not None:
            keep(healthy)
        for actor in busy if keep is not None else [*healthy, *busy]:
            ray.kill(actor, no_restart=True)
        self.idle, self.idle_spare, self.running, self.starting = [], [], {}, {}

    def _fill(self) -> None:
        while self.queue and (self.actors is None or self.idle):
            entry = self.queue.popleft()
            actor = self.idle.pop() if self.actors is not None else None
            entry.attempt += 1
            ref = self.work.submit(actor, entry.item, entry.attempt)
            deadline = self.work.deadline(entry.item, entry.attempt, self.clock())
            self.running[ref] = _Running(entry, actor, deadline)

    def _step(self) -> None:
        """One bounded wait, then every result that came and every deadline that passed."""
        refs = [*self.running, *self.starting]
        ready, _ = ray.wait(refs, num_returns=1, timeout=self.wait_s) if refs else ([], [])
        for ref in ready:
            if ref in self.starting:
                self._started(ref)
            else:
                self._finished(ref)
        now = self.clock()
        for ref in [r for r, (_, deadline) in self.starting.items() if now > deadline]:
            actor, _ = self.starting.pop(ref)
            assert self.actors is not None
            self._start_failed(actor, "expired", f"not ready after "
                               f"{self.actors.start_timeout:g} s", None)
        for ref, running in list(self.running.items()):
            why = running.deadline.overdue(now)
            if why is not None:
                del self.running[ref]
                self._end(running, ref)
                self._fail(running.entry, "expired", why, None)
        self.work.waited([running.entry.item for running in self.running.values()])

    def _finished(self, ref: Any) -> None:
        running = self.running.pop(ref)
        try:
            result = ray.get(ref, timeout=self.wait_s)
        except RayError as error:
            cause, why = _ended(error)
            if cause == "raised":  # the worker is fine: it raised, it did not die
                self._release(running.actor)
            else:
                self._end(running, None)
            self._fail(running.entry, cause, why, error)
            return
        self._release(running.actor)
        self._fill()  # the actor's next item first, then the driver's work on this one
        self.work.done(running.entry.item, result)

    def _release(self, actor: Any) -> None:
        if actor is not None:
            self.idle.append(actor)

    def _end(self, running: _Running[Item], ref: Any) -> None:
        """Kill an attempt's actor and start its replacement, or cancel its task (`ref`)."""
        if running.actor is not None:
            ray.kill(running.actor, no_restart=True)
            self._start_actor()
        elif ref is not None:
            ray.cancel(ref, force=True)

    def _fail(self, entry: _Entry[Item], cause: Cause, why: str,
              error: BaseException | None) -> None:
        restart = cause == "died" and entry.restarts < self.retry.restarts
        if restart:
            entry.restarts += 1
        else:
            entry.failed += 1
        final = not restart and (entry.failed >= self.retry.attempts
                                 or (cause == "raised" and not self.retry.raised))
        if not final:
            self.queue.appendleft(entry)
        self.work.failed(Failure(entry.item, entry.attempt, cause, why, error, restart, final))

    def _start_actor(self) -> None:
        assert self.actors is not None
        self._make_ready(self.actors.new())

    def _make_ready(self, actor: Any) -> None:
        assert self.actors is not None
        ready = self.actors.ready(actor)
        self.starting[ready] = (actor, self.clock() + self.actors.start_timeout)

    def _started(self, ref: Any) -> None:
        actor, _ = self.starting.pop(ref)
        try:
            ray.get(ref, timeout=self.wait_s)
        except RayError as error:
            self._start_failed(actor, *_ended(error), error)
            return
        self.idle.append(actor)

    def _start_failed(self, actor: Any, cause: Cause, why: str,
                      error: BaseException | None) -> None:
        ray.kill(actor, no_restart=True)
        self.start_failures += 1
        final = self.start_failures >= self.retry.starts
        failure: Failure[Item] = Failure(None, self.start_failures, cause, why, error,
                                         final=final)
        self.work.failed(failure)
        if final:
            raise StartError(failure)
        self._start_actor()


class ProgressBoard:
    """The latest progress of each item in flight, reported by the workers that run them (a
    collector after each episode): `report` overwrites, so an item that is retried starts again
    from zero and a driver's totals never count it twice.

    As a Ray actor (`ProgressBoardActor`) it lives in this module, which imports only Ray: the
    actor's worker process imports the module that defines its class, and a board defined beside
    the collectors paid for highway-env and pandas at every collection's start
    (docs/notes/test-suite.md)."""

    def __init__(self) -> None:
        self._items: dict[int, tuple[int, ...]] = {}

    def report(self, key: int, *progress: int) -> None:
        self._items[key] = tuple(progress)

    def forget(self, key: int) -> None:
        self._items.pop(key, None)

    def snapshot(self) -> dict[int, tuple[int, ...]]:
        return dict(self._items)


ProgressBoardActor = ray.remote(num_cpus=0)(ProgressBoard)
"""ProgressBoard as a (named, CPU-less) Ray actor, one per run that reports progress."""
