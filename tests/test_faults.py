"""The test-only fault seam: what a driver sees is exactly what the enclosing `inject` blocks
hold, and nothing once they are left (also by an exception)."""

from __future__ import annotations

import pytest

from didrive.platform.collect import FaultInjection
from didrive.platform.evaluate.driver import EvalFault
from didrive.platform.faults import inject, planned
from didrive.platform.jobs import TrainFault


def test_a_driver_sees_the_innermost_fault_of_its_kind_and_none_outside() -> None:
    shard = FaultInjection(shard_index=0, after_steps=1, marker="m")
    outer, inner = EvalFault(episode_id=1, after_steps=1, marker="a"), EvalFault(2, 1, "b")
    assert planned(EvalFault) is None
    with inject(shard), inject(outer):
        assert planned(FaultInjection) is shard and planned(EvalFault) is outer
        assert planned(TrainFault) is None
        with inject(inner):
            assert planned(EvalFault) is inner
        assert planned(EvalFault) is outer
    assert planned(EvalFault) is None and planned(FaultInjection) is None


def test_a_fault_is_withdrawn_when_its_block_raises() -> None:
    fault = TrainFault("td3_bc", at_step=1, marker="m")
    with pytest.raises(RuntimeError), inject(fault):
        raise RuntimeError("the run failed")
    assert planned(TrainFault) is None
