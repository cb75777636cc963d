"""Outputs verified before reuse: atomic writes, shard checksums on load, resume and fingerprint.

A small real dataset (4 episodes in 2 HDF5 shards) is collected in-process; damaging one shard's
bytes after collection must be caught by everything that reuses it, before h5py reads it.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from didrive.data.atomic import atomic_path, write_json_atomic
from didrive.data.errors import DatasetError, ShardChecksumError
from didrive.data.loader import load_dataset
from didrive.data.manifest import file_sha256, read_manifest
from didrive.data.shards import stale_temporaries
from didrive.data.validate import validate_dataset
from didrive.platform.cli import main
from didrive.platform.collect import CollectConfig, RunOptions, collect, collect_in_process
from didrive.platform.provenance import dataset_fingerprint

CONFIG = CollectConfig(episodes=4, densities=(5,), shard_episodes=2, max_steps=20, seed=11)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return collect_in_process(CONFIG, tmp_path_factory.mktemp("pristine") / "ds")


@pytest.fixture
def dataset(pristine: Path, tmp_path: Path) -> Path:
    """A fresh copy per test (tests damage it)."""
    return Path(shutil.copytree(pristine, tmp_path / "ds"))


def damage(shard: Path) -> None:
    """Flip one byte in the middle of the file (a disk fault, an edit after collection)."""
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))


# -- atomic writes -------------------------------------------------------------------------------


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = write_json_atomic(tmp_path / "summary.json", {"episodes": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text('{"episodes": 2, "trunc')
        raise RuntimeError("writer crashed")
    assert json.loads(target.read_text()) == {"episodes": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_writer_killed_mid_write_leaves_the_old_file_and_a_findable_temporary(
    tmp_path: Path,
) -> None:
    target = write_json_atomic(tmp_path / "results.json", {"best": "old"})
    script = (
        "import os, signal, sys\n"
        "from didrive.data.atomic import atomic_path\n"
        "with atomic_path(sys.argv[1]) as tmp:\n"
        "    tmp.write_text('{\"best\": \"half-writ')\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    killed = subprocess.run([sys.executable, "-c", script, str(target)], timeout=60)
    assert killed.returncode == -9
    assert json.loads(target.read_text()) == {"best": "old"}
    (leftover,) = stale_temporaries(tmp_path)
    assert leftover.name.startswith(".results.json.")


# -- verified reuse ------------------------------------------------------------------------------


def test_the_loader_refuses_a_changed_shard_by_name(dataset: Path) -> None:
    load_dataset(dataset)  # intact: loads (and its checksums are remembered by stat)
    shard = dataset / "shard-00001.h5"
    damage(shard)
    with pytest.raises(ShardChecksumError) as caught:
        load_dataset(dataset)
    message = str(caught.value)
    assert message.startswith(f"{shard}: sha256 mismatch with manifest.json")
    assert "\n" not in message and caught.value.file == shard


def test_cli_names_the_changed_shard_in_one_line(
    dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shard = dataset / "shard-00000.h5"
    damage(shard)
    for command in (["data", "stats", str(dataset)], ["data", "validate", str(dataset)]):
        assert main(command) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"didrive: error: {shard}: sha256 mismatch"), err
        assert err.count("\n") == 1 and "Traceback" not in err


def test_the_fingerprint_is_of_the_bytes_on_disk(dataset: Path) -> None:
    manifest = read_manifest(dataset)
    expected = hashlib.sha256(
        "".join(f"{e.name}:{file_sha256(dataset / e.name)}\n" for e in manifest.shards).encode()
    ).hexdigest()[:16]
    assert dataset_fingerprint(dataset) == expected
    damage(dataset / "shard-00001.h5")
    with pytest.raises(ShardChecksumError, match=r"shard-00001\.h5"):
        dataset_fingerprint(dataset)


def test_a_manifest_without_checksums_is_refused_clearly(dataset: Path) -> None:
    path = dataset / "manifest.json"
    raw = json.loads(path.read_text())
    del raw["shards"][0]["sha256"]
    path.write_text(json.dumps(raw))
    with pytest.raises(DatasetError, match=r"no 'sha256' .*recollect the dataset"):
        load_dataset(dataset)


def test_collect_resume_recollects_a_changed_shard(
    dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Against a real local Ray: the damaged shard is redone, the intact one kept."""
    before = read_manifest(dataset)
    damage(dataset / "shard-00001.h5")
    lines: list[str] = []
    result = collect(CONFIG, dataset, RunOptions(workers=1, existing="resume", progress=False),
                     log=lines.append)
    assert result.shards_kept == [0] and result.shards_written == [1]
    assert any("shard-00001.h5 differs from its sha256" in line for line in lines), lines
    after = read_manifest(dataset)
    assert [e.steps for e in after.shards] == [e.steps for e in before.shards]
    assert after.shards[1].sha256 == file_sha256(dataset / "shard-00001.h5")
    report = validate_dataset(dataset)
    assert report.ok, [str(p) for p in report.problems]
    assert load_dataset(dataset).size == before.total_steps
    assert not stale_temporaries(dataset)


@pytest.mark.parametrize(
    ("change", "named"),
    [(["--seed", "12"], "seed = 11, this one has 12"),
     (["--vehicles", "5,10"], "densities = [5], this one has [5, 10]"),
     (["--max-steps", "30"], "max_steps = 20, this one has 30")],
)
def test_collect_resume_refuses_a_changed_plan_in_one_line(
    dataset: Path, change: list[str], named: str, capsys: pytest.CaptureFixture[str]
) -> None:
    before = {p.name: file_sha256(p) for p in dataset.iterdir()}
    plan = {"--episodes": "4", "--vehicles": "5", "--shard-episodes": "2", "--max-steps": "20",
            "--seed": "11"}
    plan.update(dict(zip(change[::2], change[1::2], strict=True)))
    flags = [part for pair in plan.items() for part in pair]
    assert main(["collect", "--out", str(dataset), *flags, "--resume", "--no-progress",
                 "--no-tracking"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("didrive: error: --resume:") and named in err, err
    assert err.count("\n") == 1
    assert {p.name: file_sha256(p) for p in dataset.iterdir()} == before  # nothing touched
