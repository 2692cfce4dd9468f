"""Collection's shard workers behind one small interface: in this process, or on ``hmer_data.pool``'s processes or Ray actors.

A pool takes messages for one worker (``simulate spec``, ``write plan``, ``drop index``), which each
worker handles in the order sent, and yields events: ``("trajectory", w, outcome)``,
``("summary", w, summary)``, ``("committed", w, manifest)``, ``("error", w, text)``.
"""

from __future__ import annotations

import os
import queue
from pathlib import Path
from typing import Any

from hmer_data import pool
from hmer_data.collect.worker import ShardWorker, process_main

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


class ProcessPool(pool.ProcessPool):
    """``size`` spawned processes serving shard messages (``worker.process_main``)."""

    def __init__(self, out: Path, settings: dict[str, Any], size: int):
        super().__init__(process_main, (str(out), settings), size, {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        self.reports_trajectories = True


class RayPool:
    """``size`` Ray actors of ``ShardWorker``; results arrive as their calls finish (per actor in submission order)."""

    def __init__(self, out: Path, settings: dict[str, Any], size: int):
        self.actors = pool.RayPool(ShardWorker, (str(out), settings), size)
        self.size = size
        self.reports_trajectories = False  # outcomes arrive with each shard's summary

    def send(self, w: int, msg: tuple) -> None:
        kind = msg[0]
        if kind == "simulate":
            self.actors.call(w, "simulate", msg[1], tag="summary")
        elif kind == "write":
            self.actors.call(w, "write", msg[1], tag="committed")
        elif kind == "drop":
            self.actors.tell(w, "drop", msg[1])

    def recv(self, timeout: float) -> Event | None:
        ev = self.actors.recv(timeout)
        if ev is not None and ev[0] == "error":  # a task error: report it like a process worker's
            e = ev[2]
            return ("error", ev[1], f"{type(e).__name__}: {e}")
        return ev

    def close(self) -> None:
        self.actors.close()


def make_pool(backend: str, out: Path, settings: dict[str, Any], workers: int):
    if backend == "ray":
        return RayPool(out, settings, workers)
    if workers == 1:
        return InProcessPool(out, settings)
    return ProcessPool(out, settings, workers)
