"""One DAgger episode: a learned expert acts on its sub-task, the demonstrator labels every state it reaches.

At each step the learned skill runs its pipeline and proposes an action (and, for nav and pick, a
manoeuvre); the demonstrator's decision on the same record (``planner.demonstrator_decision``: its
action and its manoeuvre, given the previous manoeuvre the record carries, which is the learner's
own) is the label. With probability ``beta`` the label is executed instead of the learner's
decision (Ross et al. 2011's mixture policy), its manoeuvre then fed back as the previous one, and
which of the two acted is recorded. The episode ends as a sub-task evaluation does (``eval.subtasks``): the
learned skill says it is done or gives up, the env ends the episode, or the step budget runs out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hmer_data.eval.subtasks import EXPERT_OF_SUBTASK, MAX_STEPS, start_subtask, starts_at_handover, subtask_goal, subtask_outcome
from hmer_data.keys import NO_MANOEUVRE, Expert
from hmer_data.planner.demonstrator import demonstrator_decision
from hmer_data.planner.runner import skill_obs
from hmer_data.records import stored

EXECUTED_BY = ("learner", "demonstrator")  # codes of the `executed_by` column


@dataclass
class DaggerEpisode:
    """The labelled frames of one episode (per step: the record, the label, what was executed)."""

    task: str
    seed: int
    records: list[dict[str, np.ndarray]] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)
    label_manoeuvres: list[int] = field(default_factory=list)  # the demonstrator's manoeuvre (NO_MANOEUVRE for place)
    executed: list[np.ndarray] = field(default_factory=list)
    by_demonstrator: list[bool] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    image_rendered: list[bool] = field(default_factory=list)
    outcome: dict[str, Any] = field(default_factory=dict)
    reset_task: str = "full"  # the env reset it began with (a hand-over start runs the full task to its state)

    @property
    def expert(self) -> str:
        return EXPERT_OF_SUBTASK[self.task]

    @property
    def steps(self) -> int:
        return len(self.labels)

    def summary(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "seed": self.seed,
            "steps": self.steps,
            "demonstrator_steps": int(sum(self.by_demonstrator)),
            **self.outcome,
        }


def _execute(skill, proposed: np.ndarray, label: np.ndarray, label_manoeuvre: int, use_label: bool) -> np.ndarray:
    """The action to execute; when it is the demonstrator's, its manoeuvre becomes the previous one the record carries."""
    if not use_label:
        return proposed
    if label_manoeuvre != NO_MANOEUVRE:
        skill.pipeline.decided(label_manoeuvre)
        skill.manoeuvre = label_manoeuvre
    return label


def run_dagger_episode(env, skill, task: str, seed: int, beta: float, handover_planner, rng: np.random.Generator) -> DaggerEpisode | None:
    """Roll out ``skill`` (a :class:`~hmer_data.policies.learned.LearnedSkill`) on ``task`` from ``seed``.

    ``None`` when a transport episode never reaches its start (the rule-based hand-over failed).
    """
    expert = Expert(EXPERT_OF_SUBTASK[task])
    env_cfg = env.unwrapped.cfg
    obs, info = start_subtask(env, task, seed, handover_planner)
    if obs is None:
        return None
    skill.reset(subtask_goal(task, info))
    ep = DaggerEpisode(task, seed, reset_task="full" if starts_at_handover(task, seed) else task)
    for _ in range(MAX_STEPS[task]):
        proposed = skill.act(skill_obs(obs, info))
        if skill.status.done or skill.status.failed:
            break
        label, label_manoeuvre = demonstrator_decision(expert, skill.record, env_cfg)
        use_label = bool(rng.random() < beta)
        action = _execute(skill, proposed, label, label_manoeuvre, use_label)
        ep.records.append(stored(expert, skill.record))
        ep.image_rendered.append(bool(info["image_rendered"]))
        obs, _, term, trunc, info = env.step(action)
        ep.labels.append(np.asarray(label, np.float32).copy())
        ep.label_manoeuvres.append(label_manoeuvre)
        ep.executed.append(np.asarray(action, np.float32).copy())
        ep.by_demonstrator.append(use_label)
        ep.rewards.append(float(info["rewards"][expert.value]))
        if term or trunc:
            break
    ep.outcome = subtask_outcome(task, skill.status, info)
    return ep


# The sub-task whose start each FSM state is (the fsm_state tag of a full-task segment).
TASK_OF_STATE = {"nav_to_pick": "nav", "pick": "pick", "nav_to_slot": "transport", "place": "place"}


def run_dagger_full_episode(
    env, planner, seed: int, beta: float, experts: tuple[str, ...], rng: np.random.Generator
) -> list[DaggerEpisode]:
    """Roll out the learned experts under ``planner`` (the HBC runtime) on the full task from ``seed``.

    Every step an expert in ``experts`` acts (not the planner's back-off recoveries, which no expert
    learns) is labelled by the demonstrator and, with probability ``beta``, the label executed
    instead. Each stretch of one FSM state becomes its own :class:`DaggerEpisode` (task ``nav``,
    ``pick``, ``transport`` or ``place`` after the state it ran in), so a round's datasets look the
    same whichever way they were collected. A segment succeeded when its skill reported done.
    """
    from hmer_data.planner.fsm import FsmState

    env_cfg = env.unwrapped.cfg
    obs, info = env.reset(seed=seed)
    planner.reset(info)
    segments: list[DaggerEpisode] = []
    cur: DaggerEpisode | None = None
    cur_state: FsmState | None = None

    def close(seg: DaggerEpisode | None, last: bool) -> None:
        """End a segment: by a state change (its skill done or failed) or with the episode (``last``)."""
        if seg is None:
            return
        status = planner.skills[Expert(EXPERT_OF_SUBTASK[seg.task])].status
        collided = last and bool(info.get("collision", False))
        succeeded = (bool(status.done) or (last and bool(info.get("is_success", False)))) and not collided
        seg.outcome = {
            "success": succeeded,
            "collision": collided,
            "ended": "done" if succeeded else (status.reason or info.get("failure_reason") or "interrupted"),
        }
        segments.append(seg)

    while True:
        env.unwrapped.request_camera(planner.wants_camera)
        proposed, expert = planner.act(skill_obs(obs, info), info)
        if expert is None:
            break
        state = planner.state
        learning = state != FsmState.BACKOFF and expert.value in experts
        if state != cur_state:
            close(cur, last=False)
            cur, cur_state = (DaggerEpisode(TASK_OF_STATE[state.value], seed) if learning else None), state
        action = proposed
        if cur is not None:
            label, label_manoeuvre = demonstrator_decision(expert, planner.record, env_cfg)
            use_label = bool(rng.random() < beta)
            action = _execute(planner.skills[expert], proposed, label, label_manoeuvre, use_label)
            cur.records.append(stored(expert, planner.record))
            cur.image_rendered.append(bool(info["image_rendered"]))
            cur.labels.append(np.asarray(label, np.float32).copy())
            cur.label_manoeuvres.append(label_manoeuvre)
            cur.executed.append(np.asarray(action, np.float32).copy())
            cur.by_demonstrator.append(use_label)
        obs, _, term, trunc, info = env.step(action)
        if cur is not None:
            cur.rewards.append(float(info["rewards"][expert.value]))
        if term or trunc:
            break
    close(cur, last=True)
    return segments
