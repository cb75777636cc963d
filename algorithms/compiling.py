"""torch.compile as this project uses it: one static-shape Inductor graph, after a check for
the C++ compiler that Inductor's CPU kernels need. DiDrive's compiled decisions
(`acting.inference_compile`, `algorithms/fast/policy.py`) and the compiled training steps
(`algorithms/step.py`) both go through `compile_graph`."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from typing import Any

import torch


def check_compiler(setting: str) -> None:
    """The C++ compiler that Inductor's CPU kernels need: a one-line error naming `setting`
    when there is none, instead of one from inside torch.compile."""
    if not (os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")):
        raise RuntimeError(f"{setting} needs a C++ compiler (g++ or $CXX) for torch.compile's "
                           "CPU kernels; install one or turn the setting off")


def compile_graph(function: Callable[..., Any], setting: str) -> Callable[..., Any]:
    """torch.compile (Inductor) of `function` as one static-shape graph (`check_compiler`
    first).

    cpp_wrapper: the graph's kernels are called from C++, not Python, which saves Python's
    per-kernel call cost (measured in docs/notes/didrive.md).
    """
    check_compiler(setting)
    return torch.compile(function, fullgraph=True, dynamic=False, options={"cpp_wrapper": True})
