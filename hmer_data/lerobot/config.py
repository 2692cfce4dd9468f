"""``--env.type=hmer``: the forklift warehouse as a LeRobot env config (registered on import).

LeRobot parses ``--env.*`` into a registered ``EnvConfig`` subclass, builds the vector env with its
``create_envs`` and, for a policy made from the env rather than a dataset, reads its ``features``
(our keys under the env's observation names) and ``features_map`` (those names onto our keys).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from hmer_data.keys import ACTION, ACTION_NAMES, OBS_ENV_STATE
from hmer_data.lerobot.env import DEFAULT_SPLIT, LEROBOT_TASKS, SPLITS, env_factory, env_key, input_keys
from hmer_data.quiet import quiet_video_backend_probe

ENV_TYPE = "hmer"
quiet_video_backend_probe()  # lerobot-train's dataset config probes for a video decoder after plugins load


def _feature_type(key: str) -> FeatureType:
    if key.startswith("observation.images."):
        return FeatureType.VISUAL
    return FeatureType.ENV if key == OBS_ENV_STATE else FeatureType.STATE


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class HmerEnv(EnvConfig):
    """hmer/ForkliftWarehouse-v0 for lerobot-eval: one expert's sub-task (nav, pick, place) or the full task."""

    task: str | None = "pick"
    fps: int = 10
    episode_length: int | None = None  # default: 900 steps for a sub-task (as our sub-task evaluation), 2400 for full
    split: str = DEFAULT_SPLIT
    """reset(seed=i) starts scenario i of our tuning seeds (the default: lerobot-train's evaluation while it trains must
    not see the scenarios results are reported on) or, with --env.split=evaluation, of our evaluation seeds (for reporting)."""
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.task not in LEROBOT_TASKS:
            raise ValueError(f"--env.task must be one of {', '.join(LEROBOT_TASKS)}, got {self.task!r}")
        if self.split not in SPLITS:
            raise ValueError(f"--env.split must be one of {', '.join(SPLITS)}, got {self.split!r}")
        if self.episode_length is not None and self.episode_length <= 0:
            raise ValueError(f"--env.episode_length must be positive, got {self.episode_length}")
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(len(ACTION_NAMES),))}
        self.features_map = {ACTION: ACTION}
        for key, shape in input_keys(self.task).items():
            self.features[env_key(key)] = PolicyFeature(type=_feature_type(key), shape=tuple(shape))
            self.features_map[env_key(key)] = key

    @property
    def gym_kwargs(self) -> dict:
        return {"task": self.task, "episode_length": self.episode_length, "split": self.split}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        # Built here rather than through gym.make(f"gym_{type}/{task}"): no gym_hmer package to import.
        fns = [env_factory(self.task, self.episode_length, self.split) for _ in range(n_envs)]
        mode = gym.vector.AutoresetMode.SAME_STEP
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=mode)
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
        return {f"{ENV_TYPE}_{self.task}": {0: vec}}
