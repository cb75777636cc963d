"""The closed-loop cross-check against d3rlpy (`didrive bench cross-check`, issue 28 item 6) and
the IQL settings it moves toward d3rlpy's.

The cross-check's claim rests on two things tested here: a d3rlpy actor copied into our agent
acts exactly as d3rlpy's own `predict` (so the closed loop scores d3rlpy's training through our
evaluator), and each IQL setting does what its docstring says while the default stays CORL's.
The full run (training, the suite on Ray) is a benchmark, not a test.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest
import torch

from didrive.algorithms import iql
from didrive.algorithms.base import Batch, Spec
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.data.export import to_d3rlpy
from didrive.data.loader import load_dataset
from didrive.platform.bench.cross_check import VARIANTS, compare, report_lines, sides, transplant
from didrive.platform.bench.train import d3rlpy_algorithm
from didrive.platform.train import training_data

pytest.importorskip("d3rlpy")


@pytest.mark.parametrize("algo", ["iql", "td3_bc"])
def test_a_transplanted_d3rlpy_actor_acts_as_d3rlpy_predicts(driving_dataset: Path,
                                                             algo: str) -> None:
    dataset = load_dataset(driving_dataset, 0.1, 0)
    transitions, spec = training_data(dataset, 0.05)
    config = make_config(algo, {}, {"batch_size": 32, **({"log_std": "sigmoid"}
                                                          if algo == "iql" else {})})
    theirs = d3rlpy_algorithm(algo, 32, spec)
    replay = to_d3rlpy(dataset, "train")
    theirs.build_with_dataset(replay)
    for _ in range(3):  # trained a little, so no layer is at its initial value
        theirs.update(replay.sample_transition_batch(32))
    ours = make_algorithm(algo, spec, config, seed=5)
    observations = transitions.observations_at(torch.arange(64))
    before = ours.act(observations)
    transplant(theirs, ours)
    expected = torch.as_tensor(theirs.predict(observations.numpy()))
    assert torch.allclose(ours.act(observations), expected, atol=1e-5)
    assert not torch.allclose(before, expected, atol=1e-3)
    if algo == "iql":  # the log std as d3rlpy's policy computes it
        logstd = theirs.impl.policy(torch.as_tensor(observations[:1])).logstd
        assert torch.allclose(ours.actor(observations[:1])[1], logstd.reshape(-1), atol=1e-6)


def test_sides_are_ours_theirs_and_each_variant_per_seed() -> None:
    planned = sides(["iql", "td3_bc"], [0, 1], with_variants=True)
    labels = {(s.label, s.seed) for s in planned}
    assert ("iql-d3rlpy", 1) in labels and ("td3_bc-ours", 0) in labels
    assert all((label, seed) in labels for label in VARIANTS["iql"] for seed in (0, 1))
    assert len(planned) == 2 * (2 + len(VARIANTS["iql"])) + 2 * 2
    with pytest.raises(ValueError, match="--algo: cql has no d3rlpy counterpart"):
        sides(["cql"], [0], True)


SPEC = Spec(6, 2, (0.0,) * 6, (1.0,) * 6)


def minibatch(seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(32, 6, generator=g)
    return Batch(obs, torch.rand(32, 2, generator=g) * 2 - 1, torch.randn(32, generator=g),
                 torch.randn(32, 6, generator=g), torch.zeros(32), obs)


def test_the_report_gives_each_sides_seeds_their_spread_and_the_paired_difference() -> None:
    """Two seeds of 10 instances: ours passes 8 and 4 of them, d3rlpy's 2 and 2 (ours ⊇ theirs
    on each seed), so ours is 0.6 ± 0.283 between seeds, theirs 0.2 ± 0, the difference +0.4."""
    passes = {("iql-ours", 0): 8, ("iql-ours", 1): 4, ("iql-d3rlpy", 0): 2, ("iql-d3rlpy", 1): 2}
    rows = pl.DataFrame([
        {"method": label, "train_seed": seed, "family": "merge_at_line", "map": "town03",
         "instance": i, "success": i < passed}
        for (label, seed), passed in passes.items() for i in range(10)])
    report = compare(rows, sides(["iql"], [0, 1], with_variants=False))
    ours, theirs = report["pass_rate"]["iql-ours"], report["pass_rate"]["iql-d3rlpy"]
    assert ours["per_seed"] == {0: 0.8, 1: 0.4} and ours["mean"] == pytest.approx(0.6)
    assert ours["sd_seeds"] == pytest.approx(0.2 * 2**0.5) and theirs["sd_seeds"] == 0.0
    [test] = report["comparisons"]
    assert test["name"] == "iql-ours - iql-d3rlpy" and test["estimate"] == pytest.approx(0.4)
    assert test["pairs"] == 20 and test["ci_low"] > 0  # every pair >= 0, 8 of 20 above
    lines = report_lines({**report, "data": "d", "steps": 10, "seeds": [0, 1],
                          "suite": "safety-v2", "instances_per_cell": 10, "machine": "m",
                          "cpu_kind": "family 1 model 2, avx2", "git_revision": "r",
                          "train_seconds": {}, "heldout_action_mse": {"iql-ours-seed0": 0.025}})
    assert "m (family 1 model 2, avx2)" in lines[0]
    assert "pass 60.0 % (seeds: 80, 40; 20 rows, SD between seeds 28.3 points)" in lines[1]
    assert lines[-1] == "  held-out action MSE: iql-ours-seed0 0.0250"


def test_the_sigmoid_log_std_starts_at_minus_1_5_and_stays_in_d3rlpys_range() -> None:
    agent = iql.IQL(iql.Config(log_std="sigmoid"), SPEC)
    _, log_std = agent.actor(torch.zeros(1, 6))
    assert torch.allclose(log_std, torch.full((2,), -1.5))
    with torch.no_grad():
        agent.actor.log_std.copy_(torch.tensor([-50.0, 50.0]))
    _, log_std = agent.actor(torch.zeros(1, 6))
    assert torch.allclose(log_std, torch.tensor([-5.0, 2.0]))
    with pytest.raises(ValueError, match="log_std: one of clamp, sigmoid"):
        iql.IQL(iql.Config(log_std="softplus"), SPEC)


def test_critic_first_steps_q_and_v_alike_and_weights_the_actor_by_the_stepped_v() -> None:
    start = iql.IQL(iql.Config(), SPEC)
    joint, first = iql.IQL(iql.Config(), SPEC), iql.IQL(iql.Config(critic_first=True), SPEC)
    joint.load_state_dict(start.state_dict())
    first.load_state_dict(start.state_dict())
    batch = minibatch(0)
    joint.update(batch)
    first.update(batch)
    for name in ("critic", "value", "critic_target"):
        for a, b in zip(joint.nets[name].parameters(), first.nets[name].parameters(),
                        strict=True):
            assert torch.equal(a, b)  # the critic stage is the same either way
    assert not torch.allclose(joint.actor.net[0].weight, first.actor.net[0].weight)
    # CORL's joint step from the same start but with V already stepped gives critic_first's
    # actor: the only difference is which V weights the actor
    check = iql.IQL(iql.Config(), SPEC)
    check.load_state_dict(start.state_dict())
    check.value.load_state_dict(first.value.state_dict())
    check.update(batch)
    for a, b in zip(check.actor.parameters(), first.actor.parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-7)
