"""Where a command's CPU goes, by kind of process: `python scripts/cpu_by_process.py -- CMD ...`.

Runs CMD and samples every process on the machine from /proc each `--interval` seconds; each
sample's CPU (user + system, the process's own ticks) since the last one is put on the kind the
process is at that moment: a Ray worker's title (`ray::EvaluatorActor.run`, `ray::IDLE`), a
`didrive` subcommand, pytest, a Ray daemon (gcs_server, raylet, ...), or the executable's name.
Why sample instead of reading a process tree (tests/cpu_durations.py): a local Ray's workers
are orphaned when its raylet goes, and their CPU never reaches the tree's reaped-children
counts. What the samples miss (a process that lived and died between two, the last interval of
one that exited) is the machine's busy CPU (/proc/stat) less their sum, printed as `unseen`.
The machine-wide view is only the command's own when nothing else runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

PROC = Path("/proc")
TICKS = os.sysconf("SC_CLK_TCK")
RAY_DAEMONS = ("default_worker.py", "setup_worker.py", "gcs_server", "raylet", "dashboard",
               "log_monitor", "monitor.py", "agent.py", "runtime_env")
"""Matched in this order against the command line: a worker's (before it takes its `ray::`
title) names the raylet's socket, so the workers come first or they count as the raylet."""


@dataclass
class Kind:
    cpu_ticks: int = 0
    processes: set[tuple[int, int]] = field(default_factory=set)


def machine_busy_ticks() -> int:
    """Busy CPU ticks of the whole machine since boot (every field of /proc/stat's cpu line but
    idle and iowait)."""
    fields = [int(x) for x in (PROC / "stat").read_text().split("\n", 1)[0].split()[1:]]
    return sum(fields) - fields[3] - fields[4]


def process_kind(pid: str) -> str | None:
    """What `pid` is, for the table (None when it is gone)."""
    try:
        argv = (PROC / pid / "cmdline").read_bytes().split(b"\0")
        comm = (PROC / pid / "comm").read_text().strip()
    except OSError:
        return None
    words = [w.decode(errors="replace") for w in argv if w]
    if not words:
        return comm  # a kernel thread or a zombie
    if words[0].startswith("ray::"):
        return words[0].split()[0]  # Ray's title: the actor class and method, or IDLE
    joined = " ".join(words)
    for daemon in RAY_DAEMONS:
        if daemon in joined:
            return f"ray {daemon}"
    names = [Path(w).name for w in words[:3]]  # the interpreter, a script or -m, a module
    if "didrive" in names:
        rest = [w for w in words[names.index("didrive") + 1:] if not w.startswith("-")]
        return f"didrive {rest[0]}" if rest else "didrive"
    if "pytest" in names:
        return "pytest"
    if Path(words[0]).name.startswith("python") and len(words) > 1:
        if words[1] == "-m" and len(words) > 2:
            return f"python -m {words[2]}"
        if words[1] == "-c":
            return "python -c"
        script = next((w for w in words[1:] if not w.startswith("-")), "")
        return f"python {Path(script).name}"
    return Path(words[0]).name


def own_ticks(pid: str) -> tuple[int, int] | None:
    """(start time, own user + system ticks) of `pid`, None when it is gone."""
    try:
        text = (PROC / pid / "stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return int(fields[19]), int(fields[11]) + int(fields[12])


def sample(seen: dict[tuple[int, int], int], kinds: dict[str, Kind], me: int) -> None:
    """One pass over /proc: each process's ticks since its last sample onto its kind now."""
    for entry in PROC.iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        ticks = own_ticks(entry.name)
        kind = process_kind(entry.name)
        if ticks is None or kind is None:
            continue
        key = (int(entry.name), ticks[0])
        delta = ticks[1] - seen.get(key, 0)
        seen[key] = ticks[1]
        record = kinds.setdefault(kind, Kind())
        record.cpu_ticks += delta
        record.processes.add(key)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between samples")
    parser.add_argument("--json", type=Path, help="also write the table here")
    parser.add_argument("--top", type=int, default=25, help="kinds to print")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD ...")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command after --")
    seen: dict[tuple[int, int], int] = {}
    kinds: dict[str, Kind] = {}
    me = os.getpid()
    sample(seen, {}, me)  # what runs before the command is the baseline, not counted
    busy0, wall0 = machine_busy_ticks(), time.monotonic()
    child = subprocess.Popen(command)
    while child.poll() is None:
        time.sleep(args.interval)
        sample(seen, kinds, me)
    sample(seen, kinds, me)
    busy, wall = machine_busy_ticks() - busy0, time.monotonic() - wall0
    seen_ticks = sum(k.cpu_ticks for k in kinds.values())
    rows = sorted(((name, k.cpu_ticks / TICKS, len(k.processes)) for name, k in kinds.items()
                   if k.cpu_ticks), key=lambda row: -row[1])
    print(f"\ncpu_by_process: `{' '.join(command)}` exit {child.returncode}, {wall:.0f} s wall; "
          f"machine busy {busy / TICKS:.0f} CPU s of {wall * os.cpu_count():.0f} "
          f"({os.cpu_count()} cores), seen in samples {seen_ticks / TICKS:.0f}, unseen "
          f"{(busy - seen_ticks) / TICKS:.0f}", file=sys.stderr)
    for name, seconds, count in rows[:args.top]:
        print(f"{seconds:9.1f} CPU s  {count:5d} processes  {name}", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps({
            "command": command, "exit": child.returncode, "wall_seconds": wall,
            "machine_busy_cpu_seconds": busy / TICKS, "seen_cpu_seconds": seen_ticks / TICKS,
            "kinds": [{"kind": n, "cpu_seconds": s, "processes": c} for n, s, c in rows],
        }, indent=2))
    return child.returncode


if __name__ == "__main__":
    sys.exit(main())
