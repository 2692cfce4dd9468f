"""Learned experts as Skills, and the Flat policy as a planner-free controller.

A :class:`LearnedSkill` runs an :class:`ExpertPolicy` on its expert's record (the same pipeline as
the demonstrator's, ``planner.pipeline``, exactly what the phase datasets store) and acts with the
policy's mode: for nav and pick, its own manoeuvre and that manoeuvre's action. The manoeuvre goes
back to the pipeline, so the next record's ``observation.previous_manoeuvre`` is the policy's own
output of this step (``planner.skill.PipelineSkill.act``). Networks do not say when they are finished, so each skill ends by its sub-task's
termination condition, read from the record (the FSM's own predicates decide the transitions):

- nav: the planner's goal (``observation.nav_goal``) is within ``nav_goal_tol_m`` and
  ``nav_goal_tol_deg`` and the truck has stopped;
- pick: the clamp is latched and the load is lifted to the carry height (fork height, load cell);
- place: the clamp is open and the truck has backed out ``place_retreat_m`` since it opened;

and fails with ``<expert>_timeout`` after its time budget, which the FSM answers with its
recoveries. The tolerances are looser than the rule-based skills' own, which stop on exact
localisation: the learned experts see only their sensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.keys import (
    MANOEUVRES,
    NO_MANOEUVRE,
    OBS_PLACE_MEMORY,
    OBS_STATE,
    PLACE_MEMORY_NAMES,
    STATE_NAMES,
    Expert,
    Stage,
    index,
)
from hmer_data.planner.fsm import PlannerLog
from hmer_data.planner.nav import goal_error
from hmer_data.planner.skill import PipelineSkill, SkillStatus
from hmer_data.policies.config import FLAT, INPUTS, PolicyConfig
from hmer_data.policies.policy import ExpertPolicy
from hmer_data.records import check_contract, recorded_contract

_V = index(STATE_NAMES, "v")
_H = index(STATE_NAMES, "fork_height")
_CLAMP = index(STATE_NAMES, "clamp")
_LOAD = index(STATE_NAMES, "load_kg")
_RETREAT = index(PLACE_MEMORY_NAMES, "retreat_m")


@dataclass
class LearnedSkillConfig:
    """Termination conditions and time budgets of the learned experts."""

    nav_goal_tol_m: float = 0.25
    nav_goal_tol_deg: float = 6.0
    nav_stop_speed: float = 0.1  # [m/s]
    nav_give_up_s: float = 60.0
    pick_lift_height: float = 0.14  # [m], the demonstrator lifts to 0.15
    pick_min_load_kg: float = 50.0
    pick_give_up_s: float = 60.0
    place_retreat_m: float = 1.4  # the demonstrator's retreat (planner.place)
    place_give_up_s: float = 80.0


def policy_dir(checkpoints: str | Path, kind: str) -> Path:
    """Where a kind's policy lies under an ``--checkpoints`` folder.

    ``DIR/kind/deployed`` (hmer-train-bc's choice), ``DIR/kind/best`` (older runs, hmer-dagger's
    selections), ``DIR/kind`` or ``DIR``. Its ``config.json`` is read here, so that a tool that
    checks its folders before it starts workers names a corrupt one
    (:class:`~hmer_data.policies.config.CheckpointError`).
    """
    root = Path(checkpoints)
    for d in (root / kind / "deployed", root / kind / "best", root / kind, root / "deployed", root / "best", root):
        if (d / "config.json").is_file() and (d / "model.safetensors").is_file():
            PolicyConfig.load(d / "config.json")
            return d
    raise FileNotFoundError(
        f"no saved {kind} policy under {root} (looked for {root / kind / 'deployed'}, {root / kind / 'best'}, {root / kind})"
    )


def load_policy(checkpoints: str | Path, kind: str) -> ExpertPolicy:
    """The ``kind`` policy under ``checkpoints`` (``policy_dir``), refused if it was made for another record contract.

    Raises FileNotFoundError where there is none, ``CheckpointError`` (a ValueError) where its
    files are not a policy's, ValueError where it is of another kind or contract; each names the folder or file.
    """
    d = policy_dir(checkpoints, kind)
    policy = ExpertPolicy.load(d)
    if policy.kind != kind:
        raise ValueError(f"{d} holds a {policy.kind} policy, not {kind}")
    # A checkpoint from data of another contract would fail deep in a forward pass, or worse, run
    # on inputs it reads differently (a one-hot over other manoeuvres).
    made_for = (dict(policy.config.inputs), list(policy.config.manoeuvres))
    expected = (dict(INPUTS[kind]), list(MANOEUVRES[Expert(kind)]) if kind != FLAT else [])
    if made_for != expected:
        raise ValueError(
            f"{d} was trained on another record contract (manoeuvres {made_for[1]}, "
            f"inputs {sorted(made_for[0])}); this version's {kind} expert has manoeuvres {expected[1]}: "
            "train it again on a collection of this version"
        )
    check_contract(checkpoint_contract(d), str(d), "checkpoint")
    return policy


def checkpoint_contract(directory: str | Path) -> int | None:
    """The ``contract_version`` a checkpoint's ``provenance.json`` records; None where it records none (older)."""
    return recorded_contract(Path(directory) / "provenance.json")


class LearnedSkill(PipelineSkill):
    """An expert policy under the Skill interface, on the same pipeline as the demonstrator."""

    def __init__(self, expert: Expert, policy: ExpertPolicy, env_cfg: EnvConfig, cfg: LearnedSkillConfig | None = None):
        if policy.kind != expert.value:
            raise ValueError(f"a {policy.kind} policy cannot act as the {expert.value} expert")
        self.policy = policy
        self.cfg = cfg or LearnedSkillConfig()
        give_up = {Expert.NAV: self.cfg.nav_give_up_s, Expert.PICK: self.cfg.pick_give_up_s, Expert.PLACE: self.cfg.place_give_up_s}
        super().__init__(expert, env_cfg, give_up[Expert(expert)])

    def _finished(self, rec: dict[str, np.ndarray]) -> bool:
        c, s = self.cfg, rec[OBS_STATE]
        if self.expert == Expert.NAV:
            dist, dyaw = goal_error(rec)
            return dist < c.nav_goal_tol_m and abs(dyaw) < math.radians(c.nav_goal_tol_deg) and abs(s[_V]) < c.nav_stop_speed
        if self.expert == Expert.PICK:
            return bool(s[_CLAMP] > 0.5 and s[_H] >= c.pick_lift_height and s[_LOAD] > c.pick_min_load_kg)
        return bool(s[_CLAMP] < 0.5 and rec[OBS_PLACE_MEMORY][_RETREAT] >= c.place_retreat_m)

    def decide(self, record: dict[str, np.ndarray]) -> tuple[np.ndarray, int, SkillStatus]:
        if self._finished(record):
            return np.zeros(4, np.float32), NO_MANOEUVRE, SkillStatus(done=True)
        action, manoeuvre = self.policy.mode_one(record)
        return np.clip(action, -1.0, 1.0).astype(np.float32), manoeuvre, SkillStatus()


def learned_skills(checkpoints: str | Path, env_cfg: EnvConfig, cfg: LearnedSkillConfig | None = None) -> dict[Expert, LearnedSkill]:
    return {e: LearnedSkill(e, load_policy(checkpoints, e.value), env_cfg, cfg) for e in Expert}


class FlatController:
    """The Flat-BC baseline: one policy over every sensor for the whole task, no planner.

    It has the planner's interface for the episode runner (``reset``, ``act``, ``log``,
    ``wants_camera``), but never switches experts or recovers. The expert it reports is only a
    label of where in the task it acts (by the env's stage): nav before the load is placed, place
    after.
    """

    wants_camera = True

    def __init__(self, policy: ExpertPolicy):
        if policy.kind != FLAT:
            raise ValueError(f"FlatController needs a flat policy, got {policy.kind}")
        self.policy = policy
        self.keys = list(INPUTS[FLAT])
        self.log = PlannerLog()
        self.state = "flat"

    def reset(self, info: dict) -> None:
        self.log = PlannerLog()

    def act(self, obs: dict[str, np.ndarray], info: dict) -> tuple[np.ndarray, Expert]:
        self.log.last_state = str(info["stage"])
        a, _ = self.policy.mode_one({k: obs[k] for k in self.keys})
        label = Expert.PLACE if info["stage"] in (Stage.PLACED.value, Stage.RELEASED.value) else Expert.NAV
        return np.clip(a, -1.0, 1.0).astype(np.float32), label
