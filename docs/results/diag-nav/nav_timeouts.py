"""A learned navigator alone on nav sub-task resets (tuning seeds): how the episodes that do not finish end.

python docs/results/diag-nav/nav_timeouts.py CHECKPOINTS EPISODES

For each episode that does not reach its goal: how it ended, and over its last 100 steps the
learned manoeuvres, the demonstrator's on the same records, and the distance to the goal.
"""

import collections
import sys

import gymnasium as gym
import torch

import hmer_data.envs  # noqa: F401  (registers the env)
from hmer_data.eval.methods import make_planner
from hmer_data.eval.subtasks import MAX_STEPS, start_subtask, subtask_goal, subtask_outcome
from hmer_data.keys import NAV_MANOEUVRES, Expert
from hmer_data.planner.demonstrator import demonstrator_decision
from hmer_data.planner.nav import goal_error
from hmer_data.planner.runner import skill_obs
from hmer_data.policies.learned import LearnedSkill, load_policy
from hmer_data.seeds import tuning_seeds

torch.set_num_threads(1)
checkpoints, episodes = sys.argv[1], int(sys.argv[2])
env = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
cfg = env.unwrapped.cfg
handover = make_planner("rule-based-fsm", cfg)
skill = LearnedSkill(Expert.NAV, load_policy(checkpoints, "nav"), cfg)
ended = collections.Counter()
log = []
learned_decide = skill.decide


def decide(record):
    a, k, status = learned_decide(record)
    log.append((k, demonstrator_decision(Expert.NAV, record, cfg)[1], goal_error(record)[0]))
    return a, k, status


skill.decide = decide
for seed in tuning_seeds(episodes):
    obs, info = start_subtask(env, "nav", int(seed), handover)
    skill.reset(subtask_goal("nav", info))
    log.clear()
    for _ in range(MAX_STEPS["nav"]):
        a = skill.act(skill_obs(obs, info))
        if skill.status.done or skill.status.failed:
            break
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    out = subtask_outcome("nav", skill.status, info)
    ended[out["skill_status"]] += 1
    if not out["success"]:
        tail = log[-100:]
        learned = collections.Counter(NAV_MANOEUVRES[k] for k, _, _ in tail if 0 <= k < len(NAV_MANOEUVRES))
        demo = collections.Counter(NAV_MANOEUVRES[d] for _, d, _ in tail if d >= 0)
        dist = [d for *_, d in tail]
        print(f"{seed} {out['skill_status']} collision={out['collision']} steps={len(log)} goal {dist[0]:.2f} -> {dist[-1]:.2f} m")
        print(f"   learned {dict(learned)}")
        print(f"   demonstrator {dict(demo)}")
print(dict(ended))
