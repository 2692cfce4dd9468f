"""``hmer-collect``: rule-based demonstrations as LeRobot v3.0 datasets (nav, pick, place, full).

Workers record trajectories (:mod:`.recorder`), write them as shards of LeRobot datasets that are
committed atomically (:mod:`.shards`, :mod:`.writer`, :mod:`.worker`), and the shards are merged
(:mod:`.merge`, by :mod:`.run`: ``collect(cfg)``). :mod:`.render` adds images
by re-simulation (``render(cfg)``), :mod:`.push` uploads to the Hub (``push(cfg)``). Feature
schemas and tag codes: :mod:`.features`.
"""

from __future__ import annotations

from hmer_data.collect.config import CollectConfig, ConfigError, PushConfig, RenderConfig

__all__ = ["CollectConfig", "ConfigError", "PushConfig", "RenderConfig"]
