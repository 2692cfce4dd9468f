"""``hmer-collect status``: how far a run is, at what pace, and what it holds so far.

Read from the run's record (``collect.json``) and its committed shards' manifests only: it runs
beside a collection in progress, on a finished run, or on one interrupted between sittings. The
pace is the wall time from the start of the invocation in progress to its last shard commit over
the successes it committed (``collect.json`` is written as an invocation starts; the manifests'
file times say when each shard was committed), or the last invocation's own figure once the run
is complete; and, for shards whose manifests time their worker, the workers' own seconds
simulating and writing, which add up across sittings.
"""

from __future__ import annotations

import datetime as dt
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hmer_data.collect.config import ConfigError
from hmer_data.collect.shards import MANIFEST, committed_shards, select, shards_root
from hmer_data.dataset_io import DATASETS


@dataclass
class StatusConfig:
    """Say how far a collection run is: shards, successes, failures, frames, disk, pace and time left."""

    run: Path
    """Run folder written by hmer-collect (in progress, interrupted or finished)."""


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _gb(n: float) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e8 else f"{n / 1e6:.1f} MB"


def _hours(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.0f} min"


def status_lines(cfg: StatusConfig) -> list[str]:
    """The report, a line per subject."""
    run = cfg.run
    try:
        record = json.loads((run / "collect.json").read_text())
    except (OSError, ValueError):
        raise ConfigError(f"--run {run}: no readable collect.json; not a hmer-collect run folder") from None
    conf, fingerprint = record.get("config", {}), record.get("fingerprint")
    target, workers = int(conf.get("trajectories", 0)), int(conf.get("workers", 1))
    shards = {i: m for i, m in committed_shards(run).items() if fingerprint is None or m.get("fingerprint") == fingerprint}
    lines = [
        f"run: {run} ({record.get('status', 'unknown')}; target {target:,} trajectories, {workers} workers, "
        f"shards of {conf.get('shard_size')} seeds from seed {conf.get('seed')})"
    ]
    if not shards:
        return [*lines, "shards: none committed yet"]
    order = sorted(shards)
    contiguous = next((k for k, i in enumerate(order) if i != k), len(order))
    lines.append(f"shards: {len(order)} committed ({contiguous} of them in an unbroken run from shard 0)")
    sel = select({i: shards[i]["outcomes"] for i in order}, target, bool(conf.get("keep_failures", False)))
    if sel.done:  # the run's own shards and seeds, not the committed ones it does not need
        order = [i for i in order if i in sel.plans]
        outcomes = sel.used
    else:
        outcomes = [o for i in order for o in shards[i]["outcomes"]]
    successes = sum(bool(o["success"]) for o in outcomes)
    lines[-1] += f", {len(outcomes):,} seeds " + ("used" if sel.done else "simulated")
    lines.append(f"trajectories: {successes:,} successes of {len(outcomes):,} seeds ({successes / len(outcomes):.1%})")
    reasons = Counter(o.get("failure_reason") or "unknown" for o in outcomes if not o["success"])
    lines.append("failures: " + (", ".join(f"{r} {n}" for r, n in reasons.most_common()) if reasons else "none"))
    counts = {n: [0, 0] for n in DATASETS}
    for i in order:
        for n, c in shards[i]["datasets"].items():
            counts[n][0] += int(c["episodes"])
            counts[n][1] += int(c["frames"])
    lines.append("frames: " + ", ".join(f"{n} {e:,} episodes / {f:,} frames" for n, (e, f) in counts.items()))
    kept = sum(len(shards[i]["plan"]["keep_seeds"]) for i in order)
    sizes = {n: sum(_size(shards_root(run) / f"shard-{i:05d}" / n) for i in order) for n in DATASETS}
    total = sum(sizes.values())
    per = total / max(kept, 1)
    lines.append(
        "disk: " + ", ".join(f"{n} {_gb(b)}" for n, b in sizes.items()) + f"; {_gb(total)} in all, {_gb(per)} a trajectory "
        f"({_gb(per * target)} at {target:,})"
    )
    lines += _pace(run, record, shards, order, successes, target, workers)
    return lines


def _pace(run: Path, record: dict[str, Any], shards: dict[int, dict[str, Any]], order: list[int], successes: int, target: int, workers: int) -> list[str]:
    """The pace of the invocation in progress (or of the last, once complete) and of the workers."""
    out = []
    committed_at = {i: (shards_root(run) / f"shard-{i:05d}" / MANIFEST).stat().st_mtime for i in order}
    wall_pace = None
    if record.get("status") == "running":
        # collect.json is written as an invocation starts: its shards are those committed since.
        start = (run / "collect.json").stat().st_mtime
        mine = [i for i in order if committed_at[i] >= start]
        n = sum(bool(o["success"]) for i in mine for o in shards[i]["outcomes"])
        if n:
            span = max(committed_at[i] for i in mine) - start
            wall_pace = span / n
            began = dt.datetime.fromtimestamp(start, dt.UTC).strftime("%Y-%m-%d %H:%M:%S")
            out.append(
                f"pace: {wall_pace:.2f} s a trajectory, wall ({n:,} successes committed in the {_hours(span)} since this "
                f"invocation began at {began} UTC, its start-up included)"
            )
    elif "summary" in record:
        summ = record["summary"]
        reused = set(summ.get("reused_shards", []))
        n = sum(bool(o["success"]) for i in order if i not in reused for o in shards[i]["outcomes"])
        if n and summ.get("wall_time_s"):
            wall_pace = float(summ["wall_time_s"]) / n
            out.append(
                f"pace: {wall_pace:.2f} s a trajectory, wall, in its last invocation ({n:,} successes in "
                f"{_hours(float(summ['wall_time_s']))}, then the merge: {summ.get('merge_time_s')} s)"
            )
    timed = [shards[i] for i in order if "time" in shards[i]]
    if timed:
        n = sum(bool(o["success"]) for m in timed for o in m["outcomes"])
        sim = sum(m["time"]["simulate_s"] for m in timed)
        wrt = sum(m["time"]["write_s"] for m in timed)
        out.append(
            f"worker time: {sim / max(n, 1):.2f} s simulating and {wrt / max(n, 1):.2f} s writing a trajectory over "
            f"{len(timed)} timed shards ({(sim + wrt) / max(n, 1) / workers:.2f} s a trajectory on {workers} workers)"
        )
    left = max(target - successes, 0)
    if left and wall_pace is not None:
        out.append(f"left: {left:,} trajectories, about {_hours(left * wall_pace)} at that pace (then the merge)")
    elif left:
        out.append(f"left: {left:,} trajectories")
    else:
        out.append("left: none to collect" + ("" if record.get("status") == "complete" else " (--resume merges them)"))
    return out
