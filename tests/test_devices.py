"""`--device`: names checked before any work, one clear line for a device the machine lacks, and
the Ray workers of a GPU run asking Ray for their GPUs. The CUDA behaviour itself is in the
contract tests (skipped without a GPU) and `scripts/gpu-check`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from didrive.algorithms.devices import available_devices, check_device_name, resolve_device
from didrive.platform.provenance import cpu_kind
from didrive.platform.raycluster import gpu_share, worker_device
from didrive.platform.sweep import SweepError, load_sweep, train_fields, trial_resources

NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")


def test_device_names() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert available_devices()[0] == "cpu"
    for name in ("auto", "CPU", "cuda", "cuda:3"):
        assert check_device_name(name) == name  # a config may name a GPU it will run on
    for bad in ("gpu", "cuda:x", "cuda:", "mps0"):
        with pytest.raises(ValueError, match=r"--device: .* is not a device; use auto, cpu"):
            check_device_name(bad)
        with pytest.raises(ValueError, match="is not a device"):
            resolve_device(bad)


def test_cpu_kind_names_the_generation_and_the_widest_vector_extension() -> None:
    def cpuinfo(family: str, model: str, flags: str) -> list[str]:  # two cores, as /proc has it
        core = ["vendor_id\t: AuthenticAMD", f"cpu family\t: {family}", f"model\t\t: {model}",
                "model name\t: AMD EPYC", f"flags\t\t: fpu sse2 {flags}", ""]
        return core + core

    assert cpu_kind(cpuinfo("26", "2", "avx2 avx512f avx512_bf16")) == "family 26 model 2, avx512f"
    assert cpu_kind(cpuinfo("25", "1", "avx2")) == "family 25 model 1, avx2"
    assert cpu_kind(cpuinfo("6", "143", "avx2 avx512f amx_bf16")) == "family 6 model 143, amx_bf16"
    assert cpu_kind(cpuinfo("23", "49", "sse4_2")) == "family 23 model 49, no avx2"
    assert cpu_kind([]) == "unknown"
    assert cpu_kind().startswith(("family ", "unknown"))  # this host's, whatever it is


@NO_GPU
def test_a_cuda_device_this_machine_lacks_is_one_line() -> None:
    for name in ("cuda", "cuda:1"):
        with pytest.raises(ValueError, match=rf"--device {name}: this machine has no CUDA device"):
            resolve_device(name)
    with pytest.raises(ValueError, match="no CUDA device"):
        worker_device("cuda", None)  # a local run checks this machine
    assert worker_device("cuda", "ray://head:10001") == "cuda"  # a cluster's driver may lack one
    assert worker_device("auto", "ray://head:10001") == "cpu"
    assert worker_device("auto", None) == "cpu"


@NO_GPU
@pytest.mark.parametrize("command", [
    ["train", "--algo", "iql", "--steps", "5"],
    ["pipeline", "--preset", "smoke"],
])
def test_cli_refuses_a_missing_gpu_before_any_work(
    command: list[str], tmp_path: Path, driving_dataset: Path
) -> None:
    out = tmp_path / "out"
    extra = (["--data", str(driving_dataset)] if command[0] == "train" else
             ["--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"])
    done = subprocess.run(
        [sys.executable, "-m", "didrive.platform.cli", *command, *extra, "--out", str(out),
         "--device", "cuda:0"], capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    lines = done.stderr.strip().splitlines()
    assert lines[-1].startswith("didrive: error: --device cuda:0: this machine has no CUDA "
                                "device"), done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    assert not out.exists() and not (tmp_path / "mlflow.db").exists()  # nothing written


def test_gpu_shares() -> None:
    assert gpu_share("cpu", 4) == 0.0
    assert gpu_share("cuda", 4) == 0.25  # four evaluator actors share one GPU
    assert gpu_share("cuda", 1) == 1.0


def sweep_file(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "s.yaml"
    path.write_text("algo: td3_bc\ndata: {path: d}\ntrain: {steps: 10, eval_every: 10"
                    f"{extra}}}\n")
    return path


def test_sweep_trials_ask_for_the_gpus_they_train_on(tmp_path: Path) -> None:
    assert trial_resources(load_sweep(sweep_file(tmp_path, ""))) == {"cpu": 1}
    on_gpu = load_sweep(sweep_file(tmp_path, ", device: cuda"))
    assert trial_resources(on_gpu) == {"cpu": 1, "gpu": 1.0}
    path = sweep_file(tmp_path, ", device: cuda")
    path.write_text(path.read_text() + "gpus_per_trial: 0.25\n")
    assert trial_resources(load_sweep(path)) == {"cpu": 1, "gpu": 0.25}  # four per GPU
    with pytest.raises(SweepError, match=r"train\.device: 'gpu' is not a device"):
        load_sweep(sweep_file(tmp_path, ", device: gpu"))
    # the train fields a sweep may set are TrainConfig's own, less those each trial sets
    assert {"device", "threads", "precision"} <= set(train_fields())
    assert not {"algo", "seed", "out", "data"} & set(train_fields())


def test_device_bench_parity_on_the_cpu_is_exact(driving_dataset: Path) -> None:
    """`bench device` against the CPU itself: the same seed and minibatches leave no difference
    at all, so a difference on a GPU is the device's (what scripts/gpu-check reads)."""
    from didrive.platform.bench.device import run_device_bench

    report = run_device_bench("cpu", driving_dataset, updates=3, batch_sizes=(16,),
                              speed_steps=1, algorithms=("td3_bc", "iql"))
    assert report["passed"]
    for result in report["algorithms"].values():
        assert result["action_max_error"] == 0.0
        errors = result["loss_relative_error"]
        assert errors and set(errors.values()) == {0.0}
        assert result["updates_per_s"]["16"]["device"] > 0
