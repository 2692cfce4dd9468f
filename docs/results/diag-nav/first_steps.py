"""A learned navigator's first steps on one nav sub-task reset, beside the demonstrator's manoeuvre on the same records.

python docs/results/diag-nav/first_steps.py CHECKPOINTS SEED STEPS
"""

import sys

import gymnasium as gym
import numpy as np
import torch

import hmer_data.envs  # noqa
from hmer_data.eval.methods import make_planner
from hmer_data.eval.subtasks import start_subtask, subtask_goal
from hmer_data.keys import NAV_MANOEUVRES, OBS_CLEARANCE, OBS_PATH, OBS_PREV_MANOEUVRE, Expert
from hmer_data.planner.demonstrator import demonstrator_decision
from hmer_data.planner.nav import goal_error
from hmer_data.planner.runner import skill_obs
from hmer_data.policies.learned import LearnedSkill, load_policy

torch.set_num_threads(1)
env = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
cfg = env.unwrapped.cfg
skill = LearnedSkill(Expert.NAV, load_policy(sys.argv[1], "nav"), cfg)
learned = skill.decide


def decide(r):
    a, k, st = learned(r)
    dk = demonstrator_decision(Expert.NAV, r, cfg)[1]
    p = r[OBS_PATH]
    alpha = np.degrees(np.arctan2(p[1], p[0]))
    probs = skill.policy.distribution(skill.policy.batch_of_one(r))[0].manoeuvre.probs[0].detach().numpy()
    print(
        f"prev={NAV_MANOEUVRES[int(np.argmax(r[OBS_PREV_MANOEUVRE]))] if r[OBS_PREV_MANOEUVRE].max() > 0 else 'none':12} k={NAV_MANOEUVRES[k]:12} dk={NAV_MANOEUVRES[dk]:12} dist={goal_error(r)[0]:.2f} alpha={alpha:+.0f} clear={np.round(r[OBS_CLEARANCE], 2)} pathok={p[-1]:.0f} p={np.round(probs, 2)}"
    )
    return a, k, st


skill.decide = decide
obs, info = start_subtask(env, "nav", int(sys.argv[2]), make_planner("rule-based-fsm", cfg))
skill.reset(subtask_goal("nav", info))
for _ in range(int(sys.argv[3])):
    a = skill.act(skill_obs(obs, info))
    obs, *_, info = env.step(a)
