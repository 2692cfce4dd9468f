"""``hmer-collect``: schedule shards over workers, keep the first N successes in seed order, merge.

The scheduler hands blocks of seeds (shards) to idle workers, learns each block's outcomes, and as
soon as the outcomes of every earlier block are known tells the worker holding a block what to
write (its plan, see :mod:`hmer_data.collect.shards`). Committed shards are merged
(:mod:`hmer_data.collect.merge`) into OUT/{nav,pick,place,full}, each with a provenance record in
``meta/`` and a dataset card.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

from hmer_data.collect.config import CollectConfig, CollectError, ConfigError
from hmer_data.collect.features import DATASETS
from hmer_data.collect.shards import (
    ShardPlan,
    clean_uncommitted,
    committed_shards,
    discard_shard,
    select,
    shard_spec,
    shards_root,
)
from hmer_data.tables import write_text_atomic

logger = logging.getLogger(__name__)

RUN_FILE = "collect.json"


# -- the run folder -------------------------------------------------------------------------------------
def prepare_out(cfg: CollectConfig) -> tuple[CollectConfig, dict[int, dict[str, Any]]]:
    """Check the output folder, write OUT/collect.json; return the config with its shard size and the committed shards to reuse."""
    out = cfg.out
    nonempty = out.exists() and (not out.is_dir() or any(out.iterdir()))
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    if nonempty and not cfg.resume:
        raise ConfigError(f"--out {out} exists and is not empty; pass --resume to continue that run or choose a new folder")
    committed: dict[int, dict[str, Any]] = {}
    previous: dict[str, Any] = {}
    if nonempty:
        run_file = out / RUN_FILE
        try:
            previous = json.loads(run_file.read_text())
        except (OSError, ValueError):
            raise ConfigError(f"--resume: {out} holds no readable {RUN_FILE}; it is not a hmer-collect run folder") from None
    # The shard size decides which seeds each shard holds: a resumed run takes the original's, so that
    # its committed shards are reused even with another --trajectories or --workers.
    cfg = cfg.with_shard_size(previous.get("fingerprint", {}).get("shard_size"))
    fingerprint = cfg.fingerprint()
    if nonempty:
        diff = {
            k: (previous.get("fingerprint", {}).get(k), v) for k, v in fingerprint.items() if previous.get("fingerprint", {}).get(k) != v
        }
        if diff:
            what = ", ".join(f"{k}: {a!r} != {b!r}" for k, (a, b) in diff.items())
            raise ConfigError(f"--resume with settings that differ from the run in {out} ({what})")
        clean_uncommitted(out)
        committed = {i: m for i, m in committed_shards(out).items() if m.get("fingerprint") == fingerprint}
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / RUN_FILE, {"status": "running", "config": cfg.resolved(), "fingerprint": fingerprint})
    return cfg, committed


def _write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1, default=str))


def worker_settings(cfg: CollectConfig) -> dict[str, Any]:
    return {
        "planner": cfg.planner,
        "full_images": cfg.full_images,
        "video": cfg.video,
        "keep_failures": cfg.keep_failures,
        "nav_starts": cfg.nav_starts,
        "max_episode_steps": cfg.max_episode_steps,
        "repo_prefix": cfg.repo_prefix,
        "fingerprint": cfg.fingerprint(),
        "overlap_writes": cfg.overlaps_writes(),
        "writer": cfg.writer,
    }


# -- progress -------------------------------------------------------------------------------------------
class Progress:
    """Progress bar over kept successes, with trajectories/s, frames/s and the success rate."""

    def __init__(self, cfg: CollectConfig, reused_successes: int = 0):
        self.t0 = time.perf_counter()
        self.attempted = self.succeeded = self.frames = 0
        self.total = cfg.trajectories
        self.bar = None
        if cfg.progress:
            from hmer_data.progress import progress

            # A resumed run starts from the successes its committed shards already hold, so the bar
            # and its time left count only what is still to collect.
            self.bar = progress(cfg.trajectories, unit="traj", desc="hmer-collect", initial=min(reused_successes, cfg.trajectories))

    def trajectory(self, outcome: dict[str, Any]) -> None:
        self.attempted += 1
        self.frames += int(outcome["steps"])
        if outcome["success"]:
            self.succeeded += 1
            if self.bar is not None and self.bar.n < self.total:
                self.bar.update(1)
        if self.bar is not None:
            dt = max(time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix(
                {
                    "traj/s": f"{self.attempted / dt:.2f}",
                    "frames/s": f"{self.frames / dt:.0f}",
                    "success": f"{self.succeeded / self.attempted:.0%}",
                },
                refresh=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# -- the scheduler --------------------------------------------------------------------------------------
class Scheduler:
    def __init__(self, cfg: CollectConfig, committed: dict[int, dict[str, Any]], pool, progress: Progress):
        self.cfg, self.pool, self.progress = cfg, pool, progress
        self.committed = dict(committed)
        self.outcomes: dict[int, list[dict[str, Any]]] = {i: m["outcomes"] for i, m in committed.items()}
        self.held: dict[int, int] = {}  # shard -> worker holding its trajectories
        self.simulating: dict[int, int] = {}  # worker -> shard
        self.writing: set[int] = set()
        self.stale: list[int] = []  # committed shards whose plan changed: simulate and write again
        self.next_fresh = 0
        self.max_shards = -(-(cfg.seed_limit - cfg.seed) // cfg.shard_size)
        self.reused = sorted(committed)

    def _next_shard(self, done: bool) -> int | None:
        if self.stale:
            return self.stale.pop(0)
        if done:
            return None
        while self.next_fresh in self.outcomes or self.next_fresh in self.simulating.values():
            self.next_fresh += 1
        if self.next_fresh >= self.max_shards:
            return None
        i = self.next_fresh
        self.next_fresh += 1
        return i

    def _enough_in_flight(self, sel) -> bool:
        """True when the blocks being simulated would reach the target if all their seeds succeeded.

        Then no further block is started yet: a worker busy with a block that turns out not to be
        needed would hold up the writes queued behind it. (Only the pace depends on this, never
        which trajectories are kept.)
        """
        if sel.done:
            return True
        planned = max(sel.plans, default=-1)
        later = sum(o["success"] for i, outs in self.outcomes.items() if i > planned for o in outs)
        pending = sum(len(shard_spec(self.cfg.seed, self.cfg.shard_size, i, self.cfg.seed_limit).seeds) for i in self.simulating.values())
        return sel.successes + later + pending >= self.cfg.trajectories

    def _apply(self, sel) -> bool:
        """Send the plans that became known; True when every needed shard is committed."""
        complete = sel.done
        for i, plan in sel.plans.items():
            if i in self.writing:
                complete = False
                continue
            m = self.committed.get(i)
            if m is not None:
                if ShardPlan.from_dict(m["plan"]) == plan:
                    continue
                discard_shard(self.cfg.out, i)  # planned differently now (e.g. another --trajectories)
                del self.committed[i]
            complete = False
            if i in self.held:
                self.pool.send(self.held.pop(i), ("write", plan))
                self.writing.add(i)
            elif i not in self.simulating.values() and i not in self.stale:
                self.stale.append(i)
        for i in sel.skipped:
            if i in self.held:
                self.pool.send(self.held.pop(i), ("drop", i))
        return complete

    def run(self):
        while True:
            sel = select(self.outcomes, self.cfg.trajectories, self.cfg.keep_failures, number_in_run=numbers_in_run(self.cfg))
            if self._apply(sel):
                return sel
            busy = set(self.simulating)
            for w in range(self.pool.size):
                if w in busy:
                    continue
                if not self.stale and self._enough_in_flight(sel):
                    break
                i = self._next_shard(sel.done)
                if i is None:
                    break
                self.simulating[w] = i
                self.pool.send(w, ("simulate", shard_spec(self.cfg.seed, self.cfg.shard_size, i, self.cfg.seed_limit)))
            if not self.simulating and not self.writing and not self.held and not sel.done:
                raise CollectError(
                    f"only {sel.successes} of {self.cfg.trajectories} trajectories succeeded within seeds "
                    f"[{self.cfg.seed}, {self.cfg.seed_limit}); raise --max-seeds"
                )
            ev = self.pool.recv(timeout=0.5)
            if ev is not None:
                self._event(ev)

    def _event(self, ev) -> None:
        kind, w, data = ev
        if kind == "trajectory":
            self.progress.trajectory(data)
        elif kind == "summary":
            i = int(data["index"])
            self.simulating.pop(w, None)
            if i in self.outcomes and not same_outcomes(self.outcomes[i], data["outcomes"]):
                raise CollectError(f"shard {i} re-simulated differently from its committed record: the run is not reproducible here")
            self.outcomes[i] = data["outcomes"]
            self.held[i] = w
            if not self.pool.reports_trajectories:
                for o in data["outcomes"]:
                    self.progress.trajectory(o)
        elif kind == "committed":
            i = int(data["index"])
            self.writing.discard(i)
            self.committed[i] = data
        elif kind == "error":
            raise CollectError(f"worker {w} failed: {str(data).strip().splitlines()[-1]}\n{data}")


# -- merge ----------------------------------------------------------------------------------------------
def numbers_in_run(cfg: CollectConfig) -> bool:
    """Whether this run's shards number their rows in the run (the table writer, no videos): see ``writer.numbered_in_run``."""
    return cfg.writer == "tables" and not cfg.video


def merge(cfg: CollectConfig, sel, committed: dict[int, dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Concatenate the planned shards into OUT/.merge-tmp/{nav,pick,place,full}.

    Shards whose rows are numbered in the run are linked (``merge.link_datasets``: their files as
    they are); shards numbered from 0 (LeRobot's writer, a run begun by an earlier version) are
    rewritten (``merge.merge_datasets``); videos go through ``aggregate_datasets``.
    """
    from hmer_data.collect.merge import has_videos, link_datasets, merge_datasets

    out = cfg.out
    tmp = out / ".merge-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    counts: dict[str, dict[str, int]] = {}
    order = sorted(sel.plans)
    for name in DATASETS:
        roots = [shards_root(out) / f"shard-{i:05d}" / name for i in order if committed[i]["datasets"][name]["episodes"] > 0]
        counts[name] = {
            "episodes": sum(committed[i]["datasets"][name]["episodes"] for i in order),
            "frames": sum(committed[i]["datasets"][name]["frames"] for i in order),
        }
        if not roots:
            logger.warning("no %s episodes in this run: %s is not written", name, out / name)
            continue
        rows = {committed[i].get("rows", "shard") for i in order}
        if has_videos(roots[0]):
            _aggregate(cfg, name, roots, tmp)
        elif rows == {"run"}:
            link_datasets(roots, tmp / name)
        elif rows == {"shard"}:
            merge_datasets(roots, tmp / name, threads=cfg.workers)
        else:
            raise CollectError(f"{out}: some shards number their rows in the run, others from 0; collect it anew (or --resume with its first settings)")
    shutil.rmtree(tmp / ".hf-cache", ignore_errors=True)
    return counts


def _aggregate(cfg: CollectConfig, name: str, roots: list[Path], tmp: Path) -> None:
    """LeRobot's ``aggregate_datasets`` for a dataset with videos (``--video``), which concatenates the mp4s too."""
    from lerobot.datasets.aggregate import aggregate_datasets

    from hmer_data.collect.upstream import datasets_cache_in, fast_embed, linear_features, restate_index_stats
    from hmer_data.progress import quiet_library_bars

    quiet_library_bars()
    repo_id = f"{cfg.repo_prefix}_{name}"
    with fast_embed(), linear_features(), datasets_cache_in(tmp / ".hf-cache"):
        aggregate_datasets(repo_ids=[repo_id] * len(roots), aggr_repo_id=repo_id, roots=roots, aggr_root=tmp / name)
    restate_index_stats(tmp / name)


def install_merged(out: Path) -> None:
    """Move the merged datasets from OUT/.merge-tmp into place (an earlier merge is replaced)."""
    tmp = out / ".merge-tmp"
    for name in DATASETS:
        src = tmp / name
        if not src.exists():
            continue
        dst = out / name
        if dst.exists():
            old = out / f".merge-old-{name}"
            shutil.rmtree(old, ignore_errors=True)
            os.rename(dst, old)
            os.rename(src, dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(src, dst)
    shutil.rmtree(tmp, ignore_errors=True)


def same_outcomes(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    """Whether two simulations of a shard had the same outcomes (a failure's cycle time is NaN, which != itself)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def run_summary(cfg: CollectConfig, sel, counts: dict[str, dict[str, int]], committed: dict[int, dict[str, Any]] | None = None) -> dict[str, Any]:
    used = sel.used
    failures = [o for o in used if not o["success"]]
    last = used[-1]["seed"] if used else cfg.seed - 1
    reasons: dict[str, int] = {}
    for o in failures:
        reasons[o["failure_reason"]] = reasons.get(o["failure_reason"], 0) + 1
    return {
        "seed_range": [cfg.seed, int(last) + 1],
        "seeds_used": len(used),
        "successes": sel.successes,
        "failures": len(failures),
        "success_rate": sel.successes / len(used) if used else 0.0,
        "failure_reasons": reasons,
        "failed_seeds": [{"seed": o["seed"], "failure_reason": o["failure_reason"], "failure_phase": o["failure_phase"]} for o in failures],
        "trajectories_kept": len(sel.kept),
        "failures_kept": sum(1 for o in sel.kept if not o["success"]),
        "kept_seeds": [o["seed"] for o in sel.kept],
        "retries": _sum_retries(sel.kept),
        "reset_tasks": _by_reset_task(used, sel.kept),
        "datasets": counts,
        "shards": [_shard_entry(cfg, i) for i in sorted(sel.plans)],
        "shard_time_s": _shard_time(sel, committed or {}),
    }


def _shard_time(sel, committed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """The workers' seconds simulating and writing the run's shards, over every invocation that made them.

    Shards committed by a version that did not time them are counted apart (``untimed``).
    """
    timed = [committed[i]["time"] for i in sorted(sel.plans) if i in committed and "time" in committed[i]]
    return {
        "simulate": round(sum(t["simulate_s"] for t in timed), 1),
        "write": round(sum(t["write_s"] for t in timed), 1),
        "timed_shards": len(timed),
        "untimed_shards": len(sel.plans) - len(timed),
    }


def _shard_entry(cfg: CollectConfig, i: int) -> dict[str, Any]:
    spec = shard_spec(cfg.seed, cfg.shard_size, i, cfg.seed_limit)
    return {"index": i, "name": spec.name, "seeds": [spec.seed_start, spec.seed_stop]}


def _by_reset_task(used: list[dict[str, Any]], kept: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Per reset task (the dock or a nav start): seeds used, successes among them, trajectories kept."""
    out: dict[str, dict[str, int]] = {}
    for o in used:
        d = out.setdefault(o.get("reset_task", "full"), {"seeds": 0, "successes": 0, "kept": 0})
        d["seeds"] += 1
        d["successes"] += int(bool(o["success"]))
    for o in kept:
        out[o.get("reset_task", "full")]["kept"] += 1
    return out


def _sum_retries(kept: list[dict[str, Any]]) -> dict[str, int]:
    total: dict[str, int] = {}
    for o in kept:
        for k, v in o.get("retries", {}).items():
            total[k] = total.get(k, 0) + int(v)
    return total


def collect(cfg: CollectConfig) -> dict[str, Any]:
    """Run a collection end to end; returns the run summary (also in OUT/collect.json)."""
    cfg.validate()
    if cfg.backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ConfigError("--backend=ray needs Ray, which is not installed: pip install 'hmer-data[ray]'")
    from hmer_data.collect.backends import make_pool
    from hmer_data.collect.cards import write_dataset_docs
    from hmer_data.collect.worker import pin_threads

    cfg, committed = prepare_out(cfg)
    t0 = time.perf_counter()
    progress = Progress(cfg, sum(bool(o["success"]) for m in committed.values() for o in m["outcomes"]))
    if cfg.workers == 1 and cfg.backend == "local":
        pin_threads()
    pool = make_pool(cfg.backend, cfg.out, worker_settings(cfg), cfg.workers)
    try:
        sched = Scheduler(cfg, committed, pool, progress)
        sel = sched.run()
    finally:
        progress.close()
        pool.close()
    elapsed = time.perf_counter() - t0
    t_merge = time.perf_counter()
    counts = merge(cfg, sel, sched.committed)
    summary = run_summary(cfg, sel, counts, sched.committed)
    summary["wall_time_s"] = round(elapsed, 2)  # simulating and writing the shards of this invocation
    summary["merge_time_s"] = round(time.perf_counter() - t_merge, 2)
    summary["reused_shards"] = [i for i in sched.reused if i in sel.plans]
    write_dataset_docs(cfg, summary, cfg.out / ".merge-tmp")
    install_merged(cfg.out)
    _write_json(cfg.out / RUN_FILE, {"status": "complete", "config": cfg.resolved(), "fingerprint": cfg.fingerprint(), "summary": summary})
    from hmer_data.collect.manifest import write_manifest

    write_manifest(cfg.out)  # what `hmer-collect verify` checks a copy against
    return summary
