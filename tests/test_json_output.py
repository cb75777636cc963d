"""`--json` lines and summary files are valid JSON: an undefined statistic (NaN, e.g. a warning
share over no collision) is null, never the non-standard NaN token."""

from __future__ import annotations

import json
import math

import pytest

from didrive.data.atomic import json_safe
from didrive.platform.commands import emit


def strict(text: str) -> object:
    def refuse(token: str) -> None:
        raise ValueError(f"not JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def test_emit_writes_nan_and_infinities_as_null(capsys: pytest.CaptureFixture[str]) -> None:
    emit(["a line"], {"mean": math.nan, "cells": [{"ci": (1.0, math.inf)}], "n": 3}, True)
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert strict(line) == {"cells": [{"ci": [1.0, None]}], "mean": None, "n": 3}


def test_json_safe_leaves_finite_values_alone() -> None:
    value = {"x": 1.5, "y": [1, "a", None, -math.inf], "z": (0.0,)}
    assert json_safe(value) == {"x": 1.5, "y": [1, "a", None, None], "z": [0.0]}
