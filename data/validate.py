"""Check a dataset directory (manifest + shards) or one shard file against the schema.

Every problem is a DatasetError naming the file and what is wrong; the report collects them
instead of stopping at the first, so one run shows everything that needs fixing. Structural
problems of a shard (unreadable, missing key, wrong dtype/shape) stop that shard's checks, since
the data checks after them would only repeat the same cause.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from didrive.data.checks import episode_problems, nonfinite_problem
from didrive.data.errors import DatasetError
from didrive.data.layout import layout_table
from didrive.data.manifest import MANIFEST_NAME, DatasetManifest, read_manifest, verify_shard
from didrive.data.schema import (
    EPISODE_START,
    INFO_ARRAYS,
    POLICY_NAMES,
    ROOT_ARRAYS,
    SCHEMA_VERSION,
    EpisodeMeta,
)
from didrive.data.shards import (
    ShardSummary,
    index_metas,
    is_shard_name,
    open_shard,
    read_attrs,
    read_index,
    reading,
    stale_temporaries,
)

MAX_PROBLEMS_PER_SHARD = 20

STEP_SPECS: dict[str, tuple[str, tuple[int, ...]]] = {
    **ROOT_ARRAYS,
    **{f"infos/{name}": spec for name, spec in INFO_ARRAYS.items()},
}
"""Every per-step array of a shard by its key."""


@dataclass(frozen=True)
class ValidationReport:
    """What was checked and every problem found (empty `problems` means valid)."""

    path: Path
    shards: tuple[ShardSummary, ...]
    problems: tuple[DatasetError, ...]
    notes: tuple[str, ...] = ()
    """Harmless findings, e.g. temporaries left by an interrupted writer."""

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def episodes(self) -> int:
        return sum(shard.episodes for shard in self.shards)

    @property
    def steps(self) -> int:
        return sum(shard.steps for shard in self.shards)

    def raise_first(self) -> None:
        """Raise the first problem, if any (for callers that want an exception)."""
        if self.problems:
            raise self.problems[0]


def validate_dataset(path: Path) -> ValidationReport:
    """Validate a dataset directory, its manifest.json, or a single shard file."""
    path = Path(path)
    if path.name == MANIFEST_NAME and path.is_file():
        path = path.parent
    if path.is_dir():
        return _validate_directory(path)
    summary, problems = validate_shard(path)
    return ValidationReport(path, (summary,) if summary else (), tuple(problems))


# -- one shard ------------------------------------------------------------------------------------


def validate_shard(path: Path) -> tuple[ShardSummary | None, list[DatasetError]]:
    """All problems of one shard file; the summary is None when its index is unusable."""
    path = Path(path)
    try:
        attrs = read_attrs(path)
        index = read_index(path)
        problems = [DatasetError(path, p) for p in _attr_problems(attrs)]
        problems += [DatasetError(path, p) for p in _index_problems(index)]
        summary = ShardSummary(
            path, tuple(int(i) for i in index["episode_id"]), int(index["length"].sum())
        )
        if problems:
            return summary, problems
        with open_shard(path) as file:
            _check_structure(file, path, summary.steps)
            problems += [DatasetError(path, p) for p in _data_problems(file, path, index, attrs)]
    except DatasetError as error:
        return None, [error]
    return summary, problems[:MAX_PROBLEMS_PER_SHARD]


def _attr_problems(attrs: dict[str, Any]) -> Iterator[str]:
    version = attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        yield f"schema_version is {version!r}, this code reads {SCHEMA_VERSION}"
    if attrs.get("observation_layout") != layout_table():
        yield "observation_layout attribute differs from data.layout (other observation order)"
    if attrs.get("policy_names") != list(POLICY_NAMES):
        yield f"policy_names attribute is {attrs.get('policy_names')!r}, expected {POLICY_NAMES}"


def _index_problems(index: dict[str, np.ndarray]) -> Iterator[str]:
    lengths, starts = index["length"].astype(np.int64), index[EPISODE_START].astype(np.int64)
    if lengths.size == 0:
        yield "episode index is empty"
        return
    if (lengths < 1).any():
        yield f"episode {int(index['episode_id'][np.argmax(lengths < 1)])} has length < 1"
    expected = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    bad = np.flatnonzero(starts != expected)
    if bad.size:
        i = int(bad[0])
        yield (
            f"bad episode boundary: episode {int(index['episode_id'][i])} starts at row "
            f"{int(starts[i])}, expected {int(expected[i])} (episodes must be contiguous)"
        )
    ids = index["episode_id"]
    if len(np.unique(ids)) != len(ids):
        values, counts = np.unique(ids, return_counts=True)
        yield f"duplicate episode ids within the shard: {values[counts > 1][:10].tolist()}"


def _check_structure(file: h5py.File, path: Path, steps: int) -> None:
    """DatasetError for the first missing key, wrong dtype or wrong shape of a step array."""
    with reading(path):
        file.visit(_ignore)  # walks every group index, so a damaged one fails here
    for key, (dtype, shape) in STEP_SPECS.items():
        with reading(path, key):
            node = file.get(key)
        if not isinstance(node, h5py.Dataset):
            raise DatasetError(path, f"missing key {key!r}")
        if node.dtype != np.dtype(dtype):
            raise DatasetError(path, f"{key} has dtype {node.dtype}, expected {dtype}")
        if node.shape[1:] != shape:
            raise DatasetError(
                path,
                f"{key} has per-step shape {node.shape[1:]}, expected {shape} (wrong dimension)",
            )
        if node.shape[0] != steps:
            raise DatasetError(
                path, f"{key} has {node.shape[0]} rows, the episode index covers {steps}"
            )


def _ignore(name: str) -> None:
    return None


def _data_problems(
    file: h5py.File, path: Path, index: dict[str, np.ndarray], attrs: dict[str, Any]
) -> list[str]:
    problems: list[str] = []
    arrays: dict[str, np.ndarray] = {}
    for key in STEP_SPECS:
        with reading(path, key):
            arrays[key] = file[key][()]
        problem = nonfinite_problem(key, arrays[key])
        if problem:
            problems.append(problem)
    if problems:
        return problems
    infos = {name: arrays[f"infos/{name}"] for name in INFO_ARRAYS}
    max_steps = _max_steps(attrs)
    for meta, start in zip(index_metas(index), index[EPISODE_START], strict=True):
        rows = slice(int(start), int(start) + meta.length)
        episode_arrays = {name: arrays[name][rows] for name in ROOT_ARRAYS}
        episode_infos = {name: values[rows] for name, values in infos.items()}
        problems += episode_problems(meta, episode_arrays, episode_infos)
        if max_steps is not None:
            problems += _length_problems(meta.episode_id, meta.length, meta.success, max_steps)
        problems += _config_problems(meta, attrs)
        if len(problems) >= MAX_PROBLEMS_PER_SHARD:
            break
    return problems


def _max_steps(attrs: dict[str, Any]) -> int | None:
    config = attrs.get("env_config")
    value = config.get("max_steps") if isinstance(config, dict) else None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _config_problems(meta: EpisodeMeta, attrs: dict[str, Any]) -> list[str]:
    """The episode's map and density against the shard's env_config, where it records them."""
    config = attrs.get("env_config")
    if not isinstance(config, dict):
        return []
    problems = []
    if isinstance(config.get("map"), str) and meta.map != config["map"]:
        problems.append(
            f"episode {meta.episode_id}: map {meta.map!r}, env_config has {config['map']!r}"
        )
    densities = config.get("vehicles")
    allowed = densities if isinstance(densities, list) else [densities]
    if all(isinstance(v, int) for v in allowed) and meta.vehicles not in allowed:
        problems.append(
            f"episode {meta.episode_id}: {meta.vehicles} vehicles, env_config has {densities}"
        )
    return problems


def _length_problems(episode_id: int, length: int, timeout: bool, max_steps: int) -> list[str]:
    if timeout and length != max_steps:
        return [f"episode {episode_id}: timeout after {length} steps, env max_steps is {max_steps}"]
    if length > max_steps:
        return [f"episode {episode_id}: {length} steps, longer than env max_steps {max_steps}"]
    return []


# -- a dataset directory --------------------------------------------------------------------------


def _validate_directory(directory: Path) -> ValidationReport:
    try:
        manifest = read_manifest(directory)
    except DatasetError as error:
        return ValidationReport(directory, (), (error,))
    manifest_path = directory / MANIFEST_NAME
    problems: list[DatasetError] = []
    if manifest.schema_version != SCHEMA_VERSION:
        problems.append(
            DatasetError(
                manifest_path,
                f"schema_version is {manifest.schema_version}, this code reads {SCHEMA_VERSION}",
            )
        )
    summaries: list[ShardSummary] = []
    for entry_problems, summary in _listed_shards(directory, manifest):
        problems += entry_problems
        if summary is not None:
            summaries.append(summary)
    problems += _unlisted_shards(directory, manifest)
    problems += _duplicate_ids(summaries)
    if manifest.total_episodes != manifest.requested_episodes:
        problems.append(
            DatasetError(
                manifest_path,
                f"incomplete dataset: {manifest.total_episodes} episodes listed, "
                f"{manifest.requested_episodes} requested",
            )
        )
    stale = stale_temporaries(directory)
    notes = tuple(f"{p}: temporary file of an interrupted write" for p in stale)
    return ValidationReport(directory, tuple(summaries), tuple(problems), notes)


def _listed_shards(
    directory: Path, manifest: DatasetManifest
) -> Iterator[tuple[list[DatasetError], ShardSummary | None]]:
    seen: set[str] = set()
    for entry in manifest.shards:
        path = directory / entry.name
        if entry.name in seen:
            yield [DatasetError(directory / MANIFEST_NAME, f"{entry.name} listed twice")], None
            continue
        seen.add(entry.name)
        try:
            # Known-damaged bytes are not handed to HDF5: corrupt metadata can make it spin.
            verify_shard(directory, entry)
        except DatasetError as error:
            yield [error], None
            continue
        summary, problems = validate_shard(path)
        if summary is not None:
            if list(summary.episode_ids) != list(entry.episode_ids):
                problems.append(DatasetError(path, "episode ids differ from manifest.json"))
            if summary.steps != entry.steps:
                problems.append(
                    DatasetError(path, f"{summary.steps} steps, manifest.json says {entry.steps}")
                )
        yield problems, summary


def _unlisted_shards(directory: Path, manifest: DatasetManifest) -> list[DatasetError]:
    listed = {entry.name for entry in manifest.shards}
    return [
        DatasetError(path, "unlisted shard: on disk but not in manifest.json")
        for path in sorted(directory.iterdir())
        if path.is_file() and is_shard_name(path.name) and path.name not in listed
    ]


def _duplicate_ids(summaries: list[ShardSummary]) -> list[DatasetError]:
    owner: dict[int, Path] = {}
    problems: list[DatasetError] = []
    for summary in summaries:
        clashes = [i for i in summary.episode_ids if i in owner]
        if clashes:
            first = owner[clashes[0]]
            problems.append(
                DatasetError(
                    summary.path,
                    f"duplicate episode ids across shards: {clashes[:10]} also in {first.name}",
                )
            )
        for i in summary.episode_ids:
            owner.setdefault(i, summary.path)
    return problems
