"""DiDrive: ablation rows build without the switched-off modules, fast paths equal the reference
maths, both training stages give finite and reproducible losses, and learning with known answers
(the 8-mode bandit; a few real driving steps).

Reduced widths and step counts throughout (the paper-size networks are exercised by
`didrive bench policy`).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from toy_tasks import multimodal_bandit, nearest_mode
from training_state import assert_same_training_state

from didrive.algorithms.base import NonFiniteLossError, Spec
from didrive.algorithms.checkpoint import load_checkpoint, save_checkpoint
from didrive.algorithms.config import ConfigError, to_dict, with_overrides
from didrive.algorithms.dice import (
    candidate_scores,
    critic_actions,
    guidance_loss,
    log_density_ratio,
    soft_chi2_conjugate,
    value_loss,
)
from didrive.algorithms.didrive import STEERING, Config, DiDrive
from didrive.algorithms.diffusion import repeat_rows
from didrive.algorithms.fast import (
    ActingConfig,
    AutogradGuidanceGradient,
    FastDenoiser,
    GuidanceGradient,
    guidance_gradient,
    select_candidates,
)
from didrive.algorithms.registry import make_config
from didrive.algorithms.replay import Transitions
from didrive.data.layout import MODALITIES

SMALL = {
    "rhdif.width": 32, "rhdif.hidden": 64, "rhdif.blocks": 1, "rhdif.time_dim": 16,
    "rgse.risk_hidden": 16, "cmcm.heads": 2,
    "critic.hidden": [64, 64], "value.hidden": [64, 64], "guidance.net.hidden": [64, 64],
    "guidance.time_dim": 16, "critics": 4, "candidates": 8, "batch_size": 64,
}
ROWS = {  # paper Table "ablation": (3DICE, RGSE, CMCM)
    "A": (False, True, True),
    "B": (True, False, False),
    "C": (True, True, False),
    "D": (True, False, True),
    "E": (True, True, True),
}
COMPILED = {"diffusion.steps": 5}
"""The compiled-decision tests' chain: compile time grows with the unrolled steps."""
COMPILE = {"acting.inference_compile": True}
RGSE_ONLY = ("risk_mlp", "type_embedding", "vehicle_encoder")
CMCM_ONLY = ("attention", "context_gate", "latent_gate", "w_self")


def small_config(**overrides: object) -> Config:
    return with_overrides(Config(), {**SMALL, **overrides})


def toy_spec() -> Spec:
    return multimodal_bandit(n=256).spec


@pytest.mark.parametrize("row", sorted(ROWS))
def test_ablation_rows_build_without_the_switched_off_modules(row: str) -> None:
    dice, rgse, cmcm = ROWS[row]
    config = small_config(dice_enabled=dice, **{"rgse.enabled": rgse, "cmcm.enabled": cmcm},
                          pretrain_steps=1)
    task = multimodal_bandit(n=256)
    agent = DiDrive(config, task.spec)
    names = [name for name, _ in agent.nets.named_parameters()]
    assert any(part in name for name in names for part in RGSE_ONLY) == rgse
    assert any(part in name for name in names for part in CMCM_ONLY) == cmcm
    assert any(name.startswith(("critic", "value", "guidance")) for name in names) == dice
    for _ in range(2):  # one update per stage
        stats = agent.update(task.transitions.sample(32, agent.generator))
        assert all(math.isfinite(v) for v in stats.values()), stats
    obs = torch.as_tensor(task.observations[:5])
    actions = agent.act(obs)
    assert actions.shape == (5, 2) and actions.abs().max() <= 1.0
    diag = agent.diagnose(obs)
    assert diag["modality_risk_weights"].shape == (5, len(MODALITIES))
    torch.testing.assert_close(diag["modality_risk_weights"].sum(-1), torch.ones(5))
    activation = diag["risk_gate_activation"]
    assert activation.shape == (5,)
    if rgse:  # σ(·) in (0, 1)
        assert bool(((activation > 0) & (activation < 1)).all())
    else:
        assert bool(activation.isnan().all())


@pytest.mark.parametrize("guidance_repeat", [1, 4])
def test_fast_paths_equal_the_reference_maths(guidance_repeat: int) -> None:
    torch.manual_seed(0)
    agent = DiDrive(small_config(**{"guidance.action_repeat": guidance_repeat}), toy_spec())
    obs = 3 * torch.randn(3, 307)
    states = agent.normalizer(obs)
    denoiser = agent.nets["denoiser"]
    noisy, t = torch.randn(12, 2), torch.randint(0, 15, (12,))
    with torch.no_grad():
        context = repeat_rows(denoiser.encode(obs), 4)
        torch.testing.assert_close(FastDenoiser(denoiser, 15)(noisy, t, context),
                                   denoiser(noisy, t, context))
    probe = noisy.clone().requires_grad_(True)
    energy = agent.nets["guidance"](repeat_rows(states, 4), probe, t).sum()
    (expected,) = torch.autograd.grad(energy, probe)
    with torch.no_grad():
        gradient = GuidanceGradient(agent.nets["guidance"], 307, 15)
        analytic = gradient(noisy, t, gradient.state_rows(states, 4))
        torch.testing.assert_close(analytic, expected)
        candidates = torch.rand(12, 2) * 2 - 1
        tiled = critic_actions(candidates, agent.config.critic_action_repeat)
        q = agent.nets["critic"](repeat_rows(states, 4), tiled)
        scores = {"mean": q.mean(0), "min": q.amin(0), "lcb": q.mean(0) - 2.0 * q.std(0)}
        for rule, score in scores.items():
            index = score.view(3, 4).argmax(1)
            chosen, picked = select_candidates(
                agent.nets["critic"], states, candidates, 4,
                functools.partial(candidate_scores, rule=rule, k=2.0))
            torch.testing.assert_close(chosen, candidates.view(3, 4, 2)[torch.arange(3), index])
            assert picked.tolist() == index.tolist()


@pytest.mark.parametrize("overrides", [
    {}, {"diffusion.sampler": "ddim", "diffusion.sample_steps": 5},
    {"cmcm.enabled": False, "rgse.enabled": False}, {"dice_enabled": False},
    {"guidance.net.hidden": [64]}, {"selection": "lcb", "guidance.action_repeat": 8},
    {"selection": "min"}, {"selection": "mean"},
    {"guidance.net.layer_norm": True}, {"guidance.net.activation": "mish"},
], ids=["ddpm", "ddim5", "plain", "row_a", "one_hidden", "lcb_repeat8", "min", "mean",
        "guidance_layer_norm", "guidance_mish"])
def test_fused_act_equals_the_reference_decision(overrides: dict) -> None:
    """act (fused loop, tables, closed-form ∇g, or autograd's for a guidance net the closed
    form does not cover, cached per weights) vs act_reference (modules, Diffusion.sample with
    autograd ∇g), same generator state: measured max |Δ| ≤ 5e-6."""
    torch.manual_seed(1)
    agent = DiDrive(small_config(**overrides), toy_spec())
    obs = 3 * torch.randn(4, 307)
    state = agent.generator.get_state()
    outputs = []
    for fn in (lambda: agent.sample_actions(obs, 2.0, select=False),
               lambda: agent.act_reference(obs, 2.0, select=False), lambda: agent.act(obs),
               lambda: agent.act_reference(obs)):
        agent.generator.set_state(state)
        outputs.append(fn())
    torch.testing.assert_close(outputs[0], outputs[1], atol=2e-5, rtol=0)
    torch.testing.assert_close(outputs[2], outputs[3], atol=2e-5, rtol=0)
    # the per-weights cache is rebuilt after an update
    agent.update(multimodal_bandit(n=256).transitions.sample(32, agent.generator))
    state = agent.generator.get_state()
    fused = agent.act(obs)
    agent.generator.set_state(state)
    torch.testing.assert_close(fused, agent.act_reference(obs), atol=2e-5, rtol=0)


def test_the_fused_sampler_is_rebuilt_when_the_weights_change() -> None:
    """The agent drops its fused sampler on load_state_dict, `to` and `weights_changed` (and
    every update, above), not by watching the tensors: after each, `act` decides as the
    reference on the new weights does. The weight written by hand here reaches the sampler
    only through a table derived from it (the denoiser's time side), so a sampler that was
    kept would decide otherwise."""
    torch.manual_seed(3)
    agent = DiDrive(small_config(), toy_spec())
    other = DiDrive(small_config(), toy_spec(), seed=5)
    obs = 3 * torch.randn(4, 307)

    def assert_acts_as_the_reference() -> None:
        state = agent.generator.get_state()
        fused = agent.act(obs)
        agent.generator.set_state(state)
        torch.testing.assert_close(fused, agent.act_reference(obs), atol=2e-5, rtol=0)

    agent.act(obs)  # the sampler of the agent's own weights
    agent.load_state_dict(other.state_dict())
    assert_acts_as_the_reference()
    bias = agent.nets["denoiser"].latent_in.bias
    for changed in (agent.weights_changed, lambda: agent.to("cpu")):
        with torch.no_grad():
            bias.add_(0.5)
        changed()
        assert_acts_as_the_reference()


def test_a_guidance_net_edited_beyond_the_closed_form_acts_through_autograd() -> None:
    """An edit of GuidanceNet's forward that its config cannot show (SiLU, no LayerNorm still;
    here an extra energy term in the action) no longer matches the closed form: the probe
    check routes acting through autograd, whose gradient is the edited net's own."""
    agent = DiDrive(small_config(pretrain_steps=1), toy_spec())
    net, config = agent.nets["guidance_ema"], agent.config.guidance.net
    assert isinstance(guidance_gradient(net, config, 307, 15), GuidanceGradient)

    class Edited(type(net)):  # type: ignore[misc]
        def forward(self, states, noisy, t):  # type: ignore[no-untyped-def]
            return super().forward(states, noisy, t) + noisy.pow(2).sum(-1)

    net.__class__ = Edited
    gradient = guidance_gradient(net, config, 307, 15)
    assert isinstance(gradient, AutogradGuidanceGradient)
    states, noisy = torch.randn(2, 307), torch.randn(2, 2)
    with torch.enable_grad():
        probe = noisy.clone().requires_grad_(True)
        (expected,) = torch.autograd.grad(net(states, probe, torch.zeros(2, dtype=torch.long))
                                          .sum(), probe)
    assert torch.allclose(gradient(noisy, 0, gradient.state_rows(states, 1)), expected)


def test_a_guidance_net_beyond_the_closed_form_trains_and_steers() -> None:
    """A guidance net with LayerNorm and GELU: 3DICE's stage 2 trains it, the ∇g diagnostic
    and the steering probe go through autograd's gradient (`guidance_gradient`), and a
    compiled decision, which needs the closed form, is refused in one line at the config."""
    net = {"guidance.net.layer_norm": True, "guidance.net.activation": "gelu"}
    agent = DiDrive(small_config(**net, pretrain_steps=1), toy_spec())
    assert isinstance(guidance_gradient(agent.nets["guidance_ema"], agent.config.guidance.net,
                                        307, 15), AutogradGuidanceGradient)
    task = multimodal_bandit(n=256)
    for _ in range(3):
        out = agent.update(task.transitions.sample(32, agent.generator))
    assert math.isfinite(out["guidance_grad_norm"]) and out["guidance_grad_norm"] > 0.0
    steering = agent.steering(3 * torch.randn(4, 307))
    assert steering["guidance_shift"].shape == (4,)
    assert bool((steering["guidance_shift"] > 0).all())
    with pytest.raises(ValueError, match="inference_compile: the compiled decision needs"):
        small_config(**net, **COMPILE)


@pytest.mark.parametrize("overrides", [{}, {"cmcm.enabled": False, "rgse.enabled": False}],
                         ids=["full", "plain"])
def test_bfloat16_inference_follows_the_float32_decision(overrides: dict) -> None:
    """inference_dtype=bfloat16 casts the sampler's networks only: the same noise, candidates
    within bf16 rounding of the float32 ones (measured max |Δ| ≈ 0.02 at the paper's sizes),
    float32 actions; a changed config rebuilds the cached sampler."""
    torch.manual_seed(1)
    # a rule that chooses among the K candidates ("first" draws one: its own test below)
    agent = DiDrive(replace(small_config(**overrides), selection="mean"), toy_spec())
    obs = 3 * torch.randn(4, 307)
    state = agent.generator.get_state()
    exact = agent.sample_actions(obs, 2.0, select=False)
    agent.config = replace(agent.config, acting=ActingConfig(inference_dtype="bfloat16"))
    agent.generator.set_state(state)
    half = agent.sample_actions(obs, 2.0, select=False)
    assert half.dtype == torch.float32 and half.shape == exact.shape
    gap = (half - exact).abs()
    assert 0 < gap.max() < 0.1 and gap.mean() < 0.01, (gap.max(), gap.mean())
    agent.generator.set_state(state)
    chosen = agent.act(obs)
    agent.generator.set_state(state)
    candidates = agent.sample_actions(obs, agent.config.guidance_scale, select=False)
    assert chosen.dtype == torch.float32 and chosen.shape == (4, 2)
    for row, action in zip(candidates.view(4, -1, 2), chosen, strict=True):
        assert (row == action).all(1).any()  # one of its own float32 candidates
    with pytest.raises(ValueError, match="inference_dtype"):
        with_overrides(agent.config, {"acting.inference_dtype": "float16"})


def test_acting_settings_keep_their_old_top_level_names(tmp_path: Path) -> None:
    """The acting settings live in `Config.acting`; a stored config or an override under their
    old top-level names (`didrive evaluate ... inference_dtype=bfloat16`) means the same, and a
    checkpoint written with the old layout loads as it was saved."""
    config = make_config("didrive", {"inference_dtype": "bfloat16"}, ["inference_compile=true"])
    assert config.acting == ActingConfig(inference_dtype="bfloat16", inference_compile=True)
    with pytest.raises(ConfigError, match="both given"):
        make_config("didrive", {"inference_dtype": "bfloat16",
                                "acting": {"inference_dtype": "float32"}})
    agent = DiDrive(small_config(**{"acting.inference_dtype": "bfloat16"}), toy_spec())
    path = save_checkpoint(tmp_path / "old.pt", agent, step=0)
    payload = torch.load(path, weights_only=False)
    payload["config"].update(payload["config"].pop("acting"))  # the layout up to caa8064
    assert payload["config"]["inference_dtype"] == "bfloat16"
    torch.save(payload, path)
    assert load_checkpoint(path).algorithm.config == agent.config
    exact = load_checkpoint(path, overrides=["inference_dtype=float32"]).algorithm
    assert exact.config.acting == ActingConfig()
    assert to_dict(exact.config)["acting"] == {"inference_dtype": "float32",
                                               "inference_compile": False}


def test_stage_updates_count_what_the_agent_trains_in_each_stage() -> None:
    """`Config.stage_updates` (the planner's schedule) against the agent's own `stage` at each
    update of the run: the same counts, the stages without updates left out."""
    for dice, pretrain, steps in ((True, 3, 7), (True, 3, 2), (False, 3, 7), (True, 0, 4),
                                  (True, 3, 0)):
        agent = DiDrive(small_config(dice_enabled=dice, pretrain_steps=pretrain), toy_spec())
        counts: dict[int, int] = {}
        for updates in range(steps):
            agent.updates = updates
            counts[agent.stage] = counts.get(agent.stage, 0) + 1
        labels = {1: "stage 1 (behaviour)", 2: "stage 2 (3DICE)"}
        expected = [(f"stage{stage}", labels[stage], count)
                    for stage, count in sorted(counts.items())]
        assert agent.config.stage_updates(steps) == expected, (dice, pretrain, steps)
    assert Config(pretrain_steps=100).stage_updates(250) == [
        ("stage1", "stage 1 (behaviour)", 100), ("stage2", "stage 2 (3DICE)", 150)]


@pytest.mark.slow
def test_compiled_decision_follows_the_eager_one_and_is_shared_by_agents() -> None:
    """inference_compile=true: the whole decision as one torch.compile graph draws the same
    noise, so it picks the eager loop's action to float rounding; 3 states run padded to the
    4-state graph; another agent (other weights) reuses the compiled code: the graph depends
    on the weights' shapes, not their values. 5 denoising steps keep the compilation short."""
    torch.manual_seed(1)
    agent = DiDrive(small_config(**COMPILED), toy_spec())
    obs = 3 * torch.randn(3, 307)
    state = agent.generator.get_state()
    eager = agent.act(obs)
    twin = DiDrive(small_config(**COMPILED, **COMPILE), toy_spec())
    twin.load_state_dict(agent.state_dict())
    twin.generator.set_state(state)
    compiled = twin.act(obs)
    assert compiled.shape == (3, 2)
    torch.testing.assert_close(compiled, eager, atol=2e-5, rtol=0)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    other = DiDrive(small_config(**COMPILED, **COMPILE), toy_spec(), seed=7)
    assert not torch.equal(other.act(obs), compiled)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs


@pytest.mark.slow
def test_evaluation_compiles_before_the_clock_without_changing_the_episode() -> None:
    """LearnedPolicy.warm_up -> DiDrive.warm_up (run by each evaluator actor before timing
    starts) compiles the group's graph; the decisions that follow need no new graph, and since
    `reset` reseeds the generator they equal those of a policy that was not warmed up. A
    shrunk group's new graph is compiled the same way, mid-episode, with the generator left
    where it was."""
    from didrive.platform.evaluate.episode import LearnedPolicy

    torch.manual_seed(2)
    agent = DiDrive(small_config(**COMPILED, **COMPILE), toy_spec())
    twin = DiDrive(small_config(**COMPILED, **COMPILE), toy_spec())
    twin.load_state_dict(agent.state_dict())
    warmed, cold = LearnedPolicy(agent), LearnedPolicy(twin)
    warmed.warm_up(3)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    obs = (3 * torch.randn(3, 307)).numpy()
    for policy in (warmed, cold):
        policy.reset(None, seed=11)  # type: ignore[arg-type]
    np.testing.assert_array_equal(warmed.act_many(obs), cold.act_many(obs))
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs
    # a group shrunk to one state: its graph is compiled without touching the generator
    generator = agent.generator.get_state()
    warmed.warm_up(1)
    assert torch.equal(agent.generator.get_state(), generator)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    assert warmed.act_many(obs[:1]).shape == (1, 2)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs


def test_compiled_decision_without_a_compiler_is_refused(monkeypatch) -> None:
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr("shutil.which", lambda name: None)
    agent = DiDrive(small_config(**COMPILE), toy_spec())
    with pytest.raises(RuntimeError, match="C\\+\\+ compiler"):
        agent.act(torch.randn(2, 307))


def test_loss_pieces() -> None:
    y = torch.linspace(-50, 50, 101)
    log_w = log_density_ratio(y, w_max=100.0)
    w = torch.where(y >= 0, y / 2 + 1, torch.exp(y)).clamp(1e-40, 100.0)
    torch.testing.assert_close(log_w.exp(), w)
    assert bool((log_w.exp() >= 0).all())
    torch.testing.assert_close(soft_chi2_conjugate(torch.tensor([-1.0, 2.0])),
                               torch.tensor([math.exp(-1) - 1, 3.0]))
    # the paper's clamp at 0 removes the gradient of the y < 0 branch (V above Q̃)
    v = torch.tensor([2.0], requires_grad=True)
    kwargs = {"alpha": 1.0, "gamma": 0.99, "c_clip": 10.0, "lambda_v": 0.0}
    for clamp, expected in ((True, 0.01), (False, 0.01 - math.exp(-1.0))):
        (grad,) = torch.autograd.grad(
            value_loss(torch.tensor([1.0]), v, v, clamp_at_zero=clamp, **kwargs), v
        )
        assert grad.item() == pytest.approx(expected, abs=1e-6)
    # IGL: the paper's value where e^{-g} is representable, finite where it is not
    g = torch.tensor([-0.5, 0.0, 2.0])
    lw = torch.tensor([0.3, -1.0, 1.0])
    naive = (lw.exp() * torch.exp(-g) + g).mean() + 0.1 * g.var() + 0.2 * g.mean().abs()
    torch.testing.assert_close(guidance_loss(g, lw, lambda_var=0.1, lambda_mean=0.2), naive)
    extreme = torch.tensor([-1000.0, 0.0], requires_grad=True)
    loss = guidance_loss(extreme, torch.tensor([4.0, 0.0]), lambda_var=0.0, lambda_mean=0.0)
    (grad,) = torch.autograd.grad(loss, extreme)
    assert math.isfinite(loss.item()) and bool(grad.isfinite().all())


def _run(seed: int, steps: int = 4) -> tuple[list[dict[str, float]], torch.Tensor]:
    task = multimodal_bandit(n=256)
    agent = DiDrive(small_config(pretrain_steps=2), task.spec, seed=seed)
    history = [agent.update(task.transitions.sample(32, agent.generator)) for _ in range(steps)]
    return history, agent.act(torch.as_tensor(task.observations[:6]))


def test_both_stages_finite_and_deterministic() -> None:
    history, actions = _run(0)
    assert set(history[0]) == {"behaviour_loss"}
    assert {"critic_loss", "value_loss", "guidance_loss", "w_mean", "v_mean",
            "guidance_grad_norm"} <= set(history[-1])
    assert all(math.isfinite(v) for stats in history for v in stats.values())
    again, actions_again = _run(0)
    assert again == history
    assert torch.equal(actions, actions_again)
    other, _ = _run(1)
    assert other != history


def test_non_finite_reward_stops_training_with_a_clear_message() -> None:
    task = multimodal_bandit(n=256)
    agent = DiDrive(small_config(pretrain_steps=0), task.spec)
    batch = task.transitions.sample(32, agent.generator)
    poisoned = type(batch)(**{**batch.__dict__, "rewards": torch.full((32,), float("nan"))})
    before = {k: v.clone() for k, v in agent.nets["critic"].state_dict().items()}
    with pytest.raises(NonFiniteLossError, match="critic_loss=nan"):
        agent.update(poisoned)
    for name, value in agent.nets["critic"].state_dict().items():
        assert torch.equal(value, before[name])  # no optimiser step was taken


def test_compiled_training_step_is_the_eager_one() -> None:
    """compile=true: each training step one torch.compile graph, both stages. Two behaviour
    updates, then two 3DICE updates, with gradient clipping that bites (max norm 0.05): the
    same losses, diagnostics, weights, Adam state and generator as eager, to float32 rounding
    (the graphs' reductions are ordered differently). RHDif compiles once (about 100 s cold):
    a stage 2 that keeps training it would be a second graph with it in, and stages in
    sequence are covered by TD3-BC's test."""
    task = multimodal_bandit(n=256)
    config = small_config(pretrain_steps=2, grad_clip=0.05)
    eager, compiled = DiDrive(config, task.spec, seed=2), DiDrive(config, task.spec, seed=2)
    compiled.set_compile(True)
    generator = torch.Generator().manual_seed(0)
    for _ in range(4):
        batch = task.transitions.sample(64, generator)
        expected, got = eager.update(batch), compiled.update(batch)
        assert expected.keys() == got.keys()
        for key, value in expected.items():
            assert got[key] == pytest.approx(value, rel=1e-4, abs=1e-5), key
    assert expected.keys() >= {"critic_loss", "guidance_grad_norm"}
    assert_same_training_state(eager, compiled)
    assert torch.equal(eager.generator.get_state(), compiled.generator.get_state())


# -- learning with known answers -----------------------------------------------------------------

BANDIT = {
    **SMALL, "batch_size": 256, "candidates": 32, "critics": 16, "alpha": 0.2,
    "guidance_scale": 2.0, "guidance.action_repeat": 32,
    "behaviour_lr": 1e-3, "value_lr": 1e-3, "critic_lr": 1e-3, "guidance_lr": 1e-3,
    "eta": 0.9, "tau": 0.05, "pretrain_steps": 800,
}
"""α = 0.2 of mean |Q̃| (dice_units="relative"; Q ≈ 0.35 here, so about the 0.07 in Q units that
the one-step bandit needs) and guidance scale 2 (Diffusion-DICE tunes 1-4 per task)."""
DICE_STEPS = 400


@pytest.fixture(scope="module")
def bandit() -> dict[str, object]:
    """One agent: 800 behaviour updates (candidates recorded), then 400 3DICE updates."""
    task = multimodal_bandit(n=16384)
    config = with_overrides(Config(), BANDIT)
    agent = DiDrive(config, task.spec)
    for _ in range(config.pretrain_steps):
        agent.update(task.transitions.sample(config.batch_size, agent.generator))
    obs = torch.as_tensor(task.observations[:512])
    behaviour = agent.sample_actions(obs, 0.0, select=False).numpy()
    for _ in range(DICE_STEPS):
        agent.update(task.transitions.sample(config.batch_size, agent.generator))
    return {"task": task, "agent": agent, "obs": obs, "behaviour": behaviour}


def test_behaviour_diffusion_reproduces_all_eight_modes(bandit: dict) -> None:
    """Measured shares 0.09–0.15 per mode (1/8 = 0.125 in the data)."""
    samples = bandit["behaviour"]
    shares = np.bincount(nearest_mode(samples), minlength=8) / len(samples)
    assert shares.min() > 0.06 and shares.max() < 0.2, shares


def test_didrive_picks_the_best_mode(bandit: dict) -> None:
    """Guided sampling moves candidates towards mode 4 and the Q argmax (the paper's rule,
    selection "mean") picks it.

    Measured before this fixture's calibration (α 0.1 in Q units, guidance scale 1, the
    plain guidance input; critic_action_repeat = 32): mode-4 share of candidates ~0.14
    unguided -> 0.26 guided; chosen mode 4 in 0.998 of these 512 states after 200 3DICE
    updates (1.000 after 400), reward 0.71 vs behaviour 0.30. With the plain [s, a] critic input
    (critic_action_repeat = 1) the same run chose mode 4 in 0.855 after 200 updates (0.88–0.92
    after 400), reward 0.41: the critics memorised the reward through the state noise and
    stayed nearly linear in the action (docs/notes/didrive.md).
    """
    agent, task, obs = bandit["agent"], bandit["task"], bandit["obs"]
    guided = agent.sample_actions(obs, agent.config.guidance_scale, select=False).numpy()
    unguided_share = float((nearest_mode(bandit["behaviour"]) == 4).mean())
    assert float((nearest_mode(guided) == 4).mean()) > unguided_share + 0.05
    shipped = agent.config
    agent.config = replace(shipped, selection="mean")
    try:
        chosen = agent.act(obs).numpy()
        assert float((nearest_mode(chosen) == 4).mean()) >= 0.9
        assert task.evaluate(agent.act) > task.behaviour_return + 0.3
    finally:
        agent.config = shipped


def test_one_guided_sample_moves_to_the_best_mode(bandit: dict) -> None:
    """Guidance alone (selection "first": no critic picks) moves the best mode's share from the
    behaviour's ~1/8 to more than half.

    Measured (α 0.2 relative, 400 3DICE updates): mode-4 share 0.45 / 0.65 / 0.77 at guidance
    scale 1 / 2 / 3; with the plain guidance input (guidance.action_repeat = 1; α 0.1 in Q
    units, 200 updates) it was 0.26 / 0.36 / 0.51 at scale 1 / 2 / 4 (docs/notes/didrive.md).
    """
    agent, obs = bandit["agent"], bandit["obs"]
    behaviour_share = float((nearest_mode(bandit["behaviour"]) == 4).mean())
    assert behaviour_share < 0.2
    shipped = agent.config
    agent.config = replace(shipped, selection="first")
    try:
        chosen = agent.act(obs).numpy()
    finally:
        agent.config = shipped
    assert float((nearest_mode(chosen) == 4).mean()) >= 0.5


def test_steering_diagnostics_tell_inert_from_steering(bandit: dict) -> None:
    """The diagnostics are finite; trained guidance shifts the candidates towards higher Q and
    w separates the behaviour candidates (ESS / N well below 1), and the paper's rule picks
    other candidates than the first, while guidance scale 0 reads exactly 0 shift and 0 gain,
    and "first" never changes the candidate. Row A has none.

    Measured: shift 0.52, Q gain 0.15, candidate ESS / N 0.09 (scale 2, 400 updates); the
    shipped calibration on our world's data (α 0.5 in Q units) read shift 0.0005-0.007,
    gain ~1e-4 and ESS / N 0.99-1.00.
    """
    agent, obs = bandit["agent"], bandit["obs"][:64]
    shipped = agent.config
    try:
        agent.config = replace(shipped, selection="mean")
        steering = agent.steering(obs)
        agent.config = replace(shipped, guidance_scale=0.0, selection="first")
        inert = agent.steering(obs)
    finally:
        agent.config = shipped
    assert set(steering) == set(STEERING)
    assert all(bool(value.isfinite().all()) and value.shape == (64,)
               for value in steering.values())
    assert float(steering["guidance_shift"].mean()) > 0.2
    assert float(steering["guidance_q_gain"].mean()) > 0.02
    assert float(steering["candidate_w_ess"].mean()) < 0.5
    assert float(steering["selection_changed"].mean()) > 0.5  # the critics' pick
    assert float(inert["guidance_shift"].abs().max()) == 0.0
    assert float(inert["guidance_q_gain"].abs().max()) == 0.0
    assert float(inert["selection_changed"].max()) == 0.0
    assert float(inert["selection_shift"].max()) == 0.0
    row_a = DiDrive(small_config(dice_enabled=False), toy_spec())
    assert row_a.steering(obs) == {}
    assert not (set(row_a.diagnose(obs)) & set(STEERING))


def test_relative_units_make_3dice_scale_free() -> None:
    """With dice_units="relative", multiplying every reward by c multiplies Q̃, V and the losses'
    α and λ_v scale alike: the same seed gives the same density ratios at update 1 (the
    networks start equal and the first step reads only batch statistics)."""
    task = multimodal_bandit(n=512)
    ratios = []
    for scale in (1.0, 10.0):
        data = task.transitions
        scaled = Transitions.from_arrays(
            data.observations.numpy(), data.actions.numpy(), data.rewards.numpy(),
            data.next_observations.numpy(), data.dones.numpy(), reward_scale=scale)
        torch.manual_seed(0)
        agent = DiDrive(small_config(pretrain_steps=0), task.spec, seed=3)
        with torch.no_grad():  # Q̃ and Ṽ scaled by c: their output layers times c
            for net in ("critic_target", "value_ema"):
                head = [m for m in agent.nets[net].modules() if hasattr(m, "weight")][-1]
                head.weight.mul_(scale)
                head.bias.mul_(scale)
        out = agent.update(scaled.sample(64, agent.generator))
        ratios.append((out["w_mean"], out["w_std"], out["alpha_effective"] / scale))
    assert ratios[0] == pytest.approx(ratios[1], rel=1e-4)


def _driving_transitions(steps: int = 160) -> Transitions:
    from didrive.platform.world.config import WorldConfig
    from didrive.platform.world.env import DrivingEnv
    from didrive.platform.world.policies import make_policy

    env = DrivingEnv(WorldConfig(map="town03", vehicles=20, max_steps=steps // 2))
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "done")}
    starts = []
    for seed, name in ((0, "expert"), (1, "random")):
        obs, _ = env.reset(seed=seed)
        policy = make_policy(name)
        policy.reset(env, seed)
        starts.append(len(rows["obs"]))
        done = False
        while not done:
            action = np.clip(policy.act(obs, env), -1.0, 1.0)
            nxt, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(rows, (obs, action, reward, nxt, float(terminated)),
                                  strict=True):
                rows[key].append(value)
            obs, done = nxt, terminated or truncated
    arrays = {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}
    return Transitions.from_arrays(arrays["obs"], arrays["act"], arrays["rew"] / 10.0,
                                   arrays["next"], arrays["done"], np.asarray(starts))


def test_losses_fall_on_real_driving_steps() -> None:
    """Two short Town03 episodes (expert + random): both stages' losses fall.

    Measured: behaviour loss first-5 mean ~0.9 -> last-10 mean ~0.3; critic loss falls by
    more than half over 60 updates.
    """
    data = _driving_transitions()
    spec = Spec.from_arrays(data.observations.numpy(), data.actions.numpy())
    agent = DiDrive(small_config(pretrain_steps=150, behaviour_lr=1e-3, critic_lr=1e-3,
                                 value_lr=1e-3, guidance_lr=1e-3), spec)
    history = [agent.update(data.sample(64, agent.generator)) for _ in range(210)]
    bc = [h["behaviour_loss"] for h in history[:150]]
    assert np.mean(bc[-10:]) < 0.6 * np.mean(bc[:5])
    critic = [h["critic_loss"] for h in history[150:]]
    assert np.mean(critic[-10:]) < 0.5 * np.mean(critic[:5])
    diag = agent.diagnose(data.observations[:8])
    assert bool(diag["risk_gate_activation"].isfinite().all())


@pytest.mark.slow
def test_bench_policy_reports_every_figure(capsys) -> None:
    """`didrive bench policy --json` at the paper's sizes, with few repeats: the latency keys
    (compiled and eager), the batched float32 / bfloat16 per-state times and both training
    stages (also in bf16 where the CPU has AMX)."""
    from didrive.platform.cli import main
    from didrive.platform.provenance import cpu_has_amx

    assert main(["bench", "policy", "--repeats", "4", "--train-steps", "1", "--json"]) == 0
    printed = capsys.readouterr().out
    report = json.loads(printed.strip().splitlines()[-1])
    assert report["steps"] == 15 and report["candidates"] == 32 and report["critics"] == 16
    for key in ("latency_ms_median", "latency_ms_median_eager", "latency_ms_median_unguided",
                "latency_ms_median_naive", "compile_s",
                "train_steps_per_s_stage1", "train_steps_per_s_stage2"):
        assert report[key] > 0, key
    # the bf16 figures where the CPU has AMX (elsewhere they are ~10x float32's time, and
    # the report says they were not timed)
    bf16 = cpu_has_amx()
    assert set(report["batched_ms_per_state"]) == ({"float32", "bfloat16"} if bf16
                                                   else {"float32"})
    assert min(report["batched_ms_per_state"].values()) > 0
    assert set(report["train_steps_per_s_bf16"]) == ({"stage1", "stage2"} if bf16 else set())
    assert all(rate > 0 for rate in report["train_steps_per_s_bf16"].values())
    assert bf16 or "bf16 mixed precision: not timed (no AMX" in printed
    # the matmul floor: ~0.63 GFLOP a decision (docs/notes/didrive.md: denoiser 307 M,
    # guidance 252 M, critics 67 M) at this thread's best rate of the dominant shape
    assert 0.5 < report["matmul_gflop_per_decision"] < 0.8, report["matmul_gflop_per_decision"]
    assert report["matmul_floor_ms"] == pytest.approx(
        report["matmul_gflop_per_decision"] / report["gemm_gflop_per_s"] * 1e3, rel=1e-2)
    assert report["floor_ratio"] == pytest.approx(
        report["latency_ms_median"] / report["matmul_floor_ms"], rel=1e-2)


def test_selection_first_draws_one_candidate_distributed_as_the_first_of_k() -> None:
    """Under "first" a decision samples one guided candidate (`decision_candidates`), the
    fused sampler and the reference alike; asked for all (select=False) it still draws K. The
    first of K i.i.d. draws and a single draw are the same distribution: over many states from
    one observation, their means and SDs agree within sampling error."""
    torch.manual_seed(2)
    agent = DiDrive(small_config(), toy_spec())
    assert agent.config.selection == "first"
    assert agent.config.decision_candidates() == 1
    assert agent.config.decision_candidates(select=False) == agent.config.candidates
    obs = 3 * torch.randn(1, 307).expand(512, -1).contiguous()
    state = agent.generator.get_state()
    one = agent.act(obs)
    agent.generator.set_state(state)
    reference = agent.act_reference(obs)
    torch.testing.assert_close(one, reference, atol=1e-5, rtol=0)
    count = agent.config.candidates
    first_of_k = agent.sample_actions(obs, agent.config.guidance_scale,
                                      select=False).view(512, count, 2)[:, 0]
    assert one.shape == first_of_k.shape == (512, 2)
    standard_error = first_of_k.std(0) / 512**0.5
    assert ((one.mean(0) - first_of_k.mean(0)).abs() < 5 * standard_error * 2**0.5 + 1e-3).all()
    assert ((one.std(0) / first_of_k.std(0).clamp_min(1e-6) - 1).abs() < 0.25).all()
