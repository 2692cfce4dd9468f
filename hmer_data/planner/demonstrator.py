"""The demonstrator: the rule-based experts as functions of their expert's record.

``demonstrator_decision(expert, observation)`` is what the demonstrator does on one record of an
expert's phase dataset (``observation`` maps each ``observation.*`` key of that dataset to one
frame's array): its action ``[4]`` and, for nav and pick, its manoeuvre (the class index stored in
the dataset's ``manoeuvre`` column; ``NO_MANOEUVRE`` for place). ``demonstrator_action`` and
``demonstrator_manoeuvre`` are its two halves. It holds no state: the previous manoeuvre, its only
memory of its own decisions, arrives in the record (``observation.previous_manoeuvre``), fed back
by whichever controller acted. The live demonstrator calls it on the float32 record the pipeline
produced, so live and replayed decisions agree bit for bit. That is what lets the demonstrator
label any state a learner reaches, given the learner's own previous manoeuvre.
"""

from __future__ import annotations

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.keys import NO_MANOEUVRE, Expert
from hmer_data.planner.nav import nav_decision, nav_status
from hmer_data.planner.pick import pick_decision, pick_status
from hmer_data.planner.place import place_action, place_status
from hmer_data.planner.skill import PipelineSkill, SkillStatus

V0 = EnvConfig()


def _place_decision(rec: dict[str, np.ndarray], env_cfg: EnvConfig) -> tuple[np.ndarray, int]:
    return place_action(rec, env_cfg), NO_MANOEUVRE


_DECISION = {Expert.NAV: nav_decision, Expert.PICK: pick_decision, Expert.PLACE: _place_decision}
_STATUS = {Expert.NAV: nav_status, Expert.PICK: pick_status, Expert.PLACE: place_status}


def _expert(expert: str | Expert) -> Expert:
    try:
        return Expert(expert)
    except ValueError:
        raise ValueError(f"expert must be one of {[e.value for e in Expert]}, got {expert!r}") from None


def demonstrator_decision(expert: str | Expert, observation: dict[str, np.ndarray], env_cfg: EnvConfig = V0) -> tuple[np.ndarray, int]:
    """The demonstrator's action [4] (float32, in [-1, 1]) and manoeuvre on one record of ``expert``'s phase dataset."""
    return _DECISION[_expert(expert)](observation, env_cfg)


def demonstrator_action(expert: str | Expert, observation: dict[str, np.ndarray], env_cfg: EnvConfig = V0) -> np.ndarray:
    """The demonstrator's action [4] on one record (``demonstrator_decision``'s first half)."""
    return demonstrator_decision(expert, observation, env_cfg)[0]


def demonstrator_manoeuvre(expert: str | Expert, observation: dict[str, np.ndarray], env_cfg: EnvConfig = V0) -> int:
    """The demonstrator's manoeuvre on one record, ``NO_MANOEUVRE`` for place (``demonstrator_decision``'s second half)."""
    return demonstrator_decision(expert, observation, env_cfg)[1]


def demonstrator_status(expert: str | Expert, observation: dict[str, np.ndarray]) -> SkillStatus:
    """Whether the demonstrator's sub-task is done (or has failed) on this record."""
    return _STATUS[_expert(expert)](observation)


class DemonstratorSkill(PipelineSkill):
    """A rule-based expert as a Skill: its pipeline, then ``demonstrator_action`` on the record."""

    GIVE_UP_S = {Expert.NAV: 60.0, Expert.PICK: 60.0, Expert.PLACE: 80.0}

    def __init__(self, expert: str | Expert, env_cfg: EnvConfig):
        e = _expert(expert)
        super().__init__(e, env_cfg, self.GIVE_UP_S[e])

    def decide(self, record: dict[str, np.ndarray]) -> tuple[np.ndarray, int, SkillStatus]:
        action, manoeuvre = demonstrator_decision(self.expert, record, self.env_cfg)
        return action, manoeuvre, demonstrator_status(self.expert, record)
