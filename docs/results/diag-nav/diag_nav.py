"""HBC on tuning seeds, with the demonstrator's decision computed on every record the learned navigator acts on.

python docs/results/diag-nav/diag_nav.py CHECKPOINTS EPISODES

Prints each episode's outcome and, for a failed one, the navigator's last 12 steps: the learned
manoeuvre and the demonstrator's (k / dk), the commanded v and omega, learned / demonstrator, the
obstacle gaps and the speed. The last line counts the navigator's steps, those where the learner's
manoeuvre is the demonstrator's, and those where the demonstrator stands (|v| < 1e-3) while the
learner commands more than 0.1.
"""

import sys

import gymnasium as gym
import torch

import hmer_data.envs  # noqa: F401  (registers the env)
from hmer_data.eval.methods import make_planner
from hmer_data.keys import NAV_MANOEUVRES, OBS_OBSTACLES, OBS_STATE, Expert
from hmer_data.planner.demonstrator import demonstrator_decision
from hmer_data.planner.runner import run_episode
from hmer_data.seeds import tuning_seeds

torch.set_num_threads(1)
checkpoints, episodes = sys.argv[1], int(sys.argv[2])
env = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
cfg = env.unwrapped.cfg
stats = {"steps": 0, "demo_stop_learn_go": 0, "agree_k": 0}


def traced(planner, log):
    """The navigator's decide, logging the demonstrator's decision on the same record beside it."""
    skill = planner.skills[Expert.NAV]
    learned = skill.decide

    def decide(record):
        a, k, status = learned(record)
        da, dk = demonstrator_decision(Expert.NAV, record, cfg)
        gaps = record[OBS_OBSTACLES].round(2).tolist()
        log.append((planner.state.value, k, dk, float(a[0]), float(da[0]), float(a[1]), float(da[1]), gaps, float(record[OBS_STATE][0])))
        return a, k, status

    skill.decide = decide


for seed in tuning_seeds(episodes):
    planner = make_planner("hbc", cfg, checkpoints=checkpoints)
    log = []
    traced(planner, log)
    r = run_episode(env, planner, int(seed))
    for _, k, dk, v, dv, *_ in log:
        stats["steps"] += 1
        stats["agree_k"] += k == dk
        stats["demo_stop_learn_go"] += abs(dv) < 1e-3 and v > 0.1
    print(seed, r.success, r.failure_reason, r.failure_phase, r.steps, flush=True)
    if not r.success:
        for s, k, dk, v, dv, w, dw, g, vn in log[-12:]:
            print(
                f"   {s:>18} k={NAV_MANOEUVRES[k][:6]:6} dk={NAV_MANOEUVRES[dk][:6]:6} v={v:+.2f}/{dv:+.2f} w={w:+.2f}/{dw:+.2f} gaps={g} vnow={vn:+.2f}"
            )
print(stats)
