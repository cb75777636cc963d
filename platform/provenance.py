"""Where a run came from: package versions, the git revision, the dataset's fingerprint.

Collect, train and evaluate runs store these next to their outputs (shard attributes, checkpoint
metadata, MLflow tags), so a result can always be traced to the code and data that made it.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from importlib import metadata
from pathlib import Path

from didrive.data.errors import DatasetError
from didrive.data.manifest import file_sha256, read_manifest, verify_shards

PACKAGES: tuple[str, ...] = ("didrive", "numpy", "torch", "gymnasium", "highway-env", "h5py", "ray")


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    versions = {}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "missing"
    return versions


def git_revision() -> str:
    """HEAD of the source checkout ('+dirty' with local changes), or 'unknown'."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def dataset_fingerprint(path: Path) -> str:
    """16 hex digits: a hash of the shards' names and bytes (or of the one shard file).

    Each shard is hashed and checked against the manifest (ShardChecksumError names one that
    changed), so a fingerprint always describes the bytes on disk, never only what the manifest
    claims; the value equals the manifest-derived one of an intact dataset.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "no such dataset file or directory")
    digest = hashlib.sha256()
    if path.is_dir():
        manifest = read_manifest(path)
        verify_shards(path, manifest)
        for entry in sorted(manifest.shards, key=lambda entry: entry.name):
            digest.update(f"{entry.name}:{entry.sha256}\n".encode())
    else:
        digest.update(file_sha256(path).encode())
    return digest.hexdigest()[:16]


def _cpuinfo() -> list[str] | None:
    """The lines of /proc/cpuinfo; None where it is not readable."""
    try:
        return Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None


def cpu_has_amx() -> bool:
    """True where the CPU reports AMX bf16 tiles (/proc/cpuinfo's amx_bf16 flag): the CPUs on
    which bf16 mixed precision is fast; elsewhere it runs at a tenth of float32's speed."""
    lines = _cpuinfo() or []
    return any(line.startswith("flags") and "amx_bf16" in line.split() for line in lines)


def machine() -> str:
    """The CPU model and core count, for benchmark reports (speeds differ between the Intel
    hosts with AMX and the AMD hosts without); "unknown" where /proc/cpuinfo is not readable."""
    lines = _cpuinfo()
    if lines is None:
        return "unknown"
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return f"{names[0] if names else 'unknown CPU'}, {os.cpu_count()} cores"


VECTOR_FLAGS: tuple[str, ...] = ("amx_bf16", "avx512f", "avx2")
"""The widest vector extensions, widest first: the one a host has is the one its float kernels
(oneDNN, MKL, numpy's SIMD loops) take."""


def cpu_kind(cpuinfo: list[str] | None = None) -> str:
    """The CPU's family and model numbers and its widest vector extension ("family 26 model 2,
    avx512f") from `cpuinfo`'s lines (this host's /proc/cpuinfo by default); "unknown" where
    there are none.

    Why beside `machine()`: the kernels a host's float arithmetic runs through are chosen by
    these, so a run that replays bit for bit on one kind of host may not on another. Two hosts
    both named "AMD EPYC, 2 cores" gave one IQL training seed, at the same code on the same data,
    55 and 23 % suite pass rates (docs/results/study-v2/cross-check/README.md), and which kind
    each was is not on record."""
    lines = _cpuinfo() if cpuinfo is None else cpuinfo
    if not lines:
        return "unknown"
    fields: dict[str, str] = {}
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags = set(fields.get("flags", "").split())
    widest = next((flag for flag in VECTOR_FLAGS if flag in flags), "no avx2")
    return f"family {fields.get('cpu family', '?')} model {fields.get('model', '?')}, {widest}"


def cpu_model(machine: str) -> str:
    """`machine()`'s CPU model without the core count: "AMD EPYC, 2 cores" -> "AMD EPYC"
    (per-process figures do not depend on how many cores the host has)."""
    return machine.rsplit(", ", 1)[0] if machine.endswith(" cores") else machine
