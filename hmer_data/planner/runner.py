"""Run the planner in an env: one episode at a time, or as a gymnasium wrapper."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from hmer_data.keys import LOCALISATION_POSE, FailureReason
from hmer_data.planner.fsm import FsmState, SemanticTaskPlanner

StepHook = Callable[[dict[str, np.ndarray], np.ndarray, str | None, dict[str, Any]], None]


@dataclass
class EpisodeResult:
    """The outcome of one episode, as evaluation reports it."""

    seed: int
    success: bool
    collision: bool
    failure_reason: str
    failure_phase: str  # the planner's last working state (where it failed or gave up)
    skill_failure: str  # "<state>:<reason>" of the last skill failure, "" if none
    cycle_time_s: float
    steps: int
    releases: list[list[float]]  # [cm, deg] per set-down in the slot
    retries: dict[str, int] = field(default_factory=dict)
    events: list[tuple[float, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def first_retry(self) -> str:
        """Why the planner first recovered in this episode (``retry:<why>`` events), "" if it never did.

        A failure often ends far from where it began: a load set down out of tolerance is picked up
        again from the slot, and the episode may end in a collision while picking.
        """
        return next((e.split(":", 1)[1] for _, e in self.events if e.startswith("retry:")), "")


def skill_obs(obs: dict[str, np.ndarray], info: dict[str, Any]) -> dict[str, np.ndarray]:
    """The observation plus the vehicle's localised pose, which rule-based skills read.

    The env's localisation is the true base pose unless a perturbation (``envs.perturb``) adds
    noise or drift to it; an info without one (older recordings) gives the true pose.
    """
    out = dict(obs)
    out[LOCALISATION_POSE] = np.asarray((info.get("localisation") or info["privileged"])["base_pose"])
    return out


def run_episode(
    env: gym.Env, planner: SemanticTaskPlanner, seed: int, options: dict | None = None, on_step: StepHook | None = None
) -> EpisodeResult:
    """Reset with ``seed`` and run the planner until the env ends the episode or the planner gives up."""
    base = env.unwrapped
    obs, info = env.reset(seed=seed, options=options)
    planner.reset(info)
    steps = 0
    failure = FailureReason.NONE.value
    while True:
        base.request_camera(planner.wants_camera)
        action, expert = planner.act(skill_obs(obs, info), info)
        if expert is None:  # the planner finished without the env ending the episode
            failure = FailureReason.ABANDONED.value if planner.state == FsmState.ABANDONED or not info.get("is_success") else failure
            break
        if on_step is not None:
            on_step(obs, action, expert.value, info)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            failure = info["failure_reason"]
            break
    success = bool(info.get("is_success", False))
    return EpisodeResult(
        seed=seed,
        success=success,
        collision=bool(info.get("collision", False)),
        failure_reason=FailureReason.NONE.value if success else failure,
        failure_phase=planner.log.last_state or planner.state.value,
        skill_failure=planner.log.last_failure,
        cycle_time_s=float(info["cycle_time_s"]) if success else math.nan,
        steps=steps,
        releases=base.placement_errors,
        retries=dict(planner.log.retries),
        events=list(planner.log.events),
    )
