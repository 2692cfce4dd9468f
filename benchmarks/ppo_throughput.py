"""PPO training throughput end to end, against the same vector env driven by the demonstrator and stepping random actions.

Both on one task (the place sub-task by default) and ``--envs`` sub-environments of
``SharedMemoryVectorEnv``, reset the way ``hmer-finetune`` resets them (one at a time, with the
sub-task's options). PPO's figure comes from a real ``hmer-finetune`` run's ``updates.csv``:
environment steps over the time spent in rollouts plus updates (the evaluations at its start and
end are left out). The demonstrator-driven figure runs the same pool of rollout actors,
planner and pipelines with the rule-based skills deciding (camera rendered where the planner asks);
end to end / demonstrator-driven is the ratio the target is about (>= 0.6).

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
    steps: int = 49_152
    """Environment steps of each measurement (PPO: rounded to whole updates of --rollout-steps).
    The default passes the critic warm-up (5 updates: no actor backward pass) and the actor's
    learning-rate ramp (10: small steps, so the target KL rarely stops an update's epochs) and
    leaves 9 updates of the steady state that makes up a long run."""
    rollout_steps: int = 2048
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO settings of the measured runs: hmer-finetune's defaults (the anchored warm start)."""
    encoders: tuple[str, ...] = ("trained", "frozen")
    """Measure PPO with the encoders trained (``--ppo.train-encoder``) and/or frozen."""
    sb3: bool = False
    """Also Stable-Baselines3's PPO on the same sub-task and sub-environment count (``pip install -e .[sb3]``):
    ``MultiInputPolicy`` on the env's observations (``finetune.sb3.SB3SubtaskEnv``), a ``SubprocVecEnv``,
    rollouts of --rollout-steps, the same epochs and minibatch size."""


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


def demonstrator_steps_per_s(task: str, envs: int, steps: int) -> float:
    """The same pool of rollout actors, planner and pipelines, driven by the demonstrator's rule-based skills.

    What PPO's rollouts would cost if the decisions were free of networks: the camera rendered where
    the planner asks for it, the episodes reset by the actors as in ``hmer-finetune``.
    """
    import hmer_data.envs  # noqa: F401
    from hmer_data.finetune.actor import RolloutActor
    from hmer_data.finetune.pool import ActorPool
    from hmer_data.finetune.run import TRAINING_SEEDS_START

    seeds = (TRAINING_SEEDS_START, TRAINING_SEEDS_START + 100_000)
    actors = [functools.partial(RolloutActor, i, envs, task, {}, (), seeds, 0, 0.99, False, 1, True) for i in range(envs)]
    with ActorPool(actors) as pool:
        pool.call("start")
        pool.call("collect", 50)  # past first-use costs (renderers, caches)
        t = time.perf_counter()
        n = sum(r.env_steps for r in pool.call("collect", steps // envs))
        return n / (time.perf_counter() - t)


def sb3_steps_per_s(cfg: Config) -> float:
    """Env steps/s of Stable-Baselines3's PPO learning on the sub-task for --steps steps (one torch thread in the learner)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from hmer_data.finetune.sb3 import SB3SubtaskEnv

    if cfg.task == "full":
        raise SystemExit("--sb3: a sub-task (nav, pick or place); SB3 has no planner to run the full task under")
    torch.set_num_threads(1)
    makers = [functools.partial(SB3SubtaskEnv, cfg.task, 1_500_000, cfg.envs, i) for i in range(cfg.envs)]
    vec = SubprocVecEnv(makers, start_method="spawn")
    try:
        model = PPO(
            "MultiInputPolicy",
            vec,
            n_steps=cfg.rollout_steps // cfg.envs,
            batch_size=cfg.ppo.minibatch_size,
            n_epochs=cfg.ppo.epochs,
            learning_rate=cfg.ppo.lr,
            gamma=cfg.ppo.gamma,
            device="cpu",
            seed=0,
            verbose=0,
        )
        t = time.perf_counter()
        model.learn(total_timesteps=cfg.steps)
        return model.num_timesteps / (time.perf_counter() - t)
    finally:
        vec.close()


def ppo_steps_per_s(cfg: Config, ppo: PPOConfig) -> dict[str, float]:
    """Rollout-only and end-to-end steps/s of a real ``hmer-finetune`` run, over all its updates and
    over those after the warm-up and the ramp (the steady state)."""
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
    steady = [r for r in rows if int(r["update"]) >= ppo.critic_warmup_updates + ppo.actor_ramp_updates] or rows

    def rate(rs: list[dict]) -> tuple[float, float, float]:
        roll, upd = sum(float(r["rollout_s"]) for r in rs), sum(float(r["update_s"]) for r in rs)
        steps = len(rs) * cfg.rollout_steps
        return steps / (roll + upd), steps / roll, upd / len(rs)

    (e2e_all, _, _), (e2e, roll, upd) = rate(rows), rate(steady)
    return {"e2e": e2e, "rollouts": roll, "update_s": upd, "e2e_all": e2e_all, "updates": len(rows), "steady": len(steady)}


def main(cfg: Config) -> None:
    rand = random_steps_per_s(cfg.task, cfg.envs, min(cfg.steps, 8192))
    demo = demonstrator_steps_per_s(cfg.task, cfg.envs, min(cfg.steps, 8192))
    rows = []
    for enc in cfg.encoders:
        if enc not in ("trained", "frozen"):
            raise SystemExit(f"--encoders: trained and/or frozen, got {enc!r}")
        rows.append((enc, ppo_steps_per_s(cfg, replace(cfg.ppo, train_encoder=enc == "trained"))))
    print(f"PPO throughput, task {cfg.task}, {cfg.envs} envs, updates of {cfg.rollout_steps} steps ({os.cpu_count()} CPUs)\n")
    print("| measurement | env steps/s | end to end / random | end to end / demonstrator-driven (target 0.6) |")
    print("|---|---:|---:|---:|")
    print(f"| vector env, random actions | {rand:.0f} | | |")
    print(f"| the same vector env of rollout actors, planner and pipelines, driven by the demonstrator | {demo:.0f} | | |")
    for enc, m in rows:
        n = f"{m['steady']:.0f} of {m['updates']:.0f} updates"
        print(f"| encoders {enc}: rollouts only (sampling, planner, pipelines), steady state ({n}) | {m['rollouts']:.0f} | | |")
        print(
            f"| encoders {enc}: end to end, steady state ({m['update_s']:.2f} s per update) | {m['e2e']:.0f} | {m['e2e'] / rand:.2f}x "
            f"| **{m['e2e'] / demo:.2f}x** |"
        )
        print(
            f"| encoders {enc}: end to end, whole run (warm-up and ramp included) | {m['e2e_all']:.0f} | {m['e2e_all'] / rand:.2f}x "
            f"| {m['e2e_all'] / demo:.2f}x |"
        )
    if cfg.sb3:
        sb3 = sb3_steps_per_s(cfg)
        print(f"| Stable-Baselines3 PPO, `MultiInputPolicy`, same sub-environments and rollout size | {sb3:.0f} | | |")
        for enc, m in rows:
            print(f"| encoders {enc}: hmer-finetune end to end (whole run) / Stable-Baselines3 (target 1.5) | **{m['e2e_all'] / sb3:.2f}x** | | |")


if __name__ == "__main__":
    main(tyro.cli(Config))
