"""The Skill interface shared by rule-based and learned experts, and the pipeline that feeds both.

The FSM only ever calls ``reset(goal)``, ``act(obs)`` and (during its own recovery motions)
``observe(obs)``; it does not know whether a skill is a heuristic or a network. Every skill runs
its expert's observation pipeline (``planner.pipeline``) on the env observation and acts on the
resulting record, which is also what the datasets store (``skill.record`` after each call).

A skill's decision is its action and, for nav and pick, its manoeuvre (``skill.manoeuvre`` after
each ``act``). The skill feeds the manoeuvre back to its pipeline, whose next record carries it as
``observation.previous_manoeuvre``: the previous decision of whichever controller acted, never one
the pipeline computes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

import numpy as np

from hmer_data.envs.layout import Pose2D
from hmer_data.keys import NO_MANOEUVRE, Expert
from hmer_data.planner.pipeline import make_pipeline
from hmer_data.planner.status import SkillStatus  # noqa: F401  (part of the Skill interface; named here too)


@runtime_checkable
class Skill(Protocol):
    expert: Expert
    status: SkillStatus
    record: dict[str, np.ndarray]
    manoeuvre: int

    def reset(self, goal: Pose2D | None) -> None: ...

    def observe(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


class PipelineSkill(ABC):
    """A skill fed by its expert's pipeline: subclasses say what to do with a record (``decide``)."""

    expert: Expert
    give_up_s: float = 60.0

    def __init__(self, expert: Expert, env_cfg, give_up_s: float | None = None):
        self.expert, self.env_cfg = Expert(expert), env_cfg
        self.pipeline = make_pipeline(self.expert, env_cfg)
        self.dt = 1.0 / env_cfg.control_hz
        if give_up_s is not None:
            self.give_up_s = give_up_s
        self.record: dict[str, np.ndarray] = {}
        self.reset(None)

    def reset(self, goal: Pose2D | None) -> None:
        self.goal = goal
        self.status = SkillStatus()
        self.elapsed = 0.0
        self.manoeuvre = NO_MANOEUVRE  # the manoeuvre of the last decision (none yet)
        self.pipeline.reset(goal)

    def observe(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run the pipeline on one observation without acting (the planner's recovery steps)."""
        self.record = self.pipeline.update(obs)
        return self.record

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        rec = self.observe(obs)
        self.elapsed += self.dt
        action, manoeuvre, status = self.decide(rec)
        if not (status.done or status.failed) and self.elapsed > self.give_up_s:
            status = SkillStatus(failed=True, reason=f"{self.expert.value}_timeout")
        self.status = status
        self.manoeuvre = manoeuvre
        if manoeuvre != NO_MANOEUVRE:
            self.pipeline.decided(manoeuvre)
        return action

    @abstractmethod
    def decide(self, record: dict[str, np.ndarray]) -> tuple[np.ndarray, int, SkillStatus]:
        """The action and the manoeuvre (``NO_MANOEUVRE`` if none) on one record, and whether the sub-task is done or has failed."""
