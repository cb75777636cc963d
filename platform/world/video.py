"""Headless episode videos (GIF via Pillow) of any policy on any map.

highway-env renders through pygame; with SDL_VIDEODRIVER=dummy highway-env 1.12 gives black
frames, so the env renders offscreen (offscreen_rendering=True) and no display is needed.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from didrive.platform.world.config import WorldConfig
from didrive.platform.world.policies import DrivingPolicy
from didrive.platform.world.rollout import EpisodeSummary, run_episode


def record_episode(
    world: WorldConfig,
    policy: DrivingPolicy,
    seed: int,
    path: Path,
    max_steps: int = 300,
    frame_every: int = 2,
) -> EpisodeSummary:
    """Drive one episode (at most `max_steps`) and write every `frame_every`-th frame to a GIF."""
    from didrive.platform.world.env import DrivingEnv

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
    path.parent.mkdir(parents=True, exist_ok=True)
    duration_ms = int(1000 * frame_every / world.policy_frequency)
    frames[0].save(
        path, save_all=True, append_images=frames[1:], duration=duration_ms, loop=0, optimize=True
    )
    return summary
