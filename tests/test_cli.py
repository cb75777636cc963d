"""The `didrive` entry point: subcommands, bench JSON convention, videos, clear errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from didrive.platform.cli import main

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    script = shutil.which("didrive", path=str(Path(sys.executable).parent))
    command = [script] if script else [sys.executable, "-m", "didrive.platform.cli"]
    return subprocess.run([*command, *args], capture_output=True, text=True, cwd=REPO)


def test_help_lists_the_subcommands() -> None:
    result = run_cli("--help")
    assert result.returncode == 0
    for name in ("demo", "video", "world", "bench"):
        assert name in result.stdout


def test_world_info_reports_layout_and_maps(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["world", "info"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["observation_dim"] == 307
    assert payload["observation_layout"]["lidar"] == [11, 251]
    assert set(payload["maps"]) == {"town03", "town05"}


def test_bench_sim_json_is_the_last_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sim", "--steps", "15", "--vehicles", "20", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    payload = json.loads(lines[-1])
    assert payload["identical"] is True
    assert {"speedup_at_20", "full_steps_per_s_at_20", "cells"} <= set(payload)
    assert len(payload["cells"]) == 2 and all(c["steps"] == 15 for c in payload["cells"])
    assert any("town05" in line for line in lines[:-1])


def test_video_writes_a_gif_with_real_frames(tmp_path: Path) -> None:
    out = tmp_path / "clip.gif"
    code = main(
        ["video", "--map", "town05", "--vehicles", "20", "--steps", "12", "--out", str(out)]
    )
    assert code == 0
    gif = Image.open(out)
    assert gif.n_frames >= 6
    gif.seek(gif.n_frames // 2)
    pixels = np.asarray(gif.convert("RGB"), dtype=float)
    assert pixels.std() > 10.0  # not a blank (e.g. black) frame


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["video", "--map", "nowhere"], "map"),
        (["video", "--vehicles", "0"], "vehicles"),
        (["video", "--policy", "psychic"], "policy"),
        (["bench", "sim", "--vehicles", "ten"], "--vehicles"),
    ],
)
def test_bad_arguments_get_one_clear_line(args: list[str], message: str) -> None:
    result = run_cli(*args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_train_flags_are_the_train_config_fields_with_its_defaults() -> None:
    """Every TrainConfig field has a `didrive train` flag (or one of another shape), and each
    flag's default is the dataclass's: a setting is defined once."""
    import dataclasses

    from didrive.platform.cli import build_parser
    from didrive.platform.commands.train import NOT_FLAGS, train_flags
    from didrive.platform.train import TrainConfig

    names = {f.name for f in dataclasses.fields(TrainConfig)}
    assert set(train_flags()) | set(NOT_FLAGS) == names
    args = build_parser().parse_args(["train", "--algo", "iql"])
    for field in dataclasses.fields(TrainConfig):
        if field.name in train_flags():
            assert getattr(args, field.name) == field.default, field.name
    assert build_parser().parse_args(["train", "--algo", "iql", "--compile"]).compile is True
