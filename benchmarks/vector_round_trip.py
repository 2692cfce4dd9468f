"""What one parent-worker round trip of a gymnasium vector env costs, on a carrying episode.

The same env stepped directly, in a ``SyncVectorEnv`` of one and in an ``AsyncVectorEnv`` of one
worker (spawn, ``info="compact"``): the difference between the first and the last is the lock-step
round trip that a 2-env ``AsyncVectorEnv`` pays once per vector step. Prints a table.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/vector_round_trip.py [--steps 400] [--repeats 3]``
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import functools
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_throughput import make_place_env  # noqa: E402  (the same worker factory as the main benchmark)


@dataclass
class Config:
    """Round-trip probe settings."""

    steps: int = 400
    """Control steps per timed repeat."""
    repeats: int = 3
    """Repeats per variant (median reported); variants are interleaved repeat by repeat."""


def timed(step, steps: int) -> float:
    a = np.zeros(4, dtype=np.float32)
    a[3] = 1.0  # keep the clamp latched
    t = time.perf_counter()
    for i in range(steps):
        a[0] = 0.05 if (i // 10) % 2 == 0 else -0.05
        step(a)
    return steps / (time.perf_counter() - t)


def main(cfg: Config) -> None:
    plain = make_place_env(False, "compact")
    plain.reset(seed=0)
    sync = gym.vector.SyncVectorEnv([functools.partial(make_place_env, False, "compact")])
    sync.reset(seed=0)
    asyn = gym.vector.AsyncVectorEnv([functools.partial(make_place_env, False, "compact")], context="spawn")
    asyn.reset(seed=0)
    variants = {"env.step": plain.step, "SyncVectorEnv(1)": lambda a: sync.step(a[None]), "AsyncVectorEnv(1)": lambda a: asyn.step(a[None])}
    rates: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(cfg.repeats):
        for name, step in variants.items():
            rates[name].append(timed(step, cfg.steps))
    asyn.close()
    sync.close()
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"# vector env round trip ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} CPUs)\n")
    print("| variant | steps/s (median) | [min - max] | ms/step |")
    print("|---|---:|---|---:|")
    for k, v in rates.items():
        print(f"| {k} | {med[k]:.0f} | [{min(v):.0f} - {max(v):.0f}] | {1000 / med[k]:.2f} |")
    rt = 1000 / med["AsyncVectorEnv(1)"] - 1000 / med["env.step"]
    print(f"\nRound trip of one AsyncVectorEnv step: {rt:.2f} ms (AsyncVectorEnv(1) ms/step - env.step ms/step).")


if __name__ == "__main__":
    main(tyro.cli(Config))
