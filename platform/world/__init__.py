"""The driving world: two closed town maps on highway-env, registered as gymnasium ids.

Importing this package only registers the ids; highway-env loads when an env is made.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

ENV_IDS: dict[str, str] = {"town03": "DiDrive-Town03-v0", "town05": "DiDrive-Town05-v0"}
"""Gymnasium id of each map: town03 is the training map, town05 the unseen map."""

for _map_name, _env_id in ENV_IDS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="didrive.platform.world.env:DrivingEnv",
            kwargs={"map": _map_name},
            disable_env_checker=True,
        )
