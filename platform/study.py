"""The committed study: one training seed per sitting, its small summaries kept in the repo,
and the tables over every seed rebuilt from them.

`didrive study --seed N` runs (or continues) `didrive pipeline --preset study --seed N` under
`runs/study/seedN/`, then copies what the tables and figures are built from into
`docs/results/study/seedN/` (no dataset, no checkpoint):
- `eval/<method>/episodes.parquet` and `summary.json`: every evaluation episode's row;
- `train/<method>/config.yaml` and `metrics.jsonl`: settings, revision and learning curves;
- `pipeline.log` and `provenance.json`: the command, the git revision, the machine, and the
  wall time of each stage (from the log's time stamps, so sittings that continued a seed after
  an interruption still count every stage once, and the interruption not at all).
Then `didrive report` over every exported seed writes `docs/results/study/report/`; the same
command rebuilds it from the committed files alone (`report_command`).
"""

from __future__ import annotations

import itertools
import json
import shutil
from collections.abc import Sequence
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import Any

import polars as pl
import ray
import yaml

from didrive.data.atomic import write_json_atomic
from didrive.platform.evaluate.driver import (
    EPISODES,
    EPISODES_NAME,
    SUMMARY_NAME,
    EvalConfig,
    EvaluatorPool,
    PolicySource,
    RowKind,
    evaluate,
)
from didrive.platform.evaluate.suite import SUITE_ENV_VEHICLES, SuiteRows
from didrive.platform.hypotheses import PREREGISTERED, Hypothesis, run_tests, tests_markdown
from didrive.platform.jobs import STALL_SECONDS
from didrive.platform.pipeline import LOG_NAME, PipelinePreset, Say, preset, run_pipeline
from didrive.platform.provenance import cpu_kind, machine
from didrive.platform.raycluster import init_ray
from didrive.platform.report import write_report
from didrive.platform.tracking import TrackingConfig
from didrive.platform.train import CONFIG_NAME, METRICS_NAME
from didrive.platform.world.config import TRAFFIC_MODELS

STUDY_PRESET = "study"
STUDY_PRESETS: tuple[str, ...] = ("study", "study-v2")
"""The committed studies: v1 (docs/results/study) and v2 (docs/results/study-v2, its plan)."""
KEPT_FILES: dict[str, tuple[str, ...]] = {
    "eval": (EPISODES_NAME, SUMMARY_NAME),
    "train": (CONFIG_NAME, METRICS_NAME),
}
"""Per stage directory of a pipeline run: the files of each method that the report reads."""
PROVENANCE_NAME = "provenance.json"
STAGES = ("collect", "train", "evaluate", "report")
"""The pipeline's stages in the order its log numbers them ([1/4] … [4/4])."""


def stage_seconds(log: Path) -> dict[str, float]:
    """Wall seconds of each stage from a pipeline log: a stage runs from its first line to the
    next stage's first line (the report to the log's last line). A stage a later sitting kept
    ("kept …") costs that sitting's seconds only; a gap between sittings counts for none."""
    stamped = []
    for line in log.read_text().splitlines():
        try:
            when = datetime.strptime(line[:19], "%Y-%m-%d %H:%M:%S")
        except ValueError:
            continue
        text = line[20:]
        stage = next((i for i in range(-1, len(STAGES)) if text.startswith(f"[{i + 1}/")), None)
        if stage is not None:
            stamped.append((when, stage))
    seconds = dict.fromkeys(STAGES, 0.0)
    for (when, stage), (after, next_stage) in itertools.pairwise(stamped):
        # a sitting starts with [0/4] (or, in older logs, again at an earlier stage): no time
        # is counted across the gap before it
        if stage >= 0 and next_stage >= stage:
            seconds[STAGES[stage]] += (after - when).total_seconds()
    return seconds


def export_seed(run: Path, into: Path, command: str) -> Path:
    """Copy one pipeline run's summaries into `into` with its provenance; returns `into`."""
    log = run / LOG_NAME
    if not log.is_file():
        raise ValueError(f"{run}: no {LOG_NAME} (not a pipeline run directory)")
    revisions: dict[str, set[str]] = {stage: set() for stage in KEPT_FILES}
    seeds = set()
    for stage, names in KEPT_FILES.items():
        for method in sorted(p for p in (run / stage).iterdir() if p.is_dir()):
            target = into / stage / method.name
            target.mkdir(parents=True, exist_ok=True)
            for name in names:
                if not (method / name).is_file():
                    raise ValueError(f"{method}: no {name}; finish the run first")
                shutil.copy2(method / name, target / name)
            if stage == "train":
                facts = yaml.safe_load((method / CONFIG_NAME).read_text())
                revisions[stage].add(str(facts.get("git_revision")))
                seeds.add(int(facts["train"]["seed"]))
            else:  # a later sitting may evaluate with newer code than trained
                summary = json.loads((method / SUMMARY_NAME).read_text())
                revisions[stage].add(str(summary.get("git_revision")))
    shutil.copy2(log, into / LOG_NAME)
    seconds = stage_seconds(log)
    provenance: dict[str, Any] = {
        "command": command,
        "git_revision": {stage: sorted(found) for stage, found in revisions.items()},
        "training_seed": sorted(seeds),
        "machine": machine(),
        "cpu_kind": cpu_kind(),
        "stage_seconds": seconds,
        "total_seconds": sum(seconds.values()),
    }
    write_json_atomic(into / PROVENANCE_NAME, provenance, indent=2)
    return into


REFERENCE_DIR = "reference"
REFERENCE_POLICIES: tuple[str, ...] = ("expert", "stopped")
"""World policies scored on the study's episodes beside the methods: the privileged expert
(what driving well scores) and an ego that brakes to a stop (what caution alone scores)."""
SUITE_REFERENCE_POLICIES: tuple[str, ...] = (*REFERENCE_POLICIES, "random")
"""On a suite (v2) also the exploration policy: the behaviour data is 8 expert : 2 exploration
episodes, so the two rows give the data's own pass rate (0.8 · expert + 0.2 · random)."""


def reference_label(policy: str, traffic: str) -> str:
    return f"{policy} ({traffic} world)"


def run_reference_rows(results: Path, *, workers: int = 2, address: str | None = None,
                       say: Say = print, study: PipelinePreset | None = None) -> list[Path]:
    """The reference policies on the study's evaluation episodes (`study`'s, default the
    study preset's) in every traffic model (v1: the world the v1 study ran in; v2: the fixed
    one), into `results/reference/<traffic>/<policy>/`; an interrupted run resumes. A study
    evaluated on its suite alone (v2) gets them on the suite's instances, in the fixed world
    its suite is staged in."""
    study = study or preset(STUDY_PRESET)
    written = []
    kind: RowKind = EPISODES
    traffics, policies = TRAFFIC_MODELS, REFERENCE_POLICIES
    densities, episodes, lockstep = study.eval_densities, study.eval_episodes, 1
    if not study.eval_episodes:
        assert study.eval_suite is not None  # PipelinePreset refuses episodes 0 without one
        kind, traffics = SuiteRows(study.eval_suite, study.eval_suite_first), ("v2",)
        policies = SUITE_REFERENCE_POLICIES
        densities, episodes = (SUITE_ENV_VEHICLES,), study.eval_suite_instances
        lockstep = study.eval_lockstep
    started_ray = init_ray(address, workers)  # one Ray and one set of actors for all the rows
    pool = EvaluatorPool()
    try:
        for traffic in traffics:
            config = EvalConfig(maps=study.eval_maps, densities=densities, episodes=episodes,
                                seed=study.eval_seed, max_steps=study.eval_max_steps,
                                lockstep=lockstep, traffic=traffic)
            for policy in policies:
                label = reference_label(policy, traffic)
                out = results / REFERENCE_DIR / traffic / policy
                say(f"reference rows: {label} -> {out}")
                evaluate(PolicySource.from_world_policy(policy, label), config,
                         workers=workers, address=address, out=out, existing="resume",
                         kind=kind, pool=pool)
                written.append(out)
    finally:
        pool.close()
        if started_ray:
            ray.shutdown()
    return written


def reference_evaluations(results: Path) -> list[Path]:
    """The reference rows' evaluation directories under `results`, if any were run."""
    return sorted(p for p in (results / REFERENCE_DIR).glob("*/*") if (p / SUMMARY_NAME).is_file())


def exported_seeds(results: Path) -> list[Path]:
    return sorted(p for p in results.glob("seed*") if (p / PROVENANCE_NAME).is_file())


def report_command(results: Path) -> str:
    """The command that rebuilds the study's report from its committed summaries."""
    references = f" {results}/{REFERENCE_DIR}/*/*" if reference_evaluations(results) else ""
    return (f"didrive report {results}/seed*/eval/*{references} --runs {results}/seed*/train/* "
            f"--out {results}/report")


def rebuild_report(results: Path, study_preset: str = STUDY_PRESET, say: Say = print
                   ) -> list[Path]:
    """`didrive report` over every exported seed, into `results/report`; for a study with
    pre-registered tests (`hypotheses.PREREGISTERED`) also its tests, once all its planned
    seeds are exported (never before: the plan's stopping rule)."""
    seeds = exported_seeds(results)
    if not seeds:
        raise ValueError(f"{results}: no exported seed (seed*/{PROVENANCE_NAME})")
    evaluations = [p for seed in seeds for p in sorted((seed / "eval").iterdir())]
    evaluations += reference_evaluations(results)
    runs = [p for seed in seeds for p in sorted((seed / "train").iterdir())]
    return write_report(evaluations, results / "report", runs) + preregistered_tests(
        results, study_preset, say)


TESTS_NAME = "tests"


def preregistered_tests(results: Path, study_preset: str, say: Say = print) -> list[Path]:
    """The study's pre-registered tests over its exported seeds' evaluation rows, as
    report/tests.md and report/tests.json, once all its planned seeds are exported; before,
    nothing (a line saying so). A study without pre-registered tests: nothing."""
    if study_preset not in PREREGISTERED:
        return []
    hypotheses, planned = PREREGISTERED[study_preset]
    seeds = exported_seeds(results)
    if len(seeds) < planned:
        say(f"study: the pre-registered tests wait for all {planned} seeds "
            f"({len(seeds)} exported); none is computed before")
        return []
    return write_tests(seeds, hypotheses, results / "report")


def write_tests(seeds: Sequence[Path], hypotheses: Sequence[Hypothesis], out: Path
                ) -> list[Path]:
    """The tests over `seeds`' evaluation rows, as tests.md and tests.json in `out`."""
    rows = pl.concat([pl.read_parquet(path) for seed in seeds
                      for path in sorted((seed / "eval").glob(f"*/{EPISODES_NAME}"))],
                     how="diagonal_relaxed")
    tests = run_tests(rows, hypotheses)
    out.mkdir(parents=True, exist_ok=True)
    markdown, payload = out / f"{TESTS_NAME}.md", out / f"{TESTS_NAME}.json"
    markdown.write_text(tests_markdown(tests, len(seeds)))
    write_json_atomic(payload, {"seeds": [seed.name for seed in seeds], "tests": tests},
                      indent=2)
    return [markdown, payload]


def run_study_seed(
    seed: int, runs: Path, results: Path, tracking: TrackingConfig, *, workers: int = 2,
    address: str | None = None, say: Say = print, stall_seconds: float = STALL_SECONDS,
    device: str = "cpu", argv: Sequence[str] = (), study_preset: str = STUDY_PRESET,
) -> list[Path]:
    """Run (or continue) one seed of the study (`study_preset`: v1's, or v2's), export it,
    rebuild the report over seeds."""
    config = replace(preset(study_preset), seed=seed)
    run = runs / f"seed{seed}"
    run_pipeline(config, run, tracking, workers=workers, address=address, say=say,
                 stall_seconds=stall_seconds, device=device)
    command = " ".join(["didrive", *argv]) if argv else f"didrive study --seed {seed}"
    export_seed(run, results / f"seed{seed}", command)
    written = rebuild_report(results, study_preset, say)
    say(f"study: seed {seed} exported to {results / f'seed{seed}'}; report over "
        f"{len(exported_seeds(results))} seed(s) in {results / 'report'} "
        f"(rebuild: {report_command(results)})")
    return written
