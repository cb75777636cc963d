"""Measured throughputs: the figures a plan prices its work at, read from files.

Every figure is one process's rate on one CPU (one torch thread), keyed by what costs the time
(`train/<algo>[/<stage>]/b<batch>/<precision>/<eager|compiled>`, `evaluate/<algo>/lockstep<L>/
float32/<N>-worker[s]`, `collect/<N>-worker[s]`, `simulator/40`), with its source, the command
that measured it and the machine. The files live in `didrive.sweeps/figures` (package data):
`intel-xeon.json` is the built-in table (the development hosts' figures from docs/notes, see its
`machine`); the others are `didrive bench throughput --out` files, each used on a machine of its
CPU model (`committed_figures`). `--figures FILE` overlays a file of the user's.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from didrive.platform.provenance import cpu_model

FIGURES_FORMAT = "didrive-throughput/1"
"""The `format` of a figures file (`didrive bench throughput --out` writes it)."""
UNITS = ("env steps", "updates", "decisions", "bytes")
BUILT_IN = "intel-xeon.json"
"""The built-in table in `didrive.sweeps/figures`: the figures of docs/notes (training and
evaluation on a 2-core Intel Xeon with AMX, 2026-12-16; collection on a 2-core host of
2026-12-14 whose CPU the note does not name). Every plan starts from it."""


@dataclass(frozen=True)
class Throughput:
    """A measured rate of one process on one CPU (one torch thread), and where it comes from."""

    per_second: float
    unit: str
    """"env steps", "updates", "decisions" (one decision: one policy + env step of one
    episode) or "bytes" (a collective's bus bytes, `ALLREDUCE_KEY`)."""
    source: str
    """The docs/notes file and section (or the bench that wrote the file)."""
    command: str
    """The command that measured it."""
    machine: str
    note: str = ""


Figures = Mapping[str, Throughput]
"""A table of measured rates by key (the built-in one, or it overlaid with a file's)."""

COLLECT_KEY = "collect/1-worker"
COLLECT_PAIR_KEY = "collect/2-workers"
SIMULATOR_KEY = "simulator/40"
ALLREDUCE_KEY = "allreduce/gloo/2-workers"
"""A gradient all-reduce on loopback between 2 gloo processes (`bench/allreduce.py`): unit
"bytes", the bus bytes per second, which a data-parallel plan states beside the cluster network
it assumes."""


def per_worker_efficiency(figures: Figures, one: str, two: str) -> float:
    """Share of one worker's rate each of two workers keeps (measured with 2 on 2 cores), at
    most 1: a measured gain above it is the noise of short timings, not planned on."""
    return min(1.0, figures[two].per_second / (2.0 * figures[one].per_second))


def figures_payload(figures: Mapping[str, Throughput], machine: str, command: str,
                    measured_at: str) -> dict[str, Any]:
    """A figures file's contents (`load_figures` reads it back)."""
    return {"format": FIGURES_FORMAT, "machine": machine, "command": command,
            "measured_at": measured_at,
            "figures": {key: dataclasses.asdict(value) for key, value in figures.items()}}


def load_figures(path: Path) -> dict[str, Throughput]:
    """The figures of a figures file, checked: ValueError in one line naming the file (and the
    key) for anything else."""
    where = f"--figures {path}"
    try:
        raw = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{where}: no such file (write one with didrive bench throughput "
                         "--out)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{where}: not a readable JSON file ({error})") from None
    if not isinstance(raw, dict) or raw.get("format") != FIGURES_FORMAT:
        raise ValueError(f"{where}: not a figures file (format {FIGURES_FORMAT!r}, as didrive "
                         "bench throughput --out writes)")
    entries = raw.get("figures")
    if not isinstance(entries, dict) or not entries:
        raise ValueError(f"{where}: 'figures' must map keys to measured rates")
    table = {}
    names = {f.name for f in dataclasses.fields(Throughput)}
    for key, entry in entries.items():
        if not isinstance(entry, dict) or not {"per_second", "unit"} <= set(entry) \
                or not set(entry) <= names:
            raise ValueError(f"{where}: [{key}] must have per_second and unit (and only "
                             f"{', '.join(sorted(names))})")
        rate = entry["per_second"]
        if isinstance(rate, bool) or not isinstance(rate, int | float) \
                or not math.isfinite(rate) or rate <= 0:
            raise ValueError(f"{where}: [{key}] per_second must be a number > 0, got {rate!r}")
        if entry["unit"] not in UNITS:
            raise ValueError(f"{where}: [{key}] unit must be one of {', '.join(UNITS)}, got "
                             f"{entry['unit']!r}")
        table[key] = Throughput(**{"source": str(path), "command": "", "machine": "",
                                   **entry})
    return table


def figures_folder() -> Path:
    """`didrive.sweeps/figures`, where the built-in table and the committed files are."""
    return Path(str(importlib.resources.files("didrive.sweeps") / "figures"))


@functools.cache
def built_in_figures() -> Figures:
    """The built-in table (`BUILT_IN`), read once, read-only."""
    return MappingProxyType(load_figures(figures_folder() / BUILT_IN))


def committed_figures(machine: str) -> Path | None:
    """The figures file shipped in `didrive.sweeps/figures` that was measured on this CPU
    model (by `didrive bench throughput`), or None. The built-in table is not one of them: it
    is the base of every plan."""
    folder = figures_folder()
    if not folder.is_dir():
        return None
    for entry in sorted(folder.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".json") and entry.name != BUILT_IN:
            raw = json.loads(entry.read_text())
            if cpu_model(str(raw.get("machine", ""))) == cpu_model(machine):
                return entry
    return None


def figures_table(path: Path | None, machine: str = "") -> tuple[Figures, str]:
    """The built-in table, overlaid with the figures of `path`, or without one of the file
    committed for this machine's CPU model (`committed_figures`) where there is one; and the
    overlay's path ("": none)."""
    if path is None and machine:
        path = committed_figures(machine)
    if path is None:
        return built_in_figures(), ""
    return {**built_in_figures(), **load_figures(path)}, str(path)
