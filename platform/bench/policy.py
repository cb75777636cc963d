"""`didrive bench policy`: DiDrive decision latency and training throughput on one CPU thread.

Latency: one state per decision with the paper's settings (K = 15 denoising steps, 32
candidates, 16 critics) and the default (paper-size) networks of `didrive.algorithms.didrive`;
median and p90 over `repeats` decisions after a warm-up, for

- `guided` (guided DDPM, 32 candidates, 16-critic argmax, `acting.inference_compile=true`: the
  whole decision as one torch.compile graph, compiled before timing) -> latency_ms_median,
- `eager` (the same decision with the default `acting.inference_compile=false`, the fused
  eager loop of `didrive.algorithms.fast.FastPolicy`),
- `unguided` (eager, guidance scale 0, selection kept),
- `ddim` (eager guided DDIM over 5 of the 15 steps, the fast-sampler option),
- `naive` (`DiDrive.act_reference`, the unfused decision the fast path must equal: RHDif.forward
  with the time embedding every step, `Diffusion.sample` with autograd for ∇g, the critics on
  the full (s, a) concatenation).

The variants are timed interleaved (one call of each per round), so the min / median / p90 of
each come from the same stretch of machine load; the load average before and after is reported.

Matmul floor: the decision's matmul FLOPs (torch's FlopCounterMode on the eager decision, the
same maths) at the best rate this thread runs its dominant shape, (candidates, 256) @ (256,
256) (`bench train`'s `gemm_rate`): no implementation's decision takes less, and
`floor_ratio` is the guided median over it (target at most FLOOR_TARGET).

Batched: per-state time of one `act` call on BATCHED_STATES states, float32 against
`acting.inference_dtype=bfloat16` (interleaved).

Throughput: gradient steps per second at batch 1024 for stage 1 (RHDif behaviour loss) and
stage 2 (3DICE: 16 critics, value, guidance with its noised copies), in float32 and in bf16
mixed precision (`train_steps_per_s_bf16`, `AgentBase.autocast`). Random inputs in the driving
layout; the numbers do not depend on values. The thread count is set to 1.

The bf16 figures are timed by default only where the CPU has AMX (`bench train`'s rule): on a
2-core AMD EPYC without it, the bf16 batched decision took 70 of the bench's 116 s at
`--repeats 4 --train-steps 1` (2026-12-24), about ten times float32's time; `--bf16` times them
there too.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import torch

from didrive.algorithms.base import Spec
from didrive.algorithms.config import with_overrides
from didrive.algorithms.didrive import Config, DiDrive
from didrive.algorithms.replay import Transitions
from didrive.data.layout import OBS_DIM, RISK_INPUTS
from didrive.platform.bench.train import gemm_rate
from didrive.platform.compute import matmul_flops
from didrive.platform.provenance import cpu_has_amx

BATCHED_STATES = 16
"""States per call of the batched measurement (a lockstep evaluation group)."""


def _observations(count: int, generator: torch.Generator) -> torch.Tensor:
    obs = torch.randn(count, OBS_DIM, generator=generator)
    for _, index in RISK_INPUTS:
        obs[:, index] = obs[:, index].abs() * 5.0
    return obs


def _latency(variants: dict[str, Any], obs: torch.Tensor, repeats: int) -> dict[str, dict]:
    """Interleaved timing: every round times each variant once, so a change of machine load
    hits all of them alike (the machine is shared); min, median and p90 per variant."""
    for fn in variants.values():
        for _ in range(max(3, repeats // 20)):
            fn(obs)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            started = time.perf_counter()
            fn(obs)
            times[name].append((time.perf_counter() - started) * 1e3)
    out = {}
    for name, values in times.items():
        values.sort()
        out[name] = {"median": statistics.median(values),
                     "p90": values[int(0.9 * (len(values) - 1))], "min": values[0]}
    return out


FLOOR_TARGET = 2.0
"""The guided decision's median may take at most this many times its matmul floor."""


def matmul_floor_ms(agent: DiDrive, obs: torch.Tensor) -> tuple[float, float, float]:
    """(floor in ms, matmul GFLOP per decision, GFLOP/s of the dominant shape) of one
    decision of `agent` on `obs`."""
    flops = matmul_flops(lambda: agent.act(obs), calls=1)
    rate = gemm_rate(agent.config.candidates)
    return flops / (rate * 1e9) * 1e3, flops / 1e9, rate


PAPER_DECISION = Config(selection="mean")
"""The decision the latency figures time: the paper's, 32 guided candidates and the 16-critic
argmax (the default selection, "first", skips the critics)."""


def _throughput(agent: DiDrive, data: Transitions, steps: int) -> float:
    batch_size = agent.config.batch_size
    agent.update(data.sample(batch_size, agent.generator))  # warm-up
    started = time.perf_counter()
    for _ in range(steps):
        agent.update(data.sample(batch_size, agent.generator))
    return steps / (time.perf_counter() - started)


def run_policy_bench(
    repeats: int = 100, train_steps: int = 5, seed: int = 0, bf16: bool | None = None
) -> dict[str, Any]:
    """Lines for people and the figures for --json (see the module docstring). `bf16`: time the
    bf16 figures too; None: where the CPU has AMX (`cpu_has_amx`)."""
    if bf16 is None:
        bf16 = cpu_has_amx()
    torch.set_num_threads(1)
    generator = torch.Generator().manual_seed(seed)
    spec = Spec(obs_dim=OBS_DIM, act_dim=2)
    load = os.getloadavg()[0]
    agent = DiDrive(with_overrides(PAPER_DECISION, {"pretrain_steps": 0}), spec, seed=seed)
    ddim = DiDrive(with_overrides(PAPER_DECISION, {"diffusion.sampler": "ddim",
                                                   "diffusion.sample_steps": 5}), spec, seed=seed)
    compiled = DiDrive(with_overrides(PAPER_DECISION, {"pretrain_steps": 0,
                                                 "acting.inference_compile": True}), spec,
                       seed=seed)
    compiled.load_state_dict(agent.state_dict())  # the same weights as the eager variants
    obs = _observations(1, generator)
    started = time.perf_counter()
    compiled.act(obs)
    compile_s = time.perf_counter() - started
    variants = {
        "guided": lambda o: compiled.act(o),
        "eager": lambda o: agent.act(o),
        "unguided": lambda o: agent.sample_actions(o, 0.0),
        "ddim": lambda o: ddim.act(o),
        "naive": lambda o: agent.act_reference(o),
    }
    latency = _latency(variants, obs, repeats)
    load_after = os.getloadavg()[0]
    floor_ms, decision_gflop, gemm_gflops = matmul_floor_ms(agent, obs)
    floor_ratio = latency["guided"]["median"] / floor_ms
    batched_variants = {"float32": lambda o: agent.act(o)}
    if bf16:
        half = DiDrive(with_overrides(PAPER_DECISION, {"pretrain_steps": 0,
                                                 "acting.inference_dtype": "bfloat16"}), spec,
                       seed=seed)
        batched_variants["bfloat16"] = lambda o: half.act(o)
    many = _observations(BATCHED_STATES, generator)
    batched = {name: value["median"] / BATCHED_STATES for name, value in
               _latency(batched_variants, many, max(5, repeats // 10)).items()}
    rows = 4 * agent.config.batch_size
    data = Transitions.from_arrays(
        _observations(rows, generator).numpy(),
        (torch.rand(rows, 2, generator=generator) * 2 - 1).numpy(),
        torch.randn(rows, generator=generator).numpy(),
        _observations(rows, generator).numpy(),
        (torch.rand(rows, generator=generator) < 0.01).float().numpy(),
    )
    stage1 = DiDrive(with_overrides(Config(), {"pretrain_steps": 10**9}), spec, seed=seed)
    stage1_rate = _throughput(stage1, data, train_steps)
    stage2_rate = _throughput(agent, data, train_steps)
    mixed = {}
    for stage, pretrain in (("stage1", 10**9), ("stage2", 0)) if bf16 else ():
        twin = DiDrive(with_overrides(Config(), {"pretrain_steps": pretrain}), spec, seed=seed)
        twin.set_precision("bfloat16")
        mixed[stage] = round(_throughput(twin, data, train_steps), 3)
    params = {name: sum(p.numel() for p in agent.nets[name].parameters())
              for name in ("denoiser", "critic", "value", "guidance")}
    report: dict[str, Any] = {
        "latency_ms_median": round(latency["guided"]["median"], 3),
        "latency_ms_p90": round(latency["guided"]["p90"], 3),
        "latency_ms_min": round(latency["guided"]["min"], 3),
        **{f"latency_ms_median_{name}": round(v["median"], 3)
           for name, v in latency.items() if name != "guided"},
        "target_latency_ms": 10.0,
        "matmul_floor_ms": round(floor_ms, 3),
        "matmul_gflop_per_decision": round(decision_gflop, 4),
        "gemm_gflop_per_s": round(gemm_gflops, 1),
        "floor_ratio": round(floor_ratio, 2),
        "floor_target": FLOOR_TARGET,
        "compile_s": round(compile_s, 1),
        "batched_states": BATCHED_STATES,
        "batched_ms_per_state": {k: round(v, 3) for k, v in batched.items()},
        "steps": agent.config.diffusion.steps,
        "candidates": agent.config.candidates,
        "critics": agent.config.critics,
        "train_steps_per_s_stage1": round(stage1_rate, 3),
        "train_steps_per_s_stage2": round(stage2_rate, 3),
        "train_steps_per_s_bf16": mixed,
        "batch_size": agent.config.batch_size,
        "parameters": params,
        "threads": torch.get_num_threads(),
        "load_average_before": round(load, 2),
        "load_average_after_latency": round(load_after, 2),
    }
    report["lines"] = [
        f"decision latency, 1 state, {report['steps']} steps x {report['candidates']} "
        f"candidates, {report['critics']} critics, 1 thread, interleaved (load average "
        f"{load:.2f} before, {load_after:.2f} after):",
        *(f"  {name:9s} median {v['median']:7.2f} ms   p90 {v['p90']:7.2f} ms   "
          f"min {v['min']:7.2f} ms" for name, v in latency.items()),
        f"  (guided = acting.inference_compile=true, compiled in {compile_s:.1f} s before timing; "
        "the others run eagerly)",
        f"  target median <= 10 ms: {'met' if latency['guided']['median'] <= 10 else 'NOT met'}",
        f"  matmul floor {floor_ms:.2f} ms ({decision_gflop:.3f} GFLOP per decision at "
        f"{gemm_gflops:.0f} GFLOP/s, the best rate of ({report['candidates']}, 256) @ (256, "
        f"256) here): guided median x{floor_ratio:.2f} of it (target <= x{FLOOR_TARGET:g}: "
        f"{'met' if floor_ratio <= FLOOR_TARGET else 'NOT met'})",
        f"batched, {BATCHED_STATES} states per call (lockstep evaluation), per state: "
        + ", ".join(f"{name} {v:.2f} ms" for name, v in batched.items())
        + " (acting.inference_dtype)",
        f"training at batch {report['batch_size']}: stage 1 {stage1_rate:.2f} steps/s, "
        f"stage 2 {stage2_rate:.2f} steps/s; bf16 mixed precision: "
        + (f"stage 1 {mixed['stage1']:.2f}, stage 2 {mixed['stage2']:.2f} steps/s" if bf16 else
           "not timed (no AMX on this CPU: about a tenth of float32's rate; --bf16 times it)"),
        "parameters: " + ", ".join(f"{k} {v:,}" for k, v in params.items()),
    ]
    return report
