"""`pytest --cpu-durations=N`: the N tests that used the most CPU, beside pytest's wall times.

A test's wall time says little about what it costs the suite on 2 cores: a Ray test waits on
cluster starts and deadlines while its workers compute beside it. This plugin reads, before
and after each test, the CPU time (user + system) of this pytest process's whole process tree
from /proc: every live descendant's own time plus the time of the children each has reaped,
so a local Ray's raylet, its workers and a CLI subprocess count towards the test that ran
them. Missed: processes that leave the tree (a daemonised `ray start` node, re-parented to
init) and work a test's processes do after it ends. Linux only; elsewhere the option says so.
Under xdist each worker measures its own tree and sends the figures on its reports; the
controller prints them.
"""

from __future__ import annotations

import os
import time
from collections.abc import Generator
from pathlib import Path
from typing import Any

import pytest

PROC = Path("/proc")
TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _stat(pid: str) -> tuple[int, int] | None:
    """(parent pid, own + reaped children's CPU ticks) of `pid`, None if it is gone."""
    try:
        text = (PROC / pid / "stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # the command name may hold spaces
    utime, stime, cutime, cstime = (int(x) for x in fields[11:15])
    return int(fields[1]), utime + stime + cutime + cstime


def tree_cpu_seconds(root: int) -> float:
    """CPU seconds of `root` and every live descendant, reaped children included."""
    stats = {int(p.name): s for p in PROC.iterdir() if p.name.isdigit()
             if (s := _stat(p.name)) is not None}
    children: dict[int, list[int]] = {}
    for pid, (parent, _) in stats.items():
        children.setdefault(parent, []).append(pid)
    ticks, todo = 0, [root]
    while todo:
        pid = todo.pop()
        ticks += stats[pid][1] if pid in stats else 0
        todo += children.get(pid, [])
    return ticks / TICKS


CPU_PROPERTY = "cpu_seconds"
WALL_PROPERTY = "wall_seconds"
"""The report's user properties that carry a test's CPU and wall time: written where the test
ran (this process, or an xdist worker), read where the summary is printed (this process, or
xdist's controller, which receives the workers' reports)."""


class CpuDurations:
    def __init__(self, count: int) -> None:
        self.count = count
        self.started: dict[str, tuple[float, float]] = {}  # test id -> (tree CPU s, clock s)
        self.rows: list[tuple[float, float, str]] = []  # (cpu s, wall s, test id)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_protocol(self, item: pytest.Item, nextitem: pytest.Item | None) -> None:
        self.started[item.nodeid] = (tree_cpu_seconds(os.getpid()), time.perf_counter())

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_makereport(self, item: pytest.Item,
                                  call: pytest.CallInfo[None]) -> Generator[None, Any, None]:
        outcome = yield
        if call.when == "teardown" and item.nodeid in self.started:
            cpu, wall = self.started.pop(item.nodeid)
            outcome.get_result().user_properties += [
                (CPU_PROPERTY, tree_cpu_seconds(os.getpid()) - cpu),
                (WALL_PROPERTY, time.perf_counter() - wall)]

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        properties = dict(report.user_properties)
        if report.when == "teardown" and CPU_PROPERTY in properties:
            self.rows.append((float(properties[CPU_PROPERTY]),
                              float(properties[WALL_PROPERTY]), report.nodeid))

    def pytest_terminal_summary(self, terminalreporter: pytest.TerminalReporter) -> None:
        total = sum(cpu for cpu, _, _ in self.rows)
        terminalreporter.write_sep("=", f"slowest {self.count} by CPU (process tree; "
                                        f"{total:.0f} CPU s over {len(self.rows)} tests)")
        for cpu, wall, nodeid in sorted(self.rows, reverse=True)[: self.count]:
            terminalreporter.write_line(f"{cpu:7.1f}s cpu {wall:7.1f}s wall  {nodeid}")


def configure(config: pytest.Config) -> None:
    count = config.getoption("--cpu-durations")
    if not count:
        return
    if not (PROC / str(os.getpid()) / "stat").is_file():
        raise pytest.UsageError("--cpu-durations reads /proc: Linux only")
    config.pluginmanager.register(CpuDurations(count), "cpu-durations")
