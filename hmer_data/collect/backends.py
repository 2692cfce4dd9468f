"""Worker pools behind one small interface: in this process, spawned processes, or Ray actors.

A pool takes messages for one worker (``simulate spec``, ``write plan``, ``drop index``), which each
worker handles in the order sent, and yields events: ``("trajectory", w, outcome)``,
``("summary", w, summary)``, ``("committed", w, manifest)``, ``("error", w, text)``.
"""

from __future__ import annotations

import os
import queue
from pathlib import Path
from typing import Any

from hmer_data.collect.worker import ShardWorker, process_main
from hmer_data.envs.vector import SINGLE_THREAD_ENV, single_thread_children

Event = tuple[str, int, Any]


class InProcessPool:
    """One worker in this process: each message is handled as it is sent.

    With ``overlap_writes`` a write goes to the worker's writer thread while this thread simulates on.
    """

    def __init__(self, out: Path, settings: dict[str, Any]):
        self.size = 1
        self.reports_trajectories = True
        self.worker = ShardWorker(out, settings)
        self.events: queue.Queue[Event] = queue.Queue()
        self.writes_pending = 0

    def _report(self, kind: str, data: Any) -> None:
        self.events.put((kind, 0, data))

    def send(self, w: int, msg: tuple) -> None:
        kind = msg[0]
        if kind == "simulate":
            summary = self.worker.simulate(msg[1], on_trajectory=lambda s: self._report("trajectory", s))
            self._report("summary", summary)
        elif kind == "write":
            self.writes_pending += 1
            self.worker.write_then(msg[1], self._report)
        elif kind == "drop":
            self.worker.drop(msg[1])

    def recv(self, timeout: float) -> Event | None:
        try:  # wait only while a write is under way: nothing else can arrive on its own
            ev = self.events.get(timeout=timeout) if self.writes_pending else self.events.get_nowait()
        except queue.Empty:
            return None
        if ev[0] in ("committed", "error"):
            self.writes_pending -= 1
        return ev

    def close(self) -> None:
        self.worker.close()


class ProcessPool:
    """``size`` spawned processes, one inbox each and one shared outbox."""

    def __init__(self, out: Path, settings: dict[str, Any], size: int):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.size = size
        self.reports_trajectories = True
        self.outbox = ctx.Queue()
        self.inboxes = [ctx.Queue() for _ in range(size)]
        self.procs = []
        with single_thread_children({"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}):
            for w in range(size):
                p = ctx.Process(target=process_main, args=(w, str(out), settings, self.inboxes[w], self.outbox), daemon=True)
                p.start()
                self.procs.append(p)

    def send(self, w: int, msg: tuple) -> None:
        self.inboxes[w].put(msg)

    def recv(self, timeout: float) -> Event | None:
        try:
            return self.outbox.get(timeout=timeout)
        except queue.Empty:
            for w, p in enumerate(self.procs):
                if not p.is_alive() and p.exitcode not in (0, None):
                    return ("error", w, f"worker {w} died (exit code {p.exitcode})")
            return None

    def close(self) -> None:
        for q in self.inboxes:
            q.put(("stop",))
        # Every needed shard is committed (or the run failed): a worker still simulating a block
        # ahead of the last needed one holds nothing that will be written.
        for p in self.procs:
            p.join(timeout=2)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)


class RayPool:
    """``size`` Ray actors; results arrive as their calls finish (per actor in submission order)."""

    def __init__(self, out: Path, settings: dict[str, Any], size: int):
        try:
            import ray
        except ImportError:
            raise ImportError("--backend=ray needs Ray: pip install 'hmer-data[ray]'") from None
        self.ray = ray
        self.started_ray = not ray.is_initialized()
        if self.started_ray:
            ray.init(
                address=os.environ.get("RAY_ADDRESS") or None,
                runtime_env={"env_vars": {**SINGLE_THREAD_ENV, "MUJOCO_GL": "egl"}},
                log_to_driver=False,
            )
        actor = ray.remote(num_cpus=1)(ShardWorker)
        self.size = size
        self.reports_trajectories = False  # outcomes arrive with each shard's summary
        self.actors = [actor.remote(str(out), settings) for _ in range(size)]
        self.pending: dict[Any, tuple[str, int]] = {}

    def send(self, w: int, msg: tuple) -> None:
        a = self.actors[w]
        kind = msg[0]
        if kind == "simulate":
            self.pending[a.simulate.remote(msg[1])] = ("summary", w)
        elif kind == "write":
            self.pending[a.write.remote(msg[1])] = ("committed", w)
        elif kind == "drop":
            a.drop.remote(msg[1])

    def recv(self, timeout: float) -> Event | None:
        if not self.pending:
            return None
        ready, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=timeout)
        if not ready:
            return None
        ref = ready[0]
        kind, w = self.pending.pop(ref)
        try:
            return (kind, w, self.ray.get(ref))
        except Exception as e:  # a task error: report it like a process worker's
            return ("error", w, f"{type(e).__name__}: {e}")

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        if self.started_ray:
            self.ray.shutdown()


def make_pool(backend: str, out: Path, settings: dict[str, Any], workers: int):
    if backend == "ray":
        return RayPool(out, settings, workers)
    if workers == 1:
        return InProcessPool(out, settings)
    return ProcessPool(out, settings, workers)
