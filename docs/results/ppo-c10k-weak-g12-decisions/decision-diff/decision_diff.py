"""Where a fine-tuned expert decides differently from its BC start, on the states BC itself visits.

BC acts (by its mode) on the sub-task's resets; at every decision the fine-tuned policy's mode is
computed on the same record. Prints, per manoeuvre BC chose: decisions, how often the fine-tuned
manoeuvre differs, and the mean |difference| of the continuous modes (normalised action units).
Usage: python decision_diff.py BC_DIR FT_DIR EXPERT EPISODES
"""

import collections
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
import gymnasium as gym
import numpy as np
import torch

import hmer_data.envs  # noqa
from hmer_data.eval.subtasks import subtask_goal
from hmer_data.keys import MANOEUVRES, Expert
from hmer_data.planner.runner import skill_obs
from hmer_data.policies.learned import LearnedSkill, load_policy
from hmer_data.seeds import tuning_seeds

bc_dir, ft_dir, expert, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
torch.set_num_threads(1)
bc, ft = load_policy(bc_dir, expert), load_policy(ft_dir, expert)
stats = collections.defaultdict(lambda: [0, 0, []])


class Both(LearnedSkill):
    def decide(self, record):
        out = super().decide(record)
        if not out[2].done:
            a0, k0 = bc.mode_one(record)
            a1, k1 = ft.mode_one(record)
            s = stats[k0]
            s[0] += 1
            s[1] += int(k0 != k1)
            s[2].append(np.abs(a0 - a1)[bc.cont_index.numpy()])
        return out


env = gym.make("hmer/ForkliftWarehouse-v0", camera=expert == "pick")
cfg = env.unwrapped.cfg
skill = Both(Expert(expert), bc, cfg)
for seed in tuning_seeds(n):
    obs, info = env.reset(seed=int(seed), options={"task": expert})
    skill.reset(subtask_goal(expert, info))
    for _ in range(1500):
        env.unwrapped.request_camera(expert == "pick")
        a = skill.act(skill_obs(obs, info))
        if skill.status.done or skill.status.failed:
            break
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
names = MANOEUVRES[Expert(expert)]
tot = sum(s[0] for s in stats.values())
print(f"{expert}: {tot} decisions over {n} episodes; manoeuvre changed at {sum(s[1] for s in stats.values())}")
for k, (d, c, diffs) in sorted(stats.items()):
    name = names[k] if 0 <= k < len(names) else str(k)
    m = np.mean(diffs, axis=0)
    print(f"  {name:>10}: {d:5d} decisions, {c:4d} changed ({c / d:.1%}), mean |continuous mode diff| {np.round(m, 4).tolist()}")
