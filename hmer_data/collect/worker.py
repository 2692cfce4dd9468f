"""A shard worker: simulates blocks of seeds, then writes and commits the trajectories it is told to keep.

The same class runs in this process (one worker), in spawned processes (``backend=local``) and as a
Ray actor (``backend=ray``). Its env and renderer are created lazily, on the first simulation.
"""

from __future__ import annotations

import datetime
import logging
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from hmer_data.collect.shards import ShardPlan, ShardSpec, commit, shards_root, temp_shard_dir
from hmer_data.envs.vector import SINGLE_THREAD_ENV


def pin_threads() -> None:
    """One thread per worker: set before heavy imports where possible, and for torch if loaded."""
    for k, v in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(k, v)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if "torch" in sys.modules:
        import torch

        torch.set_num_threads(1)
    # LeRobot warns at import that torchcodec cannot load (images here are PNG, video decodes with pyav).
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    # Each shard's finalize draws the `datasets` library's bars too, from this process.
    from hmer_data.progress import quiet_library_bars

    quiet_library_bars()


class ShardWorker:
    """Holds the trajectories of simulated shards until they are written or dropped."""

    def __init__(self, out: str | Path, settings: dict[str, Any]):
        self.out = Path(out)
        self.settings = settings  # planner, full_images, video, keep_failures, nav_starts, max_episode_steps, repo_prefix, ...; see run.worker_settings
        self._recorder = None
        self.held: dict[int, tuple[ShardSpec, list, list[dict[str, Any]], float]] = {}  # ..., seconds simulating
        # One writer thread, so shards are written in the order they are planned.
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-writer") if settings.get("overlap_writes") else None

    def _rec(self):
        if self._recorder is None:
            from hmer_data.collect.recorder import TrajectoryRecorder, make_env

            self._recorder = TrajectoryRecorder(
                make_env(self.settings["max_episode_steps"]), self.settings["planner"], self.settings["full_images"]
            )
        return self._recorder

    def simulate(
        self, spec: ShardSpec, on_trajectory: Callable[[dict[str, Any]], None] | None = None, alive: Callable[[], bool] | None = None
    ) -> dict[str, Any]:
        """Run every seed of the block; keep the trajectories that may be written; return the outcomes."""
        t0 = time.perf_counter()
        rec = self._rec()
        from hmer_data.collect.config import reset_task_of

        keep_failures = self.settings["keep_failures"]
        nav_starts = self.settings.get("nav_starts", 0.0)
        outcomes, trajs = [], []
        for seed in spec.seeds:
            if alive is not None and not alive():
                raise SystemExit("the collector that started this worker is gone")
            traj = rec.record(seed, reset_task_of(seed, nav_starts))
            s = traj.summary()
            outcomes.append(s)
            if (traj.success or keep_failures) and traj.steps > 0:
                trajs.append(traj)
            if on_trajectory is not None:
                on_trajectory(s)
        self.held[spec.index] = (spec, trajs, outcomes, time.perf_counter() - t0)
        return {"index": spec.index, "seeds": [spec.seed_start, spec.seed_stop], "outcomes": outcomes}

    def write(self, plan: ShardPlan) -> dict[str, Any]:
        """Write the planned trajectories of a held shard as LeRobot datasets and commit it."""
        import lerobot.datasets.lerobot_dataset  # noqa: F401  (loads torch: pin its threads now)

        from hmer_data.collect.writer import numbered_in_run, write_trajectories

        pin_threads()
        t0 = time.perf_counter()
        spec, trajs, outcomes, simulate_s = self.held.pop(plan.index)
        keep = set(plan.keep_seeds)
        chosen = [t for t in trajs if t.seed in keep]
        if len(chosen) != len(keep):
            raise RuntimeError(f"{spec.name}: planned seeds {sorted(keep)} but holds {[t.seed for t in trajs]}")
        tmp = temp_shard_dir(self.out, spec)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        writer = self.settings.get("writer", "tables")
        offsets = None if plan.datasets is None else {name: plan.offsets(name) for name, _, _ in plan.datasets}
        if chosen:
            counts = write_trajectories(
                tmp,
                self.settings["repo_prefix"],
                chosen,
                plan.trajectory_offset,
                plan.frame_offset,
                self.settings["video"],
                writer=writer,
                offsets=offsets,
            )
        else:
            counts = {name: {"episodes": 0, "frames": 0} for name in ("nav", "pick", "place", "full")}
        manifest = {
            "index": spec.index,
            "seeds": [spec.seed_start, spec.seed_stop],
            "fingerprint": self.settings["fingerprint"],
            "outcomes": outcomes,
            "plan": plan.to_dict(),
            "datasets": counts,
            # "run": episode_index and index numbered where the shard begins in the run's datasets
            # (the merge links its files as they are); "shard": from 0 (the merge rewrites them).
            "rows": "run" if numbered_in_run(writer, self.settings["video"], offsets) else "shard",
            # The worker's own seconds on this shard (the env's first construction included in its
            # first shard), and when it was committed: a run's throughput across sittings.
            "time": {
                "simulate_s": round(simulate_s, 3),
                "write_s": round(time.perf_counter() - t0, 3),
                "committed_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            },
        }
        commit(tmp, self.out, spec, manifest)
        return manifest

    def write_then(self, plan: ShardPlan, report: Callable[[str, Any], None]) -> None:
        """Write a held shard, then ``report("committed", manifest)`` or ``report("error", text)``.

        With ``overlap_writes`` the write runs in the writer thread and this returns at once, so
        the caller can go on simulating; otherwise it writes before returning.
        """
        if plan.index not in self.held:
            raise KeyError(f"shard {plan.index} is not held by this worker")

        def run() -> None:
            try:
                manifest = self.write(plan)
            except BaseException:
                report("error", traceback.format_exc())
            else:
                report("committed", manifest)

        if self._writer is None:
            run()
            return
        self._writer.submit(run)  # run() reports its own errors

    def drop(self, index: int) -> None:
        self.held.pop(index, None)

    def close(self) -> None:
        if self._writer is not None:  # finish (and report) the writes already handed over
            self._writer.shutdown(wait=True)
            self._writer = None
        if self._recorder is not None:
            self._recorder.env.close()
            self._recorder = None


def _next_message(inbox, backlog: list[tuple], alive: Callable[[], bool]) -> tuple | None:
    """The next message to handle: writes and drops before simulations; None once orphaned."""
    import queue

    while not backlog:
        try:
            backlog.append(inbox.get(timeout=1.0))
        except queue.Empty:
            if not alive():
                return None
    try:  # take everything else queued too
        while True:
            backlog.append(inbox.get_nowait())
    except queue.Empty:
        pass
    backlog.sort(key=lambda m: m[0] == "simulate")  # stable: the order within each kind is kept
    return backlog.pop(0)


def process_main(worker_id: int, out: str, settings: dict[str, Any], inbox, outbox) -> None:
    """Entry point of a spawned worker process: serve (simulate | write | drop | stop) messages."""
    pin_threads()
    import multiprocessing as mp

    parent = mp.parent_process()

    def alive() -> bool:
        return parent is None or parent.is_alive()

    worker = ShardWorker(out, settings)
    backlog: list[tuple] = []
    try:
        while (msg := _next_message(inbox, backlog, alive)) is not None and msg[0] != "stop":
            try:
                if msg[0] == "simulate":
                    summary = worker.simulate(msg[1], on_trajectory=lambda s: outbox.put(("trajectory", worker_id, s)), alive=alive)
                    outbox.put(("summary", worker_id, summary))
                elif msg[0] == "write":
                    worker.write_then(msg[1], lambda kind, data: outbox.put((kind, worker_id, data)))
                elif msg[0] == "drop":
                    worker.drop(msg[1])
            except SystemExit:
                return
            except BaseException:
                outbox.put(("error", worker_id, traceback.format_exc()))
                return
    finally:
        worker.close()
        if not alive():  # orphaned: leave nothing half-written behind
            for p in shards_root(Path(out)).glob(f".tmp-*-{os.getpid()}"):
                shutil.rmtree(p, ignore_errors=True)
