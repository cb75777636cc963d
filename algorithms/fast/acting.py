"""How a decision is computed, as opposed to which decision the method makes.

`ActingConfig` is DiDrive's `Config.acting`. Its settings change the cost of a decision and,
at most, its rounding: the fused sampler with any of them is tested against the unfused
decision (`DiDrive.act_reference`). So evaluation may set them on a trained checkpoint, under
their old top-level names too (`didrive evaluate ... inference_dtype=bfloat16`, see
`didrive.algorithms.didrive.MOVED_KEYS`). Measurements: docs/notes/didrive.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class ActingConfig:
    """Settings of the fused sampler (`didrive.algorithms.fast.FastPolicy`)."""

    inference_dtype: Literal["float32", "bfloat16"] = "float32"
    """dtype of the networks inside `act`: their gathered weights are cast once per set of
    weights; the per-state encoder, the noise, the diffusion update and the returned actions
    stay float32. bfloat16 moves the candidates by its rounding; it pays where its matmuls do
    (batched decisions on CPUs with AMX)."""
    inference_compile: bool = False
    """Each decision (encode, the K-step chain, the selection) as one torch.compile graph:
    the same noise draws and, to float rounding, the same actions as the eager fused loop.
    Batches are padded to a power of two (`compiled_batch`), one static graph each, compiled
    by its first decision (evaluation compiles outside its timed decisions, `warm_up`). Needs
    a C++ compiler and the closed-form guidance gradient (`closed_form_applies`)."""
