"""Table 3's rows as config flags (`platform/ablation.py`): the row a checkpoint is reported as."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from didrive.algorithms.registry import make_config
from didrive.platform.ablation import ROW_A_ACTING, ROWS, acting_row, row_of


def _config(row: str) -> dict[str, Any]:
    return asdict(make_config("didrive", {}, ROWS[row]))


def test_every_row_is_found_from_its_flags() -> None:
    assert [row_of(_config(row)) for row in ROWS] == list(ROWS)


def test_a_full_model_acting_as_row_a_is_reported_as_row_a() -> None:
    """`didrive evaluate --checkpoint didrive.pt guidance_scale=0.0 selection=first` (the
    pipeline's row A) is row A whoever runs it, in any order, with other overrides beside;
    without them, or with only one of them, it stays the row it was trained as."""
    full = _config("E")
    assert acting_row(full, ROW_A_ACTING) == "A"
    assert acting_row(full, (*reversed(ROW_A_ACTING), "candidates=8")) == "A"
    assert acting_row(full, ()) == "E"
    assert acting_row(full, ("guidance_scale=0.0",)) == "E"
    assert acting_row(_config("C"), ROW_A_ACTING) == "C"  # not a row-E checkpoint
