"""The main job end to end (smoke preset): real Ray, real MLflow store, real files."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pytest
import ray
from mlflow import MlflowClient
from test_resume import assert_identical_state

from didrive.algorithms.checkpoint import read_checkpoint
from didrive.algorithms.registry import ALGORITHM_NAMES, make_config
from didrive.platform.cli import main
from didrive.platform.pipeline import PRESETS, method_train_config, preset
from didrive.platform.raycluster import init_ray
from didrive.platform.study import export_seed, rebuild_report, stage_seconds


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """One local Ray for the smoke pipeline's four runs: each joins it and leaves it running
    (as on a cluster), instead of starting and stopping its own."""
    started = init_ray(None, 2)
    yield
    if started:
        ray.shutdown()


def test_pipeline_smoke_runs_every_stage_tracked_and_continues(
    local_ray: None, tmp_path: Path, capsys
) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "pipe"
    args = ["pipeline", "--preset", "smoke", "--out", str(out), "--tracking-uri", uri,
            "--experiment", "pipe"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "Table 1: training map (town03)" in printed
    assert "mlflow ui --backend-store-uri" in printed
    assert "http://127.0.0.1:5000/#/experiments/" in printed  # the runs table, not traces
    tables = (out / "report" / "tables.md").read_text()
    didrive = next(line for line in tables.splitlines() if line.startswith("| DiDrive"))
    assert didrive.count("—") == 6  # 20 vehicles measured, 40/60 not in the smoke preset
    for name in ("table1_town03.tex", "table2_town05.tex", "table3_ablation.tex",
                 "cmcm_panel.png", "rgse_panel.png"):
        assert (out / "report" / name).is_file()

    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("pipe")
    runs = client.search_runs([experiment.experiment_id])
    parents = [r for r in runs if r.data.tags["kind"] == "pipeline"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parents[0].info.run_id]
    kinds = sorted(r.data.tags["kind"] for r in children)
    assert kinds == ["collect", *["evaluate"] * 6, "report", "report", "train", "train"]
    suite_runs = [r for r in children if r.data.tags.get("rows") == "suite"]
    assert len(suite_runs) == 3 and all(r.data.params["eval.suite"] == "safety-v2"
                                        for r in suite_runs)
    # The scenario suite: every method on one instance of each cell, reported apart.
    suite_tables = (out / "report-suite" / "tables.md").read_text()
    assert "**the whole suite**" in suite_tables and "**merge_at_line, town03**" in suite_tables
    suite_rows = pl.read_parquet(out / "eval-suite" / "didrive" / "episodes.parquet")
    assert suite_rows.height == 4 and set(suite_rows["family"]) == {
        "merge_at_line", "roundabout_at_line", "crossing_at_line"}
    assert all(r.info.status == "FINISHED" for r in runs)
    train_run = next(r for r in children
                     if r.data.tags["kind"] == "train" and r.data.tags["algorithm"] == "didrive")
    assert train_run.data.tags["ablation_row"] == "E"
    artifacts = [a.path for a in client.list_artifacts(train_run.info.run_id, "checkpoints")]
    assert "checkpoints/checkpoint.pt" in artifacts
    # Row A is DiDrive's checkpoint acting without guidance: no training of its own, its
    # evaluation on the same episodes is Table 3's row A.
    row_a = next(r for r in children if r.data.tags.get("method") == "didrive-A")
    assert row_a.data.tags["ablation_row"] == "A"
    assert row_a.data.tags["overrides"] == "guidance_scale=0.0 selection=first"
    table3 = tables.split("**Table 3")[1]
    row_a_line = next(line for line in table3.splitlines() if line.startswith("| A |"))
    assert row_a_line.count("—") == 6
    log = (out / "pipeline.log").read_text()
    assert "[2/4] train didrive" in log and "[4/4] report" in log
    assert "[1/4] collect: 6/6 episodes" in log  # each long stage says how far it is
    assert "[3/4] evaluate didrive: 2/2 episodes" in log

    # The paper's tables straight from the MLflow runs give the same Table 1.
    assert main(["report", "--experiment", "pipe", "--tracking-uri", uri, "--out",
                 str(tmp_path / "from-mlflow")]) == 0
    from_mlflow = (tmp_path / "from-mlflow" / "tables.md").read_text()
    assert from_mlflow.split("**Table 2")[0] == tables.split("**Table 2")[0]

    # The same command again keeps every finished stage.
    assert main(args) == 0
    again = capsys.readouterr().out
    assert "train didrive: kept" in again and "evaluate td3_bc: kept" in again

    # A final checkpoint damaged after the fact is not trusted for being there: the job
    # resumes from its step checkpoints and writes it again, the same bytes of weights; and
    # so is a kept evaluation: a truncated episodes file is evaluated again (one rerun).
    final = out / "train" / "didrive" / "checkpoint.pt"
    weights = read_checkpoint(final)["state"]
    final.write_bytes(final.read_bytes()[:1000])
    episodes = out / "eval" / "td3_bc" / "episodes.parquet"
    kept = episodes.read_bytes()
    episodes.write_bytes(kept[:100])
    assert main(args) == 0
    log = capsys.readouterr().out
    assert "train didrive:" in log and "is damaged or short; resuming" in log
    assert_identical_state(read_checkpoint(final)["state"], weights)
    assert "evaluate td3_bc:" in log and "is damaged; evaluating it again" in log
    same = ["map", "vehicles", "episode_id", "seed", "return", "success", "distance"]
    assert pl.read_parquet(episodes).select(same).equals(
        pl.read_parquet(io.BytesIO(kept)).select(same))  # the same episodes, the same rows

    # The study's export keeps what the tables are built from, and its report rebuilds from
    # those files alone to the same tables.
    results = tmp_path / "results"
    export_seed(out, results / "seed0", "didrive pipeline --preset smoke")
    assert not list(results.rglob("*.pt")) and not list(results.rglob("*.h5"))
    provenance = json.loads((results / "seed0" / "provenance.json").read_text())
    assert provenance["training_seed"] == [0] and provenance["machine"]
    assert provenance["cpu_kind"]  # the host's kind: a replay is bit for bit on the same kind
    assert provenance["stage_seconds"]["train"] > 0
    rebuild_report(results)
    rebuilt = (results / "report" / "tables.md").read_text()
    assert rebuilt.split("## Intervals")[0] == tables.split("## Intervals")[0]


def test_stage_seconds_count_each_sitting_and_no_gap_between() -> None:
    log = """2026-12-18 10:00:00 [0/4] pipeline study, training seed 0, into x
2026-12-18 10:00:00 [1/4] collect 300 episodes into x/dataset
2026-12-18 10:05:00 [2/4] train didrive (didrive, 12000 updates)
2026-12-18 10:35:00 [2/4] training: didrive 6000/12000 ETA 30 min
2026-12-18 12:00:00 [0/4] pipeline study, training seed 0, into x
2026-12-18 12:00:00 [1/4] collect 300 episodes into x/dataset (resuming)
2026-12-18 12:00:30 [2/4] train didrive (didrive, 12000 updates)
2026-12-18 12:40:30 [2/4] trained didrive: x
2026-12-18 12:40:30 [3/4] evaluate didrive: 2 cells x 30 episodes
2026-12-18 12:50:30 [4/4] report into x/report
2026-12-18 12:50:40 [4/4] report: 9 files
not a stamped line
"""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "pipeline.log"
        path.write_text(log)
        seconds = stage_seconds(path)
    assert seconds == {"collect": 330.0, "train": 1800.0 + 2400.0, "evaluate": 600.0,
                       "report": 10.0}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_method_resolves_to_a_valid_config(name: str) -> None:
    """Each method's overrides are real config fields with valid values (the paper preset is
    never run in CI, so a typo there would only surface on a cluster)."""
    config = preset(name)
    labels = [method.label for method in config.methods]
    assert len(labels) == len(set(labels)) and "didrive" in labels
    for method in config.methods:
        make_config(method.algo, {}, method.overrides)
        assert method.steps > 0
    if name == "paper":
        algos = {method.algo for method in config.methods}
        assert algos == set(ALGORITHM_NAMES) and len(labels) == 7 + 4  # + ablation rows A-D
        staged = next(m for m in config.methods if m.algo == "qgpo").overrides
        qgpo = make_config("qgpo", {}, staged)
        assert qgpo.behavior_updates == qgpo.critic_start and qgpo.cache_support
        assert config.eval_episodes == 100 and len(config.eval_maps) == 2
        assert config.eval_densities == (20, 40, 60)
        # compiled steps on the long runs, for exactly the methods that have them
        compiled = {method.label for method in config.methods
                    if method_train_config(method, "d", "o", config).compile}
        assert compiled == {method.label for method in config.methods
                            if method.algo not in ("qgpo", "diffusion_ql")}
        assert "didrive-A" in compiled and "optidice" in compiled  # ablation rows too


def test_training_progress_names_each_job_and_its_eta(tmp_path: Path) -> None:
    from didrive.platform.pipeline import Progress, training_progress

    (tmp_path / "cql").mkdir()
    (tmp_path / "cql" / "config.yaml").write_text("train: {}\n")
    (tmp_path / "iql").mkdir()
    (tmp_path / "iql" / "config.yaml").write_text("train: {}\n")
    (tmp_path / "iql" / "metrics.jsonl").write_text(
        '{"step": 500, "updates_per_s": 10.0}\n{"step": 1000, "updates_per_s": 10.0}\n{"st')
    jobs = {"cql": Progress(4000), "iql": Progress(4000), "td3_bc": Progress(4000)}
    line = training_progress(tmp_path, ["cql", "iql", "td3_bc"], jobs)
    # a half-written last line is skipped; the ETA falls back to the logged rate at first
    assert line == "training: cql started, iql 1000/4000 ETA 5 min, td3_bc queued"
    progress = Progress(100)
    progress.observe(10, now=0.0)
    progress.observe(30, now=10.0)
    assert progress.eta() == 35.0  # 70 left at the observed 2 per second
    # a later poll that sees no new line keeps the rate; the ETA counts down from it
    progress.observe(30, now=40.0)
    assert progress.eta() == 35.0 and progress.eta(now=40.0) == 5.0
    assert progress.eta(now=100.0) == 0.0
