"""HDF5 shards: write a batch of episodes atomically, read back their index and attributes.

Layout of one shard (rows are steps, episodes concatenated in the order given):

- root arrays `observations`, `actions`, `rewards`, `terminals`, `timeouts`,
  `next_observations` (D4RL names, dtypes and shapes from `schema.ROOT_ARRAYS`);
- `infos/<name>` per `schema.INFO_ARRAYS`;
- `episodes/<field>` one row per episode for every `schema.EPISODE_FIELDS` plus `episodes/start`
  (first row of the episode). `policy` is stored as its position in `POLICY_NAMES` (uint8, the
  names are in the `policy_names` attribute), `map` as fixed-length ASCII bytes;
- attributes: `schema_version`, `observation_layout` and `policy_names` (JSON), the caller's
  `attrs` (dicts and lists as JSON strings, their keys listed in the `json_attrs` attribute).

Every array is chunked (~512 KiB chunks), byte-shuffled, compressed and Fletcher-32 checksummed,
and the file uses HDF5 >= 1.10 structures whose metadata is checksummed too, so a flipped byte
surfaces as a read error instead of silently wrong numbers.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from didrive.data.atomic import TMP_SUFFIX, atomic_path
from didrive.data.checks import episode_problems, nonfinite_problem
from didrive.data.errors import DatasetError
from didrive.data.layout import layout_table
from didrive.data.schema import (
    EPISODE_DTYPES,
    EPISODE_FIELDS,
    EPISODE_START,
    INFO_ARRAYS,
    OPTIONAL_EPISODE_FIELDS,
    POLICY_NAMES,
    ROOT_ARRAYS,
    SCHEMA_VERSION,
    EpisodeMeta,
    EpisodeRecord,
)

SHARD_SUFFIXES: tuple[str, ...] = (".h5", ".hdf5")
"""File endings treated as shards when a dataset directory is scanned."""
COMPRESSION = "gzip"
COMPRESSION_LEVEL = 4
CHUNK_BYTES = 1 << 19
LIBVER = ("v110", "latest")
RESERVED_ATTRS = ("schema_version", "observation_layout", "policy_names", "json_attrs")


@dataclass(frozen=True)
class ShardSummary:
    """What a shard holds, from its episode index alone."""

    path: Path
    episode_ids: tuple[int, ...]
    steps: int

    @property
    def episodes(self) -> int:
        return len(self.episode_ids)


# -- writing ------------------------------------------------------------------------------------


def write_shard(
    path: Path, episodes: Sequence[EpisodeRecord], attrs: dict[str, Any]
) -> ShardSummary:
    """Write `episodes` to `path` atomically: a temporary file in the same folder, fsync, rename.

    Raises ValueError for a record that fails `EpisodeRecord.check`, has NaN/inf, a bad
    episode boundary or an index row that disagrees with its arrays; the target is then left
    untouched (an existing shard stays as it was) and no temporary file remains.
    """
    path = Path(path)
    _check_records(episodes)
    _check_attrs(attrs)
    with atomic_path(path) as tmp, h5py.File(tmp, "w", libver=LIBVER) as file:
        _write_contents(file, episodes, attrs)
    return ShardSummary(
        path, tuple(r.meta.episode_id for r in episodes), sum(r.meta.length for r in episodes)
    )


def _check_records(episodes: Sequence[EpisodeRecord]) -> None:
    if not episodes:
        raise ValueError("write_shard: no episodes")
    seen: set[int] = set()
    for record in episodes:
        record.check()
        problems = episode_problems(record.meta, record.arrays, record.infos)
        if problems:
            raise ValueError(problems[0])
        if record.meta.episode_id in seen:
            raise ValueError(f"episode {record.meta.episode_id}: appears twice in one shard")
        seen.add(record.meta.episode_id)


def _check_attrs(attrs: dict[str, Any]) -> None:
    reserved = sorted(set(attrs) & set(RESERVED_ATTRS))
    if reserved:
        raise ValueError(f"write_shard: attrs {reserved} are reserved for the format")
    for key, value in attrs.items():
        _encode_attr(key, value)


def _write_contents(file: h5py.File, episodes: Sequence[EpisodeRecord], attrs: dict) -> None:
    for name in ROOT_ARRAYS:
        _write_steps(file, name, [r.arrays[name] for r in episodes], episodes)
    for name in INFO_ARRAYS:
        _write_steps(file, f"infos/{name}", [r.infos[name] for r in episodes], episodes)
    for name, values in _encode_index([r.meta for r in episodes]).items():
        _create(file, f"episodes/{name}", values)
    json_keys = sorted(k for k, v in attrs.items() if _is_json(v))
    own = {
        "schema_version": SCHEMA_VERSION,
        "observation_layout": json.dumps(layout_table()),
        "policy_names": json.dumps(list(POLICY_NAMES)),
        "json_attrs": json.dumps(json_keys),
    }
    for key, value in {**own, **{k: _encode_attr(k, v) for k, v in attrs.items()}}.items():
        # Strings as fixed-length bytes: they live in the checksummed object header, while
        # h5py's default variable-length strings go to the unchecksummed global heap.
        file.attrs[key] = np.bytes_(value.encode()) if isinstance(value, str) else value


def _write_steps(
    file: h5py.File, name: str, parts: list[np.ndarray], episodes: Sequence[EpisodeRecord]
) -> None:
    for record, part in zip(episodes, parts, strict=True):
        problem = nonfinite_problem(name, part)
        if problem:
            raise ValueError(f"episode {record.meta.episode_id}: {problem}")
    _create(file, name, np.concatenate(parts))


def _create(file: h5py.File, name: str, values: np.ndarray) -> None:
    row_bytes = max(1, values[:1].nbytes)
    rows = int(min(len(values), max(1, CHUNK_BYTES // row_bytes)))
    file.create_dataset(
        name,
        data=values,
        chunks=(rows, *values.shape[1:]),
        compression=COMPRESSION,
        compression_opts=COMPRESSION_LEVEL,
        shuffle=True,
        fletcher32=True,
    )


def _encode_index(metas: Sequence[EpisodeMeta]) -> dict[str, np.ndarray]:
    columns: dict[str, np.ndarray] = {}
    for field in EPISODE_FIELDS:
        values = [getattr(meta, field) for meta in metas]
        if field == "policy":
            columns[field] = np.array([POLICY_NAMES.index(v) for v in values], dtype=np.uint8)
        elif EPISODE_DTYPES[field] == "S":
            columns[field] = np.array([v.encode("ascii") for v in values], dtype="S")
        else:
            columns[field] = np.array(values, dtype=EPISODE_DTYPES[field])
    lengths = columns["length"]
    columns[EPISODE_START] = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return columns


def _is_json(value: Any) -> bool:
    return isinstance(value, dict | list | tuple)


def _encode_attr(key: str, value: Any) -> Any:
    if _is_json(value):
        try:
            return json.dumps(value, sort_keys=True)
        except TypeError as error:
            message = f"write_shard: attr {key!r} is not JSON-serialisable: {error}"
            raise ValueError(message) from None
    if isinstance(value, str | bool | int | float | np.integer | np.floating | np.bool_):
        return value
    raise ValueError(f"write_shard: attr {key!r} has unsupported type {type(value).__name__}")


# -- reading ------------------------------------------------------------------------------------


@contextmanager
def open_shard(path: Path) -> Iterator[h5py.File]:
    """Open a shard read-only; any HDF5 failure inside the block becomes a DatasetError."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "no such shard file" if not path.exists() else "not a file")
    with reading(path):
        file = h5py.File(path, "r")
    try:
        with reading(path):
            yield file
    finally:
        file.close()


@contextmanager
def reading(path: Path, key: str | None = None) -> Iterator[None]:
    """Turn h5py/HDF5 exceptions raised in the block into one DatasetError naming `path`."""
    try:
        yield
    except DatasetError:
        raise
    except (KeyError, OSError, RuntimeError, ValueError, TypeError) as error:
        problem = describe_hdf5_error(path, error)
        raise DatasetError(path, f"{key}: {problem}" if key else problem) from None


def describe_hdf5_error(path: Path, error: BaseException) -> str:
    """One human line for an h5py failure (truncated, not HDF5, corrupt, missing key)."""
    text = _first_line(error)
    if "truncated file" in text:
        size = path.stat().st_size if path.exists() else 0
        return f"truncated HDF5 file ({size} bytes on disk; {text})"
    if "file signature not found" in text:
        return "not an HDF5 file (no HDF5 signature)"
    if "checksum" in text:
        return f"corrupt HDF5 file (checksum mismatch: {text})"
    if isinstance(error, KeyError) and "Unable to" not in text:
        return f"missing key {text}"
    return f"corrupt or unreadable HDF5 data ({type(error).__name__}: {text})"


def _first_line(error: BaseException) -> str:
    text = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    return text.strip().splitlines()[0] if text.strip() else type(error).__name__


def require(file: h5py.File, key: str, path: Path) -> h5py.Dataset:
    """The dataset at `key`, or a DatasetError naming the missing key."""
    with reading(path, key):
        node = file.get(key)
    if not isinstance(node, h5py.Dataset):
        raise DatasetError(path, f"missing key {key!r}")
    return node


def read_index(path: Path) -> dict[str, np.ndarray]:
    """The episode index, decoded: `policy` and the text fields as str arrays, plus `start`."""
    path = Path(path)
    with open_shard(path) as file:
        raw = {}
        for field in (*EPISODE_FIELDS, EPISODE_START):
            if field in OPTIONAL_EPISODE_FIELDS and f"episodes/{field}" not in file:
                continue  # a shard written before the field existed: filled in below
            node = require(file, f"episodes/{field}", path)
            expected = EPISODE_DTYPES.get(field, "int64")
            if node.dtype.kind != np.dtype(expected).kind or node.ndim != 1:
                raise DatasetError(
                    path, f"episodes/{field} is {node.dtype}{node.shape}, expected 1-d {expected}"
                )
            with reading(path, f"episodes/{field}"):
                raw[field] = node[()]
    sizes = {len(values) for values in raw.values()}
    if len(sizes) != 1:
        raise DatasetError(path, f"episodes/ arrays have different lengths {sorted(sizes)}")
    codes = raw["policy"].astype(np.int64)
    if codes.size and (codes.min() < 0 or codes.max() >= len(POLICY_NAMES)):
        raise DatasetError(
            path, f"episodes/policy has codes outside 0..{len(POLICY_NAMES) - 1} (unknown policy)"
        )
    raw["policy"] = np.array([POLICY_NAMES[c] for c in codes], dtype=object)
    count = len(raw["episode_id"])
    for field, default in OPTIONAL_EPISODE_FIELDS.items():
        if field not in raw:
            raw[field] = np.full(count, default, dtype=object if isinstance(default, str)
                                 else EPISODE_DTYPES[field])
    for field in (f for f in EPISODE_FIELDS if EPISODE_DTYPES[f] == "S"):  # map, end_cause...
        raw[field] = np.array([_text(v) for v in raw[field]], dtype=object)
    return raw


def _text(value: bytes | str) -> str:
    return value.decode("ascii", "replace") if isinstance(value, bytes) else value


def index_metas(index: dict[str, np.ndarray]) -> list[EpisodeMeta]:
    """The decoded index as EpisodeMeta rows."""
    return [
        EpisodeMeta(**{f: _python(index[f][i]) for f in EPISODE_FIELDS})
        for i in range(len(index["episode_id"]))
    ]


def _python(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def shard_summary(path: Path) -> ShardSummary:
    """Episode ids and step count from the episode index (no step arrays are read)."""
    index = read_index(path)
    return ShardSummary(
        Path(path),
        tuple(int(i) for i in index["episode_id"]),
        int(index["length"].sum()),
    )


def read_attrs(path: Path) -> dict[str, Any]:
    """The shard's attributes with JSON ones decoded (observation_layout, env_config, ...)."""
    path = Path(path)
    with open_shard(path) as file:
        raw = {key: _python(value) for key, value in file.attrs.items()}
    json_keys = {"observation_layout", "policy_names", *_json_list(raw.get("json_attrs"), path)}
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if key == "json_attrs":
            continue
        if isinstance(value, bytes):
            value = value.decode()
        if key in json_keys and isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                raise DatasetError(path, f"attribute {key!r} is not valid JSON") from None
        out[key] = value
    return out


def _json_list(value: Any, path: Path) -> list[str]:
    if value is None:
        return []
    try:
        keys = json.loads(value)
    except (TypeError, json.JSONDecodeError):
        raise DatasetError(path, "attribute 'json_attrs' is not a JSON list") from None
    return [str(k) for k in keys]


def is_shard_name(name: str) -> bool:
    """Whether a directory entry counts as a shard (hidden temporaries never do)."""
    return not name.startswith(".") and name.endswith(SHARD_SUFFIXES)


def stale_temporaries(directory: Path) -> list[Path]:
    """Leftovers of interrupted writes in `directory` (safe to delete once no writer runs)."""
    return sorted(p for p in Path(directory).glob(f".*{TMP_SUFFIX}") if p.is_file())
