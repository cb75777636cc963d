"""Exporters for interoperability: a d3rlpy `MDPDataset` and a Minari dataset directory.

d3rlpy and minari are optional and imported inside the functions. Conventions:

- d3rlpy (2.8) takes flat rows in episode order and splits episodes at `terminals | timeouts`.
  A terminal (crash/off-road) step gets a zero next state and no bootstrap; a timeout episode's
  last step is not a transition there (d3rlpy has no s' for it), so
  `transition_count = steps - timeout episodes`.
- Minari (0.5) stores one group per episode with T+1 observations (the last is the episode's
  final `next_observations` row), `terminations`/`truncations` from terminals/timeouts, the
  original episode id, policy, map and density as episode options. Per-step infos are not
  exported (Minari wants T+1 of them, the world reports T).
"""

from __future__ import annotations

import importlib
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from didrive.data.layout import OBS_DIM
from didrive.data.loader import OfflineDataset, Split, load_dataset
from didrive.data.schema import ACTION_DIM, EPISODE_START

# Lazy (docs/notes/architecture-imports.md): d3rlpy and minari (optional: INSTALL_HINTS), and
# gymnasium, which only Minari's spaces need.

MINARI_BATCH_EPISODES = 256
"""Episodes materialised at a time while writing Minari (bounds the extra memory)."""


INSTALL_HINTS: dict[str, str] = {
    # d3rlpy 2.8.1 pins gymnasium==1.0.0; the world needs 1.4, and d3rlpy runs fine on it.
    "d3rlpy": "pip install 'didrive[interop]' && pip install --no-deps d3rlpy==2.8.1",
    "minari": "pip install 'didrive[interop]'",
}


def _require(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"{module} is needed for this export: {INSTALL_HINTS[module]}") from None


def _as_dataset(source: Path | OfflineDataset) -> OfflineDataset:
    if isinstance(source, OfflineDataset):
        return source
    return load_dataset(Path(source), validation_fraction=0.0)


def _episode_rows(dataset: OfflineDataset, split: Split | None) -> Iterator[tuple[int, slice]]:
    """(position in the episode index, rows) of every episode in the split, in order."""
    starts, lengths = dataset.episodes[EPISODE_START], dataset.episodes["length"]
    in_train = dataset.train_mask[starts]
    for i, (start, length) in enumerate(zip(starts, lengths, strict=True)):
        if split is None or in_train[i] == (split == "train"):
            yield i, slice(int(start), int(start + length))


def to_d3rlpy(source: Path | OfflineDataset, split: Split | None = None) -> Any:
    """A `d3rlpy.dataset.MDPDataset` of the whole dataset or of one split's episodes."""
    _require("d3rlpy")
    from d3rlpy.constants import ActionSpace
    from d3rlpy.dataset import MDPDataset

    dataset = _as_dataset(source)
    if split is None:
        rows: slice | np.ndarray = slice(None)
    else:
        rows = np.concatenate(
            [np.arange(r.start, r.stop) for _, r in _episode_rows(dataset, split)]
        )
    return MDPDataset(
        observations=dataset.observations[rows],
        actions=dataset.actions[rows],
        rewards=dataset.rewards[rows].reshape(-1, 1),
        terminals=dataset.terminals[rows],
        timeouts=dataset.timeouts[rows],
        action_space=ActionSpace.CONTINUOUS,
        action_size=ACTION_DIM,
    )


def to_minari(
    source: Path | OfflineDataset,
    out_dir: Path,
    dataset_id: str,
    *,
    split: Split | None = None,
    description: str | None = None,
) -> Path:
    """Write a Minari dataset under the datasets root `out_dir`; return its directory.

    The result is `out_dir/<dataset_id>/` (`data/main_data.hdf5` + `data/metadata.json`);
    read it back with `MINARI_DATASETS_PATH=out_dir` and `minari.load_dataset(dataset_id)`.
    `dataset_id` follows Minari's `(namespace/)name-v<version>` syntax.
    """
    _require("minari")
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    dataset = _as_dataset(source)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    buffers = _minari_buffers(dataset, split, EpisodeBuffer)
    first = next(buffers, None)
    if first is None:
        raise ValueError(f"to_minari: no episodes in split {split!r}")
    with _minari_root(out_dir), warnings.catch_warnings():
        # Minari nags about optional provenance fields; ours is in the description.
        warnings.filterwarnings("ignore", message=r".*(is set to None|env_spec is None)")
        created = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=first,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
            action_space=gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
            algorithm_name="DiDrive collectors (expert / random exploration mix)",
            description=description or f"DiDrive offline driving dataset from {dataset.source}",
            jpeg_encoding=False,
        )
        for batch in buffers:
            created.update_dataset_from_buffer(batch)
    return out_dir / dataset_id


@contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point MINARI_DATASETS_PATH at `root` for the block (Minari resolves paths only so)."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root.resolve())
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _minari_buffers(
    dataset: OfflineDataset, split: Split | None, buffer_type: Any
) -> Iterator[list]:
    batch: list = []
    episodes = dataset.episodes
    for i, rows in _episode_rows(dataset, split):
        observations = np.concatenate(
            [dataset.observations[rows], dataset.final_observations[i : i + 1]]
        )
        batch.append(
            buffer_type(
                seed=int(episodes["seed"][i]),
                options={
                    "episode_id": int(episodes["episode_id"][i]),
                    "policy": str(episodes["policy"][i]),
                    "map": str(episodes["map"][i]),
                    "vehicles": int(episodes["vehicles"][i]),
                },
                observations=observations,
                actions=dataset.actions[rows],
                rewards=dataset.rewards[rows].astype(np.float64),
                terminations=dataset.terminals[rows] > 0,
                truncations=dataset.timeouts[rows] > 0,
                infos={},
            )
        )
        if len(batch) == MINARI_BATCH_EPISODES:
            yield batch
            batch = []
    if batch:
        yield batch
