"""The Semantic Task Planner: a deterministic finite-state machine over the env's predicates.

It activates one expert at a time, ends it by its termination condition and recovers from
failures with bounded, counted retries:

=============  ===========================================  ==========================================
state          active expert (goal)                         leaves to
=============  ===========================================  ==========================================
NAV_TO_PICK    nav (pick-zone approach pose)                PICK when nav is done; NAV_TO_SLOT if the
                                                            load is already on board
PICK           pick (camera on)                             NAV_TO_SLOT when lifted and clamped;
                                                            BACKOFF -> PICK when the pick fails
NAV_TO_SLOT    nav (slot approach pose)                     PLACE when nav is done; BACKOFF -> PICK if
                                                            the load was dropped
PLACE          place                                        DONE on release in tolerance; NAV_TO_SLOT
                                                            (lifted, backed off) when misaligned;
                                                            PICK when released out of tolerance;
                                                            BACKOFF -> PICK if dropped
BACKOFF        the expert being recovered                   the recovery's next state
=============  ===========================================  ==========================================

Sequential mode (the paper's Rule-Based row) runs NAV_TO_PICK -> PICK -> NAV_TO_SLOT -> PLACE in that
order, each until its skill says it is done or failed, with no predicate checks and no recovery.
The planner never reads the cargo's pose; it reads predicates, the stage and the task's targets.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.envs.layout import Pose2D
from hmer_data.keys import NO_MANOEUVRE, OBS_STATE, STATE_NAMES, Expert, Stage, index
from hmer_data.planner import motion
from hmer_data.planner.skill import Skill, SkillStatus

_V = index(STATE_NAMES, "v")
_H = index(STATE_NAMES, "fork_height")


class FsmState(StrEnum):
    NAV_TO_PICK = "nav_to_pick"
    PICK = "pick"
    NAV_TO_SLOT = "nav_to_slot"
    PLACE = "place"
    BACKOFF = "backoff"
    DONE = "done"
    ABANDONED = "abandoned"


EXPERT_OF_STATE = {
    FsmState.NAV_TO_PICK: Expert.NAV,
    FsmState.PICK: Expert.PICK,
    FsmState.NAV_TO_SLOT: Expert.NAV,
    FsmState.PLACE: Expert.PLACE,
}
SEQUENCE = (FsmState.NAV_TO_PICK, FsmState.PICK, FsmState.NAV_TO_SLOT, FsmState.PLACE)


class BackOff:
    """Recovery motion: back up a distance, with the load kept on raised forks or left behind."""

    def __init__(self, env_cfg: EnvConfig, expert: Expert, distance: float, keep_load: bool):
        self.env_cfg, self.expert, self.distance, self.keep_load = env_cfg, expert, distance, keep_load
        self.status = SkillStatus()
        self.travel = 0.0
        self.t = 0.0

    def reset(self, goal: Pose2D | None) -> None:
        self.status, self.travel, self.t = SkillStatus(), 0.0, 0.0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        dt = 1.0 / self.env_cfg.control_hz
        self.t += dt
        self.travel += float(obs[OBS_STATE][_V]) * dt
        clamp = 1.0 if self.keep_load else -1.0
        if self.travel <= -self.distance or self.t > 20.0:
            self.status = SkillStatus(done=True)
            return motion.action(self.env_cfg, clamp=clamp)
        h = float(obs[OBS_STATE][_H])
        if self.keep_load:
            h_dot = self.env_cfg.h_dot_max if h < 0.14 else 0.0
        else:
            h_dot = -self.env_cfg.h_dot_max if h > 0.01 else 0.0
        return motion.action(self.env_cfg, v=-0.4, h_dot=h_dot, clamp=clamp)


@dataclass
class PlannerConfig:
    """How the planner runs its experts."""

    mode: str = "fsm"  # "fsm" (recovery) or "sequential" (fixed order, no recovery)
    max_retries: int = 5  # recoveries of all kinds per episode, then the planner gives up
    backoff_m: float = 1.2
    backoff_from_slot_m: float = 2.3  # a misaligned load must leave the bay before turning

    def __post_init__(self) -> None:
        if self.mode not in ("fsm", "sequential"):
            raise ValueError(f"mode must be 'fsm' or 'sequential', got {self.mode!r}")


@dataclass
class PlannerLog:
    """What happened in an episode, as the planner saw it."""

    events: list[tuple[float, str]] = field(default_factory=list)
    retries: Counter = field(default_factory=Counter)
    last_state: str = ""  # the last working state (not done/abandoned)
    last_failure: str = ""  # "<state>:<reason>" of the last skill that failed

    def add(self, t: float, event: str) -> None:
        self.events.append((t, event))


class SemanticTaskPlanner:
    """Chooses the active expert from the env's predicates and runs it."""

    def __init__(self, skills: dict[Expert, Skill], env_cfg: EnvConfig, cfg: PlannerConfig | None = None):
        self.skills = skills
        self.env_cfg = env_cfg
        self.cfg = cfg or PlannerConfig()
        self.state = FsmState.NAV_TO_PICK
        self.after_backoff = FsmState.PICK
        self.backoff: BackOff | None = None
        self.log = PlannerLog()
        self.targets: dict[str, list[float]] = {}
        self.t = 0.0

    # -- lifecycle --------------------------------------------------------------------------------
    def reset(self, info: dict) -> None:
        self.targets = info["targets"]
        self.log = PlannerLog()
        self.t = 0.0
        self._enter(FsmState.NAV_TO_PICK if info["stage"] == Stage.UNLOADED.value else FsmState.NAV_TO_SLOT)

    @property
    def active_expert(self) -> Expert | None:
        if self.state == FsmState.BACKOFF:
            assert self.backoff is not None
            return self.backoff.expert
        return EXPERT_OF_STATE.get(self.state)

    @property
    def finished(self) -> bool:
        return self.state in (FsmState.DONE, FsmState.ABANDONED)

    @property
    def wants_camera(self) -> bool:
        return self.state == FsmState.PICK

    def _goal(self, state: FsmState) -> Pose2D | None:
        if state == FsmState.NAV_TO_PICK:
            return tuple(self.targets["pick_approach"])  # type: ignore[return-value]
        if state == FsmState.NAV_TO_SLOT:
            return tuple(self.targets["slot_approach"])  # type: ignore[return-value]
        return None

    def _enter(self, state: FsmState) -> None:
        self.state = state
        self.log.add(self.t, f"enter:{state.value}")
        expert = EXPERT_OF_STATE.get(state)
        if expert is not None:
            self.skills[expert].reset(self._goal(state))

    def _recover(self, kind: str, next_state: FsmState, expert: Expert, keep_load: bool, distance: float | None = None) -> None:
        self.log.retries[kind] += 1
        self.log.add(self.t, f"retry:{kind}")
        if sum(self.log.retries.values()) > self.cfg.max_retries:
            self.state = FsmState.ABANDONED
            self.log.add(self.t, "abandoned:retries_exhausted")
            return
        self.backoff = BackOff(self.env_cfg, expert, distance or self.cfg.backoff_m, keep_load)
        self.after_backoff = next_state
        self.state = FsmState.BACKOFF
        self.log.add(self.t, "enter:backoff")

    # -- one control step ---------------------------------------------------------------------------
    def act(self, obs: dict[str, np.ndarray], info: dict) -> tuple[np.ndarray, Expert | None]:
        """The action for this step and the expert that produced it (None once finished)."""
        self.t = float(info.get("cycle_time_s", self.t))
        for _ in range(4):  # transitions are instantaneous; a few may chain in one step
            if self.finished:
                return motion.action(self.env_cfg), None
            prev = self.state
            self.log.last_state = prev.value
            st = self._status()
            if st.failed:
                self.log.last_failure = f"{prev.value}:{st.reason}"
            if self.cfg.mode == "fsm":
                self._transition_fsm(info)
            else:
                self._transition_sequential()
            if self.state == prev:
                break
        if self.finished:
            return motion.action(self.env_cfg), None
        if self.state == FsmState.BACKOFF:
            assert self.backoff is not None
            self.skills[self.backoff.expert].observe(obs)  # the record of the expert being recovered
            return self.backoff.act(obs), self.backoff.expert
        expert = EXPERT_OF_STATE[self.state]
        return self.skills[expert].act(obs), expert

    @property
    def record(self) -> dict[str, np.ndarray]:
        """The acting expert's record of the last step (what its phase dataset stores)."""
        expert = self.active_expert
        return {} if expert is None else self.skills[expert].record

    @property
    def manoeuvre(self) -> int:
        """The acting expert's manoeuvre of the last step; ``NO_MANOEUVRE`` during the planner's own recovery motions."""
        expert = self.active_expert
        if expert is None or self.state == FsmState.BACKOFF:
            return NO_MANOEUVRE
        return self.skills[expert].manoeuvre

    def _status(self) -> SkillStatus:
        if self.state == FsmState.BACKOFF:
            assert self.backoff is not None
            return self.backoff.status
        return self.skills[EXPERT_OF_STATE[self.state]].status

    def _transition_sequential(self) -> None:
        st = self._status()
        if not (st.done or st.failed):
            return
        if not st.done:
            self.log.add(self.t, f"failed:{self.state.value}:{st.reason}")
        i = SEQUENCE.index(self.state)
        self._enter(SEQUENCE[i + 1]) if i + 1 < len(SEQUENCE) else self._finish(FsmState.DONE if st.done else FsmState.ABANDONED)

    def _finish(self, state: FsmState) -> None:
        self.state = state
        self.log.add(self.t, state.value)

    def _transition_fsm(self, info: dict) -> None:  # noqa: C901 - one branch per row of the table
        stage = Stage(info["stage"])
        p = info["predicates"]
        loaded = p["lifted"] and p["clamp"]
        st = self._status()
        s = self.state
        if s == FsmState.BACKOFF:
            if st.done:
                self._enter(self.after_backoff)
            return
        if s == FsmState.NAV_TO_PICK:
            if stage == Stage.CARRYING:
                self._enter(FsmState.NAV_TO_SLOT)
            elif st.done:
                self._enter(FsmState.PICK)
            elif st.failed:
                self._recover("replan", FsmState.NAV_TO_PICK, Expert.NAV, keep_load=False)
        elif s == FsmState.PICK:
            if st.done and loaded:
                self._enter(FsmState.NAV_TO_SLOT)
            elif st.failed or st.done:
                self._recover("pick", FsmState.PICK, Expert.PICK, keep_load=False)
        elif s == FsmState.NAV_TO_SLOT:
            if stage == Stage.UNLOADED:
                self._recover("dropped_load", FsmState.PICK, Expert.NAV, keep_load=False)
            elif st.done:
                self._enter(FsmState.PLACE)
            elif st.failed:
                self._recover("replan", FsmState.NAV_TO_SLOT, Expert.NAV, keep_load=True)
        elif s == FsmState.PLACE:
            if st.done:
                if info.get("is_success"):
                    self._finish(FsmState.DONE)
                elif stage == Stage.RELEASED:
                    # Set down out of tolerance: pick it up again from where it stands.
                    self._recover("released_out_of_tolerance", FsmState.PICK, Expert.PLACE, keep_load=False)
                else:
                    self._finish(FsmState.DONE)
            elif stage == Stage.UNLOADED and not p["in_slot"]:
                self._recover("dropped_load", FsmState.PICK, Expert.PLACE, keep_load=False)
            elif st.failed:
                if loaded:
                    self._recover(
                        "misaligned_placement", FsmState.NAV_TO_SLOT, Expert.PLACE, keep_load=True, distance=self.cfg.backoff_from_slot_m
                    )
                else:
                    self._recover("placement_lost_load", FsmState.PICK, Expert.PLACE, keep_load=False)
