"""Dataset statistics on a hand-built dataset, and the `didrive data` commands end to end."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from didrive.data.manifest import DatasetManifest, ShardEntry, write_manifest
from didrive.data.schema import SCHEMA_VERSION, EpisodeRecord
from didrive.data.shards import write_shard
from didrive.data.stats import dataset_stats, histogram_png
from didrive.data.synthetic import synthetic_episode
from didrive.platform import cli

# (policy, vehicles, ending, length): every non-penalty step earns exactly 1.
PLAN = [
    ("expert", 20, "timeout", 10),
    ("expert", 40, "collision", 5),
    ("random", 20, "offroad", 4),
    ("random", 60, "timeout", 10),
]


def hand_built(episode_id: int, policy: str, vehicles: int, end: str, length: int) -> EpisodeRecord:
    record = synthetic_episode(episode_id, length, policy=policy, end=end, vehicles=vehicles)
    rewards = record.arrays["rewards"]
    rewards[rewards != -100.0] = 1.0
    meta = dataclasses.replace(record.meta, episode_return=float(rewards.sum()))
    return dataclasses.replace(record, meta=meta)


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    directory = tmp_path / "ds"
    directory.mkdir()
    records = [hand_built(i, *row) for i, row in enumerate(PLAN)]
    entries = [
        ShardEntry.from_summary(write_shard(directory / name, part, {"shard_index": n}))
        for n, (name, part) in enumerate([("s0.h5", records[:2]), ("s1.h5", records[2:])])
    ]
    write_manifest(directory, DatasetManifest(SCHEMA_VERSION, 0, 4, {}, entries))
    return directory


def test_stats_numbers(dataset: Path) -> None:
    stats = dataset_stats(dataset)
    assert stats.episodes.height == 4 and stats.step_rewards.height == 29
    tail = stats.heavy_tail
    assert tail["penalty_event_steps"] == 2
    assert tail["penalty_event_step_share"] == pytest.approx(2 / 29)
    assert tail["collision_episode_share"] == 0.25 and tail["offroad_episode_share"] == 0.25
    assert tail["step_reward_min"] == -100.0

    by_policy = {row["policy"]: row for row in stats.by_policy.to_dicts()}
    assert by_policy["expert"]["episodes"] == 2 and by_policy["expert"]["steps"] == 15
    assert by_policy["random"]["steps"] == 14
    assert by_policy["expert"]["success_rate"] == 0.5
    assert by_policy["random"]["offroad_rate"] == 0.5
    assert by_policy["expert"]["mean_return"] == pytest.approx((10 + (4 - 100)) / 2)
    by_density = {row["vehicles"]: row for row in stats.by_density.to_dicts()}
    assert by_density[20]["episodes"] == 2 and by_density[60]["success_rate"] == 1.0
    assert by_density[40]["collision_rate"] == 1.0

    rows = {(r["quantity"], r["policy"]): r for r in stats.distributions.to_dicts()}
    steps = rows[("step_reward", "all")]
    rewards = np.array([1.0] * 27 + [-100.0] * 2)
    assert steps["count"] == 29 and steps["mean"] == pytest.approx(rewards.mean())
    assert steps["std"] == pytest.approx(rewards.std())
    assert steps["q50"] == 1.0 and steps["min"] == -100.0 and steps["q99"] == 1.0
    assert steps["q01"] == pytest.approx(np.quantile(rewards, 0.01))
    returns = rows[("episode_return", "all")]
    assert returns["mean"] == pytest.approx((10 - 96 - 97 + 10) / 4)
    assert rows[("episode_return", "random")]["max"] == 10.0
    text = stats.to_text()
    assert "4 episodes, 29 steps" in text and "penalty_event_step_share: 0.069" in text

    causes = {(r["policy"], r["end_cause"]): r for r in stats.end_causes.to_dicts()}
    assert set(causes) == {("expert", "none"), ("expert", "ran_into_leader"),
                           ("random", "none"), ("random", "offroad")}
    rear_end = causes[("expert", "ran_into_leader")]
    assert rear_end["episodes"] == 1 and rear_end["share"] == 0.5
    assert rear_end["mean_impact_dx"] == 5.0 and rear_end["mean_impact_ego_speed"] == 4.0
    assert causes[("random", "offroad")]["mean_impact_dx"] is None  # no other vehicle
    assert "what ended the episodes" in text and "ran_into_leader" in text


def test_a_dataset_written_before_end_causes_reads_as_untyped(dataset: Path) -> None:
    """A shard without the episode index's end-cause arrays (written before 2026-12-23) stays
    readable; its episodes count as untyped, and validation passes."""
    import h5py

    from didrive.data.manifest import file_sha256
    from didrive.data.schema import OPTIONAL_EPISODE_FIELDS
    from didrive.data.validate import validate_dataset

    for shard in sorted(dataset.glob("*.h5")):
        with h5py.File(shard, "a") as file:
            for field in OPTIONAL_EPISODE_FIELDS:
                del file[f"episodes/{field}"]
    manifest = json.loads((dataset / "manifest.json").read_text())
    for entry in manifest["shards"]:  # the shards' bytes changed: list their new hashes
        entry["sha256"] = file_sha256(dataset / entry["name"])
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    stats = dataset_stats(dataset)
    assert set(stats.end_causes["end_cause"].to_list()) == {"untyped"}
    assert validate_dataset(dataset).ok


def test_histogram_png(dataset: Path, tmp_path: Path) -> None:
    out = histogram_png(dataset, tmp_path / "plots" / "h.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- the CLI --------------------------------------------------------------------------------------


def run_cli(monkeypatch: pytest.MonkeyPatch, *argv: str) -> int:
    modules = tuple(dict.fromkeys((*cli.COMMAND_MODULES, "data")))
    monkeypatch.setattr(cli, "COMMAND_MODULES", modules)
    return cli.main(list(argv))


def test_cli_validate_ok(dataset: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    assert run_cli(monkeypatch, "data", "validate", str(dataset), "--json") == 0
    out = capsys.readouterr()
    assert out.out.startswith(f"OK {dataset}: 4 episodes, 29 steps in 2 shard(s)")
    assert json.loads(out.out.strip().splitlines()[-1])["ok"] is True
    assert out.err == ""


@pytest.mark.parametrize("damage", ["truncate", "not_hdf5", "missing"])
def test_cli_validate_error_is_one_line(
    dataset: Path, monkeypatch: pytest.MonkeyPatch, capsys, damage: str
) -> None:
    shard = dataset / "s1.h5"
    if damage == "truncate":
        os.truncate(shard, 200)
        target = shard
    elif damage == "not_hdf5":
        target = dataset.parent / "x.h5"
        target.write_text("hello")
    else:
        target = dataset.parent / "absent.h5"
    assert run_cli(monkeypatch, "data", "validate", str(target)) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"didrive: error: {target}: ")


def test_cli_validate_directory_problem(dataset: Path, monkeypatch, capsys) -> None:
    (dataset / "s0.h5").unlink()
    assert run_cli(monkeypatch, "data", "validate", str(dataset)) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"didrive: error: {dataset / 's0.h5'}: missing shard")
    assert err.count("\n") == 1


def test_cli_stats(dataset: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    png = tmp_path / "h.png"
    assert run_cli(monkeypatch, "data", "stats", str(dataset), "--png", str(png), "--json") == 0
    lines = capsys.readouterr().out.strip().splitlines()
    payload = json.loads(lines[-1])
    assert payload["episodes"] == 4 and payload["steps"] == 29
    assert payload["heavy_tail"]["penalty_event_steps"] == 2
    assert any(line.startswith("per policy") for line in lines) and png.is_file()
    assert run_cli(monkeypatch, "data", "stats", str(tmp_path / "nothing")) == 1
    assert "didrive: error:" in capsys.readouterr().err


def test_near_misses_and_risk_rates_per_1000_steps(tmp_path: Path) -> None:
    """A near miss is a step whose conflict TTC is below 2.5 s: a head-on vehicle 10 m ahead
    closing at 10 m/s (TTC 0.5 s) is one, a vehicle 30 m ahead at 5 m/s (TTC 5 s) and the
    empty slots are not. Rates are per 1,000 steps, per policy and overall."""
    from didrive.data.layout import NEAREST_VEHICLES, OBS_BLOCKS

    block = OBS_BLOCKS["vehicles"]
    empty = np.tile([50.0, 0.0, 0.0, 0.0], NEAREST_VEHICLES)
    records = []
    for i, row in enumerate(PLAN):
        record = hand_built(i, *row)
        observations = record.arrays["observations"]
        observations[:, block.start : block.stop] = empty
        if row[0] == "random":  # two near misses and one far vehicle per random episode
            observations[0, block.start : block.start + 4] = [10.0, 0.0, -10.0, 0.0]
            observations[1, block.start : block.start + 4] = [0.0, 9.0, 0.0, -9.0]
            observations[2, block.start : block.start + 4] = [30.0, 0.0, -5.0, 0.0]
        records.append(record)
    directory = tmp_path / "ds"
    directory.mkdir()
    entries = [ShardEntry.from_summary(write_shard(directory / "s0.h5", records, {}))]
    write_manifest(directory, DatasetManifest(SCHEMA_VERSION, 0, 4, {}, entries))
    stats = dataset_stats(directory)
    rates = {row["policy"]: row for row in stats.risk_rates.to_dicts()}
    assert stats.heavy_tail["near_miss_steps"] == 4
    assert rates["random"]["near_misses_per_1000"] == pytest.approx(1000 * 4 / 14)
    assert rates["expert"]["near_misses_per_1000"] == 0.0
    assert rates["expert"]["collisions_per_1000"] == pytest.approx(1000 * 1 / 15)
    assert rates["random"]["offroads_per_1000"] == pytest.approx(1000 * 1 / 14)
    assert rates["all"]["steps"] == 29
    assert rates["all"]["penalty_steps_per_1000"] == pytest.approx(1000 * 2 / 29)
    assert "risk per 1,000 steps" in stats.to_text()
