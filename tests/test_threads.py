"""Threads per training run: what a run asks Ray for, and how the planner prices it.

A run on T torch threads holds T CPUs: the pipeline's training task and a sweep's trial ask Ray
for them, a cluster without a node that large is refused before any work starts, and the plan
prices the run at its T-thread figure where one was measured, else at the 1-thread figure
scaled by Amdahl's law fitted to the measured 1- and 2-thread pairs, named an extrapolation.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from didrive.platform import plan
from didrive.platform.bench.throughput import training_cell, wanted_keys, with_threads
from didrive.platform.figures import Throughput
from didrive.platform.pipeline import (
    method_threads,
    method_train_config,
    preset,
    with_data_parallel,
)
from didrive.platform.pipeline import with_threads as preset_with_threads
from didrive.platform.sweep import SweepError, load_sweep, trial_resources

REPO = Path(__file__).resolve().parents[1]
STAGE2 = "train/didrive/stage2/b1024/float32/compiled"


def figure(rate: float) -> Throughput:
    return Throughput(rate, "updates", "by hand", "test", "test machine")


def test_amdahl_is_fitted_to_a_measured_pair_and_extrapolates_beyond_it() -> None:
    # 2 threads at 1.6x one: 1/1.6 = (1 - p) + p/2, so p = 0.75
    table = {STAGE2: figure(2.0), f"{STAGE2}/2-threads": figure(3.2)}
    scaling = plan.thread_scaling(table, STAGE2)
    assert scaling.parallel == pytest.approx(0.75)
    assert scaling.speedup(2) == pytest.approx(1.6)
    assert scaling.speedup(4) == pytest.approx(1 / (0.25 + 0.75 / 4))
    # measured at 2 threads: the figure itself; at 4: the 1-thread one scaled, and said so
    at_two = plan.training_figure(table, "didrive", "stage2", 1024, "float32", True, threads=2)
    assert (at_two.key, at_two.speedup, at_two.extrapolated) == (f"{STAGE2}/2-threads", 1.0,
                                                                  False)
    at_four = plan.training_figure(table, "didrive", "stage2", 1024, "float32", True, threads=4)
    assert at_four.key == STAGE2 and at_four.extrapolated
    assert at_four.speedup == pytest.approx(scaling.speedup(4))
    assert "extrapolation: 4 threads" in at_four.note
    # a key without its own pair takes the median share of the others; none at all: no gain
    other = "train/iql/b256/float32/eager"
    table |= {other: figure(10.0)}
    assert plan.thread_scaling(table, other).parallel == pytest.approx(0.75)
    assert plan.thread_scaling({other: figure(10.0)}, other).speedup(8) == 1.0
    # a measured loss at 2 threads is no negative share
    assert plan.parallel_share(2.0, 1.5) == 0.0


def test_a_run_on_more_threads_holds_their_cpus_in_the_plan_and_its_wall_time() -> None:
    built_in = plan.built_in_figures()
    table = {**built_in, f"{STAGE2}/2-threads": figure(1.6 * built_in[STAGE2].per_second)}
    base = preset("paper")
    one = plan.pipeline_plan(base, table)
    wide = plan.pipeline_plan(preset_with_threads(base, "4,iql=1"), table)
    jobs_one = {job.label: job for job in one.train.jobs}
    jobs_wide = {job.label: job for job in wide.train.jobs}
    didrive_one, didrive_wide = jobs_one["didrive"], jobs_wide["didrive"]
    assert didrive_wide.threads == 4 and jobs_wide["iql"].threads == 1
    stage2 = didrive_wide.work[1]
    assert stage2.kind == "extrapolated" and stage2.cpus == 4
    speedup = plan.thread_scaling(table, STAGE2).speedup(4)
    assert stage2.seconds == pytest.approx(didrive_one.work[1].seconds / speedup)
    assert stage2.cpu_seconds == pytest.approx(4 * stage2.seconds)
    assert plan.complete(didrive_wide.work)  # an extrapolation still prices the work
    # wall time: the critical path (the DiDrive runs) shortens; 64 CPUs hold every run at once
    target = plan.Target("nodes", 64, 64)
    wall_one = plan.wall_time(one, target).train
    wall_wide = plan.wall_time(wide, target).train
    assert wall_wide < wall_one
    assert wall_wide == pytest.approx(max(plan.job_seconds(j) for j in wide.train.jobs))
    text = "\n".join(plan.render(wide, [plan.wall_time(wide, target)], "test machine"))
    assert "extrapolation: 4 threads" in text and "on 4 CPUs" in text
    assert f"[{STAGE2}/2-threads]" in text  # the pair the fit used is listed


def test_makespan_places_a_wide_job_on_as_many_free_cpus() -> None:
    assert plan.makespan([4, 4], 4, widths=[4, 1]) == 8  # the narrow one waits for a CPU
    assert plan.makespan([4, 4], 5, widths=[4, 1]) == 4
    assert plan.makespan([3, 3, 3], 8, widths=[1, 1, 1], max_runs=2) == 6
    assert plan.makespan([3, 3, 2, 2, 2], 2) == 7  # one CPU each: as before



def test_a_run_wider_than_the_machine_shares_its_cpus_and_takes_longer() -> None:
    """A data-parallel run of 32 CPUs on a 2-core machine (the pipeline sizes its local Ray to
    fit it) shares the 2 cores, 16 processes to a core: data parallelism cannot shorten it there."""
    base = preset("paper")
    one = plan.pipeline_plan(base)
    wide = plan.pipeline_plan(with_data_parallel(base, "didrive=32"))
    didrive = {job.label: job for job in wide.train.jobs}["didrive"]
    assert didrive.threads == 32
    alone = plan.TrainStage((didrive,))
    on_two, _ = plan.train_wall(alone, 2)
    assert on_two == pytest.approx(plan.job_seconds(didrive) * 32 / 2)
    assert on_two > plan.job_seconds({j.label: j for j in one.train.jobs}["didrive"])
    on_64, _ = plan.train_wall(alone, 64)
    assert on_64 == pytest.approx(plan.job_seconds(didrive))
@pytest.mark.parametrize(("spec", "message"), [
    ("0", "must be >= 1"), ("two", "expected N or LABEL=N"),
    ("nosuch=2", "'nosuch' is not a trained method"),
])
def test_a_bad_threads_spec_is_one_line_naming_the_flag(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=f"--threads: .*{message}"):
        preset_with_threads(preset("smoke"), spec)


def test_the_training_job_runs_the_threads_it_asks_ray_for() -> None:
    smoke = preset_with_threads(preset("smoke"), "2,td3_bc=1")
    methods = {m.label: m for m in smoke.methods}
    assert method_threads(methods["didrive"], smoke) == 2
    assert method_threads(methods["td3_bc"], smoke) == 1
    train = method_train_config(methods["didrive"], "data", "out", smoke)
    assert train.threads == 2
    with pytest.raises(ValueError, match="threads must be >= 1"):
        dataclasses.replace(smoke, threads=0)


def test_a_sweep_trial_asks_for_its_threads_and_a_bad_count_is_refused(tmp_path: Path) -> None:
    raw = yaml.safe_load((REPO / "sweeps" / "3dice.yaml").read_text())
    raw["train"]["threads"] = 2
    path = tmp_path / "threads.yaml"
    path.write_text(yaml.safe_dump(raw))
    assert trial_resources(load_sweep(path))["cpu"] == 2
    raw["train"]["threads"] = "2"
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(SweepError, match=r"train\.threads must be an integer >= 1"):
        load_sweep(path)
    raw["train"]["threads"] = 1
    raw["train"]["data_parallel"] = 2
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(SweepError, match=r"train\.data_parallel: sweeps run each trial in one"):
        load_sweep(path)


def test_bench_throughput_measures_every_training_figure_at_one_and_two_threads() -> None:
    keys = wanted_keys([plan.pipeline_plan(preset("smoke"))])
    training = [k for k in keys if k.startswith("train/") and "side-by-side" not in k]
    ones = [k for k in training if not k.endswith("-threads")]
    assert ones and sorted(training) == sorted(ones + [with_threads(k, 2) for k in ones])
    assert training_cell(with_threads(STAGE2, 2)).threads == 2
    assert training_cell(STAGE2).threads == 1
    assert with_threads(with_threads(STAGE2, 2), 1) == STAGE2


def test_a_task_wider_than_every_node_is_refused_before_work() -> None:
    import ray

    from didrive.platform.raycluster import check_cpus_fit, init_ray

    started = init_ray(None, 2)
    try:
        check_cpus_fit(2, "--threads")
        with pytest.raises(ValueError, match="--threads: asks for 3 CPUs in one task; the "
                           "largest node of this Ray cluster has 2"):
            check_cpus_fit(3, "--threads")
    finally:
        if started:
            ray.shutdown()
