"""The suite's CPU tracer (`pytest --cpu-durations`) counts a child's CPU, not its waiting."""

from __future__ import annotations

import os
import subprocess
import sys
import time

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
