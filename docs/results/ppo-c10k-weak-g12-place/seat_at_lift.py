"""How a picker seats the load: the forks' insertion (depth, lateral, yaw) at the step its skill is done.

The pick sub-task counts a lift as a success however the load sits on the forks; the placer then
sets down the load where it sits. This runs pickers on the same pick sub-task scenarios (tuning
seeds; half start from the rule-based planner's hand-over, as ``hmer-eval subtasks``) and prints,
per picker, the success count and the distribution of the insertion at the lift.

Run: ``MUJOCO_GL=egl .venv/bin/python seat_at_lift.py EPISODES NAME=CHECKPOINTS [NAME=CHECKPOINTS ...]``
(CHECKPOINTS: an hmer-train-bc output with pick/, or an hmer-finetune step folder). Prints a table.
"""

from __future__ import annotations

import math
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import torch

import hmer_data.envs  # noqa: F401
from hmer_data.envs import ENV_ID
from hmer_data.eval.methods import make_planner
from hmer_data.eval.subtasks import run_subtask, start_subtask
from hmer_data.keys import Expert
from hmer_data.policies.learned import LearnedSkill, load_policy
from hmer_data.seeds import tuning_seeds


def seat(env, skill, seed: int, handover) -> tuple[bool, tuple[float, float, float]] | None:
    obs, info = start_subtask(env, "pick", seed, handover)
    if obs is None:
        return None
    run_subtask(env, skill, "pick", obs, info)
    depth, lateral, yaw, _ = env.unwrapped.task.insertion()
    return bool(skill.status.done), (depth, lateral, math.degrees(yaw))


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        sys.exit(__doc__)
    torch.set_num_threads(1)
    episodes, pickers = int(argv[0]), [a.split("=", 1) for a in argv[1:]]
    env = gym.make(ENV_ID, camera=True)
    handover = make_planner("rule-based-fsm", env.unwrapped.cfg)
    print("| picker | lifted | depth m (median, 10-90%) | abs lateral cm (median, 90%, max) | abs yaw deg (median, 90%, max) |")
    print("|---|---:|---|---|---|")
    for name, ckpt in pickers:
        skill = LearnedSkill(Expert.PICK, load_policy(ckpt, "pick"), env.unwrapped.cfg)
        rows = [seat(env, skill, s, handover) for s in tuning_seeds(episodes)]
        done = np.array([v for ok, v in (r for r in rows if r is not None) if ok])
        d, lat, yaw = done[:, 0], np.abs(done[:, 1]) * 100, np.abs(done[:, 2])
        print(
            f"| {name} | {len(done)}/{len(rows)} | {np.median(d):.2f} ({np.percentile(d, 10):.2f}-{np.percentile(d, 90):.2f}) "
            f"| {np.median(lat):.1f}, {np.percentile(lat, 90):.1f}, {lat.max():.1f} "
            f"| {np.median(yaw):.2f}, {np.percentile(yaw, 90):.2f}, {yaw.max():.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1:])
