"""Rollout actors: each sub-environment's controller runs in that sub-environment's own process.

An expert's decision costs more than the env step it drives (a batch-of-one forward pass, sampling,
the pipeline: ``BENCHMARKS.md``). Made in the learner's process for every sub-environment, the
decisions serialise there while the other cores wait. So each process of the
``SharedMemoryVectorEnv`` holds a :class:`RolloutActor` instead of a bare env: the env, its
controller (planner, pipelines, a copy of every policy) and its
:class:`~hmer_data.finetune.rollout.RolloutRunner`. The learner asks all of them at once (the vector env's ``call``, which runs sub-environment
0 in its own process while the workers run theirs) to collect a rollout, and sends the updated
weights back once per update.

Each actor has its own seed stream (seeds ``index, index + n, index + 2n, ...`` of the run's
range), its own torch random state for sampling, and its own reward scalers, so what it collects
does not depend on how fast the other actors are; ``state``/``set_state`` carry all of it for
``--resume``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hmer_data.finetune.rollout import Rollout, RolloutRunner, make_env
from hmer_data.policies.policy import ExpertPolicy

PolicySpec = dict[str, tuple[dict[str, Any], dict[str, torch.Tensor]]]
"""Expert -> (policy config, state dict): how policies travel to the actors."""


def policy_spec(policies: dict[str, ExpertPolicy]) -> PolicySpec:
    return {e: (p.config, {k: v.detach().cpu() for k, v in p.state_dict().items()}) for e, p in policies.items()}


class SeedStream:
    """Scenario seeds ``start + offset + k * stride`` in the order this actor's episodes start."""

    def __init__(self, start: int, stop: int, offset: int = 0, stride: int = 1, position: int = 0):
        self.start, self.stop, self.offset, self.stride, self.position = start, stop, offset, stride, position

    def __iter__(self) -> SeedStream:
        return self

    def __next__(self) -> int:
        s = self.start + self.offset + self.position * self.stride
        self.position += 1
        if s >= self.stop:
            raise RuntimeError("the training seed range is exhausted; use another --seed")
        return s


class RolloutActor(gym.Env):
    """One sub-environment and its controller; driven only through ``call`` (never ``step``)."""

    observation_space = gym.spaces.Box(0.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(
        self,
        index: int,
        num_envs: int,
        task: str,
        policies: PolicySpec,
        trained: tuple[str, ...],
        seeds: tuple[int, int],
        torch_seed: int,
        gamma: float,
        keep_features: bool = False,
    ):
        import hmer_data.envs  # noqa: F401 - registers the env (in a spawned worker)
        from hmer_data.envs.forklift_env import EnvConfig

        if index > 0:  # a worker process: one core, one thread
            torch.set_num_threads(1)
        self.index = index
        self.policies = {}
        for e, (config, state) in policies.items():
            p = ExpertPolicy(config)
            p.load_state_dict(state)
            self.policies[e] = p.eval()
        self.env = make_env(task)
        self.seeds = SeedStream(seeds[0], seeds[1], offset=index, stride=num_envs)
        self.runner = RolloutRunner(self.env, task, self.policies, trained, EnvConfig(), self.seeds, gamma, keep_features)
        g = torch.Generator().manual_seed(torch_seed + index)
        self.rng = g.get_state()

    # gymnasium's interface, unused: the learner drives actors by ``call``.
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        return np.zeros(1, np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        raise RuntimeError("a RolloutActor is driven by call('collect', steps), not step()")

    def _sampling(self, fn, *args):
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.rng)
            out = fn(*args)
            self.rng = torch.get_rng_state()
        return out

    def start(self) -> None:
        """Start a fresh episode (the run's start, and after every checkpoint)."""
        self._sampling(self.runner.start)

    def collect(self, steps: int) -> Rollout:
        """``steps`` env steps; every open segment is cut at the end (``RolloutRunner.collect``)."""
        r = self._sampling(self.runner.collect, steps)
        for ts in r.transitions.values():
            for t in ts:
                t.env = self.index
        r.transitions = dict(r.transitions)
        return r

    def load_policies(self, states: dict[str, dict[str, torch.Tensor]]) -> None:
        for e, s in states.items():
            self.policies[e].load_state_dict(s)

    @property
    def resume_state(self) -> dict[str, Any]:
        """What ``--resume`` needs of this actor (read with ``get_attr``, set per actor with ``set_attr``)."""
        return {
            "seed_position": self.seeds.position,
            "rng": self.rng,
            "scalers": {e: s.state_dict() for e, s in self.runner.scalers.items()},
        }

    @resume_state.setter
    def resume_state(self, state: dict[str, Any]) -> None:
        self.seeds.position = int(state["seed_position"])
        self.rng = state["rng"]
        for e, s in state["scalers"].items():
            self.runner.scalers[e].load_state_dict(s)

    def close(self) -> None:
        self.env.close()


def merge(rollouts: list[Rollout]) -> Rollout:
    """The actors' rollouts as one (transitions keep their actor's index as ``env``)."""
    out = Rollout()
    for r in rollouts:
        for e, ts in r.transitions.items():
            out.transitions[e].extend(ts)
        out.episodes.extend(r.episodes)
        out.env_steps += r.env_steps
    return out
