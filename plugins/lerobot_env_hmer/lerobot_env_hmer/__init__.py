"""Imported by LeRobot's plugin discovery: registers the env type ``hmer`` (``hmer_data.lerobot.config``)."""

from hmer_data.lerobot.config import HmerEnv  # noqa: F401  (registration happens on import)
