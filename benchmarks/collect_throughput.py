"""Throughput of ``hmer-collect``: end-to-end collection against writing the same episodes alone.

One run measures, in this order and in this process:

1. **collection**: ``hmer_data.collect.run.collect`` (the code path of ``hmer-collect``) for
   ``trajectories`` successes with ``workers`` workers into a temporary run folder: simulation,
   shard writing, the final merge (``collect.merge``) and the dataset cards, timed as one wall
   time; twice, with ``overlap_writes`` (a worker writes a finished shard in a thread
   while it simulates the next) and without (write, then simulate on);
2. **simulation alone**: ``TrajectoryRecorder.record`` (the recorder the workers use, same env
   settings) on every seed the collection used, kept in memory, nothing written;
3. **writing alone**: ``write_trajectories`` (the shard writer the workers use, same settings: same
   video / image flags, same writer) of the successful trajectories recorded in step 2 (the
   same episodes the collection wrote) into a fresh temporary folder, including ``finalize``;
4. **writing alone with LeRobot's writer** (``--writer lerobot``: ``add_frame``/``save_episode``),
   the same episodes, for the ratio of the two writers (``--no-lerobot-writer`` skips it).

Frames are control steps of the ``full`` dataset (each is also in exactly one of nav/pick/place, so
a trajectory of T steps writes 2T rows). The ratios:

* ``collection / simulation alone`` = collection frames/s divided by simulation-alone frames/s,
  and per worker (divided by the workers): how much of the simulator's pace survives the writing
  (target >= 0.8 per worker);
* ``collection / writing alone`` = collection frames/s divided by writing-alone frames/s.

The 10,000-trajectory figure is a projection, not a measurement: the measured collection seconds
per kept trajectory, times 10,000, divided by ``project_workers`` (assumes linear scaling over
workers, one core each).

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/collect_throughput.py [--trajectories 6] [--out FILE.md]``
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import datetime as _dt
import importlib.metadata as _md
import logging
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from hmer_data.seeds import COLLECTION

PROJECT_TRAJECTORIES = 10_000
TARGET_PER_WORKER = 0.8


@dataclass
class Config:
    """Benchmark settings (the collection settings mirror ``hmer-collect``'s flags)."""

    trajectories: int = 8
    """Successful trajectories to collect (the default run takes about 3 minutes on 2 cores)."""
    workers: int = 1
    """Workers of the measured collection (1 runs in this process, like ``hmer-collect --workers 1``)."""
    seed: int = COLLECTION.start
    """First collection seed."""
    shard_size: int = 2
    """Seeds per shard. A worker simulates whole shards, so hmer-collect's default of 50 would
    simulate 50 seeds for a handful of trajectories; writes overlap simulation only across shards."""
    video: bool = False
    """Store camera frames as mp4 instead of PNG (both the collection and the writing alone)."""
    full_images: bool = False
    """Record the fork camera at every step into full (both measurements)."""
    warmup: bool = True
    """Before timing, record and write one trajectory untimed (first-use costs: renderer, imports, caches),
    so that the collection, measured first, does not pay them alone."""
    lerobot_writer: bool = True
    """Also time writing the same episodes with LeRobot's own writer (``--writer lerobot``)."""
    project_workers: int = 2
    """Workers assumed in the 10,000-trajectory projection."""
    tmp_dir: Path | None = None
    """Parent of the temporary folders (default: the system temp dir); they are removed afterwards."""
    out: Path | None = None
    """Also write the markdown report to this file."""


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _versions() -> str:
    names = ("hmer-data", "lerobot", "mujoco", "gymnasium", "datasets", "pyarrow", "torch", "numpy")
    out = [f"python {platform.python_version()}"]
    for n in names:
        try:
            out.append(f"{n} {_md.version(n)}")
        except _md.PackageNotFoundError:
            out.append(f"{n} (not installed)")
    return ", ".join(out)


def _quiet() -> None:
    from hmer_data.collect.worker import pin_threads

    pin_threads()
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    import lerobot.datasets.lerobot_dataset  # noqa: F401  (imported before any timing, like a warm worker)


def measure(cfg: Config) -> dict:
    from hmer_data.collect.config import CollectConfig, reset_task_of
    from hmer_data.collect.recorder import TrajectoryRecorder, make_env
    from hmer_data.collect.run import collect
    from hmer_data.collect.writer import write_trajectories

    _quiet()
    base = Path(tempfile.mkdtemp(prefix="collect_throughput_", dir=cfg.tmp_dir))
    try:
        if cfg.warmup:
            wrec = TrajectoryRecorder(make_env(), "fsm", cfg.full_images)
            (base / "warmup").mkdir()
            write_trajectories(base / "warmup", "local/warmup", [wrec.record(cfg.seed)], 0, 0, cfg.video)
            wrec.env.close()
        # 1. end-to-end collection, with and without overlapped writes
        t_collect, t_loop = {}, {}
        for overlap in (True, False):
            ccfg = CollectConfig(
                out=base / f"run-{overlap}",
                trajectories=cfg.trajectories,
                workers=cfg.workers,
                seed=cfg.seed,
                shard_size=cfg.shard_size,
                video=cfg.video,
                full_images=cfg.full_images,
                progress=False,
                overlap_writes="on" if overlap else "off",
            )
            t0 = time.perf_counter()
            summary = collect(ccfg)
            t_collect[overlap] = time.perf_counter() - t0
            t_loop[overlap] = float(summary["wall_time_s"])
            shutil.rmtree(ccfg.out, ignore_errors=True)
        kept = list(summary["kept_seeds"])
        seeds = [s for sh in summary["shards"] for s in range(*sh["seeds"])]  # every seed the workers simulated
        frames = int(summary["datasets"]["full"]["frames"])

        # 2. simulation alone: every seed the collection used, in memory
        t0 = time.perf_counter()
        rec = TrajectoryRecorder(make_env(ccfg.max_episode_steps), ccfg.planner, cfg.full_images)
        t_env = time.perf_counter() - t0
        trajs, sim_frames_all = [], 0
        t0 = time.perf_counter()
        for s in seeds:
            traj = rec.record(s, reset_task_of(s, ccfg.nav_starts))  # how the workers began it (a share starts where nav does)
            sim_frames_all += traj.steps
            if s in kept:
                trajs.append(traj)
        t_sim = time.perf_counter() - t0
        rec.env.close()
        sim_frames = sum(t.steps for t in trajs)
        if sim_frames != frames:
            raise RuntimeError(f"re-simulation gave {sim_frames} frames of kept trajectories, the collection wrote {frames}")

        # 3. writing alone: the same episodes, the same writer, a fresh folder
        root = base / "write_only"
        root.mkdir()
        t0 = time.perf_counter()
        counts = write_trajectories(root, ccfg.repo_prefix, trajs, 0, 0, cfg.video, writer=ccfg.writer)
        t_write = time.perf_counter() - t0
        if counts["full"]["frames"] != frames:
            raise RuntimeError(f"writing alone wrote {counts['full']['frames']} full frames, the collection {frames}")
        # 4. the same with LeRobot's own frame-by-frame writer (the reference the table writer replaces)
        t_write_lerobot = None
        if cfg.lerobot_writer:
            root = base / "write_only_lerobot"
            root.mkdir()
            t0 = time.perf_counter()
            write_trajectories(root, ccfg.repo_prefix, trajs, 0, 0, cfg.video, writer="lerobot")
            t_write_lerobot = time.perf_counter() - t0
    finally:
        shutil.rmtree(base, ignore_errors=True)

    n = len(kept)
    return {
        "kept": n,
        "seeds_used": len(seeds),
        "frames": frames,
        "frames_all_seeds": sim_frames_all,
        "rows_written": sum(c["frames"] for c in counts.values()),
        "t_collect": t_collect[True],
        "t_collect_serial": t_collect[False],
        "t_collect_loop": t_loop[True],
        "t_env": t_env,
        "t_sim": t_sim,
        "t_write": t_write,
        "t_write_lerobot": t_write_lerobot,
    }


def report(cfg: Config, m: dict, started: _dt.datetime) -> str:
    n, f = m["kept"], m["frames"]
    fps_c, fps_s, fps_w = f / m["t_collect"], f / m["t_sim"], f / m["t_write"]
    # simulation alone simulated every seed used (failures included), like the collection did
    sim_per_traj = m["t_sim"] / n
    write_per_traj = m["t_write"] / n
    coll_per_traj = m["t_collect"] / n
    ratio_w = fps_c / fps_w
    fps_c0 = f / m["t_collect_serial"]
    ratio_s = fps_c / fps_s
    # The collection ran with cfg.workers workers; sim and write alone ran in one process.
    hours = PROJECT_TRAJECTORIES * coll_per_traj * cfg.workers / cfg.project_workers / 3600
    hours_sum = PROJECT_TRAJECTORIES * (sim_per_traj + write_per_traj) / cfg.project_workers / 3600
    lines = [
        "# hmer-collect throughput",
        "",
        f"- date: {started.isoformat(timespec='seconds')}",
        f"- machine: {platform.node()}, {platform.platform()}, {_cpu_model()}, {os.cpu_count()} logical CPUs",
        f"- packages: {_versions()}",
        f"- settings: trajectories={cfg.trajectories}, workers={cfg.workers}, seed={cfg.seed}, warmup={cfg.warmup}, shard_size={cfg.shard_size}, "
        f"video={cfg.video}, full_images={cfg.full_images}",
        f"- episodes: {n} kept trajectories from {m['seeds_used']} seeds simulated, {f} full frames "
        f"({m['frames_all_seeds']} steps simulated over all seeds), {m['rows_written']} rows written over nav/pick/place/full",
        "",
        "| measurement | wall time [s] | trajectories/s | frames/s | s per trajectory |",
        "|---|---:|---:|---:|---:|",
        f"| collection end to end (`collect`, incl. merge + cards; writes overlapped, `--overlap-writes on`) | {m['t_collect']:.1f} "
        f"| {n / m['t_collect']:.3f} | {fps_c:.0f} | {coll_per_traj:.2f} |",
        f"| collection end to end, `--overlap-writes off` | {m['t_collect_serial']:.1f} | {n / m['t_collect_serial']:.3f} | {fps_c0:.0f} "
        f"| {m['t_collect_serial'] / n:.2f} |",
        f"| simulation alone (recorder, the same {m['seeds_used']} seeds, in memory) | {m['t_sim']:.1f} | {n / m['t_sim']:.3f} | {fps_s:.0f} "
        f"| {sim_per_traj:.2f} |",
        f"| writing alone (`write_trajectories` + finalize, same episodes) | {m['t_write']:.1f} | {n / m['t_write']:.3f} | {fps_w:.0f} "
        f"| {write_per_traj:.2f} |",
        *(
            [
                f"| writing alone, LeRobot's own writer (`--writer lerobot`, same episodes) | {m['t_write_lerobot']:.1f} "
                f"| {n / m['t_write_lerobot']:.3f} | {f / m['t_write_lerobot']:.0f} | {m['t_write_lerobot'] / n:.2f} |"
            ]
            if m.get("t_write_lerobot")
            else []
        ),
        "",
        "| ratio | value | definition |",
        "|---|---:|---|",
        f"| collection / simulation alone | {ratio_s:.2f} | collection frames/s / simulation-alone frames/s, per worker "
        f"{ratio_s / cfg.workers:.2f} (target >= {TARGET_PER_WORKER} per worker: the simulator sets the pace) |",
        f"| collection / simulation alone, `--overlap-writes off` | {fps_c0 / fps_s:.2f} | the same without the writer thread, per worker "
        f"{fps_c0 / fps_s / cfg.workers:.2f} |",
        f"| collection / writing alone | {ratio_w:.2f} | collection frames/s / writing-alone frames/s ({fps_c0 / fps_w:.2f} without the writer thread) |",
        *(
            [f"| LeRobot's writer / table writer | {m['t_write_lerobot'] / m['t_write']:.2f} | writing-alone seconds, the same episodes |"]
            if m.get("t_write_lerobot")
            else []
        ),
        f"| collection / (simulation + writing) | {(m['t_sim'] + m['t_write']) / m['t_collect']:.2f} "
        f"| (sim-alone s + write-alone s) / collection s: 1.0 means no cost beyond the two parts |",
        "",
        "Where the time goes, per kept trajectory: "
        f"simulation {sim_per_traj:.2f} s, writing {write_per_traj:.2f} s, "
        f"collection {coll_per_traj:.2f} s ("
        + (
            f"of which {max(coll_per_traj - sim_per_traj - write_per_traj, 0):.2f} s is neither: merge, cards, env construction "
            f"({m['t_env']:.1f} s once)"
            if cfg.workers == 1
            else f"{cfg.workers} workers, each simulating and writing its own shards"
        )
        + f"; the scheduling loop alone took {m['t_collect_loop']:.1f} s, the rest is the merge and the cards).",
        "",
        f"**Projection** (not measured) for {PROJECT_TRAJECTORIES:,} trajectories with {cfg.project_workers} workers on this machine: "
        f"{hours:.1f} h from the collection's {coll_per_traj:.2f} s per trajectory with {cfg.workers} worker(s), "
        f"x {cfg.workers} / {cfg.project_workers} ({hours_sum:.1f} h from simulation + writing alone, / {cfg.project_workers}), "
        f"assuming linear scaling over workers (one core each) and the success rate of this sample; the final merge of "
        f"{-(-PROJECT_TRAJECTORIES // 50)} shards of hmer-collect's default 50 seeds is not included (a concatenation of "
        f"the shards' files, linear in the run: `benchmarks/merge_throughput.py`).",
        "",
    ]
    return "\n".join(lines)


def main(cfg: Config) -> None:
    started = _dt.datetime.now().astimezone()
    m = measure(cfg)
    text = report(cfg, m, started)
    print(text)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(text)
        print(f"written to {cfg.out}", file=sys.stderr)


if __name__ == "__main__":
    main(tyro.cli(Config))
