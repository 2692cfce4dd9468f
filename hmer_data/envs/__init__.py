"""MuJoCo forklift warehouse environments (gymnasium)."""

from __future__ import annotations

import gymnasium as gym

from hmer_data.envs.forklift_env import ENV_ID, EnvConfig, ForkliftWarehouseEnv

__all__ = ["ENV_ID", "EnvConfig", "ForkliftWarehouseEnv", "register"]


def register() -> None:
    """Register ``hmer/ForkliftWarehouse-v0`` with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="hmer_data.envs.forklift_env:ForkliftWarehouseEnv", disable_env_checker=True)


register()
