"""The pure-torch layer type-checks: `mypy algorithms` under the project's [tool.mypy] settings
reports nothing, so a torch `Tensor | Module` slip or a None path fails here, not at run time.
platform/ is not clean yet (37 errors, mostly third-party typing: highway-env, Ray, polars)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_algorithms_pass_mypy() -> None:
    result = subprocess.run([sys.executable, "-m", "mypy", "algorithms"], cwd=REPO,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-4000:]
