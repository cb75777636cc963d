"""The suite's split (tests/conftest.py): the Ray lane's shards cover its files once each, in
shards of near-equal weight, whatever order the files were collected in."""

from __future__ import annotations

from pathlib import Path

from conftest import FILE_SECONDS, PLAIN_FILES, UNLISTED_SECONDS, shard_of_files

TESTS = Path(__file__).parent
RAY_FILES = {path.name for path in TESTS.glob("test_*.py")} - PLAIN_FILES


def _weight(names: set[str]) -> float:
    return sum(FILE_SECONDS.get(name, UNLISTED_SECONDS) for name in names)


def test_the_ray_lanes_shards_hold_every_file_once_at_near_equal_weight() -> None:
    for shards in (2, 3):
        split = shard_of_files(RAY_FILES, shards)
        assert set(split) == RAY_FILES and set(split.values()) == set(range(shards))
        loads = [_weight({n for n, k in split.items() if k == shard}) for shard in range(shards)]
        heaviest = max(FILE_SECONDS.get(name, UNLISTED_SECONDS) for name in RAY_FILES)
        assert max(loads) - min(loads) <= heaviest, loads  # the rule's bound


def test_the_split_does_not_depend_on_the_collection_order() -> None:
    names = sorted(RAY_FILES)
    assert shard_of_files(set(names), 2) == shard_of_files(set(reversed(names)), 2)


def test_the_weights_name_only_test_files_that_exist() -> None:
    assert set(FILE_SECONDS) <= {path.name for path in TESTS.glob("test_*.py")}
