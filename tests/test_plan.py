"""`--plan`: the work and cost of a preset or a sweep file, before anything runs.

The arithmetic is checked by hand against the smoke and small presets (small enough to run, so
the numbers are the ones a run would do), the sweep files' trial counts against their grids, and
the commands against the promise of running nothing: no Ray, no files.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import yaml

from didrive.algorithms import didrive, qgpo
from didrive.platform import plan
from didrive.platform.cli import main
from didrive.platform.collect.plan import SURVIVAL, CollectConfig, collect_rate, estimate, make_plan
from didrive.platform.figures import (
    BUILT_IN,
    FIGURES_FORMAT,
    Throughput,
    built_in_figures,
    committed_figures,
    figures_payload,
    figures_table,
    load_figures,
)
from didrive.platform.pipeline import preset
from didrive.platform.sweep import AshaConfig, SweepError, asha_config, load_sweep

REPO = Path(__file__).resolve().parents[1]
SWEEPS = REPO / "sweeps"
CLUSTER = SWEEPS / "cluster.yaml"
SWEEP_FILES = sorted(p.name for p in SWEEPS.glob("*.yaml") if p.name != "cluster.yaml")


def rate(key: str) -> float:
    return built_in_figures()[key].per_second


def test_smoke_preset_work_is_the_preset_counted_by_hand() -> None:
    smoke = plan.pipeline_plan(preset("smoke"))
    assert smoke.collect is not None and smoke.evaluate is not None
    # collection: 6 episodes x at most 40 steps, in shards of 3
    assert smoke.collect.steps_at_most == 6 * 40
    assert smoke.collect.steps_expected == round(6 * 40 * SURVIVAL)
    assert smoke.collect.shards == 2
    hand = round(240 * SURVIVAL) / 456.6 / 3600  # CPU-h = work / measured throughput
    assert smoke.collect.work.cpu_seconds is not None
    assert smoke.collect.work.cpu_seconds / 3600 == pytest.approx(hand)
    # training: DiDrive 20 updates, 10 of them behaviour pretraining; TD3-BC 20
    jobs = {job.label: job for job in smoke.train.jobs}
    assert list(jobs) == ["didrive", "td3_bc"]
    assert [w.amount for w in jobs["didrive"].work] == [10, 10]
    assert [w.amount for w in jobs["td3_bc"].work] == [20]
    # batch 32 was never measured: said so, not guessed, and the sums say ">="
    assert all(w.figure is None and w.kind == "missing" for w in jobs["td3_bc"].work)
    assert not plan.complete(smoke.work)
    # evaluation: 2 maps x 1 density, 1 episode x at most 25 steps per cell
    assert smoke.evaluate.cells == 2 and smoke.evaluate.groups == 2
    decisions = {job.label: job.work[0] for job in smoke.evaluate.jobs}
    assert decisions["didrive"].amount == decisions["td3_bc"].amount == 2 * 1 * 25
    per_s = 24.8 * 200 / 60  # bench eval: 24.8 episodes/min of 200 steps
    assert decisions["didrive"].cpu_seconds == pytest.approx(50 / per_s, rel=1e-3)
    assert decisions["td3_bc"].kind == "lower bound"  # the simulator alone
    # the scenario suite (safety-v2: 4 cells, 1 instance each, 250-step horizons) after them
    suite = {job.label: job.work[1] for job in smoke.evaluate.jobs}
    assert suite["didrive"].amount == 4 * 250 == plan.suite_decisions("safety-v2", 1)
    assert suite["didrive"].cpu_seconds == pytest.approx(1000 / per_s, rel=1e-3)
    text = "\n".join(plan.render(smoke, [], "test machine"))
    assert "updates: 20 updates: no measured figure" in text
    assert "total: >= " in text


def test_small_preset_cpu_hours_are_updates_over_the_measured_rates() -> None:
    small = plan.pipeline_plan(preset("small"))
    didrive = next(job for job in small.train.jobs if job.label == "didrive")
    first, second, evaluation = didrive.work
    assert (first.amount, second.amount) == (4_000, 1_000)  # pretrain_steps 4000 of 5000
    assert first.figure == "train/didrive/stage1/b256/float32/eager"
    assert first.cpu_seconds == pytest.approx(4_000 * 0.0385, rel=1e-3)  # 38.5 ms per update
    assert second.cpu_seconds == pytest.approx(1_000 * 0.0746, rel=1e-3)  # 74.6 ms
    # eval_every 1000 over 5000 updates, 1 episode of <= 200 steps each (method_train_config)
    assert evaluation.amount == 5 * 1 * 200
    iql = next(job for job in small.train.jobs if job.label == "iql")
    assert iql.work[0].cpu_seconds == pytest.approx(3_000 / rate("train/iql/b256/float32/eager"))
    # three methods on two Ray CPUs: the longest first, then the shortest beside it
    wall = plan.wall_time(small, plan.Target("two", 2, 2))
    times = sorted(plan.job_seconds(job) for job in small.train.jobs)
    assert wall.train == pytest.approx(max(times[2], times[0] + times[1]))


def test_row_a_read_off_row_e_is_priced_as_a_stand_in_for_its_unguided_decisions() -> None:
    """The study's row A is row E's checkpoint acting with guidance scale 0: its decisions
    skip the guidance gradient, so DiDrive's measured figure only stands in for them."""
    study = plan.pipeline_plan(preset("study"))
    assert study.evaluate is not None
    evaluations = {job.label: job.work[0] for job in study.evaluate.jobs}
    assert "no 3DICE" not in evaluations["didrive"].note
    assert evaluations["didrive-A"].kind == "stand-in"
    assert "no 3DICE guidance" in evaluations["didrive-A"].note
    # selection "first" samples one candidate per decision: the 32-candidate figure bounds it
    assert "1 of 32 candidates sampled per decision" in evaluations["didrive"].note
    paper = {job.label: job.work[0] for job in plan.pipeline_plan(preset("paper")).evaluate.jobs}
    assert "candidates sampled" not in paper["didrive"].note  # the paper's rule, "mean"


def test_paper_preset_stages_and_cluster_walls() -> None:
    paper = plan.pipeline_plan(preset("paper"))
    assert paper.train.runs == 11 and paper.evaluate is not None
    assert paper.evaluate.cells * len(paper.evaluate.jobs) == 2 * 3 * 11
    assert paper.evaluate.groups == 6 * math.ceil(100 / 4)
    jobs = {job.label: job for job in paper.train.jobs}
    # compiled where the method has it, the staged QGPO's behaviour stage has no figure
    assert jobs["didrive"].work[1].figure == "train/didrive/stage2/b1024/float32/compiled"
    qgpo = jobs["qgpo"].work
    assert [(w.amount, w.figure) for w in qgpo[:2]] == [
        (500_000, None), (500_000, "train/qgpo/critic/b256/float32/eager")]
    assert jobs["didrive-A"].work[0].amount == 1_000_000  # row A never leaves stage 1
    assert jobs["didrive-B"].work[1].kind == "stand-in"
    # 16 CPUs hold all 11 methods: training takes the longest run, whatever the node count
    types = plan.cluster_node_types(CLUSTER)
    assert [(t.name, t.cpus, t.max_workers, t.gpus) for t in types] == [
        ("cpu_worker", 16, 4, 0), ("gpu_worker", 8, 2, 1)]
    # a GPU type is planned by its CPUs, and says so (no GPU throughput measured yet)
    (gpu_target, *_) = plan.cluster_targets(types[1:], [1])
    assert "1 GPU" in gpu_target.label and gpu_target.note == plan.GPU_NOTE
    types = types[:1]
    targets = plan.cluster_targets(types, [1, 16])  # and the type's max_workers, 4
    assert [t.cpus for t in targets] == [16, 64, 256]
    walls = [plan.wall_time(paper, t) for t in targets]
    longest = max(plan.job_seconds(job) for job in paper.train.jobs)
    assert [w.train for w in walls] == pytest.approx([longest] * 3)
    # collection: 144 shards of 50 episodes over 16 workers = 9 rounds of one shard
    shard = paper.collect.work.cpu_seconds / 144  # type: ignore[union-attr]
    per_worker = plan.collect_efficiency(paper.figures)
    assert walls[0].collect == pytest.approx(9 * shard / per_worker)
    assert walls[2].collect == pytest.approx(1 * shard / per_worker)


@pytest.mark.parametrize(("name", "size", "trials"), [
    ("ablation.yaml", "full", 5 * 3 * 3), ("ablation.yaml", "smoke", 2),
    ("baselines.yaml", "full", 7 * 2 * 3 * 3), ("baselines.yaml", "smoke", 2),
    ("3dice.yaml", "full", 40), ("3dice.yaml", "smoke", 3),  # a search: num_samples
])
def test_a_sweep_plan_counts_its_trials(name: str, size: str, trials: int) -> None:
    sweep = load_sweep(SWEEPS / name, size)
    planned = plan.sweep_plan(sweep)
    assert planned.train.runs == trials == len(sweep.trials()) * sweep.num_samples
    assert planned.collect is not None and planned.collect.workers == 2
    steps = int(sweep.train["steps"])
    assert all(sum(w.amount for w in job.work if w.unit == "updates") == steps
               for job in planned.train.jobs)


def test_asha_and_scheduling_by_hand() -> None:
    # rungs at 3, 6, 12 of 20 reports; each keeps half: 3 + 3/2 + 6/4 + 8/8
    assert plan.asha_reports(AshaConfig(20, 3, 2), 20) == pytest.approx(7.0)
    assert plan.asha_reports(AshaConfig(4, 1, 2), 4) == pytest.approx(1 + 1 / 2 + 2 / 4)
    assert plan.asha_reports(AshaConfig(20, 3, 2), 5) == pytest.approx(3 + 2 / 2)  # its 5th
    # a fractional rung (3 x 2.5 = 7.5) compares trials at the first report past it, the 8th
    assert plan.asha_reports(AshaConfig(10, 3, 2.5), 10) == pytest.approx(3 + 5 / 2.5 + 2 / 6.25)
    three_dice = plan.sweep_plan(load_sweep(SWEEPS / "3dice.yaml"))
    assert three_dice.train.early_stopping == pytest.approx(7.0 / 20)
    assert plan.makespan([3, 3, 2, 2, 2], 2) == 7  # 3+2+2 beside 3+2
    assert plan.makespan([5, 1], 8) == 5
    assert plan.rounds(144, 64) == 3


@pytest.mark.parametrize("name", SWEEP_FILES)
@pytest.mark.parametrize("size", ["full", "smoke"])
def test_every_sweep_file_plans(name: str, size: str) -> None:
    planned = plan.sweep_plan(load_sweep(SWEEPS / name, size))
    lines, payload = plan.present(planned, [plan.local_target(2, 2)])
    assert any(line.startswith("measured throughputs used") for line in lines)
    json.dumps(payload)


def test_every_built_in_figure_names_a_notes_file_a_command_and_a_machine() -> None:
    """The built-in table is sweeps/figures/intel-xeon.json: the development hosts' figures
    from docs/notes, each with its section, command and machine (an Intel Xeon with AMX, or
    the collection host whose CPU the note does not name), and the file says so."""
    raw = json.loads((SWEEPS / "figures" / BUILT_IN).read_text())
    assert "Intel Xeon" in raw["machine"] and "does not name" in raw["machine"]
    table = built_in_figures()
    assert len(table) == len(raw["figures"]) == 51
    assert committed_figures(raw["machine"]) is None  # the base of every plan, not an overlay
    for key, figure in table.items():
        assert figure.per_second > 0, key
        notes = REPO / figure.source.split(",")[0]
        assert notes.parent.name == "notes" and notes.is_file(), key
        intel = figure.machine.startswith("Intel Xeon (Sapphire Rapids)")
        assert intel or (key.startswith(("collect/", "simulator/"))
                         and "does not name its CPU" in figure.machine), key
        assert figure.command, key


PLANNED_AT_CAA8064 = {
    # (collect, train, evaluate) CPU-h and the wall seconds with 2 workers of each preset's
    # plan at the built-in table, computed at caa8064, where the table was a literal in plan.py
    "small": (0.007081325740984085, 0.08975895189389414, 0.01642529076906723, 286.4025037811791),
    "study": (0.07081325740984085, 1.3487603486173312, 0.547509692302241, 3754.485943790215),
    "paper": (0.7435392028033289, 411.2894224125786, 12.244740864554583, 765235.1995786289),
}


@pytest.mark.parametrize("name", sorted(PLANNED_AT_CAA8064))
def test_the_presets_plans_at_the_built_in_file_are_those_of_the_table_it_replaced(
    name: str,
) -> None:
    """Moving the figures, the stage schedules, ASHA and the collection model out of the
    planner changed no number of the presets' plans."""
    figures, source = figures_table(None, "No Such CPU, 2 cores")
    assert source == "" and figures is built_in_figures()
    _, payload = plan.present(plan.pipeline_plan(preset(name), figures), [plan.local_target(2)])
    hours = payload["cpu_hours"]
    assert (hours["collect"], hours["train"], hours["evaluate"],
            payload["wall_seconds"][0]["total"]) == pytest.approx(PLANNED_AT_CAA8064[name],
                                                                  rel=1e-12)


def test_plan_flag_runs_nothing_and_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import ray

    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    out = tmp_path / "pipe"
    assert main(["pipeline", "--preset", "smoke", "--out", str(out), "--plan", "--json",
                 "--cluster", str(CLUSTER)]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    payload = json.loads(printed[-1])
    assert payload["plan"]["collect"]["steps_at_most"] == 240
    # this machine, then 1, 4 (max_workers), 16 CPU workers and 1, 2 (max_workers), 4, 16 GPU ones
    assert [w["cpus"] for w in payload["wall_seconds"]] == [2, 16, 64, 256, 8, 16, 32, 128]
    from didrive.platform.provenance import machine

    # the figures committed for this CPU model where there are some, else the built-in ones
    figures, _ = figures_table(None, machine())
    assert payload["throughputs"]["collect/1-worker"]["per_second"] == figures[
        "collect/1-worker"].per_second
    assert any("no measured figure" in line for line in printed)

    sweep_out = tmp_path / "sweeps"
    assert main(["sweep", str(SWEEPS / "ablation.yaml"), "--size", "smoke", "--out",
                 str(sweep_out), "--plan", "--json", "--cluster", str(CLUSTER)]) == 0
    sweep_payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert sum(job["count"] for job in sweep_payload["plan"]["train"]["jobs"]) == 2

    assert not ray.is_initialized()
    assert not out.exists() and not sweep_out.exists()
    assert list(cwd.iterdir()) == []  # no mlflow.db, no runs/


def test_json_without_plan_is_refused_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["pipeline", "--preset", "smoke", "--json"]) == 2
    assert "--json" in capsys.readouterr().err


def hand_figures(keys: list[str]) -> dict[str, Throughput]:
    """Round rates by kind of work: 100 updates/s, 50 decisions/s with 1 evaluator (80 with
    2), 400 env steps/s collected with 1 worker (600 with 2), 500 in the bare simulator, a
    loopback all-reduce of 1.25 GB/s (10 Gbit/s)."""
    rates = {"train": 100.0, "simulator": 500.0, "allreduce": 1.25e9}
    units = {"train": "updates", "evaluate": "decisions", "collect": "env steps",
             "simulator": "env steps", "allreduce": "bytes"}
    table = {}
    for key in keys:
        kind = key.split("/")[0]
        two = key.endswith("2-workers")
        value = rates.get(kind) or {"evaluate": 80.0 if two else 50.0,
                                    "collect": 600.0 if two else 400.0}[kind]
        table[key] = Throughput(value, units[kind], "by hand", "test", "test machine")
    return table


def write_figures(path: Path, table: dict[str, Throughput]) -> Path:
    path.write_text(json.dumps(figures_payload(table, "test machine", "test", "now")))
    return path


def test_a_figures_file_prices_every_piece_of_the_plan_it_was_measured_for(
    tmp_path: Path,
) -> None:
    """What `didrive bench throughput` measures for a plan (`wanted_keys`) prices all of it:
    no stand-in, no lower bound, and the arithmetic is the file's rates."""
    from didrive.platform.bench.throughput import wanted_keys

    smoke = preset("smoke")
    keys = wanted_keys([plan.pipeline_plan(smoke)])
    assert "train/td3_bc/b32/float32/eager" in keys  # the batch the built-in table lacks
    assert "evaluate/td3_bc/lockstep4/float32/2-workers" in keys
    path = write_figures(tmp_path / "figures.json", hand_figures(keys))
    figures, source = figures_table(path)
    priced = plan.pipeline_plan(smoke, figures, source)
    assert plan.complete(priced.work)
    assert {item.figure for item in priced.work if item.amount} <= set(keys)
    jobs = {job.label: job for job in priced.train.jobs}
    assert [w.cpu_seconds for w in jobs["didrive"].work] == [10 / 100, 10 / 100]
    assert priced.collect is not None and priced.collect.work.cpu_seconds == pytest.approx(
        round(240 * SURVIVAL) / 400)
    assert priced.evaluate is not None
    evaluations = {job.label: job.work[0] for job in priced.evaluate.jobs}
    assert evaluations["td3_bc"].cpu_seconds == pytest.approx(50 / 50)  # no longer ">="
    assert plan.eval_efficiency(figures, 4) == pytest.approx(80 / (2 * 50))
    # 2 groups per method on 2 workers: one round of one group each, at 0.8 per worker
    wall = plan.wall_time(priced, plan.Target("two", 2, 2))
    assert wall.evaluate == pytest.approx(sum(
        plan.job_seconds(job) / 2 / 0.8 for job in priced.evaluate.jobs))
    # the two trainings side by side keep 100 / (2 x 100) of their rate each; alone, all
    durations = [plan.job_seconds(job) for job in priced.train.jobs]
    assert plan.train_efficiency(figures) == pytest.approx(0.5)
    assert wall.train == pytest.approx(plan.makespan([d / 0.5 for d in durations], 2))
    assert plan.wall_time(priced, plan.Target("one", 1, 1)).train == pytest.approx(
        sum(durations))
    text = "\n".join(plan.render(priced, [wall], "test machine"))
    assert "training 0.50 per run with 2 side by side" in text
    assert f"figures: {path} (didrive bench throughput)" in text
    assert "test; test machine" in text


@pytest.mark.parametrize(("contents", "message"), [
    (None, "no such file"),
    ("{not json", "not a readable JSON file"),
    (json.dumps({"figures": {}}), "not a figures file"),
    (json.dumps({"format": FIGURES_FORMAT, "figures": {}}), "'figures' must map"),
    (json.dumps({"format": FIGURES_FORMAT, "figures": {
        "train/iql/b256/float32/eager": {"per_second": -1.0, "unit": "updates"}}}),
     r"\[train/iql/b256/float32/eager\] per_second must be a number > 0, got -1.0"),
    (json.dumps({"format": FIGURES_FORMAT, "figures": {
        "simulator/40": {"per_second": 3.0, "unit": "steps"}}}), "unit must be one of"),
    (json.dumps({"format": FIGURES_FORMAT, "figures": {
        "simulator/40": {"per_second": 3.0}}}), "must have per_second and unit"),
])
def test_a_bad_figures_file_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], contents: str | None, message: str
) -> None:
    path = tmp_path / "figures.json"
    if contents is not None:
        path.write_text(contents)
    with pytest.raises(ValueError, match=message):
        load_figures(path)
    assert main(["pipeline", "--preset", "smoke", "--plan", "--figures", str(path)]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("didrive: error: --figures") and "\n" not in error, error


def test_figures_without_plan_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["pipeline", "--preset", "smoke", "--figures", "f.json"]) == 2
    assert "--figures: goes with --plan" in capsys.readouterr().err


def test_bench_throughput_measures_what_the_plan_wants_and_the_plan_prices_with_it(
    driving_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real bench (training steps, evaluator and collector actors on a local Ray) on the
    smoke preset, tiny, training on the session's dataset (not one it collects itself): every
    figure its plan wants, on this machine, and the plan of that preset from the file is
    complete."""
    from didrive.platform.bench.throughput import wanted_keys
    from didrive.platform.provenance import machine

    out = tmp_path / "figures.json"
    assert main(["bench", "throughput", "--preset", "smoke", "--steps", "1", "--eval-steps",
                 "10", "--collect-steps", "10", "--data", str(driving_dataset),
                 "--out", str(out)]) == 0
    capsys.readouterr()
    raw = json.loads(out.read_text())
    assert raw["failed"] == {}
    assert raw["machine"] == machine() and "--preset smoke" in raw["command"]
    keys = wanted_keys([plan.pipeline_plan(preset("smoke"))])
    assert sorted(raw["figures"]) == sorted(keys)
    assert all(entry["machine"] == machine() for entry in raw["figures"].values())
    assert main(["pipeline", "--preset", "smoke", "--plan", "--figures", str(out),
                 "--json"]) == 0
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert payload["cpu_hours"]["complete"]
    assert set(payload["throughputs"]) <= set(keys)


FIGURE_FILES = sorted(p for p in (SWEEPS / "figures").glob("*.json") if p.name != BUILT_IN)


@pytest.mark.parametrize("path", FIGURE_FILES, ids=[p.name for p in FIGURE_FILES])
def test_a_committed_figures_file_loads_and_prices_plans_on_its_cpu_model(path: Path) -> None:
    """Each file in sweeps/figures is a real `didrive bench throughput` output: it loads, it
    is what `--plan` uses on a machine of that CPU model (whatever its core count), and it
    prices the presets it was measured for completely."""
    raw = json.loads(path.read_text())
    figures = load_figures(path)
    assert all(f.machine == raw["machine"] and f.command == raw["command"]
               for f in figures.values())
    from didrive.platform.provenance import cpu_model

    model = cpu_model(raw["machine"])
    assert committed_figures(f"{model}, 64 cores") == path
    assert committed_figures("Some Other CPU, 2 cores") is None
    table, source = figures_table(None, f"{model}, 8 cores")
    for name in ("study", "paper"):
        if f"--preset {name}" in raw["command"]:
            priced = plan.pipeline_plan(preset(name), table, source)
            assert all(item.kind != "lower bound" and item.figure for item in priced.work
                       if item.amount and item.wants in figures), name


# -- what the planner asks others: stage schedules, ASHA, the collection model ------------------


def stages_run(due: Any, steps: int) -> dict[str, int]:
    """Updates per stage key as the agent's own schedule decides them, one update at a time."""
    counts: dict[str, int] = {}
    for step in range(steps):
        key = due(step)
        if key:
            counts[key] = counts.get(key, 0) + 1
    return counts


@pytest.mark.parametrize("overrides", [
    {}, {"pretrain_steps": 7}, {"pretrain_steps": 0}, {"pretrain_steps": 40},
    {"dice_enabled": False}, {"dice_enabled": False, "pretrain_steps": 7},
])
def test_didrive_declares_the_stages_its_agent_runs(overrides: dict[str, Any]) -> None:
    config = dataclasses.replace(didrive.Config(), **overrides)

    def due(step: int) -> str:
        stage = didrive.DiDrive.stage.fget(SimpleNamespace(config=config, updates=step))
        return f"stage{stage}"

    declared = config.stage_updates(20)
    assert {key: amount for key, _, amount in declared} == stages_run(due, 20)
    assert all(amount > 0 for *_, amount in declared)
    labels = {"stage1": "stage 1 (behaviour)", "stage2": "stage 2 (3DICE)"}
    assert all(label == labels[key] for key, label, _ in declared)


@pytest.mark.parametrize("overrides", [
    {}, {"behavior_updates": 8, "critic_start": 8}, {"behavior_updates": 12, "critic_start": 5},
    {"behavior_updates": 4, "critic_start": 9}, {"critic_start": 30}, {"behavior_updates": 0},
])
def test_qgpo_declares_the_stages_its_agent_runs(overrides: dict[str, Any]) -> None:
    """The stage of each update is what `_due` trains: the behaviour model alone, all three
    together, or Q and f with the behaviour frozen (updates training nothing count nowhere)."""
    config = dataclasses.replace(qgpo.Config(), **overrides)

    def due(step: int) -> str:
        behaviour, _, critics = qgpo.QGPO._due(SimpleNamespace(config=config, updates=step))
        return {(True, False): "behaviour", (True, True): "joint",
                (False, True): "critic"}.get((behaviour, critics), "")

    declared = config.stage_updates(20)
    assert {key: amount for key, _, amount in declared} == stages_run(due, 20)
    assert all(amount > 0 for *_, amount in declared)


def test_the_planner_prices_the_stages_a_config_declares() -> None:
    """Whatever stages a config declares are the pieces of its training work, each at its
    stage's figure; a config that declares none trains in one stage."""
    table = {"train/toy/first/b8/float32/eager": Throughput(2.0, "updates", "s", "c", "m"),
             "train/toy/b8/float32/eager": Throughput(4.0, "updates", "s", "c", "m")}

    @dataclasses.dataclass(frozen=True)
    class Staged:
        batch_size: int = 8

        def stage_updates(self, steps: int) -> list[tuple[str, str, int]]:
            return [("first", "the first", 6), ("second", "the rest", steps - 6)]

    @dataclasses.dataclass(frozen=True)
    class Plain:
        batch_size: int = 8

    staged = plan.update_work(table, "toy", Staged(), 10, "float32", False)
    assert [(w.label, w.amount, w.figure, w.cpu_seconds) for w in staged] == [
        ("the first", 6, "train/toy/first/b8/float32/eager", 3.0),
        ("the rest", 4, None, None)]
    assert staged[1].wants == "train/toy/second/b8/float32/eager"
    plain = plan.update_work(table, "toy", Plain(), 10, "float32", False)
    assert [(w.label, w.amount, w.cpu_seconds) for w in plain] == [("updates", 10, 2.5)]


@pytest.mark.parametrize("settings", [
    {}, {"max_t": 20, "grace_period": 3, "reduction_factor": 2},
    {"max_t": 4, "grace_period": 1, "reduction_factor": 2},
    {"max_t": 81, "grace_period": 1, "reduction_factor": 3},
    {"max_t": 10, "grace_period": 3, "reduction_factor": 2.5},
])
def test_asha_rungs_and_defaults_are_those_of_the_scheduler_the_sweep_builds(
    tmp_path: Path, settings: dict[str, Any]
) -> None:
    """The sweep builds Ray's ASHAScheduler from `AshaConfig`, and the rungs the planner counts
    are the scheduler's own (its one bracket's milestones)."""
    from didrive.platform.sweep import _scheduler

    path = tmp_path / "asha.yaml"
    raw = yaml.safe_load((SWEEPS / "3dice.yaml").read_text())
    raw["scheduler"] = {"asha": settings}
    path.write_text(yaml.safe_dump(raw))
    sweep = load_sweep(path)
    asha = asha_config(sweep)
    assert asha == AshaConfig(**settings)
    scheduler = _scheduler(sweep)
    (bracket,) = scheduler._brackets
    assert sorted(milestone for milestone, _ in bracket._rungs) == pytest.approx(asha.rungs())
    assert (scheduler._max_t, bracket.rf) == (asha.max_t, asha.reduction_factor)


@pytest.mark.parametrize(("scheduler", "message"), [
    ({"asha": {"max_t": 20, "brackets": 2}}, "unknown setting.s. brackets"),
    ({"asha": {"max_t": 2, "grace_period": 3}}, "grace_period <= max_t"),
    ({"asha": {"reduction_factor": 1}}, "reduction_factor > 1"),
    ({"asha": {"max_t": "twenty"}}, "must be numbers"),
    ({"hyperband": {}}, "only `asha:` is supported"),
    ({"asha": 20}, "expected a mapping"),
])
def test_a_bad_asha_setting_is_refused_when_the_sweep_loads(
    tmp_path: Path, scheduler: dict[str, Any], message: str
) -> None:
    path = tmp_path / "bad.yaml"
    raw = yaml.safe_load((SWEEPS / "3dice.yaml").read_text())
    raw["scheduler"] = scheduler
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(SweepError, match=message):
        load_sweep(path)


def test_the_collect_estimate_and_the_plan_are_one_collection_model() -> None:
    """`collect`'s estimate and `--plan` agree on the steps and the wall time of a collection,
    at the figures' rates, rounds of whole shards over the workers."""
    config = CollectConfig(episodes=10, shard_episodes=3, max_steps=100, densities=(20,))
    figures = built_in_figures()
    rate = collect_rate(figures)
    assert rate.steps_per_second == 456.6
    assert rate.per_worker == pytest.approx(787.5 / (2 * 456.6))
    stage = plan.collect_stage(figures, config)
    shards = make_plan(config).shards
    for workers in (1, 2, 3, 8):
        left = estimate(shards, config.max_steps, workers, rate)
        assert (left.steps, left.max_steps) == (stage.steps_expected, stage.steps_at_most)
        assert left.seconds == pytest.approx(plan.collect_wall(stage, workers, rate.per_worker))
    # 4 shards of 970 / 4 expected steps on 3 workers: 2 rounds, each worker at its share
    by_hand = 2 * (970 / 456.6 / 4) / rate.per_worker
    assert estimate(shards, 100, 3, rate).seconds == pytest.approx(by_hand)
    assert estimate(shards, 100, 1, rate).seconds == pytest.approx(970 / 456.6)
    assert estimate([], 100, 2, rate).seconds == 0.0
    # without a rate: the figures for this machine's CPU model
    from didrive.platform.provenance import machine

    here = collect_rate(figures_table(None, machine())[0])
    assert estimate(shards, 100, 2).seconds == pytest.approx(
        estimate(shards, 100, 2, here).seconds)


def test_the_planner_sizes_an_evaluation_to_a_detectable_difference(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--detect-success 0.10` at the notes' SD 0.665 (between seeds 0.03): 348 episodes per
    cell for one seed's checkpoints, m = 0.665² / (S (0.1 / z)² - 0.03²) per seed over S
    seeds, by the same formula as the report's; from given results, their pooled SD; without
    --plan, refused."""
    import numpy as np
    import polars as pl

    from didrive.platform.evaluate.driver import EPISODES_NAME, SUMMARY_NAME

    z = 1.959964 + 0.841621
    assert main(["pipeline", "--preset", "smoke", "--plan", "--json", "--cluster", str(CLUSTER),
                 "--detect-success", "0.10"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    (sizing,) = json.loads(printed[-1])["sizing"]
    assert sizing["checkpoints"] == math.ceil((z * 0.665 / 0.10) ** 2) == 348
    by_seeds = dict(map(tuple, sizing["per_seeds"]))
    for seeds in (1, 3, 5, 10):
        assert by_seeds[seeds] == math.ceil(0.665**2 / (seeds * (0.10 / z) ** 2 - 0.03**2))
    assert by_seeds[5] == 81 and sizing["current_episodes"] == 1
    assert sizing["current_mdd"] == pytest.approx(z * 0.665)
    assert any(line.startswith("  episodes per cell: 348 for one seed's checkpoints")
               for line in printed)

    # a variance read from results: DiDrive and IQL on 50 paired episodes, return
    # differences of known SD
    rng = np.random.default_rng(3)
    differences = rng.normal(30.0, 250.0, 50)
    for algo, returns in (("didrive", np.zeros(50)), ("iql", differences)):
        target = tmp_path / algo
        target.mkdir()
        pl.DataFrame({"algorithm": algo, "ablation_row": "E" if algo == "didrive" else None,
                      "map": "town03", "vehicles": 60, "episode_id": range(50),
                      "seed": range(50), "train_seed": 0, "success": 1.0,
                      "return": returns}).write_parquet(target / EPISODES_NAME)
        (target / SUMMARY_NAME).write_text("{}")
    assert main(["pipeline", "--preset", "smoke", "--plan", "--json", "--cluster", str(CLUSTER),
                 "--detect-return", "100", "--detect-from", str(tmp_path / "didrive"),
                 str(tmp_path / "iql")]) == 0
    (sizing,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["sizing"]
    sd = float(differences.std(ddof=1))
    assert sizing["variance"]["sd"] == pytest.approx(sd)
    assert sizing["checkpoints"] == math.ceil((z * sd / 100) ** 2)

    assert main(["pipeline", "--preset", "smoke", "--detect-success", "0.10"]) == 2
    assert "goes with --plan" in capsys.readouterr().err
    assert main(["pipeline", "--preset", "smoke", "--plan", "--detect-success", "10"]) == 2
    assert "a rate: 0.10 is 10 points" in capsys.readouterr().err


def test_the_data_parallel_model_by_hand() -> None:
    """Two workers: half the update's compute plus a ring all-reduce of the gradients, one byte
    in (2 (N - 1) / N) per worker; the pipeline's DiDrive stage 2 all-reduces its critic,
    value and guidance parameters only (`stage_optimizers`)."""
    from didrive.algorithms.registry import make_config

    model = plan.DataParallel(workers=2, gradient_bytes=10_000_000, gbit=10.0)
    assert model.allreduce_seconds() == pytest.approx(1.0 * 10e6 * 8 / 10e9)
    assert model.speedup(2.0) == pytest.approx(0.5 / (0.25 + 0.008))
    assert plan.DataParallel(1, 10**9).speedup(3.0) == pytest.approx(1.0)
    config = make_config("didrive", {}, {"critics": 2, "candidates": 4})
    stage1 = plan.stage_gradient_bytes("didrive", config, "stage1")
    stage2 = plan.stage_gradient_bytes("didrive", config, "stage2")
    assert stage1 > 0 and stage2 > 0 and stage1 != stage2
    td3_bc = plan.stage_gradient_bytes("td3_bc", make_config("td3_bc"), "")
    assert td3_bc % plan.GRADIENT_BYTES == 0


def test_the_measured_loopback_all_reduce_is_stated_beside_the_assumed_network() -> None:
    """A table with the loopback figure (bench throughput's `allreduce/gloo/2-workers`, bus
    bytes/s) states it in Gbit/s beside the assumed cluster network; without it, nothing."""
    from didrive.platform.figures import ALLREDUCE_KEY, Throughput, built_in_figures

    assert plan.loopback_line(built_in_figures()) == ""
    measured = {**built_in_figures(),
                ALLREDUCE_KEY: Throughput(2.5e9, "bytes", "bench", "", "", "")}
    assert plan.loopback_line(measured) == (
        f"; measured on loopback: 20.0 Gbit/s between 2 gloo processes of one host "
        f"[{ALLREDUCE_KEY}]")


def test_a_data_parallel_plan_prices_each_eligible_run_and_a_run_checks_its_batch(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    from didrive.platform.cli import main
    from didrive.platform.pipeline import (
        method_data_parallel,
        method_train_config,
        with_data_parallel,
    )

    paper = with_data_parallel(preset("paper"), "4")
    widths = {m.label: method_data_parallel(m, paper) for m in paper.methods if m.trained}
    assert set(widths.values()) == {4}  # all seven algorithms train data-parallel
    jobs = {job.label: job for job in plan.pipeline_plan(paper).train.jobs}
    stage2 = jobs["didrive"].work[1]
    alone = {job.label: job for job in plan.pipeline_plan(preset("paper")).train.jobs}
    assert jobs["didrive"].threads == 4 and stage2.kind == "extrapolated"
    assert "data-parallel model: 4 workers" in stage2.note
    assert "Gbit/s, the cluster network assumed" in stage2.note
    didrive = next(m for m in paper.methods if m.label == "didrive")
    assert not method_train_config(didrive, "d", "o", paper).compile  # trained eager, so priced
    assert stage2.seconds < alone["didrive"].work[1].seconds / 2
    from didrive.algorithms.cql import CQL

    monkeypatch.setattr(CQL, "data_parallel", False)  # an algorithm that could not: refused
    with pytest.raises(ValueError, match="cql cannot train data-parallel"):
        with_data_parallel(preset("paper"), "cql=2")
    # a run trains it (tests/test_data_parallel_pipeline.py); a batch it cannot split is one
    # line before Ray or any file
    assert main(["pipeline", "--preset", "smoke", "--data-parallel", "didrive=3",
                 "--out", str(tmp_path / "x")]) == 2
    assert "didrive: data-parallel: batch_size 32 does not divide into 3 workers" in (
        capsys.readouterr().err)
    assert not (tmp_path / "x").exists()
