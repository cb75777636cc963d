"""The scenario suite on the Ray evaluator actors and the CLI (`didrive evaluate --suite`): rows
are the in-process runner's instances with their verdicts, summarised per family and map; two
methods evaluated in two calls pair on every instance; an interrupted run resumes to the
unbroken rows; bad flag combinations are refused in one line."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import polars as pl
import pytest
import ray

from didrive.platform.cli import main
from didrive.platform.evaluate.driver import (
    EPISODES_NAME,
    PARTIAL_DIR,
    SUMMARY_NAME,
    EvalConfig,
    PolicySource,
    evaluate,
)
from didrive.platform.evaluate.metrics import paired_difference
from didrive.platform.evaluate.suite import (
    SUITE_ENV_VEHICLES,
    SuiteRows,
    evaluate_suite_in_process,
    make_suite_env,
    run_instance,
    suite_episodes,
)
from didrive.platform.raycluster import init_ray
from didrive.platform.world.policies import make_policy

SUITE = "safety-v2"
TIMING = ("latency_ms_mean", "latency_ms_median", "latency_ms_p95", "episode_seconds",
          "sim_seconds", "policy_seconds", "pid")


def cli(out: Path, policy: str, *extra: str) -> list[str]:
    """Two instances of each of town05's cells, two per work group, on one actor."""
    return ["evaluate", "--policy", policy, "--suite", SUITE, "--map", "town05",
            "--episodes", "2", "--lockstep", "2", "--workers", "1", "--out", str(out),
            "--no-tracking", "--no-progress", *extra]


@pytest.fixture(scope="module", autouse=True)
def local_ray() -> Iterator[None]:
    started = init_ray(None, 2)
    yield
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def expert(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("expert") / "ev"
    assert main(cli(out, "expert")) == 0
    return out


@pytest.fixture(scope="module")
def stopped(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("stopped") / "ev"
    assert main(cli(out, "stopped")) == 0
    return out


def test_the_cli_writes_each_instance_with_its_verdict(expert: Path) -> None:
    """One row per town05 instance of the suite (ids numbered over the whole suite), each the
    in-process runner's verdict; the summary is per (family, map) and records the suite."""
    rows = pl.read_parquet(expert / EPISODES_NAME)
    planned = suite_episodes(SUITE, 2, ("town05",))
    assert rows.select("episode_id", "seed").rows() == [(e.episode_id, e.seed) for e in planned]
    assert set(rows["vehicles"]) == {SUITE_ENV_VEHICLES} and set(rows["map"]) == {"town05"}
    for row, episode in zip(rows.iter_rows(named=True), planned, strict=True):
        assert episode.scenario is not None
        alone = run_instance(make_suite_env("town05"), make_policy("expert"), episode.scenario)
        assert (row["family"], row["instance"], row["success"], row["cleared"], row["steps"],
                row["end_cause"]) == (alone.family, alone.instance, alone.passed, alone.cleared,
                                      alone.steps, alone.end_cause)
        assert row["return"] == pytest.approx(alone.episode_return)
    summary = json.loads((expert / SUMMARY_NAME).read_text())
    assert summary["rows"] == "suite" and summary["plan"]["suite"] == SUITE
    cells = {(s["family"], s["map"]): s for s in summary["summary"]}
    assert set(cells) == set(rows.select("family", "map").unique().rows())
    assert all(s["episodes"] == 2 for s in cells.values())
    assert not (expert / PARTIAL_DIR).exists()


def test_the_periodic_evaluations_suite_rows_are_the_clis(expert: Path) -> None:
    """`evaluate_suite_in_process` (what training's `eval_suite` scores) gives the rows that
    `didrive evaluate --suite` wrote, on every map of the suite."""
    rows = evaluate_suite_in_process(make_policy("expert"), "expert", SUITE, 2, lockstep=2)
    assert set(rows["map"]) == {"town03", "town05"}
    cli_rows = pl.read_parquet(expert / EPISODES_NAME).drop(
        *TIMING, "algorithm", "ablation_row", "train_seed")
    assert rows.filter(pl.col("map") == "town05").drop(
        [c for c in TIMING if c in rows.columns]).equals(cli_rows)


def test_two_methods_pair_on_every_instance_and_differ(expert: Path, stopped: Path) -> None:
    """The stopped ego, evaluated in another call, never passes (it never clears the conflict)
    and pairs with the expert instance by instance."""
    still = pl.read_parquet(stopped / EPISODES_NAME)
    rows = pl.read_parquet(expert / EPISODES_NAME)
    assert not still["success"].any() and not still["cleared"].any()
    assert rows["success"].sum() > 0
    paired = paired_difference(rows, still, ("success",), by=("family", "map"))
    assert {p["family"] for p in paired} == set(rows["family"])
    assert all(p["pairs"] == 2 for p in paired)


def test_an_interrupted_suite_evaluation_resumes_to_the_unbroken_rows(
        expert: Path, tmp_path: Path) -> None:
    config = EvalConfig(maps=("town05",), densities=(SUITE_ENV_VEHICLES,), episodes=2,
                        lockstep=2)
    source, kind = PolicySource.from_world_policy("expert"), SuiteRows(SUITE)

    def interrupt(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate(source, config, workers=1, out=tmp_path, kind=kind, progress=interrupt)
    assert len(list((tmp_path / PARTIAL_DIR).glob("*.parquet"))) == 1
    result = evaluate(source, config, workers=1, out=tmp_path, kind=kind, existing="resume")
    assert result.kept == 2
    drop = list(TIMING)
    assert pl.read_parquet(tmp_path / EPISODES_NAME).drop(drop).equals(
        pl.read_parquet(expert / EPISODES_NAME).drop(drop))


@pytest.mark.parametrize(("extra", "message"), [
    (["--branches"], "--suite, --branches: one or the other"),
    (["--vehicles", "20"], "--vehicles: not with --suite"),
    (["--map", "town04"], "unknown map"),
])
def test_bad_suite_flags_are_refused_in_one_line(tmp_path: Path, extra: list[str], message: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*cli(tmp_path / "ev", "expert"), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "ev").exists()


def test_an_unknown_suite_is_refused_naming_the_suites(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    arguments = cli(tmp_path / "ev", "expert")
    arguments[arguments.index(SUITE)] = "safety-v9"
    assert main(arguments) == 2
    err = capsys.readouterr().err
    assert "unknown suite 'safety-v9'" in err and "safety-v2" in err


def test_the_risk_ttc_setting_reaches_the_rows_and_the_plan(expert: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    """`--risk-ttc conflict` feeds the rows' high-risk metrics and is part of the plan (a resume
    at the default is refused naming it); the default is left out of the plan, so evaluations
    recorded before the setting existed resume."""
    out = tmp_path / "conflict"
    assert main(cli(out, "expert", "--risk-ttc", "conflict")) == 0
    rows = pl.read_parquet(out / EPISODES_NAME)
    assert set(rows["risk_ttc"]) == {"conflict"}
    assert set(pl.read_parquet(expert / EPISODES_NAME)["risk_ttc"]) == {"front"}
    assert json.loads((out / SUMMARY_NAME).read_text())["plan"]["risk_ttc"] == "conflict"
    assert "risk_ttc" not in json.loads((expert / SUMMARY_NAME).read_text())["plan"]
    assert main(cli(out, "expert", "--resume")) == 2
    assert "risk_ttc = 'conflict', this one has '(unset)'" in capsys.readouterr().err


def test_report_tables_a_suite_per_cell_and_over_the_whole_suite(
        expert: Path, stopped: Path, tmp_path: Path) -> None:
    """`didrive report` on two suite evaluations: an interval table per (family, map) and one
    over the whole suite, the instances' end causes, aggregates per cell; no density tables."""
    assert main(["report", str(expert), str(stopped), "--out", str(tmp_path / "r")]) == 0
    text = (tmp_path / "r" / "tables.md").read_text()
    assert "**the whole suite**" in text and "**merge_at_line, town05**" in text
    assert "**crossing_at_line, town05**" in text and "vehicles**" not in text
    assert not (tmp_path / "r" / "table1.tex").exists()
    aggregates = json.loads((tmp_path / "r" / "aggregates.json").read_text())
    whole = {e["method"]: e for e in aggregates["over_episodes"] if e["family"] == "all"}
    assert set(whole) == {"expert", "stopped"} and whole["expert"]["episodes"] == 4
    assert whole["stopped"]["success"]["mean"] == 0


def test_report_refuses_to_mix_a_suite_with_random_episodes(
        expert: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    episodes = tmp_path / "episodes"
    episodes.mkdir()
    pl.read_parquet(expert / EPISODES_NAME).drop("family").write_parquet(
        episodes / EPISODES_NAME)
    (episodes / SUMMARY_NAME).write_text((expert / SUMMARY_NAME).read_text())
    assert main(["report", str(expert), str(episodes), "--out", str(tmp_path / "r")]) == 2
    assert "some results are a scenario suite's" in capsys.readouterr().err


def test_a_disjoint_instance_set_from_suite_first(expert: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """`--suite-first 1000`: instances 1000 and 1001 of every cell, none of the usual ones'
    seeds, recorded in the plan; without --suite the flag is refused."""
    out = tmp_path / "selection"
    assert main([*cli(out, "stopped"), "--suite-first", "1000"]) == 0
    rows = pl.read_parquet(out / EPISODES_NAME)
    assert set(rows["instance"]) == {1000, 1001}
    assert not set(rows["seed"]) & set(pl.read_parquet(expert / EPISODES_NAME)["seed"])
    assert json.loads((out / SUMMARY_NAME).read_text())["plan"]["suite.first"] == 1000
    arguments = cli(tmp_path / "x", "expert")
    arguments.remove("--suite")
    arguments.remove(SUITE)
    assert main([*arguments, "--suite-first", "5"]) == 2
    assert "--suite-first: only with --suite" in capsys.readouterr().err
