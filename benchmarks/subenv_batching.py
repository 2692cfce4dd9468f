"""Rollout steps per second of one process holding 1, 2, 4, ... sub-environments (``--envs-per-process``).

One :class:`~hmer_data.finetune.actor.RolloutActor` per setting, the experts sampling under the
planner on the full task (or one sub-task), one torch thread, in this process: the figure is what
one core of a ``hmer-finetune`` run collects. With several sub-environments a process steps each in
its own thread and makes their decisions in one forward pass per expert
(``hmer_data.finetune.broker``). Rounds alternate between the settings (the host is noisy); the
table gives medians, and the ratio of each setting to one sub-environment per process.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/subenv_batching.py --checkpoints BC_DIR [--per-process 1 2 4] [--task full]``
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import datetime as _dt
import importlib.metadata as _md
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro


@dataclass
class Config:
    checkpoints: Path
    """BC experts (hmer-train-bc outputs: DIR/nav, DIR/pick, DIR/place)."""
    task: str = "full"
    per_process: tuple[int, ...] = (1, 2, 4)
    """Sub-environments per process to compare."""
    steps: int = 400
    """Env steps per sub-environment in each round."""
    rounds: int = 3
    seed: int = 1_500_000
    """First scenario seed (tuning range)."""


def make_actor(cfg: Config, k: int):
    from hmer_data.finetune.actor import RolloutActor, policy_spec
    from hmer_data.finetune.run import FinetuneConfig, load_start

    tasks = (cfg.task,)
    fcfg = FinetuneConfig(checkpoints=cfg.checkpoints, out=Path("unused"), tasks=tasks, experts=_experts(cfg.task))
    spec = policy_spec(load_start(fcfg))
    return RolloutActor(0, k, cfg.task, spec, fcfg.experts, (cfg.seed, cfg.seed + 100_000), 0, 0.99, False, k)


def _experts(task: str) -> tuple[str, ...]:
    return ("nav", "pick", "place") if task == "full" else (task,)


def main(cfg: Config) -> None:
    torch.set_num_threads(1)
    actors = {k: make_actor(cfg, k) for k in cfg.per_process}
    try:
        for a in actors.values():
            a.start()
            a.collect(50)  # past the first records (renderers, caches)
        rows: dict[int, list[float]] = {k: [] for k in actors}
        decisions: dict[int, list[float]] = {k: [] for k in actors}
        for _ in range(cfg.rounds):
            for k, a in actors.items():
                t = time.perf_counter()
                r = a.collect(cfg.steps)
                rows[k].append(r.env_steps / (time.perf_counter() - t))
                decisions[k].append(sum(len(ts) for ts in r.transitions.values()) / max(r.env_steps, 1))
    finally:
        for a in actors.values():
            a.close()
    base = float(np.median(rows[cfg.per_process[0]]))
    print(f"# Sub-environments per process, {cfg.task} task, {cfg.rounds} rounds of {cfg.steps} steps per sub-environment")
    print(f"{_dt.datetime.now(_dt.UTC).isoformat(timespec='minutes')}, mujoco {_md.version('mujoco')}, torch {torch.__version__}, checkpoints {cfg.checkpoints}")
    print()
    print(f"| sub-environments per process | env steps/s (median; min-max) | policy decisions per step | / {cfg.per_process[0]} per process |")
    print("|---:|---:|---:|---:|")
    for k in actors:
        m = float(np.median(rows[k]))
        print(f"| {k} | {m:.0f} ({min(rows[k]):.0f}-{max(rows[k]):.0f}) | {np.median(decisions[k]):.2f} | **{m / base:.2f}x** |")


if __name__ == "__main__":
    main(tyro.cli(Config))
