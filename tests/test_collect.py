"""Dataset collection: the plan, the episode recorder, and faults against a real local Ray.

One small plan (12 short episodes in 6 shards, few vehicles) is collected once without faults as
the reference; every other run of that plan (1 worker instead of 2, an actor killed mid-shard, an
actor gone for good, a driver killed or interrupted and resumed) must produce the same episode ids
once each with data identical to it (a digest over every array of every shard).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
import ray

from didrive.data.errors import DatasetError
from didrive.data.manifest import MANIFEST_NAME, read_manifest
from didrive.data.shards import read_index, shard_summary
from didrive.data.validate import validate_dataset
from didrive.platform.cli import main
from didrive.platform.collect import (
    PRESETS,
    CollectConfig,
    FaultInjection,
    PlanMismatchError,
    RunOptions,
    collect,
    episode_seed,
    expert_counts,
    make_plan,
    policy_seed,
    prepare_output,
    record_episode,
    world_config,
)
from didrive.platform.faults import inject
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import make_policy

REPO = Path(__file__).resolve().parents[1]
PLAN = CollectConfig(
    map="town03", densities=(5, 10), episodes=12, seed=7, shard_episodes=2, max_steps=20
)
QUIET = RunOptions(workers=2, progress=False)


def data_digest(path: Path) -> str:
    """sha256 over every dataset's name, dtype, shape and bytes (attributes left out)."""
    digest = hashlib.sha256()
    with h5py.File(path, "r") as file:
        names: list[str] = []
        file.visititems(
            lambda name, node: names.append(name) if isinstance(node, h5py.Dataset) else None
        )
        for name in sorted(names):
            values = np.ascontiguousarray(file[name][()])
            digest.update(f"{name}:{values.dtype}:{values.shape}".encode())
            digest.update(values.tobytes())
    return digest.hexdigest()


def digests(out: Path) -> dict[str, str]:
    manifest = read_manifest(out)
    return {entry.name: data_digest(out / entry.name) for entry in manifest.shards}


def episode_ids(out: Path) -> list[int]:
    return sorted(read_manifest(out).episode_ids())


def shard_files(out: Path) -> list[Path]:
    return sorted(p for p in out.glob("*.h5") if not p.name.startswith("."))


def run_cli(*args: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "didrive.platform.cli", *args]
    env = {**os.environ, "PYGAME_HIDE_SUPPORT_PROMPT": "1"}
    return subprocess.Popen(
        command,
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def plan_args(out: Path, *extra: str) -> list[str]:
    return [
        "collect",
        "--out",
        str(out),
        "--map",
        PLAN.map,
        "--vehicles",
        ",".join(map(str, PLAN.densities)),
        "--episodes",
        str(PLAN.episodes),
        "--seed",
        str(PLAN.seed),
        "--shard-episodes",
        str(PLAN.shard_episodes),
        "--max-steps",
        str(PLAN.max_steps),
        "--no-progress",
        *extra,
    ]


# -- the plan (pure) -----------------------------------------------------------------------------


@pytest.mark.parametrize("episodes", [1, 2, 5, 7, 10, 12, 101, 7200])
@pytest.mark.parametrize("fraction", [0.8, 0.5, 0.0, 1.0, 0.33])
def test_expert_share_is_exact_per_dataset_and_near_exact_per_density(
    episodes: int, fraction: float
) -> None:
    plan = make_plan(CollectConfig(episodes=episodes, expert_fraction=fraction, seed=3))
    labels = [e.policy for e in plan.episodes]
    assert labels.count("expert") == int(np.floor(fraction * episodes + 0.5))
    assert set(labels) <= {"expert", "random"}
    for density in plan.config.densities:
        cell = [e.policy for e in plan.episodes if e.vehicles == density]
        assert abs(cell.count("expert") - fraction * len(cell)) <= 1


def test_eight_to_two_mix() -> None:
    plan = make_plan(PRESETS["paper"])
    labels = [e.policy for e in plan.episodes]
    assert (labels.count("expert"), labels.count("random")) == (5760, 1440)
    assert sum(len(s.episodes) for s in plan.shards) == 7200 >= 7000
    assert {e.vehicles for e in plan.episodes} == {20, 40, 60}
    assert 7200 * plan.config.max_steps * 0.95 >= 1.1e6  # 1.0 of the horizon measured


def test_expert_counts_apportion_exactly() -> None:
    assert expert_counts([4, 4, 4], 0.8) == [4, 3, 3]  # 9.6 -> 10 experts
    assert sum(expert_counts([3, 3, 2], 0.5)) == 4


def test_plan_is_a_pure_function_of_seed_and_episode_id() -> None:
    small, large = make_plan(PLAN), make_plan(PLAN.__class__(**{**PLAN.to_dict(), "episodes": 40}))
    assert small == make_plan(PLAN)
    for a, b in zip(small.episodes, large.episodes[: PLAN.episodes], strict=True):
        assert (a.episode_id, a.seed, a.vehicles) == (b.episode_id, b.seed, b.vehicles)
        assert a.seed == episode_seed(PLAN.seed, a.episode_id)
    seeds = [e.seed for e in large.episodes]
    assert len(set(seeds)) == len(seeds)
    assert [s.episode_ids for s in small.shards] == [
        (0, 1),
        (2, 3),
        (4, 5),
        (6, 7),
        (8, 9),
        (10, 11),
    ]
    assert [s.name for s in small.shards][:2] == ["shard-00000.h5", "shard-00001.h5"]
    other_seed = make_plan(CollectConfig(**{**PLAN.to_dict(), "seed": 8}))
    assert [e.seed for e in other_seed.episodes] != [e.seed for e in small.episodes]


@pytest.mark.parametrize(
    ("field", "value", "flag"),
    [
        ("episodes", 0, "--episodes"),
        ("densities", (), "--vehicles"),
        ("densities", (20, 0), "--vehicles"),
        ("densities", (20, 20), "--vehicles"),
        ("expert_fraction", 1.5, "--expert-fraction"),
        ("expert_fraction", float("nan"), "--expert-fraction"),
        ("map", "town99", "--map"),
        ("seed", -1, "--seed"),
        ("shard_episodes", 0, "--shard-episodes"),
        ("max_steps", 0, "--max-steps"),
        ("background_speeds", (5.0, 2.0), "--background-speeds"),
        ("background_speeds", (1.0, 40.0), "--background-speeds"),
        ("scenario_fraction", 1.5, "--scenario-fraction"),
        ("scenario_fraction", 0.5, "--max-steps"),  # 20 steps cannot hold a staged episode
        ("expert_prediction", "curved", "--expert-prediction"),
    ],
)
def test_bad_plans_are_refused_naming_the_flag(field: str, value: object, flag: str) -> None:
    with pytest.raises(ValueError, match=flag):
        CollectConfig(**{**PLAN.to_dict(), field: value})


# -- recording one episode (in process) ----------------------------------------------------------


@pytest.mark.parametrize("policy", ["expert", "random"])
def test_record_episode_is_the_env_episode(policy: str) -> None:
    episode = next(e for e in make_plan(PLAN).episodes if e.policy == policy)
    world = world_config(PLAN, episode.vehicles)
    record = record_episode(DrivingEnv(world), make_policy(policy), episode)
    record.check()
    env, driver = DrivingEnv(world), make_policy(policy)
    obs, _ = env.reset(seed=episode.seed)
    driver.reset(env, policy_seed(episode.seed))
    rewards, done = [], False
    while not done:
        obs, reward, terminated, truncated, info = env.step(driver.act(obs, env))
        rewards.append(reward)
        done = terminated or truncated
    n = len(rewards)
    assert record.meta.length == n and record.meta.policy == policy
    np.testing.assert_array_equal(record.arrays["rewards"], np.asarray(rewards, dtype=np.float32))
    np.testing.assert_array_equal(record.arrays["next_observations"][-1], obs)
    np.testing.assert_array_equal(
        record.arrays["next_observations"][:-1], record.arrays["observations"][1:]
    )
    assert (
        record.arrays["terminals"][-1] == terminated and record.arrays["timeouts"][-1] == truncated
    )
    assert not record.arrays["terminals"][:-1].any() and not record.arrays["timeouts"][:-1].any()
    assert record.meta.episode_return == pytest.approx(sum(rewards))
    assert record.meta.distance == pytest.approx(info["progress"])
    assert record.infos["speed"][-1] == np.float32(info["speed"])
    np.testing.assert_array_equal(record.infos["risk_inputs"][-1], info["risk_inputs"])


# -- against a real Ray --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ray_address() -> Iterator[str]:
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=128 * 1024**2,
        runtime_env={"env_vars": {"PYGAME_HIDE_SUPPORT_PROMPT": "1", "OMP_NUM_THREADS": "1"}},
    )
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def reference(ray_address: str, tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The plan collected once, 2 workers, no faults: shard name -> data digest."""
    out = tmp_path_factory.mktemp("reference")
    result = collect(PLAN, out, QUIET)
    assert result.failures == [] and result.steps == read_manifest(out).total_steps
    report = validate_dataset(out)
    assert report.ok, [str(p) for p in report.problems]
    assert episode_ids(out) == list(range(PLAN.episodes))
    return digests(out)


def test_same_plan_collected_twice_is_identical(reference: dict[str, str], tmp_path: Path) -> None:
    result = collect(PLAN, tmp_path, RunOptions(workers=1, progress=False))
    assert digests(tmp_path) == reference
    assert sorted(result.shards_written) == list(range(6))


def test_labels_seeds_and_densities_in_the_shards_follow_the_plan(
    reference: dict[str, str], tmp_path: Path
) -> None:
    collect(PLAN, tmp_path, QUIET)
    planned = {e.episode_id: e for e in make_plan(PLAN).episodes}
    policies = []
    for path in shard_files(tmp_path):
        index = read_index(path)
        for i, episode_id in enumerate(index["episode_id"]):
            plan = planned[int(episode_id)]
            assert (index["policy"][i], int(index["seed"][i])) == (plan.policy, plan.seed)
            assert int(index["vehicles"][i]) == plan.vehicles and index["map"][i] == PLAN.map
            policies.append(index["policy"][i])
    assert (policies.count("expert"), policies.count("random")) == (10, 2)  # round(0.8 * 12)


def assert_same_as_reference(out: Path, reference: dict[str, str]) -> None:
    """Every planned episode once, the same bytes as an uninterrupted run, and a valid dataset."""
    assert episode_ids(out) == list(range(PLAN.episodes))
    assert digests(out) == reference
    assert validate_dataset(out).ok


def test_actor_killed_mid_shard_is_restarted_and_its_shard_redone(
    reference: dict[str, str], tmp_path: Path
) -> None:
    out, marker = tmp_path / "data", tmp_path / "fault"
    fault = FaultInjection(shard_index=2, after_steps=1, marker=str(marker))
    with inject(fault):
        result = collect(PLAN, out, RunOptions(workers=2, progress=False))
    assert marker.exists(), "the collector did not die"
    assert result.failures == []  # Ray restarted the actor and retried the task itself
    assert_same_as_reference(out, reference)


def test_actor_gone_for_good_is_replaced_by_the_driver(
    reference: dict[str, str], tmp_path: Path
) -> None:
    out, marker = tmp_path / "data", tmp_path / "fault"
    fault = FaultInjection(shard_index=0, after_steps=1, marker=str(marker))
    options = RunOptions(workers=2, progress=False, restarts=0)
    with inject(fault):
        result = collect(PLAN, out, options)
    assert marker.exists()
    assert len(result.failures) == 1 and "shard 0" in result.failures[0]
    assert_same_as_reference(out, reference)


def test_stuck_actor_is_killed_after_the_shard_timeout_and_its_shard_redone(
    reference: dict[str, str], tmp_path: Path
) -> None:
    out, marker = tmp_path / "data", tmp_path / "fault"
    fault = FaultInjection(shard_index=1, after_steps=1, marker=str(marker), hang=True)
    options = RunOptions(workers=2, progress=False, shard_timeout=20.0)
    started = time.monotonic()
    with inject(fault):
        result = collect(PLAN, out, options)
    assert marker.exists(), "the collector never hung"
    assert time.monotonic() - started < 120  # not the hour the stuck actor sleeps
    assert len(result.failures) == 1 and "shard 1" in result.failures[0]
    assert "still running after 20 s" in result.failures[0]
    assert_same_as_reference(out, reference)


def test_shard_timeout_must_be_positive() -> None:
    with pytest.raises(ValueError, match="--shard-timeout"):
        RunOptions(shard_timeout=0.0)
    with pytest.raises(ValueError, match="start_timeout"):
        RunOptions(start_timeout=0.0)


def test_every_wait_on_the_collectors_is_bounded(tmp_path: Path) -> None:
    """Without a shard timeout a stuck shard is still abandoned (the default grows with the
    shard's planned steps), and collectors that cannot start in time stop the run with one
    line instead of a wait without end."""
    from didrive.platform.collect.driver import CollectError, default_shard_timeout

    assert default_shard_timeout(PLAN) == 120.0 + 0.02 * PLAN.shard_episodes * PLAN.max_steps
    with pytest.raises(CollectError, match="did not start within"):
        collect(PLAN, tmp_path / "data", RunOptions(workers=2, progress=False,
                                                    start_timeout=1e-3))


def wait_for_shards(out: Path, process: subprocess.Popen, count: int, limit: float = 90) -> int:
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        try:
            listed = len(read_manifest(out).shards)
        except DatasetError:
            listed = 0
        if listed >= count:
            return listed
        if process.poll() is not None:
            pytest.fail(f"collect exited early ({process.returncode}): {process.communicate()}")
        time.sleep(0.01)
    process.kill()
    pytest.fail(f"no {count} shard(s) after {limit} s: {process.communicate()}")


def complete_shards_state(out: Path) -> dict[str, tuple[int, str]]:
    return {
        p.name: (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
        for p in shard_files(out)
    }


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGINT], ids=["sigkill", "ctrl-c"])
def test_killed_driver_leaves_complete_shards_and_resume_finishes(
    how: signal.Signals, reference: dict[str, str], ray_address: str, tmp_path: Path
) -> None:
    out = tmp_path / "data"
    args = plan_args(out, "--workers", "1", "--address", ray_address)
    process = run_cli(*args)
    wait_for_shards(out, process, 1)
    process.send_signal(how)
    _, stderr = process.communicate(timeout=60)
    if how == signal.SIGINT:
        assert process.returncode == 130 and "--resume" in stderr
    listed = read_manifest(out).shards
    assert 1 <= len(listed) < len(make_plan(PLAN).shards), "nothing left to resume"
    for path in shard_files(out):  # every shard file present is complete
        assert shard_summary(path).episode_ids in [s.episode_ids for s in make_plan(PLAN).shards]
    kept = complete_shards_state(out)
    assert not validate_dataset(out).ok  # incomplete: fewer episodes than requested

    resumed = run_cli(*plan_args(out, "--workers", "2", "--address", ray_address, "--resume"))
    stdout, stderr = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, stderr
    assert f"{len(kept)} kept" in stdout
    after = complete_shards_state(out)
    assert {name: after[name] for name in kept} == kept  # complete shards were not redone
    assert episode_ids(out) == list(range(PLAN.episodes))
    assert digests(out) == reference
    assert not list(out.glob(".*.tmp"))
    report = validate_dataset(out)
    assert report.ok, [str(p) for p in report.problems]


def test_resume_keeps_unlisted_complete_shards_and_drops_partial_ones(
    reference: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "data"
    collect(PLAN, out, QUIET)
    manifest = read_manifest(out)
    manifest_path = out / MANIFEST_NAME
    raw = json.loads(manifest_path.read_text())
    raw["shards"] = raw["shards"][:3]  # the driver died before listing shards 3..5
    manifest_path.write_text(json.dumps(raw))
    (out / "shard-00004.h5").write_bytes((out / "shard-00004.h5").read_bytes()[:5000])
    (out / "shard-00005.h5").unlink()
    (out / ".shard-00005.h5.123.abcd.tmp").write_bytes(b"partial")
    kept = prepare_output(make_plan(PLAN), out, existing="resume")
    assert sorted(kept) == [0, 1, 2, 3]
    assert kept[3].sha256 == manifest.shards[3].sha256
    assert not (out / "shard-00004.h5").exists() and not list(out.glob(".*.tmp"))
    result = collect(PLAN, out, RunOptions(workers=2, progress=False, existing="resume"))
    assert sorted(result.shards_written) == [4, 5] and result.shards_kept == [0, 1, 2, 3]
    assert digests(out) == reference


def test_resume_refuses_another_plan_and_a_dataset_needs_resume_or_overwrite(
    reference: dict[str, str], tmp_path: Path
) -> None:
    """The run-folder policy (runfolder.py) on a dataset: refused without a mode, a resume under
    another plan refused naming both fields, a resume of the same plan keeps every shard, an
    overwrite deletes the dataset's files only and collects the other plan afresh."""
    out = tmp_path / "data"
    collect(PLAN, out, QUIET)
    with pytest.raises(ValueError, match=r"already holds a dataset \(manifest.json\); pass "
                       "--resume to finish it or --overwrite"):
        collect(PLAN, out, QUIET)
    other = CollectConfig(**{**PLAN.to_dict(), "seed": 8, "episodes": 14})
    with pytest.raises(PlanMismatchError, match=r"episodes = 12, this one has 14; seed = 7, "
                       "this one has 8; resume"):
        collect(other, out, RunOptions(progress=False, existing="resume"))
    finished = collect(PLAN, out, RunOptions(progress=False, existing="resume"))
    assert finished.shards_written == [] and len(finished.shards_kept) == 6
    (out / "notes.txt").write_text("the user's own file")
    fresh = collect(other, out, RunOptions(progress=False, existing="overwrite"))
    assert fresh.shards_kept == [] and fresh.manifest.dataset_seed == 8
    assert (out / "notes.txt").read_text() == "the user's own file"


# -- the command line ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--episodes", "0"], "--episodes: must be an integer > 0"),
        (["--episodes", "4", "--vehicles", "20,x"], "--vehicles: expected comma-separated"),
        (["--episodes", "4", "--expert-fraction", "1.5"], "--expert-fraction: must be in [0, 1]"),
        (["--episodes", "4", "--map", "town99"], "--map: unknown map 'town99'"),
        (["--episodes", "4", "--workers", "0"], "--workers: must be an integer > 0"),
        ([], "--episodes: required unless a --preset is given"),
    ],
)
def test_cli_refuses_bad_input_with_one_line(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["collect", "--out", str(tmp_path / "d"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "d").exists() or not any((tmp_path / "d").iterdir())


def test_cli_tiny_preset_with_its_own_local_ray(tmp_path: Path) -> None:
    """The CI collection: `didrive collect --preset tiny` starts a local Ray, then validate."""
    out = tmp_path / "tiny"
    process = run_cli("collect", "--preset", "tiny", "--workers", "2", "--out", str(out))
    stdout, stderr = process.communicate(timeout=180)
    assert process.returncode == 0, stderr
    assert "estimated" in stdout and "6 episodes" in stdout
    report = validate_dataset(out)
    assert report.ok, [str(p) for p in report.problems]
    assert report.episodes == PRESETS["tiny"].episodes
    shutil.rmtree(out)


def test_bench_collect_json_is_the_last_line(
    ray_address: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["--episodes", "4", "--max-steps", "10", "--vehicles", "5", "--repeats", "1"]
    assert main(["bench", "collect", *args, "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    payload = json.loads(lines[-1])
    assert {"steps_per_s_1", "steps_per_s_2", "scaling", "bare_steps_per_s"} <= set(payload)
    assert payload["identical"] is True and payload["steps"] == 40
    assert payload["scaling"] == pytest.approx(
        payload["steps_per_s_2"] / payload["steps_per_s_1"], rel=1e-2
    )
    assert any("scaling" in line for line in lines[:-1])
