"""Rollout actors: each sub-environment's controller runs in that sub-environment's own process.

An expert's decision costs more than the env step it drives (a batch-of-one forward pass, sampling,
the pipeline: ``BENCHMARKS.md``). Made in the learner's process for every sub-environment, the
decisions serialise there while the other cores wait. So each process of the run's
:class:`~hmer_data.finetune.pool.ActorPool` holds a :class:`RolloutActor`: the env, its controller
(planner, pipelines, a copy of every policy) and its :class:`~hmer_data.finetune.rollout.RolloutRunner`.
The learner asks all of them at once (the pool runs actor 0 in the learner's process while the
workers run theirs) to collect a rollout, and sends the updated weights back once per update.

A process may hold several sub-environments (``--envs-per-process``), whose decisions are then
made in one forward pass per expert (``finetune.broker``). Each sub-environment has its own seed
stream (seeds ``i, i + n, i + 2n, ...`` of the run's range) and its own reward scalers, each
process its own torch random state for sampling, so what a process collects does not depend on
how fast the others are; ``resume_state`` carries all of it for ``--resume`` (``restore``).
"""

from __future__ import annotations

import functools
from typing import Any

import torch

from hmer_data.envs.task import RewardConfig
from hmer_data.finetune.broker import DecisionBroker, SubEnvThread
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


class RolloutActor:
    """One process's sub-environments and their controllers.

    It holds ``per_process`` sub-environments, indices ``index * per_process + j``; with
    ``demonstrator`` their controllers are the rule-based skills (no policies, no transitions); ``rewards``
    the env's reward coefficients (None: the env's defaults); ``sample_continuous`` False: the
    trained experts sample their discrete choices only (``PPOConfig.learn`` "decisions"); ``handover``
    the hand-over reward (``finetune.rollout``). One is stepped
    in the process's own thread, as before there were several; more are stepped each by its own
    thread, their decisions batched by a :class:`~hmer_data.finetune.broker.DecisionBroker`.
    """

    def __init__(
        self,
        index: int,
        num_envs: int,
        task: str | tuple[str, ...],
        policies: PolicySpec,
        trained: tuple[str, ...],
        seeds: tuple[int, int],
        torch_seed: int,
        gamma: float,
        keep_features: bool = False,
        per_process: int = 1,
        demonstrator: bool = False,
        rewards: RewardConfig | None = None,
        sample_continuous: bool = True,
        handover: float = 0.0,
    ):
        import hmer_data.envs  # noqa: F401 - registers the env (in a spawned worker)
        from hmer_data.envs.forklift_env import EnvConfig

        if index > 0:  # a worker process: one core, one thread
            torch.set_num_threads(1)
        self.index = index
        tasks = (task,) * per_process if isinstance(task, str) else tuple(task)
        if len(tasks) != per_process:
            raise ValueError(f"{per_process} sub-environments in this process, {len(tasks)} tasks")
        self.subenvs = tuple(range(index * per_process, (index + 1) * per_process))
        self.policies = {}
        for e, (config, state) in policies.items():
            p = ExpertPolicy(config)
            p.load_state_dict(state)
            self.policies[e] = p.eval()
        self.broker = DecisionBroker() if per_process > 1 else None
        self.threads = [SubEnvThread(f"subenv-{i}") for i in self.subenvs] if self.broker is not None else []

        env_cfg = EnvConfig() if rewards is None else EnvConfig(rewards=rewards)  # one config: the env's and its skills'

        def build(j: int, i: int, t: str) -> RolloutRunner:
            stream = SeedStream(seeds[0], seeds[1], offset=i, stride=num_envs)
            broker = (self.broker, j) if self.broker is not None else None
            return RolloutRunner(
                make_env(t, env_cfg), t, self.policies, trained, env_cfg, stream, gamma, keep_features, broker, demonstrator,
                sample_continuous, handover,
            )  # fmt: skip

        jobs = [functools.partial(build, j, i, t) for j, (i, t) in enumerate(zip(self.subenvs, tasks, strict=True))]
        self.runners = [th.run(job) for th, job in zip(self.threads, jobs, strict=True)] if self.threads else [jobs[0]()]
        g = torch.Generator().manual_seed(torch_seed + index)
        self.rng = g.get_state()

    @property
    def runner(self) -> RolloutRunner:
        """The first sub-environment's runner (the only one at one sub-environment per process)."""
        return self.runners[0]

    def _sampling(self, fn, *args):
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.rng)
            out = fn(*args)
            self.rng = torch.get_rng_state()
        return out

    def _each(self, method: str, *args) -> list[Any]:
        """``runner.method(*args)`` of every sub-environment: in this thread, or in their threads with the broker serving."""
        if self.broker is None:
            return [getattr(self.runners[0], method)(*args)]
        return self.broker.run(self.threads, [functools.partial(getattr(r, method), *args) for r in self.runners])

    def start(self) -> None:
        """Start a fresh episode in every sub-environment (the run's start, and after every checkpoint)."""
        self._sampling(self._each, "start")

    def collect(self, steps: int) -> Rollout:
        """``steps`` env steps in each sub-environment; every open segment is cut at the end (``RolloutRunner.collect``)."""
        rollouts = self._sampling(self._each, "collect", steps)
        for i, r in zip(self.subenvs, rollouts, strict=True):
            for ts in r.transitions.values():
                for t in ts:
                    t.env = i
        out = merge(rollouts)
        out.transitions, out.handovers = dict(out.transitions), dict(out.handovers)
        return out

    def load_policies(self, states: dict[str, dict[str, torch.Tensor]]) -> None:
        for e, s in states.items():
            self.policies[e].load_state_dict(s)

    def resume_state(self) -> dict[str, Any]:
        """What ``--resume`` needs of this process (``restore`` sets it)."""
        subenvs = [{"seed_position": r.seeds.position, "scalers": {e: s.state_dict() for e, s in r.scalers.items()}} for r in self.runners]
        if len(subenvs) == 1:  # the layout of runs with one sub-environment per process
            return {**subenvs[0], "rng": self.rng}
        return {"rng": self.rng, "subenvs": subenvs}

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a ``resume_state`` of this process."""
        self.rng = state["rng"]
        subenvs = state.get("subenvs", [state])
        if len(subenvs) != len(self.runners):
            raise ValueError(f"a resume state of {len(subenvs)} sub-environments for a process of {len(self.runners)}")
        for r, sub in zip(self.runners, subenvs, strict=True):
            r.seeds.position = int(sub["seed_position"])
            for e, s in sub["scalers"].items():
                r.scalers[e].load_state_dict(s)

    def close(self) -> None:
        if not self.threads:
            self.runners[0].env.close()
            return
        for th, r in zip(self.threads, self.runners, strict=True):
            th.run(r.env.close)
            th.stop()


def merge(rollouts: list[Rollout]) -> Rollout:
    """The actors' rollouts as one (transitions keep their actor's index as ``env``)."""
    out = Rollout()
    for r in rollouts:
        for e, ts in r.transitions.items():
            out.transitions[e].extend(ts)
        for e, hs in r.handovers.items():
            out.handovers[e].extend(hs)
        out.episodes.extend(r.episodes)
        out.env_steps += r.env_steps
    return out
