"""The Skill interface shared by rule-based and learned experts, and each expert's input.

The FSM only ever calls ``reset(goal)`` and ``act(obs)``; it does not know whether a skill is a
heuristic or a network. Each expert reads its own input, built by one function per expert from
the env observation; datasets record exactly that input.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from hmer_data.envs.layout import Pose2D
from hmer_data.keys import OBS_GOAL, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_POSE_ERROR, OBS_STATE, STATE_NAMES, Expert, index


@dataclass
class SkillStatus:
    """What a skill says about itself after ``act``: finished, failed (and why)."""

    done: bool = False
    failed: bool = False
    reason: str = ""


@runtime_checkable
class Skill(Protocol):
    expert: Expert
    status: SkillStatus

    def reset(self, goal: Pose2D | None) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


# Pick sees its camera plus these ego entries (fork height, v, omega, clamp).
PICK_STATE = tuple(index(STATE_NAMES, n) for n in ("fork_height", "v", "omega", "clamp"))


def nav_input(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Navigation expert: LiDAR scan, goal in the body frame, ego state."""
    return {OBS_LIDAR: obs[OBS_LIDAR], OBS_GOAL: obs[OBS_GOAL], OBS_STATE: obs[OBS_STATE]}


def pick_input(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Picking expert: the fork camera image and fork height, v, omega, clamp."""
    return {OBS_IMAGE_FRONT: obs[OBS_IMAGE_FRONT], OBS_STATE: obs[OBS_STATE][list(PICK_STATE)]}


def place_input(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Placing expert: the perceived pose error of the load and the ego state."""
    return {OBS_POSE_ERROR: obs[OBS_POSE_ERROR], OBS_STATE: obs[OBS_STATE]}


EXPERT_INPUTS = {Expert.NAV: nav_input, Expert.PICK: pick_input, Expert.PLACE: place_input}
