"""Evaluation under faults (issue 20): a hung actor is killed and replaced and its group rerun; a
group that keeps failing is named, never dropped; a SIGKILLed `didrive evaluate` resumes from the
groups it kept on disk; a directory that holds an evaluation is refused without --resume or
--overwrite, and a resume of another plan names the field. Every result is compared with an
unbroken run's rows, in order."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pytest
import ray

from didrive.platform.cli import main
from didrive.platform.evaluate.driver import (
    EPISODES_NAME,
    MAX_GROUP_ATTEMPTS,
    PARTIAL_DIR,
    PLAN_NAME,
    SUMMARY_NAME,
    EvalConfig,
    EvalDirError,
    EvalFault,
    EvaluateError,
    PolicySource,
    check_out,
    eval_plan,
    evaluate,
    group_name,
)
from didrive.platform.evaluate.episode import episode_groups, plan_episodes
from didrive.platform.faults import inject
from didrive.platform.raycluster import init_ray

REPO = Path(__file__).resolve().parents[1]
PLAN = EvalConfig(maps=("town03",), densities=(20,), episodes=16, seed=5, max_steps=30,
                  lockstep=2)
"""8 groups of 2 episodes of at most 30 steps."""
GROUPS = episode_groups(plan_episodes(PLAN.seed, PLAN.maps, PLAN.densities, PLAN.episodes),
                        PLAN.lockstep)
EXPERT = PolicySource.from_world_policy("expert")
TIMEOUT = 10.0
"""Group timeout in these tests: a group here runs in well under a second."""
TIMING = ("latency_ms_mean", "latency_ms_median", "latency_ms_p95", "episode_seconds",
          "sim_seconds", "policy_seconds", "pid")


def cli_plan(out: Path, policy: str = "expert") -> list[str]:
    """PLAN on the command line (a later --seed or --lockstep wins)."""
    return ["evaluate", "--policy", policy, "--map", "town03", "--vehicles", "20",
            "--episodes", "16", "--seed", "5", "--max-steps", "30", "--lockstep", "2",
            "--out", str(out), "--no-tracking", "--no-progress"]


@pytest.fixture(scope="module")
def ray_address() -> Iterator[str]:
    """One local Ray for the module; the CLI's processes join it with --address."""
    init_ray(None, 2)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def reference(ray_address: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The plan evaluated once, unbroken."""
    out = tmp_path_factory.mktemp("reference") / "ev"
    result = evaluate(EXPERT, PLAN, workers=2, out=out)
    assert result.failures == [] and result.kept == 0
    return out


def comparable(out: Path) -> pl.DataFrame:
    """An evaluation's rows without what depends on the clock or the process (plan order)."""
    return pl.read_parquet(out / EPISODES_NAME).drop(*TIMING)


def keys(out: Path) -> list[tuple[str, int, int]]:
    return pl.read_parquet(out / EPISODES_NAME).select("map", "vehicles", "episode_id").rows()


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def test_a_hung_group_is_abandoned_its_actor_killed_and_the_group_rerun(
    ray_address: str, reference: Path, tmp_path: Path
) -> None:
    """The actor running episodes 4-5 sleeps for an hour after 10 decisions: after the group
    timeout it is killed, a fresh actor reruns the group, and the rows equal the unbroken run's."""
    marker = tmp_path / "hung"
    fault = EvalFault(episode_id=5, after_steps=10, marker=str(marker), hang=True)
    started = time.monotonic()
    with inject(fault):
        result = evaluate(EXPERT, PLAN, workers=2, out=tmp_path / "ev", group_timeout=TIMEOUT)
    elapsed = time.monotonic() - started
    (line,) = marker.read_text().splitlines()
    assert result.failures == [f"town03/20 episodes [4, 5] attempt 1: no result after "
                               f"{TIMEOUT:g} s"]
    assert elapsed < 6 * TIMEOUT, elapsed  # bounded: the hang itself lasts an hour
    hung_pid = int(line.split()[1])
    deadline = time.monotonic() + 10
    while alive(hung_pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(hung_pid), "the hung actor's process was not killed"
    assert keys(tmp_path / "ev") == keys(reference)
    assert comparable(tmp_path / "ev").equals(comparable(reference))
    rerun = result.rows.filter(pl.col("episode_id").is_in([4, 5]))["pid"].to_list()
    assert hung_pid not in rerun and len(set(rerun)) == 1
    assert not (tmp_path / "ev" / PARTIAL_DIR).exists()


def test_a_group_that_keeps_hanging_is_reported_by_its_episodes_and_a_resume_finishes_it(
    ray_address: str, reference: Path, tmp_path: Path
) -> None:
    """Episodes 4-5 hang on every one of their MAX_GROUP_ATTEMPTS attempts: the evaluation
    fails naming them; every other group is on disk and a resume reruns only that one."""
    out = tmp_path / "ev"
    marker = tmp_path / "hung"
    fault = EvalFault(episode_id=5, after_steps=10, marker=str(marker), hang=True,
                      times=MAX_GROUP_ATTEMPTS)
    with pytest.raises(EvaluateError, match=r"1 episode group\(s\) failed: town03/20 episodes "
                       rf"\[4, 5\]: no result after 10 s, {MAX_GROUP_ATTEMPTS} attempts"), \
            inject(fault):
        evaluate(EXPERT, PLAN, workers=2, out=out, group_timeout=TIMEOUT)
    assert len(marker.read_text().splitlines()) == MAX_GROUP_ATTEMPTS
    kept = sorted(p.name for p in (out / PARTIAL_DIR).glob("*.parquet"))
    assert kept == sorted(group_name(g) for g in GROUPS if g[0].episode_id != 4)
    assert not (out / EPISODES_NAME).exists() and not (out / SUMMARY_NAME).exists()

    with inject(fault):
        result = evaluate(EXPERT, PLAN, workers=2, out=out, group_timeout=TIMEOUT)
    assert result.kept == PLAN.episodes - 2 and result.failures == []
    assert comparable(out).equals(comparable(reference))


def wait_for_groups(partial: Path, process: subprocess.Popen, count: int,
                    limit: float = 120) -> None:
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        if len(list(partial.glob("*.parquet"))) >= count:
            return
        if process.poll() is not None:
            pytest.fail(f"evaluate exited early ({process.returncode}): {process.communicate()}")
        time.sleep(0.01)
    process.kill()
    pytest.fail(f"no {count} finished group(s) after {limit} s: {process.communicate()}")


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "didrive.platform.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=180)


def test_a_killed_evaluate_resumes_where_it_stopped(
    ray_address: str, reference: Path, tmp_path: Path
) -> None:
    """SIGKILL `didrive evaluate` after 2 groups are on disk; without --resume the directory is
    refused, with it only the missing groups run (a damaged group file is redone), and the
    rows equal the unbroken run's: none lost, none twice, the kept ones not rerun."""
    out = tmp_path / "ev"
    partial = out / PARTIAL_DIR
    args = [*cli_plan(out), "--workers", "1", "--address", ray_address]
    process = subprocess.Popen([sys.executable, "-m", "didrive.platform.cli", *args], cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_groups(partial, process, 2)
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=30)
    files = sorted(partial.glob("*.parquet"))
    assert 2 <= len(files) < len(GROUPS), "nothing left to resume"
    assert not (out / EPISODES_NAME).exists()
    damaged, *intact = files
    damaged.write_bytes(damaged.read_bytes()[:100])  # a disk error after the rename
    (partial / ".town03_20_000014.parquet.1.ab.tmp").write_bytes(b"half")  # a killed write
    pids = {path.name: pl.read_parquet(path)["pid"].to_list() for path in intact}

    refused = run_cli(*args)
    assert refused.returncode == 2, refused.stderr
    assert refused.stderr.strip().splitlines() == [
        f"didrive: error: evaluate: {out} already holds an evaluation ({PARTIAL_DIR}/"
        f"{PLAN_NAME}); pass --resume to finish it or --overwrite to start over"]

    resumed = run_cli(*args, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert f"16 episodes ({2 * len(intact)} kept)" in resumed.stdout
    assert keys(out) == keys(reference)
    assert comparable(out).equals(comparable(reference))
    rows = pl.read_parquet(out / EPISODES_NAME)
    for name, kept_pids in pids.items():  # kept rows were read back, not driven again
        first = int(name.split("_")[-1].removesuffix(".parquet"))
        assert rows.filter(pl.col("episode_id").is_in([first, first + 1]))["pid"].to_list() \
            == kept_pids
    summary = json.loads((out / SUMMARY_NAME).read_text())
    expected = json.loads((reference / SUMMARY_NAME).read_text())
    assert summary["summary"] == expected["summary"] and summary["plan"] == expected["plan"]
    assert summary["resumed_episodes"] == 2 * len(intact)
    assert not partial.exists()


def test_a_directory_with_an_evaluation_is_refused_and_another_plan_named(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without --resume or --overwrite the CLI refuses a finished evaluation in one line and
    touches nothing; a resume with other settings names the field; the same plan resumed is
    the stored result; another checkpoint's bytes are another plan."""
    out = tmp_path / "ev"
    shutil.copytree(reference, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    cases = [
        (cli_plan(out), f"already holds an evaluation ({SUMMARY_NAME}); pass --resume"),
        ([*cli_plan(out), "--resume", "--lockstep", "4"], "with lockstep = 2, this one has 4;"),
        ([*cli_plan(out), "--resume", "--seed", "6"], "with seed = 5, this one has 6;"),
        ([*cli_plan(out, "random"), "--resume"], "with method = 'expert', this one has 'random'"),
    ]
    for args, message in cases:
        assert main(args) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    result = evaluate(EXPERT, PLAN, out=out)  # the pipeline's call: resume, nothing left to run
    assert result.kept == PLAN.episodes and result.seconds == 0.0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    one, two = (PolicySource("didrive", checkpoint=data) for data in (b"weights 1", b"weights 2"))
    assert eval_plan(one, PLAN) != eval_plan(two, PLAN)
    partial = tmp_path / "partial"
    (partial / PARTIAL_DIR).mkdir(parents=True)
    (partial / PARTIAL_DIR / PLAN_NAME).write_text(json.dumps(eval_plan(one, PLAN)))
    assert check_out(partial, "resume", eval_plan(one, PLAN)) == "partial"
    with pytest.raises(EvalDirError, match="with checkpoint_sha256 = '"):
        check_out(partial, "resume", eval_plan(two, PLAN))
    assert check_out(partial, "overwrite", eval_plan(two, PLAN)) == "empty"
    (tmp_path / "file").write_text("x")
    with pytest.raises(EvalDirError, match="is a file, not a directory"):
        check_out(tmp_path / "file", "refuse", eval_plan(one, PLAN))
    assert os.listdir(partial / PARTIAL_DIR) == [PLAN_NAME]
