"""Our env and datasets in LeRobot's own tools: ``lerobot-eval --env.type=hmer`` and ``lerobot-train``.

Importing this package registers the env type ``hmer`` with LeRobot (``config.HmerEnv``). LeRobot's
scripts import it through the ``lerobot_env_hmer`` distribution (``plugins/lerobot_env_hmer``), or
with ``--env.discover_packages_path=hmer_data.lerobot``.
"""

from __future__ import annotations

import hmer_data  # noqa: F401  (headless rendering, before mujoco is imported)
from hmer_data.lerobot.config import HmerEnv
from hmer_data.lerobot.quiet import quiet_video_backend_probe

quiet_video_backend_probe()

__all__ = ["HmerEnv"]
