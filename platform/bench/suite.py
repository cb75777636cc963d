"""`didrive bench suite`: calibration of the scenario suite, the expert against exploration.

Per (family, map) cell of a suite: the instance count and the pass rates (with binomial SEs)
of the world's expert and of the exploration policy (the dataset's "random"). A family
discriminates when the expert passes at least EXPERT_TARGET of its instances and the
exploration policy fails at least EXPLORATION_FAIL_TARGET of them (docs/notes/suite.md).
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

from didrive.platform.evaluate.suite import pass_rates, run_suite
from didrive.platform.world.policies import ExpertPolicy, ExplorationPolicy
from didrive.platform.world.scenarios import DEFAULT_SUITE, suite_cells, suite_specs

EXPERT_TARGET = 0.9
EXPLORATION_FAIL_TARGET = 0.4


def run_suite_bench(suite: str | None = None, instances: int | None = None,
                    families: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run both policies on every instance of `suite` (default DEFAULT_SUITE; only `families`,
    if given)."""
    suite = DEFAULT_SUITE if suite is None else suite
    specs = [spec for spec in suite_specs(suite, instances)
             if not families or spec.family in families]
    if not specs:
        raise ValueError(f"--family: none of {list(families)} is in suite {suite!r} "
                         f"({sorted({f for f, _ in suite_cells(suite).cells})})")
    started = time.perf_counter()
    rows = run_suite(ExpertPolicy, specs) + run_suite(ExplorationPolicy, specs)
    seconds = time.perf_counter() - started
    rates = {(r.family, r.map, r.policy): r for r in pass_rates(rows)}
    cells = []
    for family, map_name in dict.fromkeys((spec.family, spec.map) for spec in specs):
        expert, explore = rates[(family, map_name, "expert")], rates[(family, map_name, "random")]
        cells.append({
            "family": family, "map": map_name, "instances": expert.instances,
            "expert_pass_rate": expert.pass_rate, "expert_se": expert.se,
            "random_pass_rate": explore.pass_rate, "random_se": explore.se,
            "expert_cleared_rate": expert.cleared_rate,
            "random_cleared_rate": explore.cleared_rate,
            "discriminates": expert.pass_rate >= EXPERT_TARGET
            and 1 - explore.pass_rate >= EXPLORATION_FAIL_TARGET,
        })
    causes: dict[str, dict[str, int]] = {}
    for row in rows:
        if not row.passed:
            key = f"{row.family}/{row.map}/{row.policy}"
            cause = row.end_cause if row.end_cause != "none" else "not_cleared"
            causes.setdefault(key, {}).setdefault(cause, 0)
            causes[key][cause] += 1
    lines = [f"suite {suite}: {len(specs)} instances x 2 policies in {seconds:.0f} s "
             f"(load average {os.getloadavg()[0]:.1f})",
             f"{'family':<16} {'map':<7} {'n':>3}  {'expert':>12}  {'random':>12}  ok"]
    for cell in cells:
        lines.append(
            f"{cell['family']:<16} {cell['map']:<7} {cell['instances']:>3}  "
            f"{cell['expert_pass_rate']:>6.0%} ±{cell['expert_se']:>4.0%}  "
            f"{cell['random_pass_rate']:>6.0%} ±{cell['random_se']:>4.0%}  "
            f"{'yes' if cell['discriminates'] else 'NO'}")
    for key, counts in causes.items():
        lines.append(f"failures {key}: {counts}")
    return {"lines": lines, "suite": suite, "cells": cells, "failures": causes,
            "seconds": seconds, "rows": [_json_row(row.to_dict()) for row in rows]}


def _json_row(row: dict[str, Any]) -> dict[str, Any]:
    """A row with NaN (no failure) written as null, which JSON has."""
    return {key: None if isinstance(value, float) and math.isnan(value) else value
            for key, value in row.items()}
