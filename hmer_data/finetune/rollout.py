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
``finetune.gae`` for how each end is bootstrapped. Sub-environments are stepped without autoreset:
the controller, not only the env, decides when an episode is over, and each is reset on its own
with the next seed of the run's seed stream.
"""

from __future__ import annotations

import functools
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.eval.subtasks import MAX_STEPS, subtask_goal, subtask_outcome
from hmer_data.finetune.gae import gae
from hmer_data.finetune.ppo import ReturnScaler
from hmer_data.keys import Expert
from hmer_data.planner.fsm import PlannerConfig, SemanticTaskPlanner
from hmer_data.planner.runner import skill_obs
from hmer_data.planner.skill import SkillStatus
from hmer_data.policies.policy import ExpertPolicy
from hmer_data.policies.skill import LearnedSkill, LearnedSkillConfig

ENV_ID = "hmer/ForkliftWarehouse-v0"
TASKS = ("full", "nav", "pick", "place")
FULL_MAX_STEPS = 2400  # the env's own limit on the full task (truncation)


@dataclass
class Decision:
    """One call of an expert's policy: the record it saw, the sampled action, its log-prob and value."""

    expert: str
    record: dict[str, np.ndarray]
    action: np.ndarray
    log_prob: float
    value: float


class SampledSkill(LearnedSkill):
    """A learned skill that samples from its policy (or takes the mode) and keeps its last decision."""

    def __init__(self, expert: Expert, policy: ExpertPolicy, env_cfg: EnvConfig, sample: bool, cfg: LearnedSkillConfig | None = None):
        self.sample = sample
        self.decision: Decision | None = None
        self.decisions = 0
        super().__init__(expert, policy, env_cfg, cfg)

    @torch.no_grad()
    def decide(self, record: dict[str, np.ndarray]) -> tuple[np.ndarray, SkillStatus]:
        if self._finished(record):
            return np.zeros(4, np.float32), SkillStatus(done=True)
        dist, value = self.policy.distribution(self.policy.batch_of_one(record))
        a = dist.sample() if self.sample else dist.mode()
        self.decision = Decision(
            self.expert.value,
            {k: np.array(record[k], copy=True) for k in self.policy.inputs},
            a[0].numpy().astype(np.float32),
            float(dist.log_prob(a)[0]),
            float(value[0]),
        )
        self.decisions += 1
        return np.clip(self.decision.action, -1.0, 1.0).astype(np.float32), SkillStatus()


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


def make_controller(task: str, policies: dict[str, ExpertPolicy], trained: tuple[str, ...], env_cfg: EnvConfig):
    """The controller of one sub-environment; the experts in ``trained`` sample, the others act by their mode."""
    skills = {Expert(e): SampledSkill(Expert(e), p, env_cfg, sample=e in trained) for e, p in policies.items()}
    if task == "full":
        return SemanticTaskPlanner(skills, env_cfg, PlannerConfig(mode="fsm"))  # type: ignore[arg-type]
    return SubtaskController(task, skills[Expert("nav" if task == "nav" else task)])


def env_fn(task: str) -> functools.partial:
    return functools.partial(gym.make, ENV_ID, camera=task in ("full", "pick"))


def info_row(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-environment ``i``'s info dict out of a vector env's batched one."""
    out: dict[str, Any] = {}
    for k, v in infos.items():
        if k.startswith("_") or not infos.get(f"_{k}", np.zeros(i + 1, bool))[i]:
            continue
        if isinstance(v, dict):
            out[k] = info_row(v, i)
        else:
            x = v[i]
            out[k] = x.item() if isinstance(x, np.generic) else x
    return out


def obs_row(obs: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {k: v[i] for k, v in obs.items()}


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
        obs = {k: torch.from_numpy(np.stack([t.decision.record[k] for t in ts])).to(device) for k in policy.inputs}
        return {
            "obs": obs,
            "actions": torch.from_numpy(np.stack([t.decision.action for t in ts])).to(device),
            "log_probs": torch.tensor([t.decision.log_prob for t in ts], dtype=torch.float32, device=device),
            "advantages": torch.from_numpy(adv).to(device),
            "returns": torch.from_numpy(ret).to(device),
        }


class RolloutRunner:
    """Steps ``envs`` (a vector env without autoreset) under one controller per sub-environment."""

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        tasks: list[str],
        policies: dict[str, ExpertPolicy],
        trained: tuple[str, ...],
        env_cfg: EnvConfig,
        seeds: Any,
        gamma: float,
    ):
        self.envs, self.tasks, self.trained = envs, tasks, trained
        self.n = envs.num_envs
        self.controllers = [make_controller(t, policies, trained, env_cfg) for t in tasks]
        self.seeds = seeds  # an iterator of scenario seeds, drawn in the order episodes start
        self.scalers = {e: ReturnScaler(self.n, gamma) for e in trained}
        self.obs: list[dict[str, np.ndarray]] = [{} for _ in range(self.n)]
        self.info: list[dict[str, Any]] = [{} for _ in range(self.n)]
        self.pending: list[Decision | None] = [None] * self.n  # the policy decision behind the next action
        self.actions = np.zeros((self.n, 4), np.float32)
        self.last: list[dict[str, Transition]] = [{} for _ in range(self.n)]  # awaiting their next value
        self.ep: list[dict[str, Any]] = [{} for _ in range(self.n)]
        self.camera = np.zeros(self.n, bool)

    # -- episodes -------------------------------------------------------------------------------
    def start(self) -> None:
        """Start a fresh episode in every sub-environment (the start of a run, and after a checkpoint)."""
        for i in range(self.n):
            self._reset(i)
            self._decide(i)

    def _reset(self, i: int) -> None:
        seed = int(next(self.seeds))
        mask = np.zeros(self.n, bool)
        mask[i] = True
        task = self.tasks[i]
        options: dict[str, Any] = {"reset_mask": mask} | ({} if task == "full" else {"task": task})
        obs, infos = self.envs.reset(seed=[seed if j == i else None for j in range(self.n)], options=options)
        self.obs[i], self.info[i] = obs_row(obs, i), info_row(infos, i)
        self.controllers[i].reset(self.info[i])
        for e in self.trained:
            self.scalers[e].ret[i] = 0.0
        self.ep[i] = {"seed": seed, "steps": 0, "returns": defaultdict(float)}

    def _close(self, i: int, expert: str, terminal: bool) -> None:
        t = self.last[i].pop(expert)
        t.terminal, t.segment_end = terminal, True
        t.next_value = 0.0 if terminal else t.decision.value  # V of the last state it acted in (see gae)
        self.scalers[expert].ret[i] = 0.0

    def _skill_done(self, i: int, expert: str) -> bool:
        skill = self.controllers[i].skills.get(Expert(expert))
        return bool(skill is not None and skill.status.done)

    def _decide(self, i: int) -> bool:
        """The controller's next action in env ``i``; False when the episode is over by the controller."""
        ctrl = self.controllers[i]
        before = {e: s.decisions for e, s in ctrl.skills.items()}
        wants = bool(ctrl.wants_camera)  # as the evaluation runner asks: before the planner acts
        action, expert = ctrl.act(skill_obs(self.obs[i], self.info[i]), self.info[i])
        self.camera[i] = wants
        self.actions[i] = action
        d = None
        if expert is not None and getattr(ctrl, "state", None) != "backoff":
            skill = ctrl.skills[expert]
            if skill.decisions != before[expert] and expert.value in self.trained:
                d = skill.decision
        self.pending[i] = d
        for e in list(self.last[i]):
            if d is not None and d.expert == e:
                self.last[i][e].next_value = d.value  # the segment goes on
                del self.last[i][e]
            else:
                self._close(i, e, terminal=self._skill_done(i, e))
        return expert is not None

    def _episode_over(self, i: int, rollout: Rollout, success: bool, collision: bool, why: str) -> None:
        ep = self.ep[i]
        rollout.episodes.append(EpisodeStats(ep["seed"], self.tasks[i], success, collision, ep["steps"], dict(ep["returns"]), why))

    def _outcome(self, i: int) -> tuple[bool, bool, str]:
        """Success, collision and why it ended (the env's failure reason, else how the skill ended)."""
        info, task = self.info[i], self.tasks[i]
        if task == "full":
            return bool(info.get("is_success", False)), bool(info.get("collision", False)), str(info.get("failure_reason", ""))
        o = subtask_outcome(task, self.controllers[i].skill.status, info)
        return o["success"], o["collision"], str(o["failure_reason"] or o["skill_status"])

    # -- one rollout ----------------------------------------------------------------------------
    def collect(self, steps_per_env: int) -> Rollout:
        """Step every sub-environment ``steps_per_env`` times; segments still open are cut at the end."""
        r = Rollout()
        for _ in range(steps_per_env):
            self._sync_camera()
            obs, _, term, trunc, infos = self.envs.step(self.actions)
            r.env_steps += self.n
            for i in range(self.n):
                self.obs[i], self.info[i] = obs_row(obs, i), info_row(infos, i)
                ep = self.ep[i]
                ep["steps"] += 1
                d = self.pending[i]
                if d is not None:
                    raw = float(self.info[i]["rewards"][d.expert])
                    t = Transition(i, d, reward=self.scalers[d.expert].scale(i, raw), raw_reward=raw)
                    r.transitions[d.expert].append(t)
                    self.last[i][d.expert] = t
                    ep["returns"][d.expert] += raw
                limit = MAX_STEPS.get(self.tasks[i], FULL_MAX_STEPS)
                if term[i] or trunc[i] or ep["steps"] >= limit:
                    for e in list(self.last[i]):
                        self._close(i, e, terminal=bool(term[i]) or self._skill_done(i, e))
                    self._episode_over(i, r, *self._outcome(i))
                    self._reset(i)
                    self._decide(i)
                elif not self._decide(i):
                    self._episode_over(i, r, *self._outcome(i))
                    self._reset(i)
                    self._decide(i)
        for i in range(self.n):  # the rollout's end cuts every segment (its next value is already known)
            for ts in r.transitions.values():
                mine = [t for t in ts if t.env == i]
                if mine:
                    mine[-1].segment_end = True
        return r

    def cut_all(self) -> None:
        """End every open segment (before episodes are restarted at a checkpoint)."""
        for i in range(self.n):
            for e in list(self.last[i]):
                self._close(i, e, terminal=False)

    def _sync_camera(self) -> None:
        if getattr(self, "_camera_sent", None) is None or not np.array_equal(self._camera_sent, self.camera):
            self.envs.set_attr("camera_requested", [bool(c) for c in self.camera])
            self._camera_sent = self.camera.copy()
