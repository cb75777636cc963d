"""Closed-loop evaluation: paired seeds, risk signals, aggregates, Ray actors and a fault."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from didrive.algorithms.checkpoint import CheckpointError
from didrive.data.layout import OBS_BLOCKS, OBS_DIM, ego_index
from didrive.platform.cli import main
from didrive.platform.evaluate.driver import (
    EPISODES_NAME,
    SUMMARY_NAME,
    EvalConfig,
    EvalFault,
    EvalResult,
    EvaluatorPool,
    PolicySource,
    evaluate,
)
from didrive.platform.evaluate.episode import (
    eval_episode_seed,
    evaluate_in_process,
    plan_episodes,
)
from didrive.platform.evaluate.metrics import bootstrap_ci, iqm, summarize
from didrive.platform.evaluate.risk import cosine, step_risk
from didrive.platform.faults import inject
from didrive.platform.raycluster import init_ray
from didrive.platform.train import TrainConfig, train

TIMING = ("latency_ms_mean", "latency_ms_median", "latency_ms_p95", "episode_seconds",
          "sim_seconds", "policy_seconds", "pid")
SMALL = EvalConfig(maps=("town03", "town05"), densities=(20,), episodes=2, seed=4, max_steps=40)


@pytest.fixture(scope="module")
def checkpoint(driving_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from didrive.algorithms.registry import make_config

    out = tmp_path_factory.mktemp("eval") / "run"
    config = TrainConfig(algo="td3_bc", data=str(driving_dataset), out=str(out), steps=20,
                         log_every=10, progress=False)
    return train(config, make_config("td3_bc", {"batch_size": 32})).checkpoint  # type: ignore[return-value]


def test_episode_seeds_are_paired_and_distinct() -> None:
    first = plan_episodes(0, ("town03", "town05"), (20, 40), 3)
    assert first == plan_episodes(0, ("town03", "town05"), (20, 40), 3)
    assert len({e.seed for e in first}) == len(first) == 12
    assert eval_episode_seed(0, "town03", 20, 1) != eval_episode_seed(1, "town03", 20, 1)


def test_reference_risk_and_high_risk_rule() -> None:
    obs = np.zeros(OBS_DIM, dtype=np.float32)
    waypoints = OBS_BLOCKS["waypoints"].slice
    obs[waypoints] = np.tile([5.0, 0.0], 18)  # straight ahead: no waypoint risk
    calm = {"speed": 5.0, "accel_lat": 0.0, "lateral_deviation": 0.0, "min_lidar": 50.0,
            "ttc": 100.0, "d_front": 100.0}
    risk = step_risk(obs, calm, v_des=5.0)
    assert not risk.high_risk and not risk.near_collision
    # Only the 2.5/TTC floor (0.025) remains, all on the vehicle modality.
    np.testing.assert_allclose(risk.r_true, [0, 0, 0, 1, 0], atol=1e-4)
    obs[ego_index("accel_long")] = -3.0  # r_ego 0.5
    close = {**calm, "ttc": 2.0, "d_front": 10.0, "lateral_deviation": 1.0}  # r_veh 1, r_lane .5
    risk = step_risk(obs, close, v_des=5.0)
    assert risk.near_collision and risk.high_risk
    np.testing.assert_allclose(risk.r_true, np.array([0.5, 0.5, 0, 1, 0]) / 2.0, atol=1e-5)
    lane_only = {**calm, "lateral_deviation": 1.5}  # composite 0.75 > 0.5 without TTC
    assert step_risk(obs, lane_only, v_des=5.0).high_risk
    assert cosine(np.array([1.0, 0, 0, 0, 0]), np.array([0.0, 1, 0, 0, 0])) == 0.0
    assert math.isnan(cosine(np.zeros(5), np.ones(5)))


def test_bootstrap_interval_and_iqm() -> None:
    values = np.array([0.0] * 30 + [1.0] * 70)
    low, high = bootstrap_ci(values, seed=0)
    assert low < 0.7 < high
    assert low > 0.55 and high < 0.85
    assert bootstrap_ci(values, seed=0) == (low, high)
    assert iqm(np.array([-1000.0, 1, 2, 3, 4, 5, 6, 1000.0])) == 3.5
    rows = pl.DataFrame({"method": ["a"] * 4, "map": ["m"] * 4, "vehicles": [20] * 4,
                         "success": [True, True, False, True], "return": [1.0, 2, 3, 4]})
    (entry,) = summarize(rows)
    assert entry["success"]["mean"] == 0.75 and entry["episodes"] == 4


def test_across_seeds_summarises_seed_means() -> None:
    from didrive.platform.evaluate.metrics import across_seeds

    rows = pl.DataFrame({
        "method": ["a"] * 6, "map": ["m"] * 6, "vehicles": [20] * 6,
        "train_seed": [0, 0, 1, 1, 2, 2],
        "success": [True, True, False, False, True, False],
        "return": [10.0, 20.0, 0.0, 10.0, 30.0, 40.0],
    })
    (entry,) = across_seeds(rows)
    assert entry["seeds"] == 3
    assert entry["return"]["mean"] == pytest.approx((15 + 5 + 35) / 3)
    assert entry["success"]["mean"] == pytest.approx((1 + 0 + 0.5) / 3)
    assert entry["return"]["ci_low"] <= entry["return"]["mean"] <= entry["return"]["ci_high"]
    with pytest.raises(ValueError, match="train_seed"):
        across_seeds(rows.drop("train_seed"))


def test_in_process_rows_are_reproducible(checkpoint: Path) -> None:
    source = PolicySource.from_checkpoint(checkpoint)
    first = evaluate_in_process(source.build(), "td3_bc", SMALL)
    second = evaluate_in_process(source.build(), "td3_bc", SMALL)
    assert first.height == 4
    assert first.drop(*TIMING[:-1]).equals(second.drop(*TIMING[:-1]))
    assert (first["latency_ms_median"] > 0).all()
    assert first["steps"].max() <= 40


def test_ray_actors_match_in_process_and_survive_a_killed_actor(
    checkpoint: Path, tmp_path: Path
) -> None:
    """An actor dies mid-episode (os._exit after 15 decisions of episode 1): the episode is
    rerun with the same seed, every episode is counted exactly once, and the rows equal the
    in-process ones (paired evaluation, whoever runs it)."""
    source = PolicySource.from_checkpoint(checkpoint, label="td3_bc")
    expected = evaluate_in_process(source.build(), "td3_bc", SMALL)
    marker = tmp_path / "died"
    with inject(EvalFault(episode_id=1, after_steps=15, marker=str(marker))):
        result = evaluate(source, SMALL, workers=2, out=tmp_path / "ev")
    assert marker.exists()
    rows = pl.read_parquet(tmp_path / "ev" / EPISODES_NAME)
    keys = rows.select("map", "vehicles", "episode_id").rows()
    assert sorted(keys) == sorted(set(keys)) and len(keys) == 4
    got = rows.drop(*TIMING, "train_seed", "algorithm", "ablation_row").sort("map", "episode_id")
    assert got.equals(expected.drop(*TIMING[:-1]).sort("map", "episode_id"))
    summary = json.loads((tmp_path / "ev" / SUMMARY_NAME).read_text())
    assert summary["episodes"] == 4 and summary["method"] == "td3_bc"
    assert {(s["map"], s["vehicles"]) for s in summary["summary"]} == {("town03", 20),
                                                                        ("town05", 20)}
    assert 0 <= summary["policy_time_share"] < 1
    assert result.rows.height == 4


def test_a_pool_serves_evaluations_on_its_actors_and_replaces_one_that_died(
    checkpoint: Path
) -> None:
    """Two evaluations through one EvaluatorPool run on the same two actor processes (their
    rows' pids) and give the rows a fresh process gives; an actor killed while the pool holds it
    is replaced when the next evaluation starts, which still runs every episode exactly once."""
    import ray

    learned = PolicySource.from_checkpoint(checkpoint, label="td3_bc")
    expert = PolicySource.from_world_policy("expert")
    expected = {"td3_bc": evaluate_in_process(learned.build(), "td3_bc", SMALL),
                "expert": evaluate_in_process(expert.build(), "expert", SMALL)}

    def same_rows(result: EvalResult, label: str) -> bool:
        got = result.rows.drop(*TIMING, "train_seed", "algorithm", "ablation_row")
        return got.sort("map", "episode_id").equals(
            expected[label].drop(*TIMING[:-1]).sort("map", "episode_id"))

    started = init_ray(None, 2)
    try:
        with EvaluatorPool() as pool:
            first = evaluate(learned, SMALL, workers=2, pool=pool)
            second = evaluate(expert, SMALL, workers=2, pool=pool)
            pids = set(first.rows["pid"])
            assert len(pids) == 2 and set(second.rows["pid"]) == pids
            assert same_rows(first, "td3_bc") and same_rows(second, "expert")
            assert len(pool.actors[("cpu", 0.0)]) == 2 and not second.failures
            ray.kill(pool.actors[("cpu", 0.0)][0], no_restart=True)
            third = evaluate(learned, SMALL, workers=2, pool=pool)
            keys = third.rows.select("map", "vehicles", "episode_id").rows()
            assert sorted(keys) == sorted(set(keys)) and len(keys) == 4
            assert same_rows(third, "td3_bc")
            assert any(f.startswith("actor start") for f in third.failures)
            assert len(set(third.rows["pid"]) - pids) == 1  # the replacement
            assert len(pool.actors[("cpu", 0.0)]) == 2
        assert pool.actors == {}
    finally:
        if started:
            ray.shutdown()


def test_cli_refuses_a_bad_checkpoint(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "c.pt"
    bad.write_bytes(b"not a checkpoint")
    code = main(["evaluate", "--checkpoint", str(bad), "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert code == 2 and "c.pt: not a readable checkpoint" in err and "Traceback" not in err
    with pytest.raises(CheckpointError):
        PolicySource.from_checkpoint(tmp_path / "missing.pt")


def test_cli_overrides_reach_the_policy_or_are_refused(checkpoint: Path, tmp_path: Path,
                                                        capsys) -> None:
    """A bad override, one that changes a weight's shape, and one given to a world policy each
    stop with one line naming it, before any episode runs."""
    out = str(tmp_path / "ev")
    cases = [
        (["--checkpoint", str(checkpoint), "no_such_field=1"], "no_such_field"),
        (["--checkpoint", str(checkpoint), "critics=3"], "change the shape"),
        (["--policy", "expert", "alpha=1"], "apply to a --checkpoint"),
    ]
    for extra, message in cases:
        code = main(["evaluate", *extra, "--out", out, "--no-tracking", "--no-progress"])
        err = capsys.readouterr().err
        assert code == 2 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "ev").exists()
    source = PolicySource.from_checkpoint(checkpoint, overrides=["alpha=5.0"])
    assert source.build().algorithm.config.alpha == 5.0
    assert source.meta["overrides"] == "alpha=5.0"


def test_bench_eval_pairs_its_two_runs(checkpoint: Path, capsys) -> None:
    """`didrive bench eval` on a tiny policy: both runs drive the same episodes; a plan of one
    lockstep group (one worker's task) is refused, since 2 workers could not both work."""
    args = ["bench", "eval", "--checkpoint", str(checkpoint), "--max-steps", "10"]
    assert main([*args, "--episodes", "4", "--lockstep", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["paired_rows_identical"] and report["scaling"] > 0
    assert 0 < report["policy_time_share"] < 1
    assert main([*args, "--episodes", "4", "--lockstep", "4"]) == 2
    assert "one group" in capsys.readouterr().err


def test_paired_difference_pairs_episodes_by_their_seeds() -> None:
    """Differences are taken episode by episode (whatever the row order), with an interval
    over the episode differences; runs that share no episode are refused."""
    from didrive.platform.evaluate.metrics import paired_difference

    rows = pl.DataFrame({"map": ["town03"] * 3, "vehicles": [60] * 3, "episode_id": [0, 1, 2],
                         "seed": [5, 6, 7], "success": [True, True, False],
                         "return": [10.0, 20.0, 30.0]})
    reference = rows.with_columns(pl.col("return") - 5.0, pl.lit(False).alias("success"))
    (entry,) = paired_difference(rows, reference.reverse())
    assert entry["pairs"] == 3
    assert {k: entry["return"][k] for k in ("mean", "ci_low", "ci_high", "n")} == {
        "mean": 5.0, "ci_low": 5.0, "ci_high": 5.0, "n": 3}
    # every difference 5: no variance, an MDD of 0, but 3 pairs are not a result
    assert entry["return"]["sd"] == 0.0 and entry["return"]["mdd"] == 0.0
    assert not entry["return"]["trusted"]
    assert entry["success"]["mean"] == pytest.approx(2 / 3)
    assert entry["success"]["ci_low"] <= 2 / 3 <= entry["success"]["ci_high"]
    with pytest.raises(ValueError, match="no episode in common"):
        paired_difference(rows, reference.with_columns(pl.col("seed") + 100))


def test_seeded_interval_carries_seed_to_seed_variance() -> None:
    """Three training seeds that disagree (means 0, 10, 20, tight episodes): the mean of seed
    means is 10 whatever the episode counts, and the two-level interval is wide where pooling
    the episodes would pretend it is narrow. One seed reduces to the episode bootstrap."""
    from didrive.platform.evaluate.metrics import (
        mean_of_seed_means,
        seeded_bootstrap_ci,
        seeded_stats,
    )

    rng = np.random.default_rng(0)
    values = np.concatenate([rng.normal(0, 1, 30), rng.normal(10, 1, 60), rng.normal(20, 1, 30)])
    groups = np.repeat([0, 1, 2], [30, 60, 30])
    assert mean_of_seed_means(values, groups) == pytest.approx(10, abs=0.5)
    low, high = seeded_bootstrap_ci(values, groups, seed=0)
    pooled_low, pooled_high = bootstrap_ci(values, seed=0)
    assert low < 5 and high > 15  # seeds drawn with replacement: 0..20 in reach
    assert pooled_high - pooled_low < 0.3 * (high - low)
    assert seeded_bootstrap_ci(values, groups, seed=0) == (low, high)  # seeded: reproducible
    one = values[groups == 1]
    assert seeded_bootstrap_ci(one, np.ones(60), seed=3) == bootstrap_ci(one, seed=3)
    stats = seeded_stats(values, groups)
    assert stats["seeds"] == 3 and stats["n"] == 120


def test_paired_difference_pairs_training_seeds_too() -> None:
    """With several training seeds on both sides, an episode pairs with the same episode of
    the same training seed; the interval then spans the seeds' disagreement."""
    from didrive.platform.evaluate.metrics import paired_difference

    base = pl.DataFrame({"map": ["town03"] * 4, "vehicles": [60] * 4,
                         "episode_id": [0, 1, 0, 1], "seed": [5, 6, 5, 6],
                         "train_seed": [0, 0, 1, 1], "success": [True, False, True, True],
                         "return": [10.0, 20.0, 30.0, 40.0]})
    # seed 0 better by 1, seed 1 better by 9 than the reference on every episode
    shift = pl.when(pl.col("train_seed") == 0).then(1.0).otherwise(9.0)
    reference = base.with_columns(pl.col("return") - shift)
    (entry,) = paired_difference(base, reference.reverse())
    assert entry["pairs"] == 4
    assert entry["return"]["mean"] == pytest.approx(5.0)
    assert entry["return"]["seeds"] == 2
    assert entry["return"]["ci_low"] == pytest.approx(1.0) and entry["return"]["ci_high"] == 9.0


def test_intervals_do_not_depend_on_row_order_or_on_other_methods_rows() -> None:
    """A bootstrap draws rows by position: the same episodes read in another order, or beside
    another method's rows, must give the same intervals (they did not: adding the study's
    reference rows moved IQL's success interval by a point)."""
    from didrive.platform.evaluate.metrics import paired_difference

    rng = np.random.default_rng(0)
    n = 40

    def rows(method: str, rate: float) -> pl.DataFrame:
        return pl.DataFrame({
            "method": [method] * 2 * n, "map": ["town03"] * 2 * n, "vehicles": [60] * 2 * n,
            "episode_id": list(range(n)) * 2, "seed": list(range(100, 100 + n)) * 2,
            "train_seed": [0] * n + [1] * n, "success": (rng.random(2 * n) < rate).tolist(),
            "return": rng.normal(100.0, 30.0, 2 * n).tolist()})

    iql, didrive, other = rows("iql", 0.7), rows("didrive", 0.6), rows("expert", 0.9)
    shuffled = iql.sample(fraction=1.0, shuffle=True, seed=3)
    assert summarize(iql) == summarize(shuffled)
    alone = [s for s in summarize(iql) if s["method"] == "iql"]
    beside = [s for s in summarize(pl.concat([other, shuffled, didrive])) if s["method"] == "iql"]
    assert alone == beside
    assert paired_difference(iql, didrive) == paired_difference(
        shuffled, didrive.sample(fraction=1.0, shuffle=True, seed=4))


def test_bench_steering_compares_rows_a_and_e_on_paired_episodes(
    driving_dataset: Path, checkpoint: Path, tmp_path: Path
) -> None:
    """`didrive bench steering` on a small stage-2 DiDrive: row A and each E variant on the same
    episodes, the paired difference against A, the steering diagnostics in E's summaries; a
    checkpoint that is not a stage-2 DiDrive is refused in one line."""
    from didrive.algorithms.config import with_overrides
    from didrive.algorithms.didrive import Config
    from didrive.platform.bench.steering import run_steering_bench

    small = {"rhdif.width": 16, "rhdif.hidden": 32, "rhdif.blocks": 1, "critics": 2,
             "candidates": 4, "critic.hidden": [32], "value.hidden": [32],
             "guidance.net.hidden": [32], "batch_size": 32, "pretrain_steps": 10}
    config = TrainConfig(algo="didrive", data=str(driving_dataset), out=str(tmp_path / "dd"),
                         steps=15, progress=False)
    didrive = train(config, with_overrides(Config(), small)).checkpoint
    assert didrive is not None
    report = run_steering_bench(didrive, maps=("town03",), vehicles=(20,), episodes=2,
                                max_steps=12, lockstep=2, workers=1, rules=("mean", "first"),
                                out=tmp_path / "steer")
    assert set(report["variants"]) == {"A", "E-mean", "E-first"}
    assert report["variants"]["A"]["vs_A"] is None
    for label in ("E-mean", "E-first"):
        (diff,) = report["variants"][label]["vs_A"]
        assert diff["pairs"] == 2
        (cell,) = report["variants"][label]["summary"]
        assert math.isfinite(cell["guidance_shift"]["mean"])
    saved = json.loads((tmp_path / "steer" / "steering.json").read_text())
    assert set(saved["variants"]) == set(report["variants"])
    assert (tmp_path / "steer" / "steering.txt").read_text().splitlines() == report["lines"]
    assert (tmp_path / "steer" / "E-mean" / "episodes.parquet").is_file()
    again = {"maps": ("town03",), "vehicles": (20,), "episodes": 2, "max_steps": 12,
             "lockstep": 2, "workers": 1, "rules": ("mean", "first"), "out": tmp_path / "steer"}
    with pytest.raises(ValueError, match=r"steer/A already holds an evaluation"):
        run_steering_bench(didrive, **again)  # refused before any episode: nothing lost
    read_back = run_steering_bench(didrive, existing="resume", **again)
    assert all(variant["episodes_kept"] == 2 for variant in read_back["variants"].values())
    assert "2 episodes read back, not timed" in read_back["lines"][1]
    with pytest.raises(ValueError, match="needs a DiDrive checkpoint with 3DICE"):
        run_steering_bench(checkpoint, episodes=1)


Z = 1.959964 + 0.841621
"""z_0.975 + z_0.8, from a normal table."""


def test_mdd_and_pairs_needed_match_the_hand_computation() -> None:
    """MDD = (z_0.975 + z_0.8) sd / sqrt(n); the notes' SD 0.665 needs 348 pairs for 10 points
    and about 1,400 for 5; 5 seeds at a seed SD of 0.05 need 115 each (the notes' 5 x 115)."""
    from didrive.platform.evaluate.metrics import (
        DEFAULT_POWER,
        PowerSpec,
        minimum_detectable_difference,
        pairs_needed,
        seeds_needed,
    )

    assert DEFAULT_POWER.z == pytest.approx(Z, abs=1e-5)
    assert minimum_detectable_difference(0.665**2 / 348) == pytest.approx(Z * 0.665 / 348**0.5)
    assert minimum_detectable_difference(0.665**2 / 348) < 0.10 < minimum_detectable_difference(
        0.665**2 / 347)
    assert pairs_needed(0.10, 0.665) == math.ceil((Z * 0.665 / 0.10) ** 2) == 348
    assert pairs_needed(0.05, 0.665) == 1389
    # sd_seeds² / S + sd² / (S m) = (0.1 / z)²  =>  m = 0.665² / (5 (0.1 / z)² - 0.05²)
    assert pairs_needed(0.10, 0.665, 0.05, 5) == math.ceil(
        0.665**2 / (5 * (0.10 / Z) ** 2 - 0.05**2)) == 115
    # a seed SD of 0.1: 10 points need more than 0.1² (z / 0.1)² = 7.8 seeds, whatever the pairs
    assert seeds_needed(0.10, 0.1) == 8
    assert pairs_needed(0.10, 0.665, 0.1, 7) is None
    assert pairs_needed(0.10, 0.665, 0.1, 8) is not None
    # a stricter test needs more pairs
    assert pairs_needed(0.10, 0.665, spec=PowerSpec(alpha=0.01, power=0.9)) > 348
    with pytest.raises(ValueError, match="difference > 0"):
        pairs_needed(0.0, 0.665)


def test_a_true_difference_of_one_mdd_is_detected_four_times_in_five() -> None:
    """Simulated paired experiments whose true difference is the MDD reject 0 at alpha 0.05 in
    about 80 % of them; at half the MDD in far fewer."""
    from didrive.platform.evaluate.metrics import minimum_detectable_difference

    rng = np.random.default_rng(0)
    pairs, experiments, sd = 100, 4000, 1.0
    mdd = minimum_detectable_difference(sd**2 / pairs)
    for shift, low, high in ((mdd, 0.77, 0.83), (mdd / 2, 0.22, 0.34)):
        draws = rng.normal(shift, sd, size=(experiments, pairs))
        z = draws.mean(axis=1) / (draws.std(axis=1, ddof=1) / math.sqrt(pairs))
        assert low < float(np.mean(np.abs(z) > 1.959964)) < high


def test_two_level_variance_and_design_effect_by_hand() -> None:
    """Seeds [0, 1, 2, 3] and [2, 3, 4, 5]: within 5/3, seed means 1.5 and 3.5 (variance 2),
    sd_seeds² = 2 - (5/3) / 4 = 19/12; Var(mean) = sd_seeds² / 2 + sd² / (2 · 4) = 1 (= the
    seed means' variance / S, balanced); DEFF = 1 / ((5/3 + 19/12) / 8) = 1 + 3 rho."""
    from didrive.platform.evaluate.metrics import DEFAULT_POWER, two_level_variance

    values = np.array([0.0, 1, 2, 3, 2, 3, 4, 5])
    variance = two_level_variance(values, np.repeat([0, 1], 4))
    assert variance.sd == pytest.approx(math.sqrt(5 / 3))
    assert variance.sd_seeds == pytest.approx(math.sqrt(19 / 12))
    assert (variance.seeds, variance.pairs) == (2, 8)
    assert variance.variance_of_mean == pytest.approx(1.0)
    rho = (19 / 12) / (5 / 3 + 19 / 12)
    assert variance.design_effect == pytest.approx(1 + 3 * rho)
    assert variance.effective_pairs == pytest.approx(8 / (1 + 3 * rho))
    assert variance.mdd() == pytest.approx(DEFAULT_POWER.z)
    assert not variance.trusted
    # one seed: the plain variance of the mean, no seed level
    one = two_level_variance(values[:4], np.zeros(4))
    assert one.sd_seeds == 0.0 and one.variance_of_mean == pytest.approx((5 / 3) / 4)
    # seeds that agree better than their episodes do: sd_seeds clipped at 0, DEFF 1
    agree = two_level_variance(np.array([0.0, 4, 0, 4]), np.array([0, 0, 1, 1]))
    assert agree.sd_seeds == 0.0 and agree.design_effect == pytest.approx(1.0)


def test_paired_difference_trusts_an_interval_on_enough_pairs_only() -> None:
    """400 pairs with a true 20-point success difference: trusted, MDD about 2.8 sd / 20,
    significant; the first 10 of them: the same kind of interval, not trusted, not
    significant; three seeds that disagree: the design effect shrinks 300 pairs below 30."""
    from didrive.platform.evaluate.metrics import (
        MIN_EFFECTIVE_PAIRS,
        paired_difference,
        significant,
    )

    rng = np.random.default_rng(1)
    n = 400
    rows = pl.DataFrame({"map": ["town03"] * n, "vehicles": [60] * n, "episode_id": range(n),
                         "seed": range(n), "success": rng.random(n) < 0.7,
                         "return": rng.normal(0, 1, n)})
    reference = rows.with_columns(success=pl.Series(rng.random(n) < 0.5))
    (entry,) = paired_difference(rows, reference)
    diff = (rows["success"].cast(float) - reference["success"].cast(float)).to_numpy()
    assert entry["success"]["sd"] == pytest.approx(diff.std(ddof=1))
    assert entry["success"]["mdd"] == pytest.approx(Z * diff.std(ddof=1) / 20, rel=1e-5)
    assert entry["success"]["trusted"] and significant(entry["success"])
    few = rows.head(10)
    (small,) = paired_difference(few, reference.head(10).with_columns(success=pl.lit(False)))
    assert small["success"]["ci_low"] > 0  # excludes 0 ...
    assert not small["success"]["trusted"] and not significant(small["success"])  # ... on 10
    seeded = pl.concat([rows.head(100).with_columns(train_seed=pl.lit(s)) for s in range(3)])
    shift = pl.col("train_seed").cast(pl.Float64) * 5.0  # seeds 0, 5, 10 better
    (spread,) = paired_difference(seeded, seeded.with_columns(pl.col("return") - shift - 1.0))
    assert spread["return"]["seeds"] == 3 and spread["return"]["ci_low"] > 0
    assert spread["return"]["effective_pairs"] < MIN_EFFECTIVE_PAIRS
    assert not significant(spread["return"])


def test_pooled_components_weigh_comparisons_by_their_degrees_of_freedom() -> None:
    from didrive.platform.evaluate.metrics import pooled_components

    sd, sd_seeds = pooled_components([
        {"sd": 1.0, "sd_seeds": 0.0, "n": 11, "seeds": 1},
        {"sd": 2.0, "sd_seeds": 0.5, "n": 23, "seeds": 3},
        {"sd": math.nan, "sd_seeds": 0.0, "n": 1, "seeds": 1},
    ])
    assert sd == pytest.approx(math.sqrt((10 * 1 + 20 * 4) / 30))
    assert sd_seeds == pytest.approx(0.5)
