"""Each episode's outcome (failure reason, steps, set-downs) of a LeRobot policy in --env.type=hmer.

lerobot-eval reports success and return per episode; this replays the same episodes (the env and
ACT at inference are deterministic) and prints what the env says about each as JSON:

    python docs/results/lerobot-act-place/outcomes.py CKPT N [TASK]
"""

import json
import sys

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_policy, make_pre_post_processors

from hmer_data.lerobot.config import HmerEnv
from hmer_data.lerobot.env import HmerLeRobotEnv


def main() -> None:
    ckpt, n = sys.argv[1], int(sys.argv[2])
    task = sys.argv[3] if len(sys.argv) > 3 else "place"
    torch.set_num_threads(1)
    cfg = PreTrainedConfig.from_pretrained(ckpt)
    cfg.pretrained_path, cfg.device = ckpt, "cpu"
    policy = make_policy(cfg, env_cfg=HmerEnv(task=task))
    policy.eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=ckpt, preprocessor_overrides={"device_processor": {"device": "cpu"}})
    env = HmerLeRobotEnv(task, split="evaluation")  # the scenarios lerobot-eval --env.split=evaluation ran
    rows = []
    for seed in range(n):  # lerobot-eval --seed=0 runs seeds 0, 1, ...
        policy.reset()
        obs, info = env.reset(seed=seed)
        t = 0
        for t in range(env._max_episode_steps):  # noqa: B007  (t counts the steps taken)
            batch = preprocess_observation({k: v[None] for k, v in obs.items()})
            batch["task"] = [env.task_description]
            with torch.inference_mode():
                action = post(policy.select_action(pre(batch)))
            obs, _, term, trunc, info = env.step(action[0].numpy())
            if term or trunc:
                break
        rows.append(
            {
                "seed": seed,
                "scenario_seed": info["scenario_seed"],
                "success": info["is_success"],
                "failure_reason": "timeout" if trunc else info["failure_reason"],
                "stage": info["stage"],
                "steps": t + 1,
                "releases": env.base.placement_errors,  # [cm, deg] of each set-down in the slot
            }
        )
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
