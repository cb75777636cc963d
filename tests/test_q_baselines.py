"""IQL, CQL and TD3-BC: known answers on the toy tasks, exact pieces of the losses, determinism;
the compiled step, which OptiDICE shares.

Learning runs use small nets (64×64), γ = 0.9 and τ = 0.05 so that bootstrapping converges in a
few hundred updates, and a Spec without normalisation statistics: the toy tasks pad their few
informative entries with 0.1-scale noise in ~300 dimensions, which standardisation would blow
up to unit variance and a 4k-transition task would then mostly teach memorisation.
Margins measured at these settings (seed 0): see docs/notes/baselines-q.md.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from toy_tasks import ToyTask, mode_centres, multimodal_bandit, nearest_mode, point_mass
from training_state import assert_same_training_state

from didrive.algorithms import cql, iql, td3_bc
from didrive.algorithms.base import AgentBase, NonFiniteLossError, Spec, adam
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.algorithms.step import Stage

SMALL = {"critic.hidden": [64, 64], "actor.hidden": [64, 64], "batch_size": 128}
FAST = {**SMALL, "discount": 0.9, "tau": 0.05}
OVERRIDES = {
    "iql": {**FAST, "value.hidden": [64, 64], "actor_lr_cosine_steps": 0, "actor_lr": 1e-3,
            "critic_lr": 1e-3, "value_lr": 1e-3},
    "td3_bc": {**FAST, "actor_lr": 1e-3, "critic_lr": 1e-3},
    "cql": {**FAST, "n_actions": 4, "actor_lr": 1e-3, "critic_lr": 1e-3, "entropy_lr": 1e-3},
    # OptiDICE shares the compiled step: its policy waits two updates, so both graphs run.
    "optidice": {"net.hidden": [64, 64], "batch_size": 128, "gamma": 0.9, "warmup_updates": 2},
}


def unnormalised(task: ToyTask):
    return dataclasses.replace(task.spec, obs_mean=None, obs_std=None)


def train(name: str, task: ToyTask, steps: int, seed: int = 0, precision: str = "float32",
          **extra):
    config = make_config(name, overrides={**OVERRIDES[name], **extra})
    algo = make_algorithm(name, unnormalised(task), config, seed=seed, precision=precision)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        out = algo.update(task.transitions.sample(config.batch_size, generator))
    return algo, out


# (algorithm, updates, required margin over the behaviour return); measured margins 5.7, 2.9, 4.1
GAP_MARGIN = 0.1
"""Measured: Q(data) - Q(uniform) 0.159 with α = 5 against -0.008 with α = 0 (150 updates)."""
POINT_MASS = [("iql", 600, 3.0), ("td3_bc", 600, 1.5), ("cql", 400, 2.0)]


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
@pytest.mark.parametrize(("name", "steps", "margin"), POINT_MASS)
def test_point_mass_beats_behaviour(name: str, steps: int, margin: float, precision: str) -> None:
    """Also in bf16 mixed precision, with the same margin (measured: docs/notes/baselines-q.md)."""
    task = point_mass()
    algo, out = train(name, task, steps, precision=precision)
    assert all(math.isfinite(v) for v in out.values())
    score = task.evaluate(lambda obs: algo.act(obs))
    assert score > task.behaviour_return + margin, (score, task.behaviour_return)


def test_td3_bc_finds_the_best_mode_of_the_bandit() -> None:
    """Q-maximisation picks the best of 8 modes (a random actor would pick it 1 time in 8)."""
    task = multimodal_bandit()
    algo, _ = train("td3_bc", task, 500)
    chosen = algo.act(torch.as_tensor(task.observations[:256])).numpy()
    assert (nearest_mode(chosen) == 4).mean() > 0.9


def test_cql_penalty_pushes_out_of_data_q_below_data_q() -> None:
    """Bandit data sit on a circle: the penalty lowers Q at uniform actions relative to data."""
    task = multimodal_bandit()
    obs = torch.as_tensor(task.observations[:512])
    data = torch.as_tensor(task.actions[:512])
    uniform = torch.rand(512, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    gaps = {}
    for weight in (0.0, 5.0):
        algo, out = train("cql", task, 150, conservative_weight=weight)
        gaps[weight] = float((algo.q_values(obs, data) - algo.q_values(obs, uniform)).mean())
    assert out["q_data_mean"] > out["q_random_mean"]
    assert gaps[5.0] > gaps[0.0] + GAP_MARGIN, gaps
    # ... and the best mode's centre has the highest Q of the 8 centres
    centres = torch.as_tensor(mode_centres(), dtype=torch.float32)
    q = torch.stack([algo.q_values(obs[:64], c.expand(64, 2)).mean() for c in centres])
    assert int(q.argmax()) == 4, q


def test_iql_expectile_loss_by_hand() -> None:
    diff = torch.tensor([1.0, -2.0, 0.5, -0.5])
    expected = (0.7 * 1.0 + 0.3 * 4.0 + 0.7 * 0.25 + 0.3 * 0.25) / 4
    assert iql.expectile_loss(diff, 0.7).item() == pytest.approx(expected)
    # expectile 0.5 is half the mean squared error
    assert iql.expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * diff.pow(2).mean().item())


def test_iql_value_is_an_upper_expectile_of_q() -> None:
    """With τ = 0.9 V(s) sits above the mean of Q over the data's actions (bandit, Q = r)."""
    task = multimodal_bandit()
    _, out = train("iql", task, 300, expectile=0.9)
    # measured: V 0.340 against mean reward 0.297 after 300 updates
    assert out["v_mean"] > float(task.transitions.rewards.mean()) + 0.03


def test_iql_advantage_weights_clamped() -> None:
    adv = torch.tensor([-1.0, 0.0, 1.0, 10.0])
    weights = iql.advantage_weights(adv, 3.0, 100.0)
    torch.testing.assert_close(weights, torch.tensor([math.exp(-3), 1.0, math.exp(3), 100.0]))


def test_iql_cosine_schedule_matches_torch() -> None:
    param = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([param], lr=3e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 50)
    for step in range(50):
        assert iql.cosine_lr(3e-4, step, 50) == pytest.approx(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()


@pytest.mark.parametrize("chunk_rows", [None, 10])
@pytest.mark.parametrize("layer_norm", [False, True])
def test_q_of_actions_is_the_ensemble_forward_on_every_pair(
    layer_norm: bool, chunk_rows: int | None
) -> None:
    """CQL's Q of 3N + 1 actions per state (`CriticEnsemble.q_of_actions`, layer 1's state part
    shared by a state's actions, whole or in chunks: 10 rows are 2 actions of the 5 states):
    the values and gradients of the plain forward on every (state, action) pair; with detached
    weights the gradient reaches the actions only."""
    torch.manual_seed(0)
    config = dataclasses.replace(cql.DEEP, layer_norm=layer_norm)
    critic = cql.CriticEnsemble(7, 2, members=2, config=config).double()
    obs = torch.randn(5, 7, dtype=torch.double)
    actions = (torch.rand(5, 9, 2, dtype=torch.double) * 2 - 1).requires_grad_()

    def grads(q_fn):
        critic.zero_grad(set_to_none=True)
        actions.grad = None
        q = q_fn()
        q.logsumexp(-1).pow(2).sum().backward()
        return [q.detach(), actions.grad.clone()] + [p.grad.clone() for p in critic.parameters()]

    shared = grads(lambda: critic.q_of_actions(critic.state_part(obs), actions,
                                               chunk_rows=chunk_rows))
    plain = grads(
        lambda: critic(obs.repeat_interleave(9, 0), actions.reshape(45, 2)).view(2, 5, 9)
    )
    for a, b in zip(shared, plain, strict=True):
        torch.testing.assert_close(a, b)
    critic.zero_grad(set_to_none=True)
    actions.grad = None
    detached = critic.q_of_actions(critic.state_part(obs).detach(), actions,
                                   detach_weights=True, chunk_rows=chunk_rows)
    torch.testing.assert_close(detached.detach(), plain[0])
    detached.logsumexp(-1).pow(2).sum().backward()
    torch.testing.assert_close(actions.grad, plain[1])
    assert all(p.grad is None for p in critic.parameters())


def test_cql_deterministic_backup_changes_only_the_td_target() -> None:
    """d3rlpy's backup (tanh μ(s')) vs CORL's sampled a': same penalty, different TD loss."""
    task = point_mass()
    batch = task.transitions.sample(64, torch.Generator().manual_seed(0))
    outs = []
    for flag in (False, True):
        config = make_config("cql", overrides={**OVERRIDES["cql"], "deterministic_backup": flag})
        outs.append(make_algorithm("cql", unnormalised(task), config, seed=0).update(batch))
    assert outs[0]["conservative_loss"] == outs[1]["conservative_loss"]
    assert outs[0]["critic_loss"] != outs[1]["critic_loss"]


def test_cql_importance_sampled_penalty_by_hand() -> None:
    q_data = torch.zeros(1, 1)
    q = torch.zeros(1, 1, 1)
    log_pi = torch.zeros(1, 1)
    penalty = cql.conservative_penalty(
        q_data, q, q, log_pi, q, log_pi, act_dim=2, temperature=1.0, importance_sample=True
    )
    # logsumexp([0 - 2 log 0.5, 0, 0]) - 0 = log(4 + 1 + 1)
    assert penalty.item() == pytest.approx(math.log(6.0))


def test_td3_bc_policy_delay_and_lambda() -> None:
    task = point_mass()
    config = make_config("td3_bc", overrides=SMALL)
    algo = make_algorithm("td3_bc", task.spec, config)
    generator = torch.Generator().manual_seed(0)
    actor = [p.detach().clone() for p in algo.actor.parameters()]
    target = [p.detach().clone() for p in algo.critic_target.parameters()]
    first = algo.update(task.transitions.sample(128, generator))
    assert "actor_loss" not in first
    assert all(torch.equal(a, p) for a, p in zip(actor, algo.actor.parameters(), strict=True))
    assert all(torch.equal(a, p) for a, p in zip(target, algo.critic_target.parameters(),
                                                  strict=True))
    second = algo.update(task.transitions.sample(128, generator))
    assert "actor_loss" in second
    assert not all(torch.equal(a, p) for a, p in zip(actor, algo.actor.parameters(), strict=True))
    q = torch.tensor([1.0, -3.0])
    _, lmbda = td3_bc.actor_loss(q, torch.zeros(2, 1), torch.zeros(2, 1), 2.5)
    assert lmbda.item() == pytest.approx(2.5 / 2.0)


@pytest.mark.parametrize("name", ["iql", "cql", "td3_bc"])
def test_same_seed_same_losses_and_actions(name: str) -> None:
    task = point_mass(episodes=20)
    runs = []
    for _ in range(2):
        config = make_config(name, overrides=SMALL)
        algo = make_algorithm(name, task.spec, config, seed=3)
        generator = torch.Generator().manual_seed(3)
        losses = [algo.update(task.transitions.sample(32, generator)) for _ in range(4)]
        obs = torch.as_tensor(task.observations[:16])
        runs.append((losses, algo.act(obs), algo.act(obs, deterministic=False)))
    assert runs[0][0] == runs[1][0]
    for a, b in zip(runs[0][1:], runs[1][1:], strict=True):
        assert torch.equal(a, b)
        assert a.shape == (16, 2) and a.abs().max() <= 1.0
    assert np.isfinite([v for step in runs[0][0] for v in step.values()]).all()


@pytest.mark.parametrize(("name", "precision", "optimizer"), [
    ("iql", "float32", ("adam", 0.0)), ("cql", "float32", ("adam", 0.0)),
    ("td3_bc", "float32", ("adam", 0.0)), ("optidice", "float32", ("adam", 0.0)),
    ("iql", "bfloat16", ("adam", 0.0)),
    ("td3_bc", "float32", ("adamw", 0.1)), ("optidice", "float32", ("adamw", 0.1)),
])
def test_compiled_update_is_the_eager_update(
    name: str, precision: str, optimizer: tuple[str, float]
) -> None:
    """compile=true runs each training step as one torch.compile graph (gradients, torch's
    Adam, target averaging) and must change nothing but speed: from one seed, the same losses
    and weights as eager over four updates (TD3-BC's actor step runs on the 2nd and 4th,
    OptiDICE's policy trains from the 3rd), the same generator; a compiled agent that loads a
    checkpoint continues exactly like the eager one. Also with AdamW's weight decay
    (`set_optimizer`). In bf16 the two round the bf16 gradients differently, and Adam's first
    steps (±lr where a gradient is near 0) then move single weights apart by up to 2·lr
    (measured 2e-3), so there only the losses are compared, to 1e-3. Adam's L2 term is tested
    on `Grouped`: Inductor rounds g + λp one ulp apart from eager, which those first steps
    amplify in the same way."""
    tolerance = {"rel": 1e-4, "abs": 1e-5} if precision == "float32" else {"rel": 1e-3, "abs": 1e-5}
    task = point_mass()
    config = make_config(name, overrides=OVERRIDES[name])
    spec = unnormalised(task)
    kind, weight_decay = optimizer
    eager, compiled = (make_algorithm(name, spec, config, precision=precision, compile=flag,
                                      optimizer=kind, weight_decay=weight_decay)
                       for flag in (False, True))
    generator = torch.Generator().manual_seed(3)
    for _ in range(4):
        batch = task.transitions.sample(config.batch_size, generator)
        expected, got = eager.update(batch), compiled.update(batch)
        assert expected.keys() == got.keys()
        for key, value in expected.items():
            assert got[key] == pytest.approx(value, **tolerance), key
    assert_same_training_state(eager, compiled, values=precision == "float32")
    assert torch.equal(eager.generator.get_state(), compiled.generator.get_state())
    # A second compiled agent shares the first one's graph but must train its own weights
    # (the second of its updates shows whether the first one stepped the right tensors).
    resumed = make_algorithm(name, spec, config, precision=precision, compile=True,
                             optimizer=kind, weight_decay=weight_decay)
    resumed.load_state_dict(copy.deepcopy(eager.state_dict()))  # as from a checkpoint file
    for _ in range(2):
        batch = task.transitions.sample(config.batch_size, generator)
        expected, got = eager.update(batch), resumed.update(batch)
        for key, value in expected.items():
            assert got[key] == pytest.approx(value, **tolerance), key


@pytest.mark.parametrize("name", ["iql", "td3_bc"])
def test_compiled_step_with_a_non_finite_loss_changes_nothing(name: str) -> None:
    """The compiled step applies its update only where every loss is finite, so a NaN reward
    raises NonFiniteLossError with the weights, Adam moments and step counters untouched,
    as eager raises before stepping (the training loop then keeps its last checkpoint)."""
    task = point_mass()
    config = make_config(name, overrides=OVERRIDES[name])
    algo = make_algorithm(name, unnormalised(task), config, compile=True)
    generator = torch.Generator().manual_seed(0)
    algo.update(task.transitions.sample(config.batch_size, generator))
    before = copy.deepcopy(algo.state_dict())
    batch = task.transitions.sample(config.batch_size, generator)
    poisoned = dataclasses.replace(batch, rewards=batch.rewards.clone().fill_(float("nan")))
    with pytest.raises(NonFiniteLossError, match="critic_loss=nan"):
        algo.update(poisoned)
    after = algo.state_dict()
    for key, value in before["nets"].items():
        assert torch.equal(after["nets"][key], value), key
    for name_, optimizer in before["optimizers"].items():
        for index, state in optimizer["state"].items():
            for field_, value in state.items():
                assert torch.equal(after["optimizers"][name_]["state"][index][field_], value)


class Scalar(torch.nn.Module):
    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = torch.nn.Parameter(torch.tensor(value))


class TwoStages(AgentBase):
    """Two scalars a = 0, b = 0.05 under Adam (lr 0.1, so a first step moves each by ±0.1):
    stage 1 pulls a to 1, stage 2 pulls b to the a that stage 1 has just stepped (0.1). b rises
    to 0.15 only if stage 2 sees the stepped a; against the old a (0) it would fall to -0.05."""

    name = "two_stages"
    compilable = True

    def __init__(self) -> None:
        super().__init__(None, Spec(obs_dim=307, act_dim=2))
        self.nets.update({"a": Scalar(0.0), "b": Scalar(0.05)})
        self.optimizers = {key: adam(self.nets[key].parameters(), 0.1) for key in ("a", "b")}

    def pull_a(self, target: torch.Tensor):
        return {"a_loss": (self.nets["a"].value - target).pow(2)}, {}

    def pull_b(self, offset: torch.Tensor):
        a = self.nets["a"].value.detach()
        return {"b_loss": (self.nets["b"].value - a - offset).pow(2)}, {"a_seen": a}

    def step(self, offset: float) -> dict[str, float]:
        losses, extra = self.optimise(Stage(self.pull_a, (torch.tensor(1.0),), ("a",)),
                                      Stage(self.pull_b, (torch.tensor(offset),), ("b",)))
        return {key: float(value.detach()) for key, value in {**losses, **extra}.items()}


@pytest.mark.parametrize("compiled", [False, True])
def test_a_later_stage_sees_the_earlier_stage_stepped(compiled: bool) -> None:
    """The stages of one step run in order, in one compiled graph too (TD3-BC's actor stage
    reads the critic its critic stage has just stepped); a non-finite stage changes nothing of
    its own while the finite stage before it has stepped, eager and compiled alike."""
    agent = TwoStages()
    agent.set_compile(compiled)
    result = agent.step(0.0)
    assert result["a_seen"] == pytest.approx(0.1, abs=1e-6)
    assert agent.nets["a"].value.item() == pytest.approx(0.1, abs=1e-6)
    assert agent.nets["b"].value.item() == pytest.approx(0.15, abs=1e-6)
    b_before = copy.deepcopy(agent.optimizers["b"].state_dict())
    with pytest.raises(NonFiniteLossError, match="b_loss=nan"):
        agent.step(float("nan"))
    assert agent.nets["a"].value.item() == pytest.approx(0.2, abs=1e-3)  # stage 1 stepped
    assert agent.nets["b"].value.item() == pytest.approx(0.15, abs=1e-6)
    for index, state in b_before["state"].items():
        for field_, value in state.items():
            assert torch.equal(agent.optimizers["b"].state_dict()["state"][index][field_], value)


class Grouped(AgentBase):
    """Two scalars in one optimiser with two parameter groups of their own settings, pulled
    to 1 and -1: the compiled step must step each group with its own learning rate, weight
    decay and AMSGrad maximum, as torch.optim does (to float32 rounding: Inductor may fuse
    Adam's L2 term g + λp into one multiply-add, measured 7e-6 relative after 4 steps)."""

    name = "grouped"
    compilable = True

    def __init__(self, optimizer: type[torch.optim.Optimizer]) -> None:
        super().__init__(None, Spec(obs_dim=307, act_dim=2))
        self.nets.update({"a": Scalar(0.0), "b": Scalar(0.5)})
        self.optimizers = {"both": optimizer([
            {"params": self.nets["a"].parameters(), "lr": 0.1, "weight_decay": 0.5},
            {"params": self.nets["b"].parameters(), "lr": 0.03, "amsgrad": True},
        ], lr=0.01)}

    def pull(self, scale: torch.Tensor):
        a, b = self.nets["a"].value, self.nets["b"].value
        return {"a_loss": (a - 1.0).pow(2) * scale, "b_loss": (b + 1.0).pow(2) * scale}, {}

    def step(self, scale: float) -> None:
        self.optimise(Stage(self.pull, (torch.tensor(scale),), ("both",), max_grad_norm=0.5))
        self.updates += 1


@pytest.mark.parametrize("optimizer", [torch.optim.Adam, torch.optim.AdamW])
def test_compiled_step_runs_each_parameter_group_with_its_own_settings(optimizer) -> None:
    eager, compiled = Grouped(optimizer), Grouped(optimizer)
    compiled.set_compile(True)
    for scale in (1.0, 3.0, 0.2, 0.2):  # the AMSGrad maximum keeps the large second moment
        eager.step(scale)
        compiled.step(scale)
    for key in ("a", "b"):
        assert compiled.nets[key].value.item() == pytest.approx(
            eager.nets[key].value.item(), rel=1e-5), key
    for (index, state), (_, expected) in zip(compiled.optimizers["both"].state_dict()["state"]
                                             .items(), eager.optimizers["both"].state_dict()
                                             ["state"].items(), strict=True):
        assert set(state) == set(expected), index
        for field_, value in expected.items():
            assert torch.allclose(state[field_].float(), value.float(), rtol=1e-5), field_
    assert eager.nets["b"].value.item() != pytest.approx(0.5)  # both groups moved


def test_compile_refuses_an_optimiser_it_cannot_run() -> None:
    """The compiled step runs Adam and AdamW: anything else is refused when compile is set,
    in one line naming the optimiser, before any update."""
    agent = TwoStages()
    agent.optimizers["a"] = torch.optim.SGD(agent.nets["a"].parameters(), lr=0.1)
    with pytest.raises(ValueError, match="AdamW, not SGD; train it with compile off"):
        agent.set_compile(True)
    agent.step(0.0)  # eager trains any torch.optim optimiser
    assert agent.nets["a"].value.item() == pytest.approx(0.2, abs=1e-6)  # SGD: 0.1·2·(1-0)


def test_compile_is_refused_where_it_cannot_run(monkeypatch) -> None:
    """An update without a compiled form, or no C++ compiler for Inductor: a one-line error
    when the algorithm is built, before any training."""
    spec = unnormalised(point_mass())
    with pytest.raises(ValueError, match="diffusion_ql's update has no compiled form"):
        make_algorithm("diffusion_ql", spec, compile=True)
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr("shutil.which", lambda name: None)
    with pytest.raises(RuntimeError, match="compile=true needs a C\\+\\+ compiler"):
        make_algorithm("iql", spec, compile=True)
    assert make_algorithm("iql", spec).compile is False  # eager needs no compiler


def test_the_registry_names_exactly_the_compilable_algorithms() -> None:
    from didrive.algorithms.registry import ALGORITHM_NAMES, COMPILABLE, algorithm_module

    compilable = [name for name in ALGORITHM_NAMES if algorithm_module(name).ALGORITHM.compilable]
    assert tuple(compilable) == COMPILABLE


def test_cql_lagrange_variant_tunes_its_weight() -> None:
    task = point_mass(episodes=20)
    config = make_config("cql", overrides={**SMALL, "lagrange": True})
    algo = make_algorithm("cql", task.spec, config)
    generator = torch.Generator().manual_seed(0)
    first = algo.update(task.transitions.sample(32, generator))
    second = algo.update(task.transitions.sample(32, generator))
    # the penalty is below the threshold (10), so α' is pushed down
    assert first["penalty"] < config.lagrange_threshold
    assert second["lagrange_alpha"] < first["lagrange_alpha"] <= 1.0


@pytest.mark.slow
def test_bench_train_cross_check_reports_every_variant(driving_dataset) -> None:
    """`didrive bench train --json` on a real dataset file against the real d3rlpy 2.8.1: the
    like-for-like float32 ratio (compiled step) and, beside it, float32 eager and bf16 mixed
    precision, each with its agreement figures; all of ours saw the same minibatches, so they
    stay close."""
    from didrive.platform.bench.train import CROSS_CHECKED, run_train_bench

    report = run_train_bench(data=driving_dataset, steps=8, batch_sizes=(32,), speed_steps=0,
                             bf16=True)  # bf16 is timed by default only on CPUs with AMX
    for key in ("ratio_vs_d3rlpy", "ratio_vs_d3rlpy_eager", "ratio_vs_d3rlpy_bf16"):
        assert set(report[key]) == set(CROSS_CHECKED), key
    for name in CROSS_CHECKED:
        result = report["cross_check"][name]
        assert min(result["ratio"], result["ratio_eager"], result["ratio_bf16"],
                   result["d3rlpy_steps_per_s"]) > 0
        for key in ("mean_q_data", "action_mse"):
            for suffix in ("", "_eager", "_bf16"):
                assert math.isfinite(result[key + suffix]), (key, suffix)
        assert abs(result["action_mse"] - result["action_mse_eager"]) < 1e-3, result
        assert abs(result["action_mse"] - result["action_mse_bf16"]) < 0.05, result
        assert min(result["gflop_per_update"], result["d3rlpy_gflop_per_update"]) > 0
        assert 0 < result["ceiling_ratio"] < math.inf
        assert result["compile_s"] >= 0
    # Our CQL computes its critics' state part once per state instead of once per action row.
    cql = report["cross_check"]["cql"]
    assert cql["gflop_per_update"] < 0.8 * cql["d3rlpy_gflop_per_update"], cql
    assert report["matmul_ceiling_gflop_per_s"] > 0
    assert len(report["lines"]) == 2 + 3 * len(CROSS_CHECKED)
