"""Where a PPO rollout step's time goes, against a random-action step of the same env, in one process.

One :class:`~hmer_data.finetune.actor.RolloutActor` (the experts sampling, as ``hmer-finetune``
runs them in each sub-environment's process) collects on the full task, and the same env steps
uniform random actions (reset when an episode ends), in alternating rounds. Each rollout step is
split by timing the calls it makes:

- the env step, and the share of it spent on the steps on which the picker's camera is rendered
  (the random actions never ask for it);
- the experts' pipelines (``planner.pipeline``: the records the policies read);
- the networks: encoders, actor and critic heads, sampling;
- the rest: the planner, transitions and bookkeeping.

The last rows say what fraction of the random-action rate a rollout would reach with the networks
free, and with the networks and pipelines free: a ceiling on ``ppo_throughput.py``'s end-to-end
ratio (which also pays the updates) that no change to the networks' speed can lift.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/rollout_breakdown.py --checkpoints BC_DIR [--rounds 3 --steps 1000]``
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import statistics
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro


@dataclass
class Config:
    """Rollout breakdown settings."""

    checkpoints: Path
    """BC experts (hmer-train-bc outputs) or an hmer-finetune step folder."""
    rounds: int = 3
    """Alternating rounds of random-action steps and rollout steps; figures are medians over rounds."""
    steps: int = 1000
    """Steps of each kind per round."""
    frozen_encoder: bool = False
    """Collect as ``--ppo.no-train-encoder`` does (each decision keeps its encoder features)."""
    seed: int = 10_500_000
    """First scenario seed (training seeds; the same for both kinds of step)."""


class Timers:
    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)

    def wrap(self, obj: Any, name: str, key: str, when=None) -> None:
        """Time every call of ``obj.name`` under ``key`` (and under ``key + '|camera'`` when ``when()``)."""
        f = getattr(obj, name)

        def timed(*args, **kwargs):
            t = time.perf_counter()
            out = f(*args, **kwargs)
            dt = time.perf_counter() - t
            self.total[key] += dt
            if when is not None and when():
                self.total[key + "|camera"] += dt
            return out

        object.__setattr__(obj, name, timed)  # instance attribute: also on an nn.Module (forward)


def make_actor(cfg: Config):
    from hmer_data.finetune.actor import RolloutActor, policy_spec
    from hmer_data.finetune.ppo import PPOConfig
    from hmer_data.finetune.run import FinetuneConfig, load_start

    fcfg = FinetuneConfig(checkpoints=cfg.checkpoints, out=Path("unused"), ppo=PPOConfig(train_encoder=not cfg.frozen_encoder))
    policies = load_start(fcfg)
    experts = ("nav", "pick", "place")
    return RolloutActor(0, 1, "full", policy_spec(policies), experts, (cfg.seed, cfg.seed + 1_000_000), 0, 0.99, cfg.frozen_encoder)


def instrument(actor) -> Timers:
    tm = Timers()
    runner = actor.runner
    tm.wrap(runner.env, "step", "env step", when=lambda: runner.camera)
    for skill in runner.controller.skills.values():
        p = skill.policy
        tm.wrap(skill.pipeline, "update", "pipelines")
        tm.wrap(p, "features", "encoders")
        tm.wrap(p.actor, "forward", "heads")
        tm.wrap(p.critic, "forward", "heads")
        tm.wrap(p, "sample_one", "sampling")
        tm.wrap(p, "distribution_from_output", "sampling")
    return tm


def random_round(env, rng: np.random.Generator, steps: int, seeds) -> float:
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        if term or trunc:
            env.reset(seed=next(seeds))
    return (time.perf_counter() - t) / steps


def main(cfg: Config) -> None:
    import itertools

    import hmer_data.envs  # noqa: F401
    from hmer_data.finetune.rollout import make_env

    torch.set_num_threads(1)
    actor = make_actor(cfg)
    tm = instrument(actor)
    env = make_env("full")
    seeds = itertools.count(cfg.seed + 500_000)
    env.reset(seed=next(seeds))
    rng = np.random.default_rng(0)
    actor.start()
    actor.collect(200)  # past the first episode's start
    rows: dict[str, list[float]] = defaultdict(list)
    for _ in range(cfg.rounds):
        rows["random"].append(random_round(env, rng, cfg.steps, seeds))
        tm.total.clear()
        t = time.perf_counter()
        actor.collect(cfg.steps)
        total = time.perf_counter() - t
        rows["rollout"].append(total / cfg.steps)
        for k, v in tm.total.items():
            rows[k].append(v / cfg.steps)
        nets = sum(tm.total[k] for k in ("encoders", "heads", "sampling"))
        accounted = tm.total["env step"] + tm.total["pipelines"] + nets
        rows["rest"].append((total - accounted) / cfg.steps)
        rows["ceiling_nets"].append(rows["random"][-1] / ((total - nets) / cfg.steps))
        rows["ceiling_nets_pipes"].append(rows["random"][-1] / ((total - nets - tm.total["pipelines"]) / cfg.steps))
        rows["ratio"].append(rows["random"][-1] / rows["rollout"][-1])
    env.close()
    actor.close()

    def ms(k: str) -> str:
        return f"{1e3 * statistics.median(rows[k]):.3f}" if rows[k] else "0"

    print(
        f"\nfull task, one process, {cfg.rounds} rounds of {cfg.steps} steps each (medians); encoders {'frozen' if cfg.frozen_encoder else 'trained'}\n"
    )
    print("| per step | ms |")
    print("|---|---:|")
    print(f"| random-action env step | {ms('random')} |")
    print(f"| rollout step, all of it | {ms('rollout')} |")
    print(f"| - env step | {ms('env step')} |")
    print(f"|   of which on camera steps | {ms('env step|camera')} |")
    print(f"| - pipelines | {ms('pipelines')} |")
    print(f"| - encoders | {ms('encoders')} |")
    print(f"| - actor and critic heads | {ms('heads')} |")
    print(f"| - sampling | {ms('sampling')} |")
    print(f"| - planner, transitions, bookkeeping | {ms('rest')} |")
    print()
    print("| rollout steps/s / random-action steps/s | ratio |")
    print("|---|---:|")
    print(f"| measured | {statistics.median(rows['ratio']):.2f} |")
    print(f"| with the networks free | {statistics.median(rows['ceiling_nets']):.2f} |")
    print(f"| with the networks and the pipelines free | {statistics.median(rows['ceiling_nets_pipes']):.2f} |")


if __name__ == "__main__":
    main(tyro.cli(Config))
