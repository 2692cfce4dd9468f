"""PPO training throughput end to end, against the same vector env stepping random actions.

Both on one task (the place sub-task by default) and ``--envs`` sub-environments of
``SharedMemoryVectorEnv``, reset the way ``hmer-finetune`` resets them (one at a time, with the
sub-task's options). PPO's figure comes from a real ``hmer-finetune`` run's ``updates.csv``:
environment steps over the time spent in rollouts plus updates (the evaluations at its start and
end are left out). Prints a table; the ratio is what the issue's gate is about (>= 0.6).

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/ppo_throughput.py --checkpoints BC_DIR [--task place] [--steps 4096]``
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import csv
import functools
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import tyro

from hmer_data.finetune.ppo import PPOConfig


@dataclass
class Config:
    """PPO throughput probe settings."""

    checkpoints: Path
    """BC experts (hmer-train-bc outputs) to fine-tune."""
    task: str = "place"
    """nav, pick, place (sub-task resets) or full (under the planner; fine-tunes all three experts)."""
    envs: int = 2
    steps: int = 4096
    """Environment steps of each measurement (PPO: rounded to whole updates of --rollout-steps)."""
    rollout_steps: int = 2048
    ppo: PPOConfig = field(default_factory=lambda: PPOConfig(critic_warmup_updates=0, actor_ramp_updates=0, init_std=0.01, bc_kl_coef=1.0))
    """PPO settings of the measured runs. By default those of the anchored warm start
    (docs/results.md), without the critic warm-up: its updates skip the actor's backward pass,
    so a short run inside it would time cheaper updates than the run's steady state."""
    encoders: tuple[str, ...] = ("trained", "frozen")
    """Measure PPO with the encoders trained (``--ppo.train-encoder``) and/or frozen."""


def random_steps_per_s(task: str, envs: int, steps: int) -> float:
    from gymnasium.vector import AutoresetMode

    import hmer_data.envs  # noqa: F401
    from hmer_data.envs.vector import SharedMemoryVectorEnv
    from hmer_data.finetune.rollout import make_env

    v = SharedMemoryVectorEnv([functools.partial(make_env, task)] * envs, autoreset_mode=AutoresetMode.DISABLED)
    try:
        rng = np.random.default_rng(0)
        opts = {} if task == "full" else {"task": task}
        v.reset(seed=list(range(envs)), options=opts)
        seed = envs
        t = time.perf_counter()
        for _ in range(steps // envs):
            _, _, term, trunc, _ = v.step(rng.uniform(-1, 1, (envs, 4)).astype(np.float32))
            for i in np.flatnonzero(term | trunc):
                mask = np.zeros(envs, bool)
                mask[i] = True
                v.reset(seed=[seed] * envs, options={**opts, "reset_mask": mask})
                seed += 1
        return (steps // envs) * envs / (time.perf_counter() - t)
    finally:
        v.close()


def ppo_steps_per_s(cfg: Config, ppo: PPOConfig) -> tuple[float, float, float, int]:
    from hmer_data.finetune.run import FinetuneConfig, finetune

    experts = ("nav", "pick", "place") if cfg.task == "full" else ("nav" if cfg.task == "nav" else cfg.task,)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "ft"
        finetune(
            FinetuneConfig(
                checkpoints=cfg.checkpoints,
                out=out,
                experts=experts,
                tasks=(cfg.task,),
                steps=cfg.steps,
                envs=cfg.envs,
                rollout_steps=cfg.rollout_steps,
                eval_every=10**9,
                eval_episodes=1,
                eval_workers=1,
                ppo=ppo,
                progress=False,
            )
        )
        with (out / "updates.csv").open() as f:
            rows = list(csv.DictReader(f))
    steps = int(rows[-1]["step"])
    roll = sum(float(r["rollout_s"]) for r in rows)
    upd = sum(float(r["update_s"]) for r in rows)
    return steps / (roll + upd), steps / roll, upd / len(rows), steps


def main(cfg: Config) -> None:
    rand = random_steps_per_s(cfg.task, cfg.envs, cfg.steps)
    rows = []
    for enc in cfg.encoders:
        if enc not in ("trained", "frozen"):
            raise SystemExit(f"--encoders: trained and/or frozen, got {enc!r}")
        rows.append((enc, *ppo_steps_per_s(cfg, replace(cfg.ppo, train_encoder=enc == "trained"))))
    print(f"PPO throughput, task {cfg.task}, {cfg.envs} envs, updates of {cfg.rollout_steps} steps ({os.cpu_count()} CPUs)\n")
    print("| measurement | env steps/s | per update | end to end / random |")
    print("|---|---:|---:|---:|")
    print(f"| vector env, random actions | {rand:.0f} | | |")
    for enc, e2e, roll, upd, steps in rows:
        print(
            f"| PPO, encoders {enc}: rollouts only (policy sampling, planner, pipelines) | {roll:.0f} | {cfg.rollout_steps / roll:.2f} s | |"
        )
        print(
            f"| PPO, encoders {enc}: end to end ({steps} steps, rollouts + updates) | {e2e:.0f} | update {upd:.2f} s | **{e2e / rand:.2f}x** |"
        )


if __name__ == "__main__":
    main(tyro.cli(Config))
