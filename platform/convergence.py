"""Row A's convergence curve as a planning input (issue 28, item 5).

`scripts/convergence_curve` trains DiDrive's behaviour model alone and scores checkpoints on the
suite (`docs/results/study-v2/convergence/`). This module reads that folder back: the best
scored checkpoint, the window where the held-out loss is lowest, and the dataset it was trained
on (`dataset.json`, `didrive data stats --json`), so that the planner can size another
dataset's stage 1 at the same number of epochs. Equal epochs is an extrapolation, and is named
one wherever it is used: a larger dataset may take more epochs before the model overfits it
(the curve's 300 episodes were overfit by 64,000 updates), never fewer for the same model.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

DEFAULT_CURVE = Path("docs/results/study-v2/convergence")
"""Where `scripts/convergence_curve` wrote row A's curve (relative to the repo root)."""
HELDOUT_WINDOW = 4_000
"""Updates per window over which the held-out loss is averaged (one value per 1,000 updates is
noisy: neighbours differ by up to 0.003, the curve's README)."""


@dataclass(frozen=True)
class Curve:
    """What the curve says about stage 1."""

    best_step: int
    """The scored checkpoint with the highest suite pass rate."""
    best_pass: tuple[float, float, float]
    """Its pass rate and 95 % interval."""
    scored: tuple[int, ...]
    heldout_window: tuple[int, int]
    """First and last update of the window whose mean held-out loss is lowest."""
    batch: int
    train_transitions: int
    """The dataset's steps less its validation share (the loader holds out whole episodes, so
    this is the expected count, not the exact one)."""
    source: Path

    @property
    def epochs(self) -> float:
        """Passes over the training transitions at the best checkpoint."""
        return self.best_step * self.batch / self.train_transitions

    def updates_at_equal_epochs(self, train_transitions: int, batch: int) -> int:
        """Stage-1 updates that give another dataset the same epochs at `batch`."""
        return max(1, round(self.epochs * train_transitions / batch))


def _read(path: Path) -> Any:
    try:
        text = path.read_text()
        return yaml.safe_load(text) if path.suffix == ".yaml" else json.loads(text)
    except (OSError, ValueError, yaml.YAMLError) as error:
        raise ValueError(f"convergence curve: cannot read {path}: {error}") from None


def heldout_window(metrics: Path, window: int = HELDOUT_WINDOW) -> tuple[int, int]:
    """The window of `window` updates (1–4,000, 4,001–8,000, …) whose mean held-out behaviour
    loss is lowest, as (its first logged step, its last)."""
    try:
        records = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as error:
        raise ValueError(f"convergence curve: cannot read {metrics}: {error}") from None
    windows: dict[int, list[tuple[int, float]]] = {}
    for record in records:
        loss = record.get("heldout/behaviour_loss")
        if isinstance(loss, int | float) and math.isfinite(loss):
            step = int(record["step"])
            windows.setdefault((step - 1) // window, []).append((step, float(loss)))
    if not windows:
        raise ValueError(f"convergence curve: {metrics} logs no heldout/behaviour_loss")
    lowest = min(windows.values(), key=lambda w: sum(loss for _, loss in w) / len(w))
    return lowest[0][0], lowest[-1][0]


def load_curve(folder: Path = DEFAULT_CURVE) -> Curve:
    """The curve in `folder` (curve.json, train/config.yaml, train/metrics.jsonl, dataset.json);
    ValueError naming the file that is missing or broken."""
    folder = Path(folder)
    points = _read(folder / "curve.json")
    config = _read(folder / "train" / "config.yaml")
    dataset = _read(folder / "dataset.json")
    try:
        best = max(points, key=lambda p: p["suite"]["mean"])
        batch = int(config["algorithm"]["batch_size"])
        fraction = float(config["train"]["validation_fraction"])
        steps = int(dataset["steps"])
        suite = best["suite"]
        scored = tuple(int(p["step"]) for p in points)
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"convergence curve: {folder} lacks a field ({error})") from None
    return Curve(int(best["step"]), (suite["mean"], suite["ci_low"], suite["ci_high"]), scored,
                 heldout_window(folder / "train" / "metrics.jsonl"), batch,
                 round(steps * (1 - fraction)), folder)
