"""Study v2's preset (docs/results/study-v2/PLAN.md): what it trains and evaluates, that it
fits its budget by the planner, a baseline read off at an intermediate step (equal CPU
seconds), and a pipeline that evaluates on the scenario suite alone."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pytest
import ray

from didrive.algorithms.registry import make_config
from didrive.platform import plan
from didrive.platform.figures import load_figures
from didrive.platform.pipeline import (
    STUDY_V2_BEHAVIOUR_UPDATES,
    STUDY_V2_EQUAL_CPU_STEP,
    STUDY_V2_UPDATES,
    Method,
    PipelinePreset,
    kept_steps,
    method_train_config,
    preset,
    run_pipeline,
)
from didrive.platform.raycluster import init_ray
from didrive.platform.tracking import TrackingConfig
from didrive.platform.train import TrainConfig, train
from didrive.platform.world.scenarios import suite_specs

# the AMD figures the plan was registered with (sweeps/figures/amd-epyc.json of 2026-12-22)
FIGURES = (Path(__file__).resolve().parents[1] / "docs" / "results" / "study-v2"
           / "figures-2026-12-22.json")


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """One local Ray for this module's Ray tests: the pipeline and the reference rows join a
    running Ray and leave it running, as on a cluster."""
    started = init_ray(None, 2)
    yield
    if started:
        ray.shutdown()


def test_study_v2_trains_and_evaluates_what_the_plan_says() -> None:
    v2 = preset("study-v2")
    methods = {m.label: m for m in v2.methods}
    assert sorted(methods) == ["cql", "didrive", "didrive-A", "diffusion_ql", "diffusion_ql-cpu",
                               "iql", "td3_bc"]
    didrive = make_config("didrive", {}, methods["didrive"].overrides)
    assert didrive.pretrain_steps == STUDY_V2_BEHAVIOUR_UPDATES == 16_000
    assert methods["didrive"].steps == STUDY_V2_UPDATES == 24_000
    assert {label: methods[label].steps for label in ("diffusion_ql", "iql", "td3_bc")} == {
        "diffusion_ql": 24_000, "iql": 24_000, "td3_bc": 24_000}
    assert methods["cql"].steps == 12_000
    equal_cpu = methods["diffusion_ql-cpu"]
    assert (equal_cpu.checkpoint_of, equal_cpu.checkpoint_step) == ("diffusion_ql", 6_500)
    assert kept_steps(methods["diffusion_ql"], v2) == (6_500,)
    assert method_train_config(methods["diffusion_ql"], "d", "o", v2).keep_steps == (6_500,)
    assert method_train_config(methods["cql"], "d", "o", v2).keep_steps == ()
    assert (v2.eval_episodes, v2.eval_suite, v2.eval_suite_instances) == (0, "safety-v2", 28)
    assert v2.eval_suite_first == 1000  # disjoint from the curve's and the evidence's 0-99
    v1 = preset("study")  # the same dataset and seeds as v1
    assert (v2.collect, v2.eval_seed, v2.eval_lockstep) == (v1.collect, v1.eval_seed,
                                                            v1.eval_lockstep)


def test_study_v2_fits_150_minutes_on_the_amd_figures_and_its_cpu_step_matches_them() -> None:
    """The budget of issue 28 (every seed within 150 minutes on the 2-core AMD EPYC) by the
    planner on the committed figures; and Diffusion-QL's equal-CPU step is DiDrive's training
    CPU seconds at Diffusion-QL's rate (within the 500 it is rounded to)."""
    figures = load_figures(FIGURES)
    v2_plan = plan.pipeline_plan(preset("study-v2"), figures)
    wall = plan.wall_time(v2_plan, plan.local_target(2))
    assert wall.total < 150 * 60
    jobs = {job.label: job for job in v2_plan.train.jobs}
    didrive_updates = [item for item in jobs["didrive"].work if "periodic" not in item.label]
    seconds = plan.cpu_seconds(didrive_updates)
    rate = figures["train/diffusion_ql/b256/float32/eager"].per_second
    assert 0 <= seconds * rate - STUDY_V2_EQUAL_CPU_STEP < 500
    # the suite's decisions from each cell's first instance: a family's horizon is fixed
    assert plan.suite_decisions("safety-v2", 3) == sum(
        spec.horizon for spec in suite_specs("safety-v2", 3))
    evaluate = plan.evaluate_lines(v2_plan.evaluate)[0]
    assert "4 scenario cells" in evaluate and "28 safety-v2 instances" in evaluate


def test_a_step_read_off_needs_a_longer_trained_run_of_its_algorithm() -> None:
    smoke = preset("smoke")
    td3 = next(m for m in smoke.methods if m.label == "td3_bc")  # 20 updates
    for step in (0, 20, 30):
        bad = Method("td3_bc-x", "td3_bc", checkpoint_of="td3_bc", checkpoint_step=step)
        with pytest.raises(ValueError, match="checkpoint_step"):
            dataclasses.replace(smoke, methods=(*smoke.methods, bad))
    with pytest.raises(ValueError, match="checkpoint_step"):
        dataclasses.replace(smoke, methods=(*smoke.methods,
                                            Method("x", "td3_bc", checkpoint_step=5)))
    assert td3.steps == 20
    with pytest.raises(ValueError, match="eval_episodes"):
        dataclasses.replace(smoke, eval_episodes=0, eval_suite=None)


def test_kept_steps_survive_pruning_and_bad_ones_are_refused(
    driving_dataset: Path, tmp_path: Path
) -> None:
    config = TrainConfig(algo="td3_bc", data=str(driving_dataset), out=str(tmp_path / "run"),
                         steps=9, checkpoint_every=4, keep_checkpoints=1, keep_steps=(3,),
                         log_every=3, progress=False, eval_loss_every=0)
    train(config, make_config("td3_bc", {}, {"batch_size": 16}))
    kept = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert kept == ["step_3.pt", "step_8.pt"]  # step 4 pruned by keep 1; 3 kept, off-grid
    for steps in ((0,), (9,), (12,)):
        with pytest.raises(ValueError, match="keep-steps"):
            dataclasses.replace(config, keep_steps=steps)


def test_pipeline_on_the_suite_alone_reads_a_step_checkpoint(
    local_ray: None, tmp_path: Path
) -> None:
    """The v2 shape at smoke size: no random episodes, the suite's rows are the evaluation
    (eval/, report/), and a method read off another's step checkpoint is evaluated on it."""
    smoke = preset("smoke")
    td3 = next(m for m in smoke.methods if m.label == "td3_bc")
    early = Method("td3_bc-10", "td3_bc", checkpoint_of="td3_bc", checkpoint_step=10)
    config = dataclasses.replace(smoke, name="suite-only", methods=(td3, early),
                                 eval_episodes=0, eval_suite_first=5)
    out = tmp_path / "pipe"
    tracking = TrackingConfig(f"sqlite:///{tmp_path / 'mlflow.db'}", "suite-only")
    result = run_pipeline(config, out, tracking, workers=2, say=lambda _: None)
    assert not (out / "eval-suite").exists() and not (out / "report-suite").exists()
    tables = result.tables.read_text()
    assert "**the whole suite**" in tables and "**crossing_at_line, town05**" in tables
    for label in ("td3_bc", "td3_bc-10"):
        rows = pl.read_parquet(out / "eval" / label / "episodes.parquet")
        assert rows.height == 4 and set(rows["family"]) == {
            "merge_at_line", "roundabout_at_line", "crossing_at_line"}
        assert rows["instance"].to_list() == [5] * 4  # from eval_suite_first
    step = out / "train" / "td3_bc" / "checkpoints" / "step_10.pt"
    summary = json.loads((out / "eval" / "td3_bc-10" / "summary.json").read_text())
    assert summary["source"]["step"] == 10
    assert summary["plan"]["checkpoint_sha256"] == hashlib.sha256(step.read_bytes()).hexdigest()


def test_suite_reference_rows_add_the_exploration_policy_in_the_fixed_world(
    local_ray: None, tmp_path: Path
) -> None:
    from didrive.platform.study import REFERENCE_DIR, run_reference_rows

    suite_only: PipelinePreset = dataclasses.replace(preset("smoke"), eval_episodes=0,
                                                     eval_suite_first=5)
    written = run_reference_rows(tmp_path, workers=1, study=suite_only, say=lambda _: None)
    assert [p.relative_to(tmp_path / REFERENCE_DIR).as_posix() for p in written] == [
        "v2/expert", "v2/stopped", "v2/random"]
    frames = [pl.read_parquet(p / "episodes.parquet") for p in written]
    for frame in frames:
        assert frame.height == 4 and frame["family"].null_count() == 0
        assert frame["instance"].to_list() == [5] * 4
        assert frame["seed"].to_list() == frames[0]["seed"].to_list()  # the same instances
