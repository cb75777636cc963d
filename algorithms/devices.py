"""Where an algorithm's tensors live: `--device auto|cpu|cuda[:N]`, checked before any work.

Random draws stay on the CPU: every algorithm draws its noise from its own CPU generator and
moves it to the device (`torch.randn(..., generator=g).to(device)`), and the minibatch
sampler's indices come from a CPU generator too. So a seed gives the same noise and the same
minibatches on every device, a run resumes on another device from the same stream, and a CUDA
run differs from a CPU run by floating-point arithmetic only (what `scripts/gpu-check`
measures). The copies are a few kB per update.
"""

from __future__ import annotations

import torch

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"


def resolve_device(name: str) -> torch.device:
    """The device `name` means on this machine: "auto" is the first CUDA device when there is
    one, else the CPU. ValueError in one line for a name that is no device, or a CUDA device
    this machine does not have."""
    name = check_device_name(name).strip().lower()
    if name == "auto":
        return torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    index_text = name.partition(":")[2] or "0"
    if not torch.cuda.is_available():
        build = "built without CUDA" if torch.version.cuda is None else "no GPU visible"
        raise ValueError(f"--device {name}: this machine has no CUDA device (torch "
                         f"{torch.__version__}, {build}); use --device cpu or auto")
    count, index = torch.cuda.device_count(), int(index_text)
    if index >= count:
        raise ValueError(f"--device {name}: there is no CUDA device {index}; this machine has "
                         f"{count} (cuda:0 to cuda:{count - 1})")
    return torch.device(f"cuda:{index}")


def check_device_name(name: str) -> str:
    """`name` if it names a device at all (a config may be written on a machine without the
    GPU it will run on; `resolve_device` checks the machine); ValueError otherwise."""
    text = name.strip().lower()
    index = text.partition(":")[2]
    if text in ("auto", "cpu", "cuda") or (text.startswith("cuda:") and index.isdigit()):
        return name
    raise ValueError(f"--device: {name!r} is not a device; use {DEVICE_CHOICES}")


def available_devices() -> list[str]:
    """"cpu", and each CUDA device where there are any: what the contract tests run on."""
    return ["cpu", *(f"cuda:{i}" for i in range(torch.cuda.device_count()))]
