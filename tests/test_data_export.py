"""Exporters round trip: d3rlpy MDPDataset and a Minari dataset directory read back."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from didrive.data.loader import load_dataset
from didrive.data.shards import write_shard
from didrive.data.synthetic import synthetic_episode

ENDINGS = ("timeout", "collision", "offroad")


@pytest.fixture
def shard(tmp_path: Path) -> Path:
    records = [
        synthetic_episode(
            i, 12 + 3 * i, policy="random" if i % 4 == 0 else "expert", end=ENDINGS[i % 3]
        )
        for i in range(9)
    ]
    path = tmp_path / "s.h5"
    write_shard(path, records, {})
    return path


def test_to_d3rlpy(shard: Path) -> None:
    pytest.importorskip(
        "d3rlpy", reason="d3rlpy not installed (see didrive.data.export.INSTALL_HINTS)"
    )
    from didrive.data.export import to_d3rlpy

    data = load_dataset(shard, validation_fraction=0.3, seed=0)
    mdp = to_d3rlpy(data)
    timeouts = int(data.timeouts.sum())
    assert len(mdp.episodes) == data.num_episodes == 9
    assert mdp.transition_count == data.size - timeouts  # no s' after a timeout's last step
    for episode, length in zip(mdp.episodes, data.episodes["length"], strict=True):
        assert episode.size() == length
    first = mdp.episodes[0]
    np.testing.assert_array_equal(first.observations, data.observations[: first.size()])
    assert bool(first.terminated) == bool(data.terminals[first.size() - 1])
    terminated = sum(bool(e.terminated) for e in mdp.episodes)
    assert terminated == int(data.terminals.sum())
    val = to_d3rlpy(data, split="validation")
    assert len(val.episodes) == len(data.split_episode_ids("validation"))


def test_to_minari(shard: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip(
        "minari", reason="minari not installed (see didrive.data.export.INSTALL_HINTS)"
    )
    import minari

    from didrive.data.export import to_minari

    root = tmp_path / "minari"
    out = to_minari(shard, root, "didrive/town03/test-v0")
    assert out == root / "didrive/town03/test-v0" and (out / "data" / "metadata.json").is_file()
    assert "MINARI_DATASETS_PATH" not in os.environ or os.environ["MINARI_DATASETS_PATH"] != str(
        root
    )
    data = load_dataset(shard, validation_fraction=0.0)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    loaded = minari.load_dataset("didrive/town03/test-v0")
    assert loaded.total_episodes == data.num_episodes and loaded.total_steps == data.size
    for episode, length, start in zip(
        loaded.iterate_episodes(), data.episodes["length"], data.episodes["start"], strict=True
    ):
        assert episode.observations.shape == (length + 1, data.observations.shape[1])
        rows = slice(int(start), int(start + length))
        np.testing.assert_array_equal(episode.observations[:-1], data.observations[rows])
        np.testing.assert_array_equal(episode.observations[-1], data.next_observations[rows][-1])
        np.testing.assert_allclose(episode.rewards, data.rewards[rows])
        assert episode.terminations[-1] == bool(data.terminals[rows][-1])
        assert episode.truncations[-1] == bool(data.timeouts[rows][-1])
