"""Record one demonstration: the rule-based demonstrator in the env, every step kept in memory.

The recorder wraps the env (to see each step's result) and hooks ``run_episode`` (to see the
observation each action was computed from and the expert that acted). The action the env executes
is the recorded float32 action itself, so ``reset(seed)`` followed by the recorded actions
re-simulates the trajectory exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from hmer_data.collect.features import (
    FSM_STATES,
    LOW_DIM_OBS,
    OUTCOME_COMPLETED,
    OUTCOME_FAILED,
    OUTCOME_RECOVERY,
    RESET_TASKS,
    reset_options,
)
from hmer_data.keys import EXPERTS, OBS_IMAGE_FRONT, Expert
from hmer_data.planner.fsm import FsmState, SemanticTaskPlanner
from hmer_data.planner.rule_based import rule_based_planner
from hmer_data.planner.runner import run_episode
from hmer_data.records import stored

PLANNER_METHODS = {"fsm": "rule-based-fsm", "sequential": "rule-based"}


@dataclass
class Segment:
    """A maximal run of consecutive steps with the same acting expert."""

    start: int
    stop: int  # exclusive
    expert: str
    outcome: int  # index into features.SEGMENT_OUTCOMES


@dataclass
class Trajectory:
    """One recorded episode; arrays are per control step (T rows)."""

    seed: int
    success: bool
    failure_reason: str
    failure_phase: str
    cycle_time_s: float
    retries: dict[str, int]
    events: list[tuple[float, str]]
    releases: list[list[float]]
    obs: dict[str, np.ndarray]  # LOW_DIM_OBS stacked, float32
    action: np.ndarray  # (T, 4) float32, exactly what the env executed
    manoeuvre: np.ndarray  # (T,) int64: the acting expert's manoeuvre (keys.MANOEUVRES), NO_MANOEUVRE if none
    reward: np.ndarray  # (T,) float32: the env's task reward of the step's result
    expert_rewards: np.ndarray  # (T, 3) float32: info["rewards"][e] for e in EXPERTS
    next_success: np.ndarray  # (T,) bool: info["is_success"] of the step's result
    expert: np.ndarray  # (T,) int64 index into EXPERTS
    fsm_state: np.ndarray  # (T,) int64 index into FSM_STATES
    recovery: np.ndarray  # (T,) bool
    image_rendered: np.ndarray  # (T,) bool: the observation's camera image was rendered
    base_pose: np.ndarray  # (T, 3) float32
    cargo_pose: np.ndarray  # (T, 7) float32
    inputs: list[dict[str, np.ndarray]]  # the acting expert's record per step (planner.pipeline)
    full_images: np.ndarray | None = None  # (T, 84, 84, 3) uint8 fork camera at every step
    segments: list[Segment] = field(default_factory=list)
    reset_task: str = "full"  # the env reset task it began with (features.RESET_TASKS)

    @property
    def steps(self) -> int:
        return len(self.action)

    def summary(self) -> dict[str, Any]:
        """What the scheduler needs to know (small, picklable)."""
        return {
            "seed": self.seed,
            "success": self.success,
            "steps": self.steps,
            "reset_task": self.reset_task,
            "failure_reason": self.failure_reason,
            "failure_phase": self.failure_phase,
            "cycle_time_s": self.cycle_time_s,
            "retries": dict(self.retries),
            "datasets": self.dataset_counts(),
        }

    def dataset_counts(self) -> dict[str, list[int]]:
        """``{dataset: [episodes, frames]}`` this trajectory writes (one phase episode per expert segment)."""
        counts = {e: [0, 0] for e in EXPERTS}
        for seg in self.segments:
            counts[seg.expert][0] += 1
            counts[seg.expert][1] += seg.stop - seg.start
        counts["full"] = [int(self.steps > 0), self.steps]
        return counts


def split_segments(expert: np.ndarray, recovery: np.ndarray, success: bool) -> list[Segment]:
    """Expert segments of a trajectory and their outcomes (see ``features.SEGMENT_OUTCOMES``)."""
    segs: list[Segment] = []
    start = 0
    n = len(expert)
    for t in range(1, n + 1):
        if t == n or expert[t] != expert[start]:
            last = t == n
            if last and not success:
                outcome = OUTCOME_FAILED
            elif recovery[t - 1]:
                outcome = OUTCOME_RECOVERY
            else:
                outcome = OUTCOME_COMPLETED
            segs.append(Segment(start, t, EXPERTS[int(expert[start])], outcome))
            start = t
    return segs


class _Recording(gym.Wrapper):
    """Records each step's result; steps the env with the float32 action that will be stored."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.results: list[tuple[float, dict[str, float], bool]] = []

    def reset(self, **kwargs):
        self.results = []
        return self.env.reset(**kwargs)

    def step(self, action):
        a = np.asarray(action, dtype=np.float32)
        obs, reward, terminated, truncated, info = self.env.step(a)
        self.results.append((float(reward), dict(info["rewards"]), bool(info["is_success"])))
        return obs, reward, terminated, truncated, info


class TrajectoryRecorder:
    """Runs the demonstrator in one env and returns :class:`Trajectory` records."""

    def __init__(self, env: gym.Env, planner: str = "fsm", full_images: bool = False):
        if planner not in PLANNER_METHODS:
            raise ValueError(f"planner must be one of {sorted(PLANNER_METHODS)}, got {planner!r}")
        self.env = _Recording(env)
        self.method = PLANNER_METHODS[planner]
        self.full_images = full_images

    def record(self, seed: int, reset_task: str = "full") -> Trajectory:
        """The demonstrator's whole task from ``reset(seed, options={"task": reset_task})`` (the dock, or a nav start)."""
        if reset_task not in RESET_TASKS:
            raise ValueError(f"reset_task must be one of {RESET_TASKS}, got {reset_task!r}")
        base = self.env.unwrapped
        planner: SemanticTaskPlanner = rule_based_planner(base.cfg, self.method)
        rows: list[tuple] = []
        fsm_index = {s: i for i, s in enumerate(FSM_STATES)}
        expert_index = {e: i for i, e in enumerate(EXPERTS)}

        def hook(obs: dict[str, np.ndarray], action: np.ndarray, expert: str | None, info: dict[str, Any]) -> None:
            assert expert is not None
            low = {k: np.array(obs[k], dtype=np.float32, copy=True) for k in LOW_DIM_OBS}
            inputs = stored(Expert(expert), planner.record)
            image = None
            if self.full_images:
                image = np.array(obs[OBS_IMAGE_FRONT], copy=True) if info["image_rendered"] else base.camera.render().copy()
            priv = info["privileged"]
            rows.append(
                (
                    low,
                    np.asarray(action, dtype=np.float32).copy(),
                    planner.manoeuvre,
                    expert_index[expert],
                    fsm_index[planner.state.value],
                    planner.state == FsmState.BACKOFF,
                    bool(info["image_rendered"]),
                    np.asarray(priv["base_pose"], dtype=np.float32),
                    np.asarray(priv["cargo_pose"], dtype=np.float32),
                    inputs,
                    image,
                )
            )

        res = run_episode(self.env, planner, seed, options=reset_options(reset_task), on_step=hook)
        results = self.env.results
        assert len(results) == len(rows), (len(results), len(rows))
        T = len(rows)
        traj = Trajectory(
            seed=seed,
            success=res.success,
            failure_reason=res.failure_reason,
            failure_phase=res.failure_phase,
            cycle_time_s=float(res.cycle_time_s),
            retries=dict(res.retries),
            events=list(res.events),
            releases=res.releases,
            obs={k: np.stack([r[0][k] for r in rows]) if T else np.zeros((0,), np.float32) for k in LOW_DIM_OBS},
            action=np.stack([r[1] for r in rows]) if T else np.zeros((0, 4), np.float32),
            manoeuvre=np.array([r[2] for r in rows], dtype=np.int64),
            reward=np.array([r[0] for r in results], dtype=np.float32),
            expert_rewards=np.array([[r[1][e] for e in EXPERTS] for r in results], dtype=np.float32).reshape(T, len(EXPERTS)),
            next_success=np.array([r[2] for r in results], dtype=bool),
            expert=np.array([r[3] for r in rows], dtype=np.int64),
            fsm_state=np.array([r[4] for r in rows], dtype=np.int64),
            recovery=np.array([r[5] for r in rows], dtype=bool),
            image_rendered=np.array([r[6] for r in rows], dtype=bool),
            base_pose=np.stack([r[7] for r in rows]) if T else np.zeros((0, 3), np.float32),
            cargo_pose=np.stack([r[8] for r in rows]) if T else np.zeros((0, 7), np.float32),
            inputs=[r[9] for r in rows],
            full_images=np.stack([r[10] for r in rows]) if (self.full_images and T) else None,
        )
        traj.reset_task = reset_task
        traj.segments = split_segments(traj.expert, traj.recovery, traj.success)
        return traj


def make_env(max_episode_steps: int | None = None) -> gym.Env:
    """The collection env: ``hmer/ForkliftWarehouse-v0`` with the fork camera available."""
    from hmer_data.envs import ENV_ID, EnvConfig  # importing registers the id

    cfg = EnvConfig(camera=True)
    if max_episode_steps is not None:  # an EnvConfig field (gym.make's own keyword would add a TimeLimit)
        cfg = EnvConfig(camera=True, max_episode_steps=max_episode_steps)
    return gym.make(ENV_ID, config=cfg)
