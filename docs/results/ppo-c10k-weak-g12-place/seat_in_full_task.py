"""How the load sits on the forks in the full task: the insertion when the planner hands over to nav_to_slot and to place.

``seat_at_lift.py`` measures the seat on the pick sub-task; here HBC runs the whole task under the
planner (checkpoint folders that may mix experts, e.g. links to a fine-tuned picker beside the BC
navigator and placer) on tuning scenarios, and the forks' insertion (depth, lateral, yaw) is read
on the first step of the first ``nav_to_slot`` and of the first ``place``, beside the first release's
error. Prints a table per checkpoint folder.

Run: ``MUJOCO_GL=egl .venv/bin/python seat_in_full_task.py EPISODES NAME=CHECKPOINTS [NAME=CHECKPOINTS ...]``
"""

from __future__ import annotations

import math
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import hmer_data.envs  # noqa: F401
from hmer_data.envs import ENV_ID
from hmer_data.eval.methods import make_planner
from hmer_data.planner.runner import run_episode
from hmer_data.seeds import tuning_seeds


def episode(env, planner, seed: int) -> dict:
    seen: dict[str, tuple[float, float, float]] = {}

    def hook(obs, action, expert, info) -> None:
        s = planner.state.value
        if s in ("nav_to_slot", "place") and s not in seen:
            depth, lateral, yaw, _ = env.unwrapped.task.insertion()
            seen[s] = (depth, lateral * 100, math.degrees(yaw))

    r = run_episode(env, planner, seed, on_step=hook)
    return {"success": r.success, "seat": seen, "release": r.releases[0][0] if r.releases else math.nan}


def summary(values: list[float]) -> str:
    v = np.abs(np.asarray(values))
    return f"{np.median(v):.1f}, {np.percentile(v, 90):.1f}, {v.max():.1f}" if len(v) else "-"


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        sys.exit(__doc__)
    episodes, folders = int(argv[0]), [a.split("=", 1) for a in argv[1:]]
    env = gym.make(ENV_ID, camera=True)
    print(
        "| checkpoints | success | abs lateral cm at nav_to_slot (median, 90%, max) | at place | abs yaw deg at place | first release cm (median, 90%) |"
    )
    print("|---|---:|---|---|---|---|")
    for name, ckpt in folders:
        planner = make_planner("hbc", env.unwrapped.cfg, ckpt)
        rows = [episode(env, planner, s) for s in tuning_seeds(episodes)]
        lat_slot = [r["seat"]["nav_to_slot"][1] for r in rows if "nav_to_slot" in r["seat"]]
        lat_place = [r["seat"]["place"][1] for r in rows if "place" in r["seat"]]
        yaw_place = [r["seat"]["place"][2] for r in rows if "place" in r["seat"]]
        rel = np.array([r["release"] for r in rows if not math.isnan(r["release"])])
        print(
            f"| {name} | {sum(r['success'] for r in rows)}/{len(rows)} | {summary(lat_slot)} | {summary(lat_place)} "
            f"| {summary(yaw_place)} | {np.median(rel):.1f}, {np.percentile(rel, 90):.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1:])
