"""A Stable-Baselines3-ready view of one sub-task: the baseline of PPO's throughput.

Stable-Baselines3's ``MultiInputPolicy`` keeps one encoder per observation key in a
``torch.nn.ModuleDict``, which refuses keys with dots, and the env's keys are the datasets' feature
names (``observation.lidar``). :class:`SB3SubtaskEnv` renames them (dots to underscores), resets
on the sub-task's starts with seeds of its own stream (``reset(seed=...)`` from a VecEnv is ignored,
so the runs are reproducible without SB3's seeding), rewards the sub-task's expert by its own
reward (``info["rewards"][expert]``) and truncates at the sub-task's step limit, as ``hmer-finetune``
does. Stable-Baselines3 is an optional extra (``pip install -e .[sb3]``); this module needs only
gymnasium.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from hmer_data.eval.subtasks import MAX_STEPS

SUBTASKS = ("nav", "pick", "place")


def sb3_key(key: str) -> str:
    """The observation key as ``MultiInputPolicy`` accepts it."""
    return key.replace(".", "_")


class SB3SubtaskEnv(gym.Env):
    """The forklift env on one sub-task's resets, its observation keys without dots."""

    metadata = {"render_modes": []}

    def __init__(self, task: str = "place", seed_start: int = 1_500_000, seed_stride: int = 1, seed_offset: int = 0):
        import hmer_data.envs  # noqa: F401 - registers the env (in a spawned worker)
        from hmer_data.finetune.rollout import make_env

        if task not in SUBTASKS:
            raise ValueError(f"task must be one of {', '.join(SUBTASKS)}, got {task!r}")
        self.task = task
        self.env = make_env(task)
        self.keys = tuple(self.env.observation_space.spaces)
        self.observation_space = gym.spaces.Dict({sb3_key(k): self.env.observation_space[k] for k in self.keys})
        self.action_space = self.env.action_space
        self._next_seed = seed_start + seed_offset
        self._stride = seed_stride
        self._steps = 0

    def _obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {sb3_key(k): obs[k] for k in self.keys}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        s = self._next_seed
        self._next_seed += self._stride
        self._steps = 0
        obs, info = self.env.reset(seed=s, options={"task": self.task})
        return self._obs(obs), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, _, term, trunc, info = self.env.step(np.asarray(action, np.float32))
        self._steps += 1
        reward = float(info["rewards"][self.task])
        return self._obs(obs), reward, bool(term), bool(trunc or self._steps >= MAX_STEPS[self.task]), info

    def close(self) -> None:
        self.env.close()
