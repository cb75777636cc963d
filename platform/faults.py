"""Test-only fault injection: the one seam through which a test makes a job fail on purpose.

A test enters `inject(fault)`; a driver asks `planned(kind)` once, when its run starts, and puts
the fault into the work items it sends out: `collect`'s `ShardTask` (`collect.recorder.
FaultInjection`), `evaluate`'s group call to an evaluator actor (`evaluate.driver.EvalFault`),
the pipeline's training task (`jobs.TrainFault`). So the fault reaches the Ray worker that acts
on it as part of the work it is given, and the public signatures (`collect`, `evaluate`,
`run_pipeline`) carry no test hook. An environment variable read in the worker was the other
way: it would outlive the test in a Ray instance kept between tests and reach every job there.

Nothing outside the tests enters `inject`; with nothing injected `planned` is None and every
driver runs as if this module did not exist.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import TypeVar

Fault = TypeVar("Fault")

_INJECTED: list[object] = []


@contextlib.contextmanager
def inject(fault: object) -> Iterator[None]:
    """Runs started inside the block see `fault` (the innermost of its type wins)."""
    _INJECTED.append(fault)
    try:
        yield
    finally:
        _INJECTED.remove(fault)


def planned(kind: type[Fault]) -> Fault | None:
    """The injected fault of type `kind` a run starting now should carry, or None."""
    for fault in reversed(_INJECTED):
        if isinstance(fault, kind):
            return fault
    return None
