"""`didrive bench steering`: does 3DICE change the closed loop? Row A against row E, paired.

One trained DiDrive checkpoint is evaluated several times on the same episodes (one evaluation
seed, so every variant meets the same worlds), each time with acting overrides only:
- `A`: `guidance_scale=0 selection=first`, one sample of the behaviour model. Stage 2 freezes
  the behaviour model (`stage2_behaviour=false`), so this is the run's stage-1 policy: ablation
  row A's policy, trained on the same data for the same behaviour updates.
- `E-<rule>`: guided candidates at the checkpoint's guidance scale (or each `--guidance-scales`
  value), chosen by selection rule `<rule>` (`mean` is the paper's).

Reported per variant and map: success rate and return with bootstrap intervals, the steering
diagnostics' episode means (`DiDrive.steering`), and the paired difference against A with its
bootstrap interval (`metrics.paired_difference`). With `--out`, every variant's episode rows
(`<variant>/episodes.parquet`, `summary.json`), the comparison (`steering.json`) and the
printed lines (`steering.txt`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from didrive.algorithms.checkpoint import read_checkpoint
from didrive.algorithms.registry import declared_diagnostics
from didrive.data.atomic import json_safe
from didrive.platform.ablation import ROW_A_ACTING
from didrive.platform.evaluate.driver import (
    EvalConfig,
    EvaluatorPool,
    PolicySource,
    check_out,
    eval_plan,
    evaluate,
)
from didrive.platform.evaluate.metrics import paired_difference, summarize
from didrive.platform.provenance import git_revision, machine
from didrive.platform.raycluster import init_ray

# Lazy (docs/notes/architecture-imports.md): ray.

RULES = ("mean", "lcb", "min", "first")


@dataclass(frozen=True)
class Variant:
    label: str
    overrides: tuple[str, ...]


def variants(rules: tuple[str, ...], scales: tuple[float | None, ...]) -> list[Variant]:
    """Row A, then E with every (rule, scale); scale None keeps the checkpoint's."""
    unknown = sorted(set(rules) - set(RULES))
    if unknown:
        raise ValueError(f"--rules: unknown rule(s) {', '.join(unknown)}; choose from "
                         f"{', '.join(RULES)}")
    out = [Variant("A", ROW_A_ACTING)]
    for scale in scales:
        for rule in rules:
            suffix = "" if scale is None else f"-s{scale:g}"
            extra = () if scale is None else (f"guidance_scale={scale}",)
            out.append(Variant(f"E-{rule}{suffix}", (f"selection={rule}", *extra)))
    return out


def check_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint's config, refusing what this comparison cannot read as rows A and E."""
    payload = read_checkpoint(path)
    config = payload["config"]
    if payload["algorithm"] != "didrive" or not config.get("dice_enabled", True):
        raise ValueError(f"{path}: bench steering needs a DiDrive checkpoint with 3DICE "
                         f"(algorithm {payload['algorithm']}, dice_enabled "
                         f"{config.get('dice_enabled')})")
    if config.get("stage2_behaviour"):
        raise ValueError(f"{path}: trained with stage2_behaviour=true, so its behaviour model "
                         "is not the stage-1 one: row A cannot be read off it")
    if int(payload["step"]) <= int(config["pretrain_steps"]):
        raise ValueError(f"{path}: step {payload['step']} is still stage 1 (pretrain_steps "
                         f"{config['pretrain_steps']}): no 3DICE to compare")
    return config


def run_steering_bench(
    checkpoint: Path,
    *,
    maps: tuple[str, ...] = ("town03", "town05"),
    vehicles: tuple[int, ...] = (60,),
    episodes: int = 30,
    max_steps: int = 1000,
    seed: int = 0,
    lockstep: int = 16,
    workers: int = 2,
    rules: tuple[str, ...] = RULES,
    scales: tuple[float | None, ...] = (None,),
    out: Path | None = None,
    existing: str = "refuse",
) -> dict[str, Any]:
    """`existing` (refuse, resume, overwrite) is what to do with variants' evaluations already
    in `out`; every variant is checked before the first episode runs."""
    check_checkpoint(checkpoint)
    revision = git_revision()  # of the code that runs, read before the long run
    config = EvalConfig(maps=maps, densities=vehicles, episodes=episodes, seed=seed,
                        max_steps=max_steps, lockstep=lockstep)
    planned = variants(rules, scales)
    variants_by = {variant.label: variant.overrides for variant in planned}
    sources = {variant.label: PolicySource.from_checkpoint(checkpoint, variant.label,
                                                           variant.overrides)
               for variant in planned}
    if out is not None:
        for label, source in sources.items():
            check_out(out / label, existing, eval_plan(source, config))
    started = init_ray(None, workers)
    results = {}
    pool = EvaluatorPool()  # the variants on the same actors
    try:
        for label, source in sources.items():
            clock = time.perf_counter()
            result = evaluate(source, config, workers=workers, existing=existing,
                              out=None if out is None else out / label, pool=pool)
            results[label] = (result, time.perf_counter() - clock)
    finally:
        pool.close()
        if started:
            import ray

            ray.shutdown()
    reference = results["A"][0].rows
    report: dict[str, Any] = {"checkpoint": str(checkpoint), "episodes": episodes,
                              "max_steps": max_steps, "seed": seed, "lockstep": lockstep,
                              "git_revision": revision, "machine": machine(),
                              "variants": {}}
    lines = [f"bench steering: {checkpoint}, {episodes} episodes per cell, {max_steps} steps, "
             f"maps {','.join(maps)}, vehicles {','.join(map(str, vehicles))}, seed {seed}; "
             f"{report['machine']}, revision {report['git_revision']}"]
    for label, (result, seconds) in results.items():
        summary = summarize(result.rows, by=("map", "vehicles"), seed=seed,
                            diagnostics=declared_diagnostics("didrive"))
        paired = (None if label == "A" else
                  paired_difference(result.rows, reference, seed=seed))
        report["variants"][label] = {"seconds": seconds, "episodes_kept": result.kept,
                                     "summary": summary, "vs_A": paired}
        differences = {(d["map"], d["vehicles"]): d for d in paired or []}
        kept = f" ({result.kept} episodes read back, not timed)" if result.kept else ""
        lines.append(f"{label}: {seconds / 60:.1f} min{kept}, overrides "
                     f"{' '.join(variants_by[label])}")
        for cell in summary:
            line = (f"{label:>10} {cell['map']}/{cell['vehicles']}: "
                    f"SR {_ci(cell['success'], 100)} %  return {_ci(cell['return'], 1)}")
            diff = differences.get((cell["map"], cell["vehicles"]))
            if diff is not None:
                line += (f"  | vs A: SR {_ci(diff['success'], 100)} pts, "
                         f"return {_ci(diff['return'], 1)}")
            steering = [f"{name} {cell[name]['mean']:.3g}"
                        for name in declared_diagnostics("didrive")
                        if name in cell and cell[name]["n"]]
            if steering:
                line += "  | " + ", ".join(steering)
            lines.append(line)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        _write_atomic(out / "steering.json", json.dumps(json_safe(report), indent=2))
        _write_atomic(out / "steering.txt", "\n".join(lines) + "\n")
    return {"lines": lines, **report}


def _write_atomic(path: Path, text: str) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text)
    temporary.replace(path)


def _ci(stats: dict[str, float], factor: float) -> str:
    return (f"{stats['mean'] * factor:.1f} [{stats['ci_low'] * factor:.1f}, "
            f"{stats['ci_high'] * factor:.1f}]")
