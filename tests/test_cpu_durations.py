"""The suite's CPU tracer (`pytest --cpu-durations`) counts a child's CPU, not its waiting,
in one process and under xdist."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cpu_durations import tree_cpu_seconds

BUSY = "import time\nend = time.process_time() + 0.4\nwhile time.process_time() < end: pass\n"


def test_a_childs_cpu_counts_and_its_sleep_does_not() -> None:
    before = tree_cpu_seconds(os.getpid())
    subprocess.run([sys.executable, "-c", BUSY], check=True)  # reaped: counted via cutime
    busy = tree_cpu_seconds(os.getpid()) - before
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.6)"])
    time.sleep(0.3)  # the sleeper is alive: counted as a live descendant
    before = tree_cpu_seconds(os.getpid())
    sleeper.wait()
    idle = tree_cpu_seconds(os.getpid()) - before
    assert busy >= 0.35, busy
    assert idle < 0.2, idle


CONFTEST = f"""
import sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
import cpu_durations

def pytest_addoption(parser):
    parser.addoption("--cpu-durations", type=int, default=0)

def pytest_configure(config):
    cpu_durations.configure(config)
"""

TESTS = f"""
import subprocess, sys, time

def test_busy_child():
    subprocess.run([sys.executable, "-c", {BUSY!r}], check=True)

def test_sleeps():
    time.sleep(0.5)
"""


@pytest.mark.parametrize("workers", [[], ["-n", "2"]], ids=["one process", "xdist"])
def test_the_summary_ranks_the_busy_test_first(tmp_path: Path, workers: list[str]) -> None:
    (tmp_path / "conftest.py").write_text(CONFTEST)
    (tmp_path / "test_pair.py").write_text(TESTS)
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--cpu-durations=2",
         *workers], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    (header,) = [i for i, line in enumerate(lines) if "slowest 2 by CPU" in line]
    assert "over 2 tests" in lines[header]
    first, second = (lines[header + 1].split(), lines[header + 2].split())
    assert first[-1].endswith("test_busy_child") and second[-1].endswith("test_sleeps")
    assert float(first[0].rstrip("s")) >= 0.35 and float(second[0].rstrip("s")) < 0.2
    assert float(second[2].rstrip("s")) >= 0.5  # its wall: the sleep
