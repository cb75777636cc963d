"""Shards, manifest, validator and loader on real HDF5 files built from synthetic episodes."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from didrive.data.errors import DatasetError
from didrive.data.layout import OBS_DIM, layout_table
from didrive.data.loader import load_dataset, normalize_observations
from didrive.data.manifest import (
    MANIFEST_NAME,
    DatasetManifest,
    ShardEntry,
    file_sha256,
    read_manifest,
    write_manifest,
)
from didrive.data.schema import SCHEMA_VERSION, EpisodeRecord
from didrive.data.shards import (
    index_metas,
    read_attrs,
    read_index,
    shard_summary,
    write_shard,
)
from didrive.data.synthetic import synthetic_episode
from didrive.data.validate import validate_dataset

ATTRS = {
    "env_config": {"map": "town03", "max_steps": 40},
    "package_versions": {"numpy": np.__version__},
    "git_revision": "0123abc",
    "dataset_seed": 7,
    "shard_index": 0,
}
ENDINGS = ("timeout", "collision", "offroad")


def episodes(ids: range, timeout_length: int = 40) -> list[EpisodeRecord]:
    """Timeouts run max_steps (40), terminations stop earlier; every 5th episode is random."""
    out = []
    for i in ids:
        end = ENDINGS[i % 3]
        length = timeout_length if end == "timeout" else 10 + i % 17
        policy = "random" if i % 5 == 0 else "expert"
        out.append(synthetic_episode(i, length, policy=policy, end=end, vehicles=20 + 20 * (i % 3)))
    return out


def make_dataset(directory: Path, shards: list[range], requested: int | None = None) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    entries = []
    for number, ids in enumerate(shards):
        attrs = {**ATTRS, "shard_index": number}
        summary = write_shard(directory / f"shard-{number:05d}.h5", episodes(ids), attrs)
        entries.append(ShardEntry.from_summary(summary))
    total = sum(len(ids) for ids in shards)
    manifest = DatasetManifest(SCHEMA_VERSION, 7, requested or total, ATTRS["env_config"], entries)
    write_manifest(directory, manifest)
    return directory


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "ds", [range(0, 6), range(6, 14)])


def problems(path: Path) -> list[str]:
    return [str(error) for error in validate_dataset(path).problems]


def assert_one_problem(path: Path, bad_file: Path, *words: str) -> str:
    found = problems(path)
    assert found, f"validate_dataset({path}) found nothing"
    message = found[0]
    assert message.startswith(f"{bad_file}: "), message
    for word in words:
        assert word in message, message
    return message


# -- writing and reading back ---------------------------------------------------------------------


def test_round_trip_index_attrs_and_arrays(tmp_path: Path) -> None:
    records = episodes(range(3, 9))
    path = tmp_path / "s.h5"
    summary = write_shard(path, records, ATTRS)
    assert summary == shard_summary(path)
    assert summary.episode_ids == tuple(range(3, 9)) and summary.episodes == 6
    assert summary.steps == sum(r.meta.length for r in records)
    read_back = [dataclasses.asdict(m) for m in index_metas(read_index(path))]
    np.testing.assert_equal(read_back, [dataclasses.asdict(r.meta) for r in records])  # NaN == NaN
    attrs = read_attrs(path)
    assert attrs["schema_version"] == SCHEMA_VERSION
    assert attrs["observation_layout"] == layout_table()
    assert {k: attrs[k] for k in ATTRS} == ATTRS
    with h5py.File(path) as file:
        assert file["observations"].compression == "gzip" and file["observations"].fletcher32
        assert file["observations"].chunks[1] == OBS_DIM
    data = load_dataset(path, validation_fraction=0.0)
    for record in records:
        rows = data.episode_ids == record.meta.episode_id
        for name, values in record.arrays.items():
            np.testing.assert_array_equal(getattr(data, name)[rows], values.astype(np.float32))
    assert validate_dataset(path).ok


def test_loader_orders_episodes_by_id_whatever_the_shard_order(tmp_path: Path) -> None:
    make_dataset(tmp_path / "a", [range(0, 5), range(5, 9)])
    make_dataset(tmp_path / "b", [range(5, 9), range(0, 5)])
    one, two = load_dataset(tmp_path / "a"), load_dataset(tmp_path / "b")
    np.testing.assert_array_equal(one.episode_ids, two.episode_ids)
    np.testing.assert_array_equal(one.observations, two.observations)
    assert np.all(np.diff(one.episode_ids) >= 0)
    compact = load_dataset(tmp_path / "b", next_observations=False)
    assert compact.next_observations is None
    np.testing.assert_array_equal(
        compact.next_observations_at(np.arange(compact.size)), one.next_observations
    )


def test_failed_write_leaves_no_file_and_keeps_a_good_shard(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    bad = episodes(range(3))
    bad[1].arrays["actions"] = bad[1].arrays["actions"][:, :1]  # fails EpisodeRecord.check
    with pytest.raises(ValueError, match="actions"):
        write_shard(path, bad, ATTRS)
    assert list(tmp_path.iterdir()) == []

    write_shard(path, episodes(range(3)), ATTRS)
    good = file_sha256(path)
    # NaN in next_observations is found while the arrays are written: a failure midway.
    midway = episodes(range(3))
    midway[2].arrays["next_observations"][-1, 0] = np.nan
    with pytest.raises(ValueError, match="next_observations has 1 NaN"):
        write_shard(path, midway, ATTRS)
    assert file_sha256(path) == good
    assert [p.name for p in tmp_path.iterdir()] == ["s.h5"]


def test_write_rejects_inconsistent_episodes(tmp_path: Path) -> None:
    record = episodes(range(1))[0]
    early = dataclasses.replace(record, arrays={**record.arrays})
    early.arrays["timeouts"] = record.arrays["timeouts"].copy()
    early.arrays["timeouts"][3] = True
    with pytest.raises(ValueError, match="bad episode boundary"):
        write_shard(tmp_path / "s.h5", [early], ATTRS)
    with pytest.raises(ValueError, match="appears twice"):
        write_shard(tmp_path / "s.h5", [record, record], ATTRS)
    with pytest.raises(ValueError, match="reserved"):
        write_shard(tmp_path / "s.h5", [record], {"schema_version": 2})
    assert list(tmp_path.iterdir()) == []


def test_manifest_round_trip_and_errors(dataset: Path, tmp_path: Path) -> None:
    manifest = read_manifest(dataset)
    assert manifest.total_episodes == 14 and manifest.episode_ids() == list(range(14))
    assert manifest.total_steps == sum(e.steps for e in manifest.shards)
    with pytest.raises(DatasetError, match="no manifest"):
        read_manifest(tmp_path)
    (tmp_path / MANIFEST_NAME).write_text('{"schema_version": 1}')
    with pytest.raises(DatasetError, match="dataset_seed"):
        read_manifest(tmp_path)


# -- the validator --------------------------------------------------------------------------------


def test_valid_dataset_reports_counts(dataset: Path) -> None:
    report = validate_dataset(dataset)
    assert report.ok, report.problems
    assert report.episodes == 14 and len(report.shards) == 2
    assert report.steps == read_manifest(dataset).total_steps


def test_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(4)), ATTRS)
    os.truncate(path, path.stat().st_size // 2)
    assert_one_problem(path, path, "truncated")
    with pytest.raises(DatasetError, match="truncated"):
        shard_summary(path)


def test_corrupted_bytes(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(4)), ATTRS)
    with h5py.File(path) as file:
        offset = file["observations"].id.get_chunk_info(0).byte_offset
    raw = bytearray(path.read_bytes())
    raw[offset + 100 : offset + 116] = bytes(16)
    path.write_bytes(bytes(raw))
    assert_one_problem(path, path, "observations", "corrupt")


def test_not_hdf5_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    path.write_text("not a shard\n")
    assert_one_problem(path, path, "not an HDF5 file")
    assert_one_problem(tmp_path / "nope.h5", tmp_path / "nope.h5", "no such")


def test_missing_key(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(4)), ATTRS)
    with h5py.File(path, "a") as file:
        del file["infos/ttc"]
    assert_one_problem(path, path, "missing key", "infos/ttc")
    with h5py.File(path, "a") as file:
        del file["episodes/length"]
    with pytest.raises(DatasetError, match="missing key 'episodes/length'"):
        shard_summary(path)


def test_wrong_observation_dimension(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(4)), ATTRS)
    with h5py.File(path, "a") as file:
        short = file["observations"][:, :-1]
        del file["observations"]
        file["observations"] = short
    assert_one_problem(path, path, "observations", "(306,)", "expected (307,)")


def test_nan_in_a_float_array(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(4)), ATTRS)
    with h5py.File(path, "a") as file:
        file["rewards"][17] = np.inf
        file["observations"][5, 3] = np.nan
    message = assert_one_problem(path, path, "observations", "NaN/inf", "row 5")
    assert any("rewards" in p and "row 17" in p for p in problems(path)), message


@pytest.mark.parametrize(
    ("key", "row", "value", "words"),
    [
        ("episodes/start", 2, 1, ("bad episode boundary", "starts at row")),
        ("terminals", 3, True, ("bad episode boundary", "step 3")),
        ("timeouts", 39, False, ("exactly one of terminals/timeouts",)),
        ("episodes/length", 3, 39, ("has 103 rows", "covers 102")),
        ("next_observations", 4, 0.5, ("next_observations[4] != observations[5]",)),
        ("episodes/success", 1, True, ("success",)),
    ],
)
def test_bad_episode_boundaries(
    tmp_path: Path, key: str, row: int, value: object, words: tuple[str, ...]
) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(4)), ATTRS)
    with h5py.File(path, "a") as file:
        target = file[key]
        if target.ndim == 2:
            target[row, 0] = value
        else:
            target[row] = target[row] + value if key == "episodes/start" else value
    assert_one_problem(path, path, *words)


def test_timeout_length_checked_against_env_max_steps(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(3), timeout_length=30), ATTRS)
    assert_one_problem(path, path, "timeout after 30 steps", "max_steps is 40")


def test_map_and_density_checked_against_env_config(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    config = {"map": "town05", "vehicles": [20, 40], "max_steps": 40}
    write_shard(path, episodes(range(3)), {**ATTRS, "env_config": config})
    found = problems(path)
    assert any("map 'town03', env_config has 'town05'" in p for p in found), found
    assert any("episode 2: 60 vehicles, env_config has [20, 40]" in p for p in found), found


def test_duplicate_episode_ids_across_shards(tmp_path: Path) -> None:
    directory = make_dataset(tmp_path / "ds", [range(0, 4), range(3, 7)], requested=8)
    second = directory / "shard-00001.h5"
    assert_one_problem(directory, second, "duplicate episode ids", "[3]", "shard-00000.h5")
    with pytest.raises(DatasetError, match="duplicate episode ids"):
        load_dataset(directory)


def test_manifest_sha_mismatch(dataset: Path) -> None:
    shard = dataset / "shard-00001.h5"
    with h5py.File(shard, "a") as file:
        file.attrs["git_revision"] = "edited"
    assert_one_problem(dataset, shard, "sha256 mismatch")


def test_missing_shard(dataset: Path) -> None:
    shard = dataset / "shard-00000.h5"
    shard.unlink()
    assert_one_problem(dataset, shard, "missing shard")


def test_unlisted_shard(dataset: Path) -> None:
    extra = dataset / "shard-00099.h5"
    shutil.copy(dataset / "shard-00000.h5", extra)
    assert_one_problem(dataset, extra, "unlisted shard")
    # Hidden temporaries of an interrupted write are noted, not counted as shards.
    extra.rename(dataset / ".shard-00099.h5.123.abcd.tmp")
    report = validate_dataset(dataset)
    assert report.ok and len(report.notes) == 1


def test_incomplete_dataset(tmp_path: Path) -> None:
    directory = make_dataset(tmp_path / "ds", [range(0, 4)], requested=10)
    assert_one_problem(directory, directory / MANIFEST_NAME, "4 episodes listed, 10 requested")


def test_schema_version_and_policy_code(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    write_shard(path, episodes(range(4)), ATTRS)
    with h5py.File(path, "a") as file:
        file["episodes/policy"][0] = 9
    assert_one_problem(path, path, "unknown policy")
    with h5py.File(path, "a") as file:
        file["episodes/policy"][0] = 0
        file.attrs["schema_version"] = 99
    assert_one_problem(path, path, "schema_version is 99")


# -- loader: split and normalisation --------------------------------------------------------------


def test_split_is_by_episode_deterministic_and_norms_use_train_only(dataset: Path) -> None:
    data = load_dataset(dataset, validation_fraction=0.3, seed=3)
    train, val = data.split_episode_ids("train"), data.split_episode_ids("validation")
    assert not set(train) & set(val) and len(train) + len(val) == 14 and len(val) >= 3
    assert set(data.episode_ids[data.rows("train")]) == set(train)
    assert set(data.episode_ids[data.rows("validation")]) == set(val)
    again = load_dataset(dataset, validation_fraction=0.3, seed=3)
    np.testing.assert_array_equal(again.train_mask, data.train_mask)
    other = load_dataset(dataset, validation_fraction=0.3, seed=4)
    assert not np.array_equal(other.train_mask, data.train_mask)
    # Both policies stay represented in training.
    policies = data.episodes["policy"][np.isin(data.episodes["episode_id"], train)]
    assert set(policies) == {"expert", "random"}

    rows = data.rows("train")
    norm = data.normalization
    np.testing.assert_allclose(norm.obs_mean, data.observations[rows].mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(norm.obs_std, data.observations[rows].std(axis=0), rtol=1e-4)
    assert norm.reward_min == pytest.approx(float(data.rewards[rows].min()))
    assert norm.reward_mean == pytest.approx(float(data.rewards[rows].mean()), rel=1e-5)
    assert not np.allclose(norm.obs_mean, data.observations.mean(axis=0), atol=1e-5)
    normalised = normalize_observations(data.observations[rows], norm)
    assert normalised.dtype == np.float32
    np.testing.assert_allclose(normalised.mean(axis=0), 0.0, atol=1e-3)


def test_std_floor_for_constant_features(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    records = episodes(range(3))
    for record in records:
        record.arrays["observations"][:, 0] = 1.0
        record.arrays["next_observations"][:, 0] = 1.0
    write_shard(path, records, ATTRS)
    norm = load_dataset(path, validation_fraction=0.0).normalization
    assert norm.obs_std[0] == pytest.approx(norm.std_floor)
    assert np.isfinite(normalize_observations(np.ones((2, OBS_DIM)), norm)).all()
