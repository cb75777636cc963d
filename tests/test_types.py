"""The project type-checks: `mypy algorithms platform sweeps data` under the project's
[tool.mypy] settings reports nothing, so a torch `Tensor | Module` slip, a None path or a
polars value that may be null fails here, not at run time. Third-party attributes that
highway-env and Ray leave untyped are annotated where the project relies on them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("algorithms", "platform", "sweeps", "data")


def test_the_packages_pass_mypy() -> None:
    result = subprocess.run([sys.executable, "-m", "mypy", *PACKAGES], cwd=REPO,
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-4000:]
