"""Several sub-environments in one process, their experts' decisions made in one forward pass.

A decision at a batch of one costs more than the env step it drives (``BENCHMARKS.md``), and most
of that cost is the same for one record or for eight. So a rollout process may hold several
sub-environments (``hmer-finetune --envs-per-process``), each stepped by its own
:class:`SubEnvThread`, and a :class:`DecisionBroker` makes their decisions: a skill that must
decide posts its record and waits; once every thread waits or has finished its work, the broker
runs one forward pass per expert over the posted records and hands each its decision.

The threads take turns rather than run side by side (they mostly hold the GIL, and the process has
one core); what they buy is the batch. Each batch holds the next decision of every thread still
working, in sub-environment order, and the samples are drawn in that order from the process's one
generator, so what a rollout collects does not depend on how the threads were scheduled. Each
thread builds its env itself: an EGL context belongs to the thread that made it current.
"""

from __future__ import annotations

import queue
import threading
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from hmer_data.finetune.rollout import Decision, SampledSkill


class SubEnvThread:
    """A thread that runs the calls handed to it, in order (one sub-environment's env, runner and controller)."""

    def __init__(self, name: str):
        self._calls: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            item = self._calls.get()
            if item is None:
                return
            fn, future = item
            try:
                future.set_result(fn())
            except BaseException as e:  # handed to whoever waits on the future
                future.set_exception(e)

    def submit(self, fn: Callable[[], Any]) -> Future:
        future: Future = Future()
        self._calls.put((fn, future))
        return future

    def run(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` in this thread, waited for (building and closing the env)."""
        return self.submit(fn).result()

    def stop(self) -> None:
        self._calls.put(None)
        self._thread.join()


class DecisionBroker:
    """Serves the decisions of the skills of several sub-environments' threads in batches (see the module)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._busy = 0  # threads running a task and not waiting for a decision
        self._posted: dict[int, tuple[SampledSkill, dict[str, np.ndarray]]] = {}
        self._served: dict[int, Decision] = {}
        self.batches = 0  # forward passes made (one per expert and batch), for the benchmarks
        self.decisions = 0

    # -- the sub-environments' side ------------------------------------------------------------
    def decide(self, slot: int, skill: SampledSkill, record: dict[str, np.ndarray]) -> Decision:
        """Post ``record`` for ``skill`` of sub-environment ``slot`` and wait for its decision (a thread's call)."""
        with self._cond:
            self._posted[slot] = (skill, record)
            self._busy -= 1
            self._cond.notify_all()
            self._cond.wait_for(lambda: slot in self._served)
            return self._served.pop(slot)

    # -- the process's side --------------------------------------------------------------------
    def run(self, threads: list[SubEnvThread], tasks: list[Callable[[], Any]]) -> list[Any]:
        """Run ``tasks[i]`` in ``threads[i]``, serving their decisions, until all have returned; their results.

        Called in the process's own thread, inside the actor's sampling context: the samples come
        from torch's global generator, as ``SampledSkill.decide`` draws them at a batch of one.
        """
        with self._cond:
            self._busy = len(tasks)
        futures = [t.submit(self._finishing(fn)) for t, fn in zip(threads, tasks, strict=True)]
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._busy == 0)
                if not self._posted:
                    break
                posted = dict(sorted(self._posted.items()))
                self._posted.clear()
                self._served.update(self._serve(posted))
                self._busy += len(posted)
                self._cond.notify_all()
        return [f.result() for f in futures]  # raises a task's exception

    def _finishing(self, fn: Callable[[], Any]) -> Callable[[], Any]:
        def task() -> Any:
            try:
                return fn()
            finally:
                with self._cond:
                    self._busy -= 1
                    self._cond.notify_all()

        return task

    @torch.inference_mode()
    def _serve(self, posted: dict[int, tuple[SampledSkill, dict[str, np.ndarray]]]) -> dict[int, Decision]:
        """One forward pass per expert over its posted records; the decisions in slot order."""
        by_expert: dict[str, list[int]] = defaultdict(list)
        for slot, (skill, _) in posted.items():
            by_expert[skill.expert.value].append(slot)
        out: dict[int, Decision] = {}
        decided: dict[int, tuple[Any, ...]] = {}
        for slots in by_expert.values():
            policy = posted[slots[0]][0].policy
            obs = {k: torch.from_numpy(np.stack([posted[s][1][k] for s in slots])) for k in policy.inputs}
            f = policy.features(obs)
            values = policy.value_from_features(f)
            heads = policy.actor_output(f)
            for j, s in enumerate(slots):
                decided[s] = (f[j : j + 1], heads[j : j + 1], float(values[j]))
            self.batches += 1
        for s in sorted(posted):  # the draws in slot order, whatever the experts
            skill, record = posted[s]
            f, head, value = decided[s]
            out[s] = skill.decision_from(record, f, head, value)
        self.decisions += len(posted)
        return out
