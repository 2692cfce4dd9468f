"""Rollouts of the experts in a vector env, every transition attributed to the expert that acted.

Each sub-environment has its own controller, built from :class:`SampledSkill` (a learned skill that
samples its actions and remembers each decision):

- task ``full``: the Semantic Task Planner over the three experts, the planner's recovery motions
  included (they are the planner's, never a policy's transition);
- task ``nav``, ``pick`` or ``place``: that expert alone on the sub-task resets of
  ``hmer_data.eval.subtasks``, the episode ending when the skill is done or gives up.

A transition is one step on which an expert's policy chose the action. Its reward is that expert's
own reward of the step (``info["rewards"][expert]``, scaled by that expert's :class:`ReturnScaler`).
An expert's segment ends when the next action in that env is not its policy's (a hand-over, a
recovery, its sub-goal reached, the episode over) and at the end of every rollout; see
``finetune.gae`` for how each end is bootstrapped.

An expert's reward ends where its segment does, so nothing in it sees how well the next expert can
start from where it stopped (the navigator's stop before the pallet and before the slot). With a
``handover`` reward, the last transition of a trained expert that reaches its sub-goal and hands
over to another expert under the planner is paid ``+handover`` when the next expert's phase
completes (the planner moves on; for the placer, the episode succeeds) and ``-handover`` when the
planner recovers from it or the episode fails in it. It is paid when that outcome is known; a
hand-over still open when the rollout ends is paid nothing (its transition is already in the
update). The env is stepped without autoreset:
the controller, not only the env, decides when an episode is over, and it resets the env with the
next seed of its seed stream.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch

from hmer_data.envs import ENV_ID
from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.eval.subtasks import MAX_STEPS, subtask_goal, subtask_outcome
from hmer_data.finetune.gae import gae
from hmer_data.finetune.ppo import ReturnScaler
from hmer_data.keys import NO_MANOEUVRE, Expert
from hmer_data.planner.fsm import EXPERT_OF_STATE, SEQUENCE, FsmState, PlannerConfig, SemanticTaskPlanner
from hmer_data.planner.runner import skill_obs
from hmer_data.planner.skill import SkillStatus
from hmer_data.policies.learned import LearnedSkill, LearnedSkillConfig
from hmer_data.policies.policy import ExpertPolicy

if TYPE_CHECKING:
    from hmer_data.finetune.broker import DecisionBroker

FINETUNE_TASKS = ("full", "nav", "pick", "place")
FULL_MAX_STEPS = 2400  # the env's own limit on the full task (truncation)


@dataclass
class Decision:
    """One call of an expert's policy: what it saw, the sampled action, its log-prob and value.

    What it saw is the record, or (encoder frozen) its encoder's features of the record.
    """

    expert: str
    record: dict[str, np.ndarray] | None
    action: np.ndarray
    log_prob: float
    value: float
    features: np.ndarray | None = None
    manoeuvre: int = NO_MANOEUVRE  # the sampled manoeuvre (nav, pick), part of the decision and its log-prob


class SampledSkill(LearnedSkill):
    """A learned skill that samples from its policy (or takes the mode) and keeps its last decision."""

    def __init__(
        self,
        expert: Expert,
        policy: ExpertPolicy,
        env_cfg: EnvConfig,
        sample: bool,
        cfg: LearnedSkillConfig | None = None,
        keep_features: bool = False,
        broker: tuple[DecisionBroker, int] | None = None,
        continuous: bool = True,
    ):
        self.sample = sample
        self.continuous = continuous  # False: continuous actions at their mean, out of the log-prob (PPOConfig.learn)
        self.keep_features = keep_features  # the encoder is frozen: PPO needs its features, not the record
        self.broker = broker  # (broker, this sub-environment's slot): decisions batched with other sub-environments'
        self.decision: Decision | None = None
        self.decisions = 0
        super().__init__(expert, policy, env_cfg, cfg)

    @torch.inference_mode()
    def decide(self, record: dict[str, np.ndarray]) -> tuple[np.ndarray, int, SkillStatus]:
        if self._finished(record):
            return np.zeros(4, np.float32), NO_MANOEUVRE, SkillStatus(done=True)
        if self.broker is not None:
            broker, slot = self.broker
            self.decision = broker.decide(slot, self, record)
        else:
            f = self.policy.features(self.policy.batch_of_one(record))
            self.decision = self.decision_from(record, f, self.policy.actor_output(f), float(self.policy.value_from_features(f)[0]))
        self.decisions += 1
        return np.clip(self.decision.action, -1.0, 1.0).astype(np.float32), self.decision.manoeuvre, SkillStatus()

    def decision_from(self, record: dict[str, np.ndarray], f: torch.Tensor, head: torch.Tensor, value: float) -> Decision:
        """The decision on ``record`` from its encoder features ``f`` ``[1, F]``, actor output ``head`` ``[1, D]`` and value.

        Samples (or takes the mode) from torch's global generator; ``DecisionBroker`` calls it for
        the records it batched.
        """
        if self.policy.n_bins:
            if not self.continuous:
                raise ValueError("PPO on the decisions alone needs a single-Gaussian policy (action_bins 0)")
            dist = self.policy.distribution_from_output(head)
            a, k = dist.sample_decision() if self.sample else dist.mode_decision()
            action, manoeuvre, log_prob = a[0].numpy().astype(np.float32), int(k[0]), float(dist.log_prob(a, k)[0])
        else:
            action, manoeuvre, log_prob = self.policy.sample_one(head, self.sample, self.continuous)
        keep = self.keep_features
        return Decision(
            self.expert.value,
            None if keep else {k: np.array(record[k], copy=True) for k in self.policy.inputs},
            action,
            log_prob,
            value,
            f[0].numpy().copy() if keep else None,
            manoeuvre,
        )


class SubtaskController:
    """One expert alone on its sub-task, with the planner's interface (``reset``, ``act``, ``wants_camera``)."""

    def __init__(self, task: str, skill: SampledSkill):
        self.task, self.skill = task, skill
        self.skills = {skill.expert: skill}
        self.wants_camera = task == "pick"

    def reset(self, info: dict) -> None:
        self.skill.reset(subtask_goal(self.task, info))

    def act(self, obs: dict[str, np.ndarray], info: dict) -> tuple[np.ndarray, Expert | None]:
        if self.skill.status.done or self.skill.status.failed:
            return np.zeros(4, np.float32), None
        return self.skill.act(obs), self.skill.expert


def make_controller(
    task: str,
    policies: dict[str, ExpertPolicy],
    trained: tuple[str, ...],
    env_cfg: EnvConfig,
    keep_features: bool = False,
    broker: tuple[DecisionBroker, int] | None = None,
    demonstrator: bool = False,
    sample_continuous: bool = True,
):
    """The controller of one sub-environment; the experts in ``trained`` sample, the others act by their mode.

    ``sample_continuous`` False: the trained experts sample their discrete choices only (``SampledSkill``).

    ``demonstrator``: the rule-based skills instead of ``policies`` (a vector env driven by the
    demonstrator, the throughput PPO is measured against; it collects no transitions).
    """
    if demonstrator:
        from hmer_data.planner.rule_based import rule_based_skills

        skills = rule_based_skills(env_cfg)
    else:
        skills = {
            Expert(e): SampledSkill(
                Expert(e), p, env_cfg, sample=e in trained, keep_features=keep_features, broker=broker, continuous=sample_continuous
            )
            for e, p in policies.items()
        }
    if task == "full":
        return SemanticTaskPlanner(skills, env_cfg, PlannerConfig(mode="fsm"))  # type: ignore[arg-type]
    return SubtaskController(task, skills[Expert("nav" if task == "nav" else task)])


def make_env(task: str, config: EnvConfig | None = None) -> gym.Env:
    """The env of a sub-environment running ``task`` (the fork camera where the picker acts), on ``config`` (None: v0's)."""
    return gym.make(ENV_ID, config=config, camera=task in ("full", "pick"))


@dataclass
class Transition:
    env: int
    decision: Decision
    reward: float = 0.0
    raw_reward: float = 0.0
    next_value: float = 0.0
    terminal: bool = False
    segment_end: bool = False


@dataclass
class EpisodeStats:
    seed: int
    task: str
    success: bool
    collision: bool
    steps: int
    returns: dict[str, float]
    failure_reason: str = ""


@dataclass
class Rollout:
    """One rollout's transitions per expert, and the episodes that ended in it."""

    transitions: dict[str, list[Transition]] = field(default_factory=lambda: defaultdict(list))
    episodes: list[EpisodeStats] = field(default_factory=list)
    env_steps: int = 0
    handovers: dict[str, list[bool]] = field(default_factory=lambda: defaultdict(list))
    """Per expert, the outcome of each hand-over paid in this rollout (True: the next phase completed)."""

    def batch(self, expert: str, policy: ExpertPolicy, gamma: float, lam: float, device: torch.device) -> dict[str, Any] | None:
        """The expert's transitions as tensors with GAE advantages and returns (None if it never acted)."""
        ts = self.transitions.get(expert, [])
        if not ts:
            return None
        adv = np.zeros(len(ts), np.float32)
        ret = np.zeros(len(ts), np.float32)
        by_env: dict[int, list[int]] = defaultdict(list)
        for j, t in enumerate(ts):
            by_env[t.env].append(j)
        for idx in by_env.values():
            a, r = gae(
                np.array([ts[j].reward for j in idx]),
                np.array([ts[j].decision.value for j in idx]),
                np.array([ts[j].next_value for j in idx]),
                np.array([ts[j].terminal for j in idx]),
                np.array([ts[j].segment_end for j in idx]),
                gamma,
                lam,
            )
            adv[idx], ret[idx] = a, r
        if ts[0].decision.features is not None:  # a frozen encoder's features, kept by the rollout
            inputs: dict[str, Any] = {"features": torch.from_numpy(np.stack([t.decision.features for t in ts])).to(device)}
        else:
            inputs = {"obs": {k: torch.from_numpy(np.stack([t.decision.record[k] for t in ts])).to(device) for k in policy.inputs}}
        return {
            **inputs,
            "actions": torch.from_numpy(np.stack([t.decision.action for t in ts])).to(device),
            "manoeuvres": torch.tensor([t.decision.manoeuvre for t in ts], dtype=torch.long, device=device),
            "log_probs": torch.tensor([t.decision.log_prob for t in ts], dtype=torch.float32, device=device),
            "advantages": torch.from_numpy(adv).to(device),
            "returns": torch.from_numpy(ret).to(device),
        }


class RolloutRunner:
    """Steps one env (no autoreset: it resets the env itself) under its controller, collecting transitions."""

    def __init__(
        self,
        env: gym.Env,
        task: str,
        policies: dict[str, ExpertPolicy],
        trained: tuple[str, ...],
        env_cfg: EnvConfig,
        seeds: Any,
        gamma: float,
        keep_features: bool = False,
        broker: tuple[DecisionBroker, int] | None = None,
        demonstrator: bool = False,
        sample_continuous: bool = True,
        handover: float = 0.0,
    ):
        self.env, self.task, self.trained = env, task, trained
        self.handover_reward = handover
        self.handover: tuple[Transition, str, int] | None = None  # (transition, expert, planner events before the hand-over)
        self.base = env.unwrapped
        self.controller = make_controller(task, policies, trained, env_cfg, keep_features, broker, demonstrator, sample_continuous)
        self.seeds = seeds  # an iterator of scenario seeds, drawn in the order episodes start
        self.scalers = {e: ReturnScaler(1, gamma) for e in trained}
        self.limit = MAX_STEPS.get(task, FULL_MAX_STEPS)
        self.obs: dict[str, np.ndarray] = {}
        self.info: dict[str, Any] = {}
        self.pending: Decision | None = None  # the policy decision behind the next action
        self.action = np.zeros(4, np.float32)
        self.camera = False
        self.last: dict[str, Transition] = {}  # an expert's last transition, awaiting its next value
        self.ep: dict[str, Any] = {}

    # -- episodes -------------------------------------------------------------------------------
    def start(self) -> None:
        """Start a fresh episode (the start of a run, and after a checkpoint)."""
        self._reset()
        self._decide()

    def _reset(self) -> None:
        seed = int(next(self.seeds))
        self.obs, self.info = self.env.reset(seed=seed, options=None if self.task == "full" else {"task": self.task})
        self.controller.reset(self.info)
        for s in self.scalers.values():
            s.ret[0] = 0.0
        self.ep = {"seed": seed, "steps": 0, "returns": defaultdict(float)}

    def _close(self, expert: str, terminal: bool) -> None:
        t = self.last.pop(expert)
        t.terminal, t.segment_end = terminal, True
        t.next_value = 0.0 if terminal else t.decision.value  # V of the last state it acted in (see gae)
        self.scalers[expert].ret[0] = 0.0
        if terminal and self.handover_reward and isinstance(self.controller, SemanticTaskPlanner):
            self.handover = (t, expert, len(self.controller.log.events))  # its sub-goal reached: the planner hands over next

    def _pay_handover(self, rollout: Rollout, ended: bool = False, success: bool = False) -> None:
        """Pay the open hand-over once the next phase's outcome is known (see the module docstring)."""
        if self.handover is None:
            return
        t, expert, seen = self.handover
        handed: FsmState | None = None  # the next expert's phase, once the planner has entered it
        outcome = None
        for _, event in self.controller.log.events[seen:]:
            kind, _, what = event.partition(":")
            if handed is None:
                if kind == "enter" and EXPERT_OF_STATE.get(FsmState(what)) not in (None, Expert(expert)):
                    handed = FsmState(what)
                continue
            i = SEQUENCE.index(handed)
            if i + 1 < len(SEQUENCE) and event == f"enter:{SEQUENCE[i + 1].value}":  # the placer's phase: success ends it
                outcome = True
            elif kind in ("retry", FsmState.ABANDONED.value):
                outcome = False
            if outcome is not None:
                break
        if handed is None:
            return
        if outcome is None and ended:
            outcome = success
        if outcome is None:
            return
        self.handover = None
        bonus = self.handover_reward if outcome else -self.handover_reward
        t.raw_reward += bonus
        t.reward += bonus / max(self.scalers[expert].std, self.scalers[expert].eps)
        self.ep["returns"][expert] += bonus
        rollout.handovers[expert].append(outcome)

    def _skill_done(self, expert: str) -> bool:
        skill = self.controller.skills.get(Expert(expert))
        return bool(skill is not None and skill.status.done)

    def _decide(self) -> bool:
        """The controller's next action; False when the controller ends the episode."""
        ctrl = self.controller
        before = {e: getattr(s, "decisions", 0) for e, s in ctrl.skills.items()}  # a rule-based skill makes none
        self.camera = bool(ctrl.wants_camera)  # as the evaluation runner asks: before the planner acts
        action, expert = ctrl.act(skill_obs(self.obs, self.info), self.info)
        self.action = action
        d = None
        if expert is not None and expert.value in self.trained and ctrl.skills[expert].decisions != before[expert]:
            d = ctrl.skills[expert].decision  # its policy chose this step's action (not a recovery motion)
        self.pending = d
        for e in list(self.last):
            if d is not None and d.expert == e:
                self.last.pop(e).next_value = d.value  # the segment goes on
            else:
                self._close(e, terminal=self._skill_done(e))
        return expert is not None

    def _end_episode(self, rollout: Rollout, terminated: bool) -> None:
        self._pay_handover(rollout, ended=True, success=bool(self.info.get("is_success", False)))
        for e in list(self.last):
            self._close(e, terminal=terminated or self._skill_done(e))
        self.handover = None  # a sub-goal reached as the episode ends hands over to nothing
        info = self.info
        if self.task == "full":
            success, collision, why = (
                bool(info.get("is_success", False)),
                bool(info.get("collision", False)),
                str(info.get("failure_reason", "")),
            )
        else:
            o = subtask_outcome(self.task, self.controller.skill.status, info)
            success, collision, why = o["success"], o["collision"], str(o["failure_reason"] or o["skill_status"])
        ep = self.ep
        rollout.episodes.append(EpisodeStats(ep["seed"], self.task, success, collision, ep["steps"], dict(ep["returns"]), why))
        self._reset()
        self._decide()

    # -- one rollout ----------------------------------------------------------------------------
    def collect(self, steps: int) -> Rollout:
        """Step the env ``steps`` times; the segments still open are cut at the end."""
        r = Rollout()
        for _ in range(steps):
            self.base.request_camera(self.camera)
            self.obs, _, term, trunc, self.info = self.env.step(self.action)
            r.env_steps += 1
            self.ep["steps"] += 1
            d = self.pending
            if d is not None:
                raw = float(self.info["rewards"][d.expert])
                t = Transition(0, d, reward=self.scalers[d.expert].scale(0, raw), raw_reward=raw)
                r.transitions[d.expert].append(t)
                self.last[d.expert] = t
                self.ep["returns"][d.expert] += raw
            if term or trunc or self.ep["steps"] >= self.limit:
                self._end_episode(r, terminated=bool(term))
            elif not self._decide():
                self._end_episode(r, terminated=False)
            else:
                self._pay_handover(r)
        self.handover = None  # its transition is in this rollout's update: paid nothing
        for ts in r.transitions.values():  # the rollout's end cuts every segment (its next value is already known)
            if ts:
                ts[-1].segment_end = True
        return r
