"""The dataset manifest: `manifest.json` next to the shards, listing each one with its checksum.

A dataset directory is complete exactly when its manifest lists every shard file in it and each
listed file matches its sha256; the manifest is rewritten atomically after every shard. Whatever
reuses a shard (the loader, `collect --resume`, the dataset fingerprint) checks its bytes against
that sha256 first (`verify_shard`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeGuard

from didrive.data.atomic import write_text_atomic
from didrive.data.errors import DatasetError, ShardChecksumError
from didrive.data.shards import ShardSummary

MANIFEST_NAME = "manifest.json"


@dataclass
class ShardEntry:
    """One shard as the manifest lists it; `name` is relative to the dataset directory."""

    name: str
    episode_ids: list[int]
    steps: int
    sha256: str

    @classmethod
    def from_summary(cls, summary: ShardSummary) -> ShardEntry:
        """The entry for a shard just written (hashes the file)."""
        return cls(
            name=summary.path.name,
            episode_ids=list(summary.episode_ids),
            steps=summary.steps,
            sha256=file_sha256(summary.path),
        )


@dataclass
class DatasetManifest:
    """Everything needed to check a dataset directory and to know what it was collected for."""

    schema_version: int
    dataset_seed: int
    requested_episodes: int
    config: dict[str, Any]
    shards: list[ShardEntry] = field(default_factory=list)

    @property
    def total_episodes(self) -> int:
        return sum(len(shard.episode_ids) for shard in self.shards)

    @property
    def total_steps(self) -> int:
        return sum(shard.steps for shard in self.shards)

    def episode_ids(self) -> list[int]:
        return [i for shard in self.shards for i in shard.episode_ids]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


_VERIFIED: set[tuple[int, int, int, int, str]] = set()
"""Shards whose bytes matched their sha256 in this process, by (device, inode, size, mtime_ns,
sha256): loading a dataset and fingerprinting it then hash each shard once, and any rewrite of
the file (new inode or mtime) is hashed again."""


def verify_shard(directory: Path, entry: ShardEntry) -> Path:
    """The shard's path once its bytes match `entry.sha256`; DatasetError when it is missing,
    ShardChecksumError when it differs (before any HDF5 library reads it)."""
    path = Path(directory) / entry.name
    try:
        stat = path.stat()
    except FileNotFoundError:
        raise DatasetError(path, "missing shard: in manifest.json but not on disk") from None
    key = (stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns, entry.sha256)
    if key not in _VERIFIED:
        if file_sha256(path) != entry.sha256:
            raise ShardChecksumError(path)
        _VERIFIED.add(key)
    return path


def verify_shards(directory: Path, manifest: DatasetManifest) -> list[Path]:
    """Every listed shard verified (`verify_shard`), in manifest order."""
    return [verify_shard(directory, entry) for entry in manifest.shards]


def write_manifest(directory: Path, manifest: DatasetManifest) -> Path:
    """Write `directory/manifest.json` atomically."""
    text = json.dumps(manifest.to_dict(), indent=1, sort_keys=True)
    return write_text_atomic(Path(directory) / MANIFEST_NAME, text + "\n")


def read_manifest(directory: Path) -> DatasetManifest:
    """Parse `directory/manifest.json`; DatasetError when it is absent or malformed."""
    path = Path(directory) / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(path, "no manifest (not a dataset directory, or collection unfinished)")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(path, f"unreadable manifest: {error}") from None
    return _parse(path, raw)


def _parse(path: Path, raw: Any) -> DatasetManifest:
    if not isinstance(raw, dict):
        raise DatasetError(path, "manifest must be a JSON object")
    top = {"schema_version": int, "dataset_seed": int, "requested_episodes": int, "config": dict}
    for key, kind in top.items():
        if not isinstance(raw.get(key), kind) or isinstance(raw.get(key), bool):
            raise DatasetError(path, f"manifest field {key!r} missing or not {kind.__name__}")
    if not isinstance(raw.get("shards"), list):
        raise DatasetError(path, "manifest field 'shards' missing or not a list")
    shards = [_parse_shard(path, i, entry) for i, entry in enumerate(raw["shards"])]
    return DatasetManifest(
        schema_version=raw["schema_version"],
        dataset_seed=raw["dataset_seed"],
        requested_episodes=raw["requested_episodes"],
        config=raw["config"],
        shards=shards,
    )


def _parse_shard(path: Path, position: int, entry: Any) -> ShardEntry:
    where = f"manifest shards[{position}]"
    if not isinstance(entry, dict):
        raise DatasetError(path, f"{where} is not an object")
    name, ids, steps, sha = (entry.get(k) for k in ("name", "episode_ids", "steps", "sha256"))
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise DatasetError(path, f"{where}: 'name' must be a plain file name, got {name!r}")
    if not isinstance(ids, list) or not all(_is_int(i) for i in ids):
        raise DatasetError(path, f"{where} ({name}): 'episode_ids' must be a list of integers")
    if not _is_int(steps) or steps < 0:
        raise DatasetError(path, f"{where} ({name}): 'steps' must be a non-negative integer")
    if sha is None:
        raise DatasetError(
            path, f"{where} ({name}): no 'sha256' (a manifest this code cannot verify); "
            "recollect the dataset"
        )
    if not isinstance(sha, str) or len(sha) != 64:
        raise DatasetError(path, f"{where} ({name}): 'sha256' must be 64 hex digits")
    return ShardEntry(name=name, episode_ids=list(ids), steps=steps, sha256=sha)


def _is_int(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)
