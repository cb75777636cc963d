"""One policy for a folder that a command writes into and that may hold an earlier run of it.

`didrive train`, `evaluate`, `collect` and the benches that write all follow it. A command asks
`claim` what to do with its `--out`, given the file that shows an earlier run is there (its
checkpoint or metrics, an evaluation's plan or summary, a dataset's manifest or shards):

- nothing there: "fresh";
- `existing="refuse"` (every CLI's default, no flag): a one-line RunFolderError naming the file,
  and nothing is touched;
- `existing="overwrite"` (`--overwrite`): "overwrite", and the command deletes its own files
  there (never anything else in the folder);
- `existing="resume"` (`--resume`): "resume"; the command compares the recorded plan with its
  own (`check_same_plan`: every field that differs, named, before anything runs) and redoes
  only what is missing, so that the result equals an unbroken run.

A path that is a file, not a folder, is refused in every mode.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

EXISTING_MODES: tuple[str, ...] = ("refuse", "resume", "overwrite")
UNSET = "(unset)"
"""How a field one side lacks reads in a plan mismatch."""
SHOWN_DIFFERENCES = 3
"""Fields a plan mismatch names before "and N more"."""


class RunFolderError(ValueError):
    """A folder this command may not write into or resume, named in one line."""


def check_existing(existing: str) -> str:
    """`existing` if it is one of EXISTING_MODES; ValueError naming them otherwise."""
    if existing not in EXISTING_MODES:
        raise ValueError(f"existing: one of {', '.join(EXISTING_MODES)}, got {existing!r}")
    return existing


def claim(out: Path, existing: str, found: str | None, command: str, what: str) -> str:
    """What to do with `out` ("fresh", "overwrite" or "resume"; see the module doc). `found`
    names the file that shows `out` holds `what` ("a run", "an evaluation", "a dataset") from
    an earlier run of `command`, or is None when it holds none."""
    check_existing(existing)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out: {out} is a file, not a directory")
    if found is None:
        return "fresh"
    if existing == "refuse":
        raise RunFolderError(f"{command}: {out} already holds {what} ({found}); pass --resume "
                             "to finish it or --overwrite to start over")
    return existing


def check_same_plan(where: Path, what: str, recorded: Mapping[str, Any],
                    planned: Mapping[str, Any],
                    otherwise: str = "start over with --overwrite") -> None:
    """RunFolderError naming every field (flat keys) whose recorded value differs from this
    run's, and `otherwise`, what the user can do instead of resuming. A field one side lacks
    counts as None (a field added since, at a None default, still resumes) and reads
    '(unset)'."""
    differing = [key for key in sorted(set(recorded) | set(planned))
                 if recorded.get(key) != planned.get(key)]
    if not differing:
        return
    named = [f"{key} = {recorded.get(key, UNSET)!r}, this one has {planned.get(key, UNSET)!r}"
             for key in differing[:SHOWN_DIFFERENCES]]
    more = len(differing) - SHOWN_DIFFERENCES
    if more > 0:
        named.append(f"and {more} more")
    raise RunFolderError(f"--resume: {where} holds {what} with {'; '.join(named)}; resume with "
                         f"the same settings, or {otherwise}")

