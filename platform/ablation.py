"""The paper's ablation rows (Table 3) as DiDrive config flags: an ablation is a flag, not a fork.

| row | 3DICE | RGSE | CMCM |
|-----|-------|------|------|
| A   |       |  ✓   |  ✓   |
| B   |  ✓    |      |      |
| C   |  ✓    |  ✓   |      |
| D   |  ✓    |      |  ✓   |
| E   |  ✓    |  ✓   |  ✓   |  (the full model)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

ROWS: dict[str, dict[str, bool]] = {
    "A": {"dice_enabled": False, "rgse.enabled": True, "cmcm.enabled": True},
    "B": {"dice_enabled": True, "rgse.enabled": False, "cmcm.enabled": False},
    "C": {"dice_enabled": True, "rgse.enabled": True, "cmcm.enabled": False},
    "D": {"dice_enabled": True, "rgse.enabled": False, "cmcm.enabled": True},
    "E": {"dice_enabled": True, "rgse.enabled": True, "cmcm.enabled": True},
}
"""Row -> dotted DiDrive config overrides."""
FULL_MODEL = "E"
ROW_A_ACTING = ("guidance_scale=0.0", "selection=first")
"""Acting overrides that turn a row-E checkpoint into row A: one sample of its behaviour model,
no guidance. Stage 2 freezes the behaviour model (`stage2_behaviour=false`), so this is the
run's stage-1 policy, trained on the same data for the same behaviour updates: row A without
a training of its own."""


def overrides(row: str) -> dict[str, bool]:
    """The DiDrive config overrides of one row; ValueError naming the rows otherwise."""
    if row not in ROWS:
        raise ValueError(f"ablation row {row!r}: choose one of {', '.join(ROWS)}")
    return dict(ROWS[row])


def row_of(config: Mapping[str, Any]) -> str | None:
    """The row a (nested) DiDrive config belongs to, or None for a combination not in Table 3."""
    flags = {
        "dice_enabled": bool(config.get("dice_enabled", True)),
        "rgse.enabled": bool(config.get("rgse", {}).get("enabled", True)),
        "cmcm.enabled": bool(config.get("cmcm", {}).get("enabled", True)),
    }
    for row, wanted in ROWS.items():
        if flags == wanted:
            return row
    return None


def acting_row(config: Mapping[str, Any], acting: Sequence[str]) -> str | None:
    """The row a DiDrive checkpoint evaluates as under acting overrides: a row-E checkpoint
    acting with `ROW_A_ACTING` (whatever else it overrides, in any order) is row A; otherwise
    the row it was trained as (`row_of`)."""
    row = row_of(config)
    if row == FULL_MODEL and set(ROW_A_ACTING) <= {a.replace(" ", "") for a in acting}:
        return "A"
    return row
