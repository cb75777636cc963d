"""The report's Compute table (platform/compute.py): updates, training and evaluation CPU
seconds, matmul FLOPs per update; from real run and evaluation folders."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import polars as pl
import pytest
import yaml

from didrive.algorithms.registry import make_config
from didrive.platform.cli import main
from didrive.platform.compute import (
    ComputeError,
    compute_table,
    mean_flops,
    read_run,
    read_windows,
    stage_flops,
    stage_start,
    total_flops,
    training_wall_seconds,
)
from didrive.platform.evaluate.driver import EvalConfig, PolicySource, finish
from didrive.platform.evaluate.episode import evaluate_in_process
from didrive.platform.report import write_report
from didrive.platform.train import TrainConfig, train

PLAN = EvalConfig(maps=("town03",), densities=(20,), episodes=2, seed=1, max_steps=30)
WINDOWS = ((100, 10.0), (200, 20.0), (300, 50.0))
"""A run's log windows (step, updates_per_s): 10 s, 5 s and 2 s of wall time."""


def hand_run(folder: Path, threads: int = 1, data_parallel: int | None = None,
             tail: str = "", seed: int = 0) -> Path:
    """A run folder written by hand: config.yaml and metrics.jsonl of WINDOWS (+ `tail`)."""
    folder.mkdir(parents=True)
    train_facts = {"algo": "td3_bc", "steps": 300, "seed": seed, "threads": threads,
                   **({} if data_parallel is None else {"data_parallel": data_parallel})}
    (folder / "config.yaml").write_text(yaml.safe_dump(
        {"train": train_facts, "algorithm": {"batch_size": 16}}))
    lines = [json.dumps({"step": s, "critic_loss": 0.1, "updates_per_s": r}) for s, r in WINDOWS]
    (folder / "metrics.jsonl").write_text("\n".join(lines) + "\n" + tail)
    return folder


def test_training_cpu_seconds_sum_windows_up_to_the_step_times_the_cpus(tmp_path: Path) -> None:
    one = read_run(hand_run(tmp_path / "one"))
    assert one.cpu_seconds(300) == pytest.approx(17.0)
    assert one.cpu_seconds(200) == pytest.approx(15.0)  # a step checkpoint mid-run
    assert one.cpu_seconds(150) == pytest.approx(10.0 + 50 / 20)  # mid-window: pro rata
    assert read_run(hand_run(tmp_path / "two", threads=2)).cpu_seconds(300) == pytest.approx(34)
    workers = read_run(hand_run(tmp_path / "dp", threads=2, data_parallel=3))
    assert workers.cpus == 6 and workers.cpu_seconds(100) == pytest.approx(60.0)


def test_a_half_written_last_line_is_left_out_and_a_bad_middle_line_named(tmp_path: Path) -> None:
    run = read_run(hand_run(tmp_path / "live", tail='{"step": 400, "upda'))
    assert run.cpu_seconds(300) == pytest.approx(17.0)
    with pytest.raises(ComputeError, match="ends at step 300, before step 400"):
        run.cpu_seconds(400)
    broken = tmp_path / "broken" / "metrics.jsonl"
    broken.parent.mkdir()
    broken.write_text('{"step": 100, "updates_per_s": 1.0}\nnot json\n{"step": 300, '
                      '"updates_per_s": 1.0}\n')
    with pytest.raises(ComputeError, match="line 2 is not JSON"):
        read_windows(broken)
    with pytest.raises(ComputeError, match=r"no metrics\.jsonl"):
        read_windows(tmp_path / "nothing" / "metrics.jsonl")
    assert training_wall_seconds(read_windows(tmp_path / "live" / "metrics.jsonl"), 0) == 0.0


def summary_of(label: str, checkpoint: str, step: int, seed: int = 0) -> dict[str, object]:
    return {"method": label, "source": {"checkpoint": checkpoint, "algorithm": "td3_bc",
                                        "step": step, "train_seed": seed}}


def test_a_method_read_off_a_run_shows_the_step_it_was_read_at(tmp_path: Path) -> None:
    run = hand_run(tmp_path / "train" / "td3_bc")
    rows = pl.DataFrame({"policy_seconds": [1.0, 2.0], "sim_seconds": [3.0, 4.0]})
    results = [(summary_of("td3_bc", "/elsewhere/train/td3_bc/checkpoint.pt", 300), rows),
               (summary_of("td3_bc-early", "/elsewhere/train/td3_bc/checkpoints/step_200.pt",
                           200), rows)]
    table, problems = compute_table(results, [run])
    by_label = {entry.label: entry for entry in table}
    assert problems == []
    assert by_label["td3_bc"].updates == 300 and by_label["td3_bc-early"].updates == 200
    assert by_label["td3_bc"].train_cpu_seconds == pytest.approx(17.0)
    assert by_label["td3_bc-early"].train_cpu_seconds == pytest.approx(15.0)
    assert by_label["td3_bc"].eval_cpu_seconds == pytest.approx(10.0)
    early = by_label["td3_bc-early"]
    assert early.train_gflop == pytest.approx(200 * early.gflop_per_update)


def test_seeds_merge_into_their_mean_and_a_missing_run_is_a_dash_with_a_reason(
        tmp_path: Path) -> None:
    runs = [hand_run(tmp_path / f"seed{s}" / "td3_bc", threads=1 + s, seed=s) for s in (0, 1)]
    (tmp_path / "seed2" / "td3_bc").mkdir(parents=True)  # a run folder without config/metrics
    rows = pl.DataFrame({"policy_seconds": [1.0], "sim_seconds": [1.0]})
    results = [(summary_of("td3_bc", f"/x/seed{s}/train/td3_bc/checkpoint.pt", 300, s), rows)
               for s in (0, 1)]
    table, problems = compute_table(results, runs)
    assert len(table) == 1 and table[0].seeds == 2
    assert table[0].train_cpu_seconds == pytest.approx((17.0 + 34.0) / 2)
    results.append((summary_of("td3_bc", "/x/seed2/train/td3_bc/checkpoint.pt", 300, 2), rows))
    table, problems = compute_table(results, [*runs, tmp_path / "seed2" / "td3_bc"])
    assert table[0].seeds == 3 and math.isnan(table[0].train_cpu_seconds)
    assert table[0].eval_cpu_seconds == pytest.approx(2.0)
    assert any("no config.yaml" in p for p in problems)
    assert any("(seed 2): no run folder 'td3_bc'" in p for p in problems)


def test_td3_bc_flops_per_update_double_with_the_batch() -> None:
    small = mean_flops(stage_flops("td3_bc", {"batch_size": 64}, 10))
    large = mean_flops(stage_flops("td3_bc", {"batch_size": 128}, 10))
    assert large / small == pytest.approx(2.0, rel=0.01)


def test_didrive_stage_two_costs_more_and_a_run_is_their_weighted_mean() -> None:
    config = {"batch_size": 16, "pretrain_steps": 5}
    stages = stage_flops("didrive", config, 12)
    assert [(s.key, s.updates) for s in stages] == [("stage1", 5), ("stage2", 7)]
    first, second = (s.flops for s in stages)
    assert second > first > 0
    assert mean_flops(stages) == pytest.approx((5 * first + 7 * second) / 12)
    assert total_flops(stages) == pytest.approx(5 * first + 7 * second)
    assert [s.flops for s in stage_flops("didrive", config, 4)] == [first]  # stage 1 only
    assert make_config("didrive", config).pretrain_steps == 5


def test_each_stage_is_counted_from_its_first_update_past_an_idle_gap() -> None:
    """QGPO trains its behaviour model alone for 3 updates, idles until 6, then Q and f."""
    config = make_config("qgpo", {"behavior_updates": 3, "critic_start": 6})
    assert [stage_start(config, key, 10) for key in ("behaviour", "critic")] == [0, 6]
    assert stage_start(make_config("didrive", {"pretrain_steps": 5}), "stage2", 12) == 5
    stages = stage_flops("qgpo", {"batch_size": 16, "behavior_updates": 3, "critic_start": 6}, 10)
    assert [(s.key, s.updates) for s in stages] == [("behaviour", 3), ("critic", 4)]
    assert all(s.flops > 0 for s in stages)


@pytest.fixture(scope="module")
def evaluated(driving_dataset: Path, tmp_path_factory: pytest.TempPathFactory
              ) -> dict[str, Path]:
    """TD3-BC and DiDrive (stage 2 from update 10) trained for 20 updates each, evaluated at
    the end and, as a read-off method, TD3-BC at its step-10 checkpoint."""
    root = tmp_path_factory.mktemp("compute")
    out = {}
    for algo, extra in (("td3_bc", {}), ("didrive", {"pretrain_steps": 10})):
        run = TrainConfig(algo=algo, data=str(driving_dataset), out=str(root / "train" / algo),
                          steps=20, log_every=5, checkpoint_every=10, progress=False)
        checkpoint = train(run, make_config(algo, {"batch_size": 16, **extra})).checkpoint
        assert checkpoint is not None
        out[f"run_{algo}"] = root / "train" / algo
        sources = [(algo, checkpoint)]
        if algo == "td3_bc":
            sources.append(("td3_bc-early", root / "train" / algo / "checkpoints" / "step_10.pt"))
        for label, path in sources:
            source = PolicySource.from_checkpoint(path, label=label)
            rows = evaluate_in_process(source.build(), source.label, PLAN).to_dicts()
            finish(source, PLAN, rows, 1.0, [], root / "eval" / label)
            out[label] = root / "eval" / label
    return out


def test_the_report_has_the_compute_table_with_each_methods_updates(
        evaluated: dict[str, Path], tmp_path: Path) -> None:
    results = [evaluated[k] for k in ("td3_bc", "td3_bc-early", "didrive")]
    write_report(results, tmp_path / "r", [evaluated["run_td3_bc"], evaluated["run_didrive"]])
    section = (tmp_path / "r" / "tables.md").read_text().split("## Compute")[1]
    lines = {line.split(" | ")[0]: line.split(" | ") for line in section.splitlines()
             if line.startswith("| ") and not line.startswith("| Method")}
    assert set(lines) == {"| TD3-BC", "| TD3-BC (early)", "| DiDrive"}
    assert [lines[k][2] for k in ("| TD3-BC", "| TD3-BC (early)", "| DiDrive")] == [
        "20", "10", "20"]
    assert not any("—" in " | ".join(cells) for cells in lines.values())
    compute = {e["label"]: e for e in
               json.loads((tmp_path / "r" / "aggregates.json").read_text())["compute"]}
    assert compute["td3_bc-early"]["train_cpu_seconds"] < compute["td3_bc"]["train_cpu_seconds"]
    didrive = stage_flops("didrive", read_run(evaluated["run_didrive"]).algorithm_config, 20)
    assert compute["didrive"]["gflop_per_update"] == pytest.approx(mean_flops(didrive) / 1e9)
    assert compute["didrive"]["train_gflop"] == pytest.approx(total_flops(didrive) / 1e9)


def test_a_report_without_its_runs_shows_dashes_and_says_why(
        evaluated: dict[str, Path], tmp_path: Path) -> None:
    write_report([evaluated["td3_bc"]], tmp_path / "r")
    section = (tmp_path / "r" / "tables.md").read_text().split("## Compute")[1]
    row = next(line for line in section.splitlines() if line.startswith("| TD3-BC"))
    assert row.split(" | ")[2] == "20" and row.count("—") == 3  # train CPU s, GFLOPs
    assert "no run folder 'td3_bc' of that training seed given (--runs)" in section
    entry = json.loads((tmp_path / "r" / "aggregates.json").read_text())["compute"][0]
    assert entry["updates"] == 20 and entry["train_cpu_seconds"] is None
    assert entry["eval_cpu_seconds"] > 0


def test_a_run_folder_without_metrics_is_a_dash_or_one_line(
        evaluated: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The table alone shows "—" and says why; the whole report stops at the learning curves'
    one-line error, as it did before the table."""
    bare = tmp_path / "train" / "td3_bc"
    bare.mkdir(parents=True)
    shutil.copy2(evaluated["run_td3_bc"] / "config.yaml", bare / "config.yaml")
    summary = json.loads((evaluated["td3_bc"] / "summary.json").read_text())
    rows = pl.read_parquet(evaluated["td3_bc"] / "episodes.parquet")
    table, problems = compute_table([(summary, rows)], [bare])
    assert math.isnan(table[0].train_cpu_seconds) and table[0].updates == 20
    assert problems == [f"td3_bc (seed 0): {bare}: no metrics.jsonl"]
    code = main(["report", str(evaluated["td3_bc"]), "--out", str(tmp_path / "r"),
                 "--runs", str(bare)])
    error = capsys.readouterr().err
    assert code == 2 and error.count("\n") == 1 and "no metrics.jsonl" in error


def test_a_report_over_a_run_with_a_half_written_last_line_reads_the_rest(
        evaluated: dict[str, Path], tmp_path: Path) -> None:
    live = tmp_path / "train" / "td3_bc"
    shutil.copytree(evaluated["run_td3_bc"], live)
    with open(live / "metrics.jsonl", "a") as metrics:
        metrics.write('{"step": 25, "critic_lo')
    write_report([evaluated["td3_bc"]], tmp_path / "r", [live])
    entry = json.loads((tmp_path / "r" / "aggregates.json").read_text())["compute"][0]
    assert entry["train_cpu_seconds"] > 0 and entry["gflop_per_update"] > 0


def test_evaluation_cpu_seconds_count_a_lockstep_groups_clock_once(
        evaluated: dict[str, Path]) -> None:
    """Both episodes ran in one lockstep group of 2: their decision and simulator seconds fit
    in the group's clock (the later episode's episode_seconds), Σ episode_seconds does not."""
    from didrive.platform.compute import evaluation_cpu_seconds

    rows = pl.read_parquet(evaluated["didrive"] / "episodes.parquet")
    assert rows["lockstep_group"].to_list() == [2, 2]
    group_clock = float(rows["episode_seconds"].max())
    cpu = evaluation_cpu_seconds(rows)
    assert 0 < cpu <= group_clock < float(rows["episode_seconds"].sum())
