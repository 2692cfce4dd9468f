"""Carry a load to its slot with one navigator, place it with one placer: the hand-over and the release.

    python docs/notes/placement/handover.py NAV PLACE CKPT N

NAV and PLACE are ``rule`` or ``learned`` (the BC experts in CKPT/nav, CKPT/place). Each of N
tuning seeds starts as the transport sub-task does (``hmer_data.eval.subtasks``: the rule-based
planner brings the load to the transport start); the navigator drives to the slot approach, the
placer takes over. Prints the pose error at the hand-over (dx, dy [cm], and the raw dyaw field x 57.3)
and the env's release error [cm, deg].
"""

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np
import torch

from hmer_data.eval import subtasks as st
from hmer_data.keys import OBS_POSE_ERROR, Expert
from hmer_data.planner.rule_based import rule_based_skills
from hmer_data.planner.runner import skill_obs
from hmer_data.policies.learned import LearnedSkill, load_policy
from hmer_data.seeds import tuning_seeds


def run_skill(env, skill, obs, info):
    for _ in range(900):
        a = skill.act(skill_obs(obs, info))
        if skill.status.done or skill.status.failed:
            return obs, info, True
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            return obs, info, False
    return obs, info, False


def main() -> None:
    nav_by, place_by, ckpt, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    torch.set_num_threads(1)
    st._init("rule-based", None, ("nav", "place"))
    env = st._w["env"]
    cfg = env.unwrapped.cfg
    rule = rule_based_skills(cfg)
    nav = rule[Expert.NAV] if nav_by == "rule" else LearnedSkill(Expert.NAV, load_policy(ckpt, "nav"), cfg)
    place = rule[Expert.PLACE] if place_by == "rule" else LearnedSkill(Expert.PLACE, load_policy(ckpt, "place"), cfg)
    hand, rel = [], []
    for seed in tuning_seeds(n):
        obs, info = st.start_subtask(env, "transport", seed, st._w["handover"])
        if obs is None:
            continue
        nav.reset(st.subtask_goal("transport", info))
        obs, info, arrived = run_skill(env, nav, obs, info)
        if not (arrived and nav.status.done):
            print(seed, "the navigator did not arrive", nav.status)
            continue
        hand.append(np.asarray(obs[OBS_POSE_ERROR])[:3] * [100, 100, 57.3])
        place.reset(None)
        run_skill(env, place, obs, info)
        r = env.unwrapped.placement_errors
        rel.append(r[-1] if r else [np.nan, np.nan])
        print(seed, "hand-over", np.round(hand[-1], 2).tolist(), "release", np.round(r, 2).tolist(), flush=True)
    print(
        f"{nav_by} navigator, {place_by} placer: mean |hand-over| {np.abs(hand).mean(0).round(2).tolist()}, mean release {np.nanmean(rel, 0).round(2).tolist()}"
    )


if __name__ == "__main__":
    main()
