"""Checkpoints: weights_only round trip, and every wrong file refused with one clear message."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from didrive.algorithms.base import Spec
from didrive.algorithms.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.data.layout import OBS_DIM

FAST = "td3_bc"


@pytest.fixture
def checkpoint(tmp_path: Path) -> Path:
    algorithm = make_algorithm(FAST, Spec(OBS_DIM, 2), make_config(FAST, {"batch_size": 8}))
    return save_checkpoint(tmp_path / "c.pt", algorithm, step=5, meta={"seed": 0})


def test_loads_with_weights_only(checkpoint: Path) -> None:
    payload = torch.load(checkpoint, weights_only=True)
    assert payload["algorithm"] == FAST
    assert payload["config"]["batch_size"] == 8
    assert load_checkpoint(checkpoint).step == 5


def _rewrite(path: Path, **changes: object) -> None:
    payload = torch.load(path, weights_only=True)
    payload.update(changes)
    torch.save(payload, path)


def test_truncated_file(checkpoint: Path) -> None:
    data = checkpoint.read_bytes()
    checkpoint.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"c\.pt: not a readable checkpoint"):
        load_checkpoint(checkpoint)


def test_not_a_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(CheckpointError, match="not a DiDrive checkpoint"):
        load_checkpoint(path)
    path.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_another_format_version(checkpoint: Path) -> None:
    _rewrite(checkpoint, version=99)
    with pytest.raises(CheckpointError, match="format version 99"):
        read_checkpoint(checkpoint)


def test_another_algorithm_is_refused(checkpoint: Path) -> None:
    with pytest.raises(CheckpointError, match="checkpoint of 'td3_bc', expected 'iql'"):
        load_checkpoint(checkpoint, expect_algorithm="iql")


def test_another_observation_layout_is_refused(checkpoint: Path) -> None:
    layout = {"ego": (0, 9), "rest": (9, OBS_DIM)}
    with pytest.raises(CheckpointError, match="observation layout"):
        load_checkpoint(checkpoint, expect_layout=layout)


def test_weights_that_do_not_fit_the_config(checkpoint: Path) -> None:
    payload = torch.load(checkpoint, weights_only=True)
    key = next(k for k in payload["state"]["nets"] if k.endswith("weight"))
    payload["state"]["nets"][key] = torch.zeros(3, 3)
    torch.save(payload, checkpoint)
    with pytest.raises(CheckpointError, match="weights do not fit 'td3_bc'"):
        load_checkpoint(checkpoint)


def test_unknown_config_key_in_checkpoint(checkpoint: Path) -> None:
    payload = torch.load(checkpoint, weights_only=True)
    payload["config"]["from_the_future"] = 1
    torch.save(payload, checkpoint)
    with pytest.raises(CheckpointError, match="from_the_future"):
        load_checkpoint(checkpoint)


@pytest.fixture
def didrive_checkpoint(tmp_path: Path) -> Path:
    small = {"critics": 2, "candidates": 4, "rhdif.hidden": 32, "rhdif.width": 16,
             "guidance.net.hidden": [16], "critic.hidden": [16], "value.hidden": [16]}
    algorithm = make_algorithm("didrive", Spec(OBS_DIM, 2), make_config("didrive", {}, small))
    return save_checkpoint(tmp_path / "d.pt", algorithm, step=1)


def test_acting_overrides_keep_the_weights(didrive_checkpoint: Path) -> None:
    """The sampler and the guidance scale change; the weights are the stored ones."""
    stored = load_checkpoint(didrive_checkpoint).algorithm
    fast = load_checkpoint(didrive_checkpoint, overrides=[
        "diffusion.sampler=ddim", "diffusion.sample_steps=5", "guidance_scale=2.0"]).algorithm
    assert fast.config.diffusion.sampler == "ddim" and fast.config.guidance_scale == 2.0
    assert stored.config.diffusion.sampler == "ddpm"
    for (name, a), (_, b) in zip(stored.nets.state_dict().items(),
                                 fast.nets.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, msg=name)
    obs = torch.randn(3, OBS_DIM)
    assert fast.act(obs).shape == (3, 2)


def test_overrides_that_change_the_weights_are_refused(didrive_checkpoint: Path) -> None:
    with pytest.raises(CheckpointError, match=r"overrides critics=3 change the shape"):
        load_checkpoint(didrive_checkpoint, overrides=["critics=3"])
    with pytest.raises(ValueError, match="no_such_field"):
        load_checkpoint(didrive_checkpoint, overrides=["no_such_field=1"])


def test_a_checkpoint_from_before_the_new_settings_acts_as_it_did(didrive_checkpoint: Path) -> None:
    """A DiDrive checkpoint written before `selection`, `dice_units` and the running Q scale
    existed (2d853c5) loads with the meaning it had: the critics' argmax and α in Q units."""
    payload = torch.load(didrive_checkpoint, weights_only=False)
    for key in ("selection", "dice_units"):
        del payload["config"][key]
    del payload["state"]["nets"]["q_scale.value"]
    torch.save(payload, didrive_checkpoint)
    loaded = load_checkpoint(didrive_checkpoint).algorithm
    assert loaded.config.selection == "mean" and loaded.config.dice_units == "absolute"
    assert float(loaded.nets["q_scale"].value) == 0.0
    assert loaded.act(torch.randn(2, OBS_DIM)).shape == (2, 2)
    fresh = make_algorithm("didrive", Spec(OBS_DIM, 2))
    assert fresh.config.selection == "first"  # new runs get the new defaults
