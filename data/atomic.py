"""Atomic file writes: a reader (a later step, a resume) sees the old file or the whole new one.

Every write goes to a temporary file in the target's own directory (same filesystem, so the
rename is atomic), is flushed and fsynced, renamed over the target with `os.replace`, and the
directory is fsynced so the rename itself survives a power cut. A write that fails leaves the
target untouched and no temporary behind. Temporaries are `.<name>.<pid>.<random>.tmp`: hidden,
never a shard or manifest name, and found by `stale_temporaries` after a killed writer.
"""

from __future__ import annotations

import json
import math
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp"


def temporary_name(path: Path) -> Path:
    """A fresh hidden temporary next to `path` (unique per process and call)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TMP_SUFFIX}")


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path to write `path` through (for writers that want a path: HDF5,
    parquet); on a clean exit it is fsynced and renamed over `path`, on an error deleted."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync(path.parent)


def write_bytes_atomic(path: Path | str, data: bytes) -> Path:
    """Write `data` to `path` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        handle.write(data)
    return path


def write_text_atomic(path: Path | str, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically."""
    return write_bytes_atomic(path, text.encode())


def json_safe(value: Any) -> Any:
    """NaN and infinities -> None (JSON has neither), recursively through dicts, lists and
    tuples."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def write_json_atomic(path: Path | str, value: Any, **dumps: Any) -> Path:
    """Write `json.dumps(value, **dumps)` plus a newline to `path` atomically."""
    return write_text_atomic(path, json.dumps(value, **dumps) + "\n")


def fsync(path: Path) -> None:
    """fsync a file or a directory by path (a directory: its entries, i.e. a rename)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
