"""Headless episode videos (GIF via Pillow) of any policy on any map.

highway-env renders through pygame; with SDL_VIDEODRIVER=dummy highway-env 1.12 gives black
frames, so the env renders offscreen (offscreen_rendering=True) and no display is needed.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from didrive.platform.world.config import WorldConfig
from didrive.platform.world.env import DrivingEnv
from didrive.platform.world.policies import DrivingPolicy
from didrive.platform.world.rollout import EpisodeSummary, run_episode


def episode_frames(
    world: WorldConfig,
    policy: DrivingPolicy,
    seed: int,
    max_steps: int = 300,
    frame_every: int = 2,
) -> tuple[list[Image.Image], EpisodeSummary]:
    """Drive one episode (at most `max_steps`), keeping every `frame_every`-th rendered frame."""
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    # SDL complains on stderr when there is no runtime dir (headless machines, CI).
    os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.gettempdir())
    env = DrivingEnv(world, render_mode="rgb_array")
    frames: list[Image.Image] = []

    def capture(env: DrivingEnv) -> None:
        if env.episode_step % frame_every == 0 or env.done:
            frames.append(Image.fromarray(np.asarray(env.render())))

    try:
        summary = run_episode(env, policy, seed, max_steps=max_steps, on_step=capture)
    finally:
        env.close()
    return frames, summary


def save_gif(frames: list[Image.Image], path: Path, world: WorldConfig, frame_every: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    duration_ms = int(1000 * frame_every / world.policy_frequency)
    frames[0].save(
        path, save_all=True, append_images=frames[1:], duration=duration_ms, loop=0, optimize=True
    )


def record_episode(
    world: WorldConfig,
    policy: DrivingPolicy,
    seed: int,
    path: Path,
    max_steps: int = 300,
    frame_every: int = 2,
) -> EpisodeSummary:
    """Drive one episode (at most `max_steps`) and write every `frame_every`-th frame to a GIF."""
    frames, summary = episode_frames(world, policy, seed, max_steps, frame_every)
    save_gif(frames, path, world, frame_every)
    return summary


def record_side_by_side(
    world: WorldConfig,
    policies: list[tuple[str, DrivingPolicy]],
    seed: int,
    path: Path,
    max_steps: int = 300,
    frame_every: int = 2,
) -> list[EpisodeSummary]:
    """Several policies on the same episode seed, one labelled panel each, in one GIF.

    A policy whose episode ends early keeps showing its last frame (the crash stays visible).
    """
    runs = [episode_frames(world, policy, seed, max_steps, frame_every) for _, policy in policies]
    length = max(len(frames) for frames, _ in runs)
    width, height = runs[0][0][0].size
    combined = []
    for index in range(length):
        canvas = Image.new("RGB", (width * len(runs), height), "white")
        for panel, ((label, _), (frames, summary)) in enumerate(zip(policies, runs, strict=True)):
            canvas.paste(frames[min(index, len(frames) - 1)], (panel * width, 0))
            ended = index >= len(frames) - 1 and summary.steps < max_steps
            text = f"{label}" + (" (crashed)" if ended and summary.crashed else "")
            text += " (off-road)" if ended and summary.offroad else ""
            ImageDraw.Draw(canvas).text((panel * width + 8, 8), text, fill=(0, 0, 0))
        combined.append(canvas)
    save_gif(combined, path, world, frame_every)
    return [summary for _, summary in runs]
