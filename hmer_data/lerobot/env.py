"""The forklift warehouse as LeRobot's rollout sees an env: one task, the expert's record as observation.

``lerobot-eval`` steps a gymnasium vector env, turns each observation dict into policy inputs with
``lerobot.envs.utils.preprocess_observation`` and reads ``info["is_success"]``,
``_max_episode_steps`` and ``task_description``. That function maps ``agent_pos`` to
``observation.state``, ``pixels/<name>`` to ``observation.images.<name>`` (uint8 HWC to float CHW
in [0, 1], as ``LeRobotDataset`` returns images), ``environment_state`` to
``observation.environment_state`` and any other key ``k`` to ``observation.k``. So this env names
its observations such that the policy receives exactly the keys and values of our datasets:

- ``nav``, ``pick``, ``place``: the expert's record (``planner.pipeline``, the phase dataset's
  columns, ``observation.environment_state`` included), from that expert's sub-task reset
  (``eval.subtasks``);
- ``full``: the env's raw observation with the fork camera at every step (``full`` /
  ``full_images``), from the dock.

An episode succeeds as ``python -m hmer_data.eval.subtasks`` judges its sub-task
(``eval.subtasks.subtask_outcome``); ``full`` and ``place`` end on the env's own success, and ``nav``
and ``pick`` end here when theirs is reached (a LeRobot policy never says it is finished: a
navigator is done when it stands at the goal pose). ``info["is_success"]`` is that success on every
step. The reward is the acting expert's (``info["rewards"]``; the env's task reward for ``full``).

Seeds: ``reset(seed=i)`` starts scenario ``i`` of the split: ``seeds.tuning_seeds(1, offset=i)`` by
default, ``seeds.evaluation_seeds(1, offset=i)`` with ``split="evaluation"``. The default is tuning
because ``lerobot-train`` evaluates its policy in the env while it trains (``--eval_freq``): a run
may look at those scenarios and be chosen by them, so they must not be the ones results are
reported on. Reporting asks for the evaluation split by name: ``lerobot-eval --env.split=evaluation
--seed=0 --eval.n_episodes=N`` runs the same N scenarios as our evaluation. A seed past the split's
range is refused (``ValueError`` naming the range).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hmer_data.collect.features import TASK_STRINGS
from hmer_data.envs.forklift_env import ForkliftWarehouseEnv
from hmer_data.eval.subtasks import MAX_STEPS, subtask_goal, subtask_outcome
from hmer_data.keys import (
    OBS_ENV_STATE,
    OBS_IMAGE_FRONT,
    OBS_STATE,
    STATE_NAMES,
    Expert,
    index,
)
from hmer_data.planner.pipeline import make_pipeline
from hmer_data.planner.runner import skill_obs
from hmer_data.planner.skill import SkillStatus
from hmer_data.policies.learned import LearnedSkillConfig
from hmer_data.policies.policy import FLAT, INPUTS
from hmer_data.records import ENV_STATE_KEYS, RECORD_KEYS, environment_state
from hmer_data.seeds import evaluation_seeds, tuning_seeds

LEROBOT_TASKS = ("nav", "pick", "place", "full")
SPLITS = {"evaluation": evaluation_seeds, "tuning": tuning_seeds}
DEFAULT_SPLIT = "tuning"  # safe for lerobot-train's evaluation while it trains (module docstring)
FULL_STEPS = 2400  # the env's own truncation (EnvConfig.max_episode_steps)
_V = index(STATE_NAMES, "v")

# Our feature keys under the names preprocess_observation maps back onto them (module docstring).
AGENT_POS, PIXELS, ENV_STATE = "agent_pos", "pixels", "environment_state"
FULL_KEYS: dict[str, tuple[int, ...]] = INPUTS[FLAT]  # the raw observations of full, as our Flat policy reads them


def input_keys(task: str) -> dict[str, tuple[int, ...]]:
    """Our feature keys a policy receives in ``task`` and their shapes (environment_state included for the experts)."""
    if task not in LEROBOT_TASKS:
        raise ValueError(f"task must be one of {', '.join(LEROBOT_TASKS)}, got {task!r}")
    if task == "full":
        return dict(FULL_KEYS)
    keys = dict(RECORD_KEYS[Expert(task)])
    keys[OBS_ENV_STATE] = (sum(int(np.prod(RECORD_KEYS[Expert(task)][k])) for k in ENV_STATE_KEYS[Expert(task)]),)
    return keys


def env_key(key: str) -> str:
    """The observation name under which ``key`` reaches a LeRobot policy as ``key`` (``pixels/front`` for an image)."""
    if key == OBS_STATE:
        return AGENT_POS
    if key == OBS_ENV_STATE:
        return ENV_STATE
    if key.startswith("observation.images."):
        return f"{PIXELS}/{key.removeprefix('observation.images.')}"
    return key.removeprefix("observation.")


def lerobot_observation(values: dict[str, np.ndarray], keys: dict[str, tuple[int, ...]]) -> dict[str, Any]:
    """Our observation (or record) under LeRobot's rollout names; images nested under ``pixels``."""
    out: dict[str, Any] = {}
    for k in keys:
        name = env_key(k)
        if name.startswith(f"{PIXELS}/"):
            out.setdefault(PIXELS, {})[name.split("/", 1)[1]] = np.asarray(values[k], dtype=np.uint8)
        else:
            out[name] = np.asarray(values[k], dtype=np.float32)
    return out


def _space(keys: dict[str, tuple[int, ...]]) -> spaces.Dict:
    out: dict[str, Any] = {}
    for k, shape in keys.items():
        name = env_key(k)
        if name.startswith(f"{PIXELS}/"):
            out.setdefault(PIXELS, {})[name.split("/", 1)[1]] = spaces.Box(0, 255, shape, np.uint8)
        else:
            out[name] = spaces.Box(-np.inf, np.inf, shape, np.float32)
    return spaces.Dict({k: spaces.Dict(v) if isinstance(v, dict) else v for k, v in out.items()})


class HmerLeRobotEnv(gym.Env):
    """One task of ``hmer/ForkliftWarehouse-v0`` with LeRobot's observation names (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "pick", episode_length: int | None = None, split: str = DEFAULT_SPLIT, render_size: tuple[int, int] = (240, 320)):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
        self.keys = input_keys(task)
        self.task = task
        self.task_description = TASK_STRINGS[task]
        self.split = split
        self._max_episode_steps = int(episode_length or (FULL_STEPS if task == "full" else MAX_STEPS[task]))
        if self._max_episode_steps <= 0:
            raise ValueError("episode_length must be positive")
        self.base = ForkliftWarehouseEnv(
            camera=OBS_IMAGE_FRONT in self.keys, camera_always=task == "full", max_episode_steps=max(self._max_episode_steps, FULL_STEPS)
        )
        self.pipeline = None if task == "full" else make_pipeline(Expert(task), self.base.cfg)
        self.observation_space = _space(self.keys)
        self.action_space = self.base.action_space
        self.render_mode = "rgb_array"
        self.render_size = render_size
        self._view = None
        self._steps = 0
        self.base_info: dict[str, Any] = {}  # the env's full info of the last step, for checks and replay

    def _observe(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> dict[str, Any]:
        if self.pipeline is None:
            return lerobot_observation(obs, self.keys)
        record = self.pipeline.update(skill_obs(obs, info))
        record = {**record, OBS_ENV_STATE: environment_state(Expert(self.task), record)}
        return lerobot_observation(record, self.keys)

    def success(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> bool:
        """Our success of the episode so far (``eval.subtasks.subtask_outcome``; the env's own for ``full``)."""
        if self.task == "full":
            return bool(info["is_success"])
        stopped = abs(float(obs[OBS_STATE][_V])) < LearnedSkillConfig().nav_stop_speed
        return bool(subtask_outcome(self.task, SkillStatus(done=stopped), info)["success"])

    def _info(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> dict[str, Any]:
        self.base_info = info
        return {
            "is_success": self.success(obs, info),
            "collision": bool(info["collision"]),
            "failure_reason": str(info["failure_reason"]),
            "stage": str(info["stage"]),
            "scenario_seed": self.scenario_seed,
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # ``options`` carries LeRobot's own flags (a new rollout); the task is this env's.
        self.scenario_seed = -1 if seed is None else int(SPLITS[self.split](1, offset=int(seed))[0])
        obs, info = self.base.reset(seed=None if seed is None else self.scenario_seed, options=None if self.task == "full" else {"task": self.task})
        if self.pipeline is not None:
            self.pipeline.reset(subtask_goal(self.task, info))
            self.base.request_camera(self.task == "pick")
        self._steps = 0
        return self._observe(obs, info), self._info(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.base.step(action)
        self._steps += 1
        out = self._info(obs, info)
        if self.task != "full":
            reward = float(info["rewards"][self.task])
        terminated = bool(terminated or out["is_success"])
        truncated = bool(not terminated and (truncated or self._steps >= self._max_episode_steps))
        return self._observe(obs, info), float(reward), terminated, truncated, out

    def render(self) -> np.ndarray:
        """The warehouse from above (the env's overview camera), small: LeRobot's eval writes its first episodes as videos."""
        if self._view is None:
            from hmer_data.envs.sensors import FrontCamera

            self._view = FrontCamera(self.base.physics, camera="overview", shape=(*self.render_size, 3))
        return self._view.render()

    def close(self) -> None:
        self.base.close()
        if self._view is not None:
            self._view.close()


def make_env(task: str, episode_length: int | None, split: str, freeze: bool = True) -> gym.Env:
    """One env; with ``freeze`` it replays its last step once its episode has ended instead of simulating a new one.

    LeRobot's rollout keeps stepping every env of a batch until the slowest one ends, and the vector
    env resets a finished one at once: frozen, a finished env costs nothing (LeRobot's own wrapper).
    """
    env: gym.Env = HmerLeRobotEnv(task, episode_length, split)
    if freeze:
        from lerobot.envs.utils import FreezeAfterEpisodeEnd

        env = FreezeAfterEpisodeEnd(env)
    return env


def env_factory(task: str, episode_length: int | None, split: str):
    """A picklable factory for vector envs (an async vector env builds each env in its own process)."""
    return partial(make_env, task, episode_length, split)
