"""The demonstrator: the rule-based experts as functions of their expert's record.

``demonstrator_action(expert, observation)`` is the action the demonstrator takes on one record of
an expert's phase dataset (``observation`` maps each ``observation.*`` key of that dataset to one
frame's array). It holds no state; the live demonstrator calls it on the float32 record the
pipeline produced, so live and replayed decisions agree bit for bit. That is what lets the
demonstrator label any state a learner reaches.
"""

from __future__ import annotations

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.keys import Expert
from hmer_data.planner.nav import nav_action, nav_status
from hmer_data.planner.pick import pick_action, pick_status
from hmer_data.planner.place import place_action, place_status
from hmer_data.planner.skill import PipelineSkill, SkillStatus

V0 = EnvConfig()
_ACTION = {Expert.NAV: nav_action, Expert.PICK: pick_action, Expert.PLACE: place_action}
_STATUS = {Expert.NAV: nav_status, Expert.PICK: pick_status, Expert.PLACE: place_status}


def _expert(expert: str | Expert) -> Expert:
    try:
        return Expert(expert)
    except ValueError:
        raise ValueError(f"expert must be one of {[e.value for e in Expert]}, got {expert!r}") from None


def demonstrator_action(expert: str | Expert, observation: dict[str, np.ndarray], env_cfg: EnvConfig = V0) -> np.ndarray:
    """The demonstrator's action [4] (float32, in [-1, 1]) on one record of ``expert``'s phase dataset."""
    return _ACTION[_expert(expert)](observation, env_cfg)


def demonstrator_status(expert: str | Expert, observation: dict[str, np.ndarray]) -> SkillStatus:
    """Whether the demonstrator's sub-task is done (or has failed) on this record."""
    return _STATUS[_expert(expert)](observation)


class DemonstratorSkill(PipelineSkill):
    """A rule-based expert as a Skill: its pipeline, then ``demonstrator_action`` on the record."""

    GIVE_UP_S = {Expert.NAV: 60.0, Expert.PICK: 60.0, Expert.PLACE: 80.0}

    def __init__(self, expert: str | Expert, env_cfg: EnvConfig):
        e = _expert(expert)
        super().__init__(e, env_cfg, self.GIVE_UP_S[e])

    def decide(self, record: dict[str, np.ndarray]) -> tuple[np.ndarray, SkillStatus]:
        return demonstrator_action(self.expert, record, self.env_cfg), demonstrator_status(self.expert, record)
