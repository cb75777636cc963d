"""Shards -> training arrays in RAM, an episode-level train/validation split and normalisation.

Rows come out sorted by episode id (each episode's steps contiguous and in time order), so the
arrays do not depend on which collector finished which shard first. The arrays are preallocated
once and filled shard by shard: peak memory is the dataset plus one shard's largest array.
At the paper's scale (1.1 M steps) `observations` is 1.35 GB and `next_observations` another
1.35 GB; pass `next_observations=False` to keep only the per-episode final observation and get
next states through `OfflineDataset.next_observations_at`. A directory's shards are checked
against the manifest's sha256 before HDF5 reads them (streamed sha256, about a second per GB:
docs/notes/dataset.md), so a shard changed after collection is refused by name.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from didrive.data.errors import DatasetError
from didrive.data.layout import OBS_DIM
from didrive.data.manifest import read_manifest, verify_shards
from didrive.data.schema import EPISODE_FIELDS, EPISODE_START, ROOT_ARRAYS
from didrive.data.shards import open_shard, read_index, reading

Split = Literal["train", "validation"]
STD_FLOOR = 1e-3
"""Smallest observation std used for normalisation (constant features would divide by ~0)."""
NORM_CHUNK_ROWS = 1 << 16


@dataclass(frozen=True, eq=False)
class Normalization:
    """Statistics of the training split; saved with checkpoints to normalise at test time."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    """Per-dimension std, floored at `std_floor`."""
    reward_mean: float
    reward_std: float
    reward_min: float
    reward_max: float
    std_floor: float = STD_FLOOR

    def to_dict(self) -> dict[str, Any]:
        return {
            "obs_mean": self.obs_mean.tolist(),
            "obs_std": self.obs_std.tolist(),
            "reward_mean": self.reward_mean,
            "reward_std": self.reward_std,
            "reward_min": self.reward_min,
            "reward_max": self.reward_max,
            "std_floor": self.std_floor,
        }

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Normalization:
        return cls(
            obs_mean=np.asarray(raw["obs_mean"], dtype=np.float32),
            obs_std=np.asarray(raw["obs_std"], dtype=np.float32),
            reward_mean=float(raw["reward_mean"]),
            reward_std=float(raw["reward_std"]),
            reward_min=float(raw["reward_min"]),
            reward_max=float(raw["reward_max"]),
            std_floor=float(raw.get("std_floor", STD_FLOOR)),
        )


@dataclass(frozen=True, eq=False)
class OfflineDataset:
    """A whole dataset as flat float32 step arrays plus its episode index and split."""

    source: Path
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    next_observations: np.ndarray | None
    """None when loaded with `next_observations=False` (see `next_observations_at`)."""
    episode_ids: np.ndarray
    """Episode id of every row (int64)."""
    episodes: dict[str, np.ndarray]
    """Episode index sorted by id: EPISODE_FIELDS plus `start` (row in these arrays)."""
    final_observations: np.ndarray
    """(episodes, OBS_DIM) next observation after each episode's last step."""
    train_mask: np.ndarray
    """Per row: True for rows of training episodes."""
    normalization: Normalization

    @property
    def size(self) -> int:
        return len(self.rewards)

    @property
    def num_episodes(self) -> int:
        return len(self.episodes["episode_id"])

    @property
    def validation_mask(self) -> np.ndarray:
        return ~self.train_mask

    def episodes_in(self, split: Split) -> np.ndarray:
        """Per episode (index order): True for the episodes of one split."""
        in_train = self.train_mask[self.episodes[EPISODE_START]]
        return in_train if split == "train" else ~in_train

    def split_episode_ids(self, split: Split) -> np.ndarray:
        """Sorted episode ids of one split."""
        return self.episodes["episode_id"][self.episodes_in(split)]

    def rows(self, split: Split) -> np.ndarray:
        """Row indices of one split (for sampling minibatches)."""
        return np.flatnonzero(self.train_mask if split == "train" else ~self.train_mask)

    def next_observations_at(self, rows: np.ndarray) -> np.ndarray:
        """s' for the given rows, from `next_observations` or rebuilt from the next row."""
        rows = np.asarray(rows, dtype=np.int64)
        if self.next_observations is not None:
            return self.next_observations[rows]
        last = (self.terminals[rows] > 0) | (self.timeouts[rows] > 0)
        out = self.observations[np.minimum(rows + 1, self.size - 1)]
        if last.any():
            episode = np.searchsorted(self.episodes[EPISODE_START], rows[last], side="right") - 1
            out[last] = self.final_observations[episode]
        return out


def normalize_observations(observations: np.ndarray, norm: Normalization) -> np.ndarray:
    """(obs - mean) / std as float32, for any leading shape."""
    return ((observations - norm.obs_mean) / norm.obs_std).astype(np.float32, copy=False)


def normalize_rewards(rewards: np.ndarray, norm: Normalization) -> np.ndarray:
    """(r - mean) / std as float32 (std floored like the observations')."""
    std = max(norm.reward_std, norm.std_floor)
    return ((rewards - norm.reward_mean) / std).astype(np.float32, copy=False)


def load_dataset(
    path: Path,
    validation_fraction: float = 0.1,
    seed: int = 0,
    *,
    next_observations: bool = True,
    std_floor: float = STD_FLOOR,
) -> OfflineDataset:
    """Load a dataset directory (shards in its manifest) or one shard file into RAM.

    The split is by episode, stratified by behaviour policy, and a pure function of (episode
    ids, policies, validation_fraction, seed). Normalisation uses training rows only.
    """
    path = Path(path)
    if not 0.0 <= validation_fraction < 1.0:
        raise ValueError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
    shards = shard_paths(path)
    indices = [read_index(shard) for shard in shards]
    plan = _plan(shards, indices)
    arrays = _allocate(plan.total, next_observations)
    final = np.empty((len(plan.episodes["episode_id"]), OBS_DIM), dtype=np.float32)
    for shard, index, dest, positions in zip(
        shards, indices, plan.dest_starts, plan.final_rows, strict=True
    ):
        _fill(shard, index, dest, positions, arrays, final)
    episode_ids = np.repeat(plan.episodes["episode_id"], plan.episodes["length"])
    train_episodes = split_episodes(plan.episodes, validation_fraction, seed)
    train_mask = np.repeat(train_episodes, plan.episodes["length"])
    norm = compute_normalization(arrays["observations"], arrays["rewards"], train_mask, std_floor)
    return OfflineDataset(
        source=path,
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=arrays["timeouts"],
        next_observations=arrays.get("next_observations"),
        episode_ids=episode_ids,
        episodes=plan.episodes,
        final_observations=final,
        train_mask=train_mask,
        normalization=norm,
    )


def shard_paths(path: Path) -> list[Path]:
    """The shard files of a dataset directory (manifest order, each verified against its sha256:
    ShardChecksumError names a changed one) or the file itself."""
    path = Path(path)
    if path.is_dir():
        manifest = read_manifest(path)
        if not manifest.shards:
            raise DatasetError(path / "manifest.json", "manifest lists no shards")
        return verify_shards(path, manifest)
    if not path.exists():
        raise DatasetError(path, "no such dataset file or directory")
    return [path]


@dataclass(frozen=True, eq=False)
class _Plan:
    total: int
    episodes: dict[str, np.ndarray]
    """Merged index sorted by episode id, `start` = row in the loaded arrays."""
    dest_starts: list[np.ndarray]
    """Per shard, per episode in file order: its first row in the loaded arrays."""
    final_rows: list[np.ndarray]
    """Per shard, per episode in file order: its position in the merged index."""


def _plan(shards: Sequence[Path], indices: Sequence[dict[str, np.ndarray]]) -> _Plan:
    ids = np.concatenate([index["episode_id"] for index in indices]).astype(np.int64)
    values, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        dupes = values[counts > 1][:10].tolist()
        owners = [
            shard.name
            for shard, index in zip(shards, indices, strict=True)
            if np.isin(dupes, index["episode_id"]).any()
        ]
        raise DatasetError(shards[0].parent, f"duplicate episode ids {dupes} in shards {owners}")
    order = np.argsort(ids, kind="stable")
    merged = {
        field: np.concatenate([index[field] for index in indices])[order]
        for field in EPISODE_FIELDS
    }
    lengths = merged["length"].astype(np.int64)
    merged[EPISODE_START] = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    position = np.empty(len(ids), dtype=np.int64)
    position[order] = np.arange(len(ids))
    bounds = np.cumsum([0, *[len(index["episode_id"]) for index in indices]])
    final_rows = [position[a:b] for a, b in itertools.pairwise(bounds)]
    dest = [merged[EPISODE_START][rows] for rows in final_rows]
    return _Plan(int(lengths.sum()), merged, dest, final_rows)


def _allocate(total: int, with_next: bool) -> dict[str, np.ndarray]:
    names = [n for n in ROOT_ARRAYS if with_next or n != "next_observations"]
    return {n: np.empty((total, *ROOT_ARRAYS[n][1]), dtype=np.float32) for n in names}


def _fill(
    shard: Path,
    index: dict[str, np.ndarray],
    dest_starts: np.ndarray,
    positions: np.ndarray,
    arrays: dict[str, np.ndarray],
    final: np.ndarray,
) -> None:
    """Copy one shard's episodes to their rows; `positions` = their rows in the merged index."""
    starts, lengths = index[EPISODE_START], index["length"]
    with open_shard(shard) as file:
        for name in ROOT_ARRAYS:
            expected = (int(lengths.sum()), *ROOT_ARRAYS[name][1])
            with reading(shard, name):
                node = file[name]
                if node.shape != expected:
                    raise DatasetError(shard, f"{name} has shape {node.shape}, expected {expected}")
                source = node[()]
            if name in arrays:
                for start, length, dest in zip(starts, lengths, dest_starts, strict=True):
                    arrays[name][dest : dest + length] = source[start : start + length]
            if name == "next_observations":
                final[positions] = source[starts + lengths - 1]
            del source


def split_episodes(
    episodes: dict[str, np.ndarray], validation_fraction: float, seed: int
) -> np.ndarray:
    """Per episode (index order): True for training. Stratified by policy, deterministic."""
    rng = np.random.default_rng(seed)
    train = np.ones(len(episodes["episode_id"]), dtype=bool)
    for policy in sorted(set(episodes["policy"].tolist())):
        members = np.flatnonzero(episodes["policy"] == policy)
        n_val = round(validation_fraction * len(members))
        if n_val and n_val == len(members):
            n_val -= 1  # keep every policy in the training split
        train[rng.permutation(members)[:n_val]] = False
    return train


def compute_normalization(
    observations: np.ndarray, rewards: np.ndarray, mask: np.ndarray, std_floor: float = STD_FLOOR
) -> Normalization:
    """Mean/std (two-pass, float64, chunked: no full-size temporary) over rows where `mask`."""
    count = int(mask.sum())
    if count == 0:
        raise ValueError("normalisation needs at least one training row")
    total = np.zeros(observations.shape[1], dtype=np.float64)
    for chunk in _chunks(observations, mask):
        total += chunk.sum(axis=0, dtype=np.float64)
    mean = total / count
    squares = np.zeros_like(mean)
    for chunk in _chunks(observations, mask):
        squares += np.square(chunk - mean).sum(axis=0)
    std = np.maximum(np.sqrt(squares / count), std_floor)
    train_rewards = rewards[mask].astype(np.float64)
    return Normalization(
        obs_mean=mean.astype(np.float32),
        obs_std=std.astype(np.float32),
        reward_mean=float(train_rewards.mean()),
        reward_std=float(train_rewards.std()),
        reward_min=float(train_rewards.min()),
        reward_max=float(train_rewards.max()),
        std_floor=std_floor,
    )


def _chunks(observations: np.ndarray, mask: np.ndarray) -> Iterator[np.ndarray]:
    for start in range(0, len(observations), NORM_CHUNK_ROWS):
        rows = slice(start, start + NORM_CHUNK_ROWS)
        yield observations[rows][mask[rows]]
