"""`didrive bench cross-check`: our IQL and TD3-BC against d3rlpy 2.8.1's, in closed loop.

Issue 28 item 6: trained on the study's dataset, d3rlpy's IQL passed far fewer episodes than ours
(47 / 27 % against 76 / 54 %). This benchmark finds out why by training, per algorithm and
training seed, on the same training split:

- `ours`: the platform's own run (`train.train`) with the study-v2 preset's settings for that
  method (its overrides, reward scale, batch size; `--steps` updates);
- `d3rlpy`: d3rlpy's algorithm with the same networks, batch, learning rates, γ, τ, reward scale
  and observation standardisation (`bench.train.d3rlpy_algorithm`), its trained actor then
  copied into our agent (the same layers: `transplant`) and saved as our checkpoint;
- each of `VARIANTS`: ours with one setting moved to d3rlpy's choice, and one with all of them.

Every checkpoint then acts through the same evaluator on the same scenario-suite instances, so
the differences are the training's, not the acting's. Reported per side: the suite pass rate
with its two-level interval (training seeds, then instances), and its paired difference against
d3rlpy's and against ours (`hypotheses.evaluate_hypothesis`, no correction: an exploration, not
a pre-registered test). The run folder resumes: a finished training or evaluation is kept.

d3rlpy is imported only here and in bench.train (a benchmark-only dependency).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import polars as pl
import torch

from didrive.algorithms.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from didrive.algorithms.config import flatten, to_dict
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.data.atomic import json_safe, write_json_atomic
from didrive.data.export import to_d3rlpy
from didrive.data.loader import load_dataset
from didrive.platform.bench.train import d3rlpy_algorithm
from didrive.platform.compute import read_windows, training_wall_seconds
from didrive.platform.evaluate.driver import EvalConfig, EvaluatorPool, PolicySource, evaluate
from didrive.platform.evaluate.suite import SUITE_ENV_VEHICLES, SuiteRows
from didrive.platform.hypotheses import Hypothesis, evaluate_hypothesis
from didrive.platform.launch import train_tracked
from didrive.platform.provenance import cpu_kind, git_revision, machine
from didrive.platform.raycluster import init_ray
from didrive.platform.runfolder import check_same_plan
from didrive.platform.train import resolve_reward_scale, split_transitions, training_data

# Lazy (docs/notes/architecture-imports.md): d3rlpy (bench.train imports it inside), ray.

ALGORITHMS = ("iql", "td3_bc")
VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "iql": {
        "iql-sigmoid-std": {"log_std": "sigmoid"},
        "iql-critic-first": {"critic_first": True},
        "iql-constant-lr": {"actor_lr_cosine_steps": 0},
        "iql-all-three": {"log_std": "sigmoid", "critic_first": True,
                          "actor_lr_cosine_steps": 0},
    },
    "td3_bc": {},
}
"""Per algorithm, our settings that differ from d3rlpy 2.8.1's, one per variant, then all at
once. IQL: d3rlpy's actor log std is −5 + 7 σ(θ) from θ = 0 (CORL's: a clamped parameter from
0), its Q and V step before the actor (CORL: one step from the same values), and its actor
learning rate is constant (CORL: cosine over 1M updates, so nearly constant at the study's
lengths). TD3-BC: none found in the code (d3rlpy follows the authors' λ = α / mean |Q|, delay 2,
smoothing 0.2 clipped at 0.5)."""
STUDY_PRESET = "study-v2"


@dataclasses.dataclass(frozen=True)
class Side:
    label: str
    algo: str
    seed: int
    overrides: dict[str, Any]
    d3rlpy: bool = False

    @property
    def name(self) -> str:
        return f"{self.label}-seed{self.seed}"


def sides(algorithms: Sequence[str], seeds: Sequence[int], with_variants: bool) -> list[Side]:
    """Ours, d3rlpy's and (with `with_variants`) each variant, per algorithm and seed."""
    unknown = sorted(set(algorithms) - set(ALGORITHMS))
    if unknown:
        raise ValueError(f"--algo: {', '.join(unknown)} has no d3rlpy counterpart here; "
                         f"choose from {', '.join(ALGORITHMS)}")
    out = []
    for algo in algorithms:
        variants = VARIANTS[algo] if with_variants else {}
        for seed in seeds:
            out += [Side(f"{algo}-ours", algo, seed, {}), Side(f"{algo}-d3rlpy", algo, seed, {},
                                                               d3rlpy=True)]
            out += [Side(label, algo, seed, overrides) for label, overrides in variants.items()]
    return out


def side_configs(side: Side, data: Path, out: Path, steps: int) -> tuple[Any, Any]:
    """(TrainConfig, algorithm config) of `side`: study v2's settings for its algorithm (the
    pipeline's own `method_train_config`, so the split, the reward scale and the batch are the
    study's) at `steps` updates and `side.seed`, with the side's overrides (d3rlpy's IQL: its
    log-std form, which the copied actor is read with)."""
    from didrive.platform.pipeline import method_train_config, preset

    study = preset(STUDY_PRESET)
    method = next(m for m in study.methods if m.algo == side.algo and m.trained)
    train_config = dataclasses.replace(
        method_train_config(dataclasses.replace(method, steps=steps), str(data), str(out),
                            study),
        seed=side.seed, eval_every=0, keep_steps=())
    overrides = dict(side.overrides)
    if side.d3rlpy and side.algo == "iql":
        overrides["log_std"] = "sigmoid"
    return train_config, make_config(side.algo, {}, {**method.overrides, **overrides})


def kept_plan(train: dict[str, Any], algorithm: dict[str, Any]) -> dict[str, Any]:
    """What makes a kept training this side's: the data, the length, the seed, the reward
    scale and every algorithm setting."""
    return {"data": str(Path(train["data"]).resolve()), "steps": train["steps"],
            "seed": train["seed"], "reward_scale": train["reward_scale"],
            **{f"algorithm.{k}": v for k, v in flatten(algorithm).items()}}


def kept(checkpoint: Path, train_config: Any, algorithm: Any) -> bool:
    """Whether `checkpoint` is this side's finished training (RunFolderError if it is
    another's: it is never trained over)."""
    if not checkpoint.is_file():
        return False
    meta = read_checkpoint(checkpoint)["meta"]
    check_same_plan(checkpoint.parent, "a finished run",
                    kept_plan(meta["train"], meta["algorithm"]),
                    kept_plan(train_config.__dict__, to_dict(algorithm)),
                    otherwise="use another --out")
    return True


def train_ours(side: Side, data: Path, out: Path, steps: int) -> Path:
    """Our run with the study's settings for `side.algo` and `side.overrides`; resumes."""
    train_config, algorithm = side_configs(side, data, out, steps)
    if not kept(out / "checkpoint.pt", train_config, algorithm):
        train_tracked(train_config, algorithm, None)  # untracked; data-parallel where set
    return out / "checkpoint.pt"


def linear_layers(module: torch.nn.Module) -> list[torch.nn.Linear]:
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


def transplant(theirs: Any, ours: Any) -> None:
    """d3rlpy's trained actor into our agent: its encoder's and head's Linear layers, in order,
    onto our actor's (the same shapes, checked), and IQL's log-std parameter θ (our config then
    reads it as d3rlpy does, `log_std="sigmoid"`). Our observation normaliser already holds the
    statistics d3rlpy's scaler was given."""
    policy = theirs.impl.policy
    source, target = linear_layers(policy), linear_layers(ours.actor)
    shapes = ([tuple(m.weight.shape) for m in source], [tuple(m.weight.shape) for m in target])
    if shapes[0] != shapes[1]:
        raise ValueError(f"transplant: d3rlpy's actor layers {shapes[0]} are not ours "
                         f"{shapes[1]}")
    with torch.no_grad():
        for theirs_layer, our_layer in zip(source, target, strict=True):
            our_layer.weight.copy_(theirs_layer.weight)
            our_layer.bias.copy_(theirs_layer.bias)
        if hasattr(ours.actor, "log_std"):
            ours.actor.log_std.copy_(policy._logstd.detach().reshape(-1))


def train_d3rlpy(side: Side, data: Path, out: Path, steps: int) -> Path:
    """d3rlpy's run on our training split of `side.seed`, saved as our checkpoint (`transplant`);
    kept where it exists."""
    import d3rlpy

    checkpoint = out / "checkpoint.pt"
    train_config, config = side_configs(side, data, out, steps)
    if kept(checkpoint, train_config, config):
        return checkpoint
    dataset = load_dataset(data, train_config.validation_fraction, side.seed)
    scale = resolve_reward_scale(train_config.reward_scale, dataset)
    _, spec = training_data(dataset, scale)
    d3rlpy.seed(side.seed)
    torch.set_num_threads(1)
    theirs = d3rlpy_algorithm(side.algo, config.batch_size, spec, reward_scale=scale)
    replay = to_d3rlpy(dataset, "train")
    theirs.build_with_dataset(replay)
    started = time.perf_counter()
    for _ in range(steps):
        theirs.update(replay.sample_transition_batch(config.batch_size))
    seconds = time.perf_counter() - started
    ours = make_algorithm(side.algo, spec, config, seed=side.seed)
    transplant(theirs, ours)
    meta = {"train": {**train_config.__dict__, "data": str(data)},
            "algorithm": to_dict(config), "trained_by": f"d3rlpy {d3rlpy.__version__}",
            "transplanted": "actor", "train_seconds": seconds, "reward_scale": scale}
    return save_checkpoint(checkpoint, ours, steps, meta)


def training_seconds(checkpoint: Path, steps: int) -> float:
    """Wall seconds of a side's `steps` updates as its training recorded them, so that a kept
    training reports its own time: d3rlpy's loop time in the checkpoint's meta, ours from its
    metrics.jsonl's log windows (`compute.training_wall_seconds`, periodic evaluation and
    held-out losses excluded)."""
    meta = read_checkpoint(checkpoint)["meta"]
    if "train_seconds" in meta:
        return float(meta["train_seconds"])
    return training_wall_seconds(read_windows(checkpoint.parent / "metrics.jsonl"), steps)


def heldout_action_errors(checkpoints: dict[str, Path], data: Path) -> dict[str, float]:
    """Per side, the mean squared difference between its action and the data's on its training
    seed's validation episodes: the open-loop fit, read beside the closed loop (two actors can
    fit the held-out actions alike and pass the suite very differently). Each seed's split is
    loaded once, for all the sides trained on it."""
    splits: dict[tuple[float, int], Any] = {}
    errors = {}
    for name, path in checkpoints.items():
        loaded = load_checkpoint(path)
        train = loaded.meta["train"]
        key = (float(train["validation_fraction"]), int(train["seed"]))
        if key not in splits:
            splits[key] = split_transitions(load_dataset(data, *key), "validation", 1.0)
        held_out = splits[key]
        with torch.no_grad():
            actions = loaded.algorithm.act(
                held_out.observations_at(torch.arange(len(held_out.actions))))
        errors[name] = float(((actions - held_out.actions) ** 2).mean())
    return errors


def run_cross_check(
    data: Path,
    out: Path,
    *,
    algorithms: Sequence[str] = ALGORITHMS,
    seeds: Sequence[int] = (0, 1, 2),
    steps: int = 24_000,
    instances: int = 28,
    suite: str = "safety-v2",
    workers: int = 2,
    with_variants: bool = True,
) -> dict[str, Any]:
    """Train every side, evaluate each on the suite, compare; writes `out/cross_check.json`
    and `.txt`."""
    if steps < 1 or instances < 1:
        raise ValueError(f"--steps and --instances: must be >= 1, got {steps}, {instances}")
    planned = sides(algorithms, seeds, with_variants)
    revision = git_revision()
    trained: dict[str, tuple[Side, Path, float]] = {}
    for side in planned:
        runner = train_d3rlpy if side.d3rlpy else train_ours
        path = runner(side, Path(data), out / "train" / side.name, steps)
        trained[side.name] = (side, path, training_seconds(path, steps))
    config = EvalConfig(maps=("town03", "town05"), densities=(SUITE_ENV_VEHICLES,),
                        episodes=instances, seed=0, max_steps=1000, lockstep=4)
    started_ray = init_ray(None, workers)
    frames = []
    pool = EvaluatorPool()
    try:
        for name, (side, path, _) in trained.items():
            source = PolicySource.from_checkpoint(path, side.label)
            result = evaluate(source, config, workers=workers, out=out / "eval" / name,
                              kind=SuiteRows(suite), pool=pool)
            frames.append(result.rows)
    finally:
        pool.close()
        if started_ray:
            import ray

            ray.shutdown()
    rows = pl.concat(frames, how="diagonal_relaxed")
    report = compare(rows, planned)
    report["heldout_action_mse"] = heldout_action_errors(
        {name: path for name, (_, path, _) in trained.items()}, Path(data))
    report |= {"data": str(data), "steps": steps, "instances_per_cell": instances,
               "suite": suite, "seeds": list(seeds), "git_revision": revision,
               "machine": machine(), "cpu_kind": cpu_kind(),
               "train_seconds": {name: seconds for name, (_, _, seconds) in trained.items()}}
    lines = report_lines(report)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "cross_check.json", json_safe(report), indent=2)
    (out / "cross_check.txt").write_text("\n".join(lines) + "\n")
    return {"lines": lines, **report}


def compare(rows: pl.DataFrame, planned: Sequence[Side]) -> dict[str, Any]:
    """Each side's pass rate, and its paired difference against d3rlpy's and ours."""
    labels = list(dict.fromkeys(side.label for side in planned))
    algo_of = {side.label: side.algo for side in planned}
    passes = {}
    for label in labels:
        frame = rows.filter(pl.col("method") == label)
        per_seed = {int(seed): float(rate) for seed, rate in frame.group_by("train_seed").agg(
            pl.col("success").cast(pl.Float64).mean()).sort("train_seed").iter_rows()}
        rates = list(per_seed.values())
        passes[label] = {"mean": sum(rates) / len(rates), "n": frame.height,
                         "per_seed": per_seed,
                         "sd_seeds": statistics.stdev(rates) if len(rates) > 1 else None}
    comparisons = []
    for label in labels:
        algo = algo_of[label]
        for reference in (f"{algo}-d3rlpy", f"{algo}-ours"):
            if label in (reference, f"{algo}-d3rlpy"):  # d3rlpy's is the reference of all
                continue
            test = evaluate_hypothesis(rows, Hypothesis(f"{label} - {reference}", "", label,
                                                        reference))
            comparisons.append(test)
    return {"pass_rate": passes, "comparisons": comparisons}


def report_lines(report: dict[str, Any]) -> list[str]:
    lines = [f"bench cross-check: {report['data']}, {report['steps']:,} updates, seeds "
             f"{report['seeds']}, {report['suite']} at {report['instances_per_cell']} per cell; "
             f"{report['machine']} ({report.get('cpu_kind', 'kind not recorded')}), revision "
             f"{report['git_revision']}"]
    for label, stats in report["pass_rate"].items():
        seeds = ", ".join(f"{100 * v:.0f}" for v in stats["per_seed"].values())
        spread = ("" if stats.get("sd_seeds") is None
                  else f", SD between seeds {100 * stats['sd_seeds']:.1f} points")
        lines.append(f"  {label:>18}: pass {100 * stats['mean']:.1f} % (seeds: {seeds}; "
                     f"{stats['n']} rows{spread})")
    for test in report["comparisons"]:
        lines.append(f"  {test['name']:>36}: {100 * test['estimate']:+.1f} "
                     f"[{100 * test['ci_low']:+.1f}, {100 * test['ci_high']:+.1f}] points, "
                     f"p {test['p']:.3f}, MDD {100 * test['mdd']:.1f}, {test['pairs']} pairs")
    seconds = report["train_seconds"]
    lines.append("  training seconds: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items()))
    fits = report.get("heldout_action_mse", {})  # absent from reports before 2026-12-25
    if fits:
        lines.append("  held-out action MSE: " + ", ".join(f"{k} {v:.4f}"
                                                           for k, v in fits.items()))
    return lines
