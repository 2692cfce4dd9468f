"""Shards: fixed blocks of seeds, which trajectories of each block are kept, and atomic commits.

Shard ``i`` of a run is the block of ``shard_size`` consecutive seeds starting at
``seed + i * shard_size``. A worker simulates a whole block, reports each seed's outcome, and is
then told which of its trajectories to write and at which global offsets (the plan). The plan is a
function of the outcomes of the blocks before it, in seed order, so it does not depend on how many
workers ran or in which order they finished: the run keeps the first ``trajectories`` successful
trajectories in seed order (and, with ``keep_failures``, the failed ones among the seeds before the
last of them).

A shard is written as its own set of LeRobot datasets in a temporary folder under
``DIR/shards/``, finalized, described by ``shard.json`` and committed by one atomic rename.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from hmer_data.dataset_io import DATASETS

MANIFEST = "shard.json"
SHARDS_DIR = "shards"
MANIFEST_FORMAT = 1


@dataclass(frozen=True)
class ShardSpec:
    index: int
    seed_start: int
    seed_stop: int  # exclusive

    @property
    def name(self) -> str:
        return f"shard-{self.index:05d}"

    @property
    def seeds(self) -> range:
        return range(self.seed_start, self.seed_stop)


def shard_spec(seed: int, shard_size: int, index: int, seed_limit: int) -> ShardSpec:
    start = seed + index * shard_size
    return ShardSpec(index, start, min(start + shard_size, seed_limit))


@dataclass(frozen=True)
class ShardPlan:
    """What one shard writes: which of its seeds, at which global trajectory and frame offsets.

    ``datasets``: where the shard's episodes and frames begin in each of the run's datasets,
    ``((name, episode_offset, frame_offset), ...)``; the shard numbers its rows from there, so the
    run's datasets take its files as they are (``merge.link_datasets``). None for outcomes recorded
    without per-dataset counts (runs begun by an earlier version): such shards number their rows
    from 0 and the merge rewrites them.
    """

    index: int
    keep_seeds: tuple[int, ...]
    trajectory_offset: int
    frame_offset: int
    datasets: tuple[tuple[str, int, int], ...] | None = None

    def offsets(self, name: str) -> tuple[int, int]:
        """``(episode_offset, frame_offset)`` of dataset ``name`` ((0, 0) when the plan numbers from 0)."""
        for n, e, f in self.datasets or ():
            if n == name:
                return e, f
        return 0, 0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["keep_seeds"] = list(self.keep_seeds)
        d["datasets"] = None if self.datasets is None else [list(x) for x in self.datasets]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ShardPlan:
        ds = d.get("datasets")
        return cls(
            int(d["index"]),
            tuple(int(s) for s in d["keep_seeds"]),
            int(d["trajectory_offset"]),
            int(d["frame_offset"]),
            None if ds is None else tuple((str(n), int(e), int(f)) for n, e, f in ds),
        )


@dataclass
class Selection:
    """The plans of the contiguous prefix of shards whose outcomes are known."""

    plans: dict[int, ShardPlan]  # shards that write something (possibly nothing kept: empty keep_seeds)
    skipped: list[int]  # known shards after the last needed one
    successes: int  # successes among the seeds used so far
    done: bool  # the known prefix holds the requested number of successes
    last_shard: int | None  # the shard holding the last needed success (when done)
    used: list[dict[str, Any]]  # outcomes of every seed up to the last needed success, in seed order
    kept: list[dict[str, Any]]  # outcome + trajectory_index of every kept trajectory, in order


def select(
    outcomes: Mapping[int, Sequence[Mapping[str, Any]]], trajectories: int, keep_failures: bool, number_in_run: bool = True
) -> Selection:
    """Decide, in seed order, which trajectories are kept; ``outcomes[i]`` lists shard i's seeds.

    ``number_in_run``: plan each shard's rows where they begin in the run's datasets
    (``ShardPlan.datasets``); False for writers that number every shard from 0.
    """
    sel = Selection({}, [], 0, False, None, [], [])
    frames = 0
    # Running (episodes, frames) of each dataset over the kept trajectories; None once an outcome
    # lacks its per-dataset counts (then every later shard numbers its rows from 0).
    totals: dict[str, list[int]] | None = {} if number_in_run else None
    i = 0
    while i in outcomes:
        if sel.done:
            sel.skipped.append(i)
            i += 1
            continue
        keep: list[int] = []
        traj_offset, frame_offset = len(sel.kept), frames
        starts = None if totals is None else tuple((n, *totals.get(n, (0, 0))) for n in DATASETS)
        for o in outcomes[i]:
            if sel.done:
                break
            sel.used.append(dict(o))
            if (o["success"] or keep_failures) and o["steps"] > 0:
                keep.append(int(o["seed"]))
                sel.kept.append({**o, "trajectory_index": len(sel.kept), "frame_offset": frames})
                frames += int(o["steps"])
                if totals is not None and "datasets" in o:
                    for n, (e, f) in o["datasets"].items():
                        t = totals.setdefault(n, [0, 0])
                        t[0] += int(e)
                        t[1] += int(f)
                elif totals is not None:
                    totals, starts = None, None
            if o["success"]:
                sel.successes += 1
                if sel.successes >= trajectories:
                    sel.done, sel.last_shard = True, i
        sel.plans[i] = ShardPlan(i, tuple(keep), traj_offset, frame_offset, starts)
        i += 1
    return sel


# -- manifests and commits ------------------------------------------------------------------------------
def shards_root(out: Path) -> Path:
    return out / SHARDS_DIR


def read_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest of a committed shard folder, or None when it is not a complete commit."""
    try:
        m = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return m if m.get("format") == MANIFEST_FORMAT else None


def committed_shards(out: Path) -> dict[int, dict[str, Any]]:
    """Index -> manifest of every committed shard of a run folder."""
    root = shards_root(out)
    found: dict[int, dict[str, Any]] = {}
    if not root.is_dir():
        return found
    for p in sorted(root.glob("shard-*")):
        m = read_manifest(p)
        if m is not None and p.name == f"shard-{int(m['index']):05d}":
            found[int(m["index"])] = m
    return found


def clean_uncommitted(out: Path) -> list[Path]:
    """Remove temporary shard folders left by an interrupted run (never a committed shard)."""
    root = shards_root(out)
    removed = []
    if root.is_dir():
        for p in root.glob(".tmp-*"):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def discard_shard(out: Path, index: int) -> None:
    """Remove a committed shard whose plan no longer matches (e.g. a different trajectory count)."""
    p = shards_root(out) / f"shard-{index:05d}"
    if p.exists():
        trash = shards_root(out) / f".tmp-discard-{index:05d}-{os.getpid()}"
        os.rename(p, trash)  # atomic: a half-deleted shard never looks committed
        shutil.rmtree(trash, ignore_errors=True)


def temp_shard_dir(out: Path, spec: ShardSpec) -> Path:
    root = shards_root(out)
    root.mkdir(parents=True, exist_ok=True)
    return root / f".tmp-{spec.name}-{os.getpid()}"


def commit(tmp: Path, out: Path, spec: ShardSpec, manifest: dict[str, Any]) -> Path:
    """Write the manifest into ``tmp`` and rename it into place: the shard exists whole or not at all."""
    manifest = {"format": MANIFEST_FORMAT, **manifest}
    mpath = tmp / MANIFEST
    with open(mpath, "w") as f:
        json.dump(manifest, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    final = shards_root(out) / spec.name
    os.rename(tmp, final)  # fails if a committed shard of that name exists: never overwritten
    _fsync_dir(shards_root(out))
    return final


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
