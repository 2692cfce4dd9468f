"""``hmer-collect verify``: check that a run folder, or a copy of one, is what its record says.

    hmer-collect verify --run=DIR [--resimulate=3] [--no-checksums]

One line per check (``ok`` or ``FAIL``, with what it compared or the file at fault); the exit status
is 1 if any check failed. The checks, in order:

- ``record``: ``collect.json`` is there and says the run completed;
- ``checksums``: every file of the datasets matches ``SHA256SUMS`` (written at the end of the
  collection, and by ``hmer-collect manifest``), and no file is missing from it or extra;
- ``counts``: each dataset's episodes and frames, in the run's record, in ``meta/info.json``, in its
  episodes table and in the parquet files' row counts, all agree;
- ``stats``: each non-image feature's min, max, mean, std and count in ``meta/stats.json`` equal the
  ones computed from the data (quantiles are LeRobot's per-shard approximations and are skipped);
- ``images``: every stored PNG frame is whole and matches its chunk checksums;
- ``partition``: every frame of ``full`` is in exactly one phase dataset (by ``full_index``) and the
  copies agree with ``full`` (action, seed, trajectory and reset task);
- ``resimulation``: a few episodes of ``full``, spread over the run, re-simulated from their seeds,
  reset task and recorded actions give every low-dimensional observation bit for bit (the same
  build and CPU type; MuJoCo is deterministic there, not across them).

Nothing reads the shards: a copy of the four dataset folders, ``collect.json`` and ``SHA256SUMS``
is a complete run to this command.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hmer_data.collect.manifest import MANIFEST, RECORD, dataset_dirs, manifest_files, read_manifest, sha256
from hmer_data.dataset_io import read_info

DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass
class VerifyConfig:
    """Check a run folder written by hmer-collect (or a copy of one) against its own record.

    Prints one line per check and exits 1 if any failed; see ``hmer_data.collect.verify``.
    """

    run: Path
    """Run folder: nav/, pick/, place/, full/ (and any rendered dataset), collect.json, SHA256SUMS."""
    resimulate: int = 3
    """Episodes of full to re-simulate from their seeds (0: none), spread evenly over the run."""
    checksums: bool = True
    """Check every file against SHA256SUMS."""


@dataclass
class ManifestConfig:
    """Write RUN/SHA256SUMS over the run's datasets and record (for runs collected before it was written)."""

    run: Path
    """Run folder written by hmer-collect."""
    force: bool = False
    """Replace an existing SHA256SUMS."""


@dataclass
class Check:
    name: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'ok  ' if self.ok else 'FAIL'} {self.name}: {self.detail}"


# -- the manifest: written by the collection, checked here ---------------------------------------------


def check_checksums(run: Path) -> Check:
    if not (run / MANIFEST).is_file():
        return Check("checksums", False, f"no {MANIFEST} in {run} (hmer-collect manifest --run={run} writes one)")
    listed = read_manifest(run)
    present = set(manifest_files(run))
    missing = sorted(set(listed) - present)
    extra = sorted(present - set(listed))
    bad = [rel for rel in sorted(set(listed) & present) if sha256(run / rel) != listed[rel]]
    problems = [f"{rel} differs from {MANIFEST}" for rel in bad]
    problems += [f"{rel} is listed but missing" for rel in missing] + [f"{rel} is not in {MANIFEST}" for rel in extra]
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        return Check("checksums", False, "; ".join(problems[:3]) + more)
    return Check("checksums", True, f"{len(listed)} files match {MANIFEST}")


# -- the data -------------------------------------------------------------------------------------------
def _info(root: Path) -> dict[str, Any]:
    return read_info(root)


def _parquet_rows(files: Iterable[Path]) -> int:
    import pyarrow.parquet as pq

    n = 0
    for f in files:
        try:
            n += pq.ParquetFile(f).metadata.num_rows
        except Exception as e:
            raise ValueError(f"{f} is not a readable parquet file ({type(e).__name__})") from None
    return n


def check_counts(run: Path, record: dict[str, Any]) -> Check:
    recorded = record.get("summary", {}).get("datasets", {})
    got, problems = [], []
    for d in dataset_dirs(run):
        info = _info(d)
        data_rows = _parquet_rows(sorted((d / "data").glob("*/*.parquet")))
        episode_rows = _parquet_rows(sorted((d / "meta" / "episodes").glob("*/*.parquet")))
        want = recorded.get(d.name)
        seen = {
            "meta/info.json": (info["total_episodes"], info["total_frames"]),
            "meta/episodes": (episode_rows, None),
            "data": (None, data_rows),
        }
        if want is not None:
            seen[RECORD] = (want["episodes"], want["frames"])
        episodes = {v[0] for v in seen.values() if v[0] is not None}
        frames = {v[1] for v in seen.values() if v[1] is not None}
        if len(episodes) > 1 or len(frames) > 1:
            problems.append(f"{d.name}: " + ", ".join(f"{k} {e if e is not None else '-'} episodes / {f if f is not None else '-'} frames" for k, (e, f) in seen.items()))
        got.append(f"{d.name} {info['total_episodes']:,} episodes / {info['total_frames']:,} frames")
    missing = sorted(set(recorded) - {d.name for d in dataset_dirs(run)})
    problems += [f"{name}: in {RECORD} but no dataset folder" for name in missing]
    if problems:
        return Check("counts", False, "; ".join(problems))
    return Check("counts", True, ", ".join(got))


def _numeric_features(root: Path) -> dict[str, dict[str, Any]]:
    feats = _info(root)["features"]
    return {k: v for k, v in feats.items() if v["dtype"] not in ("image", "video", "string")}


class _RunningStats:
    """min, max, mean, std and count of a column read file by file (Chan et al.'s pairwise update, float64).

    A whole column at once does not fit: the navigator's environment state of 10,000 trajectories
    is 14 GB as float32, twice that in float64.
    """

    def __init__(self):
        self.n, self.mean, self.m2, self.lo, self.hi = 0, None, None, None, None

    def add(self, x: np.ndarray) -> None:
        x = x.reshape(len(x), -1).astype(np.float64)
        if not len(x):
            return
        n, mean = len(x), x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        if self.n == 0:
            self.n, self.mean, self.m2, self.lo, self.hi = n, mean, m2, x.min(0), x.max(0)
            return
        total = self.n + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.n * n / total)
        self.n = total
        self.lo, self.hi = np.minimum(self.lo, x.min(0)), np.maximum(self.hi, x.max(0))

    def stats(self) -> dict[str, np.ndarray]:
        return {"min": self.lo, "max": self.hi, "mean": self.mean, "std": np.sqrt(self.m2 / self.n), "count": np.array([self.n])}


def _stats_by_file(root: Path, keys: list[str]) -> dict[str, dict[str, np.ndarray]]:
    import pyarrow.parquet as pq

    from hmer_data.dataset_io import column_array

    running = {k: _RunningStats() for k in keys}
    for f in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(f, columns=keys)
        for k in keys:
            running[k].add(column_array(table[k]))
    return {k: r.stats() for k, r in running.items() if r.n}


def check_stats(run: Path) -> Check:
    problems, n_checked = [], 0
    for d in dataset_dirs(run):
        stats_file = d / "meta" / "stats.json"
        stats = json.loads(stats_file.read_text())
        feats = _numeric_features(d)
        missing = [k for k in feats if k not in stats]
        problems += [f"{stats_file.relative_to(run)}: no entry for {k}" for k in missing]
        computed = _stats_by_file(d, [k for k in feats if k in stats])
        for key, mine in computed.items():
            for stat, value in mine.items():
                stored = np.asarray(stats[key][stat], dtype=np.float64).reshape(-1)
                if stat in ("min", "max") and feats[key]["dtype"] == "float32":  # written from float32 values
                    stored, value = stored.astype(np.float32), value.astype(np.float32)
                # Exact for min, max and count; LeRobot sums the mean and variance in float32 per
                # episode before combining them (relative errors up to about 3e-6 here).
                tol = 0.0 if stat in ("min", "max", "count") else 3e-5
                if stored.shape != value.shape or not np.all(np.abs(stored - value) <= tol * (1.0 + np.abs(value))):
                    problems.append(f"{stats_file.relative_to(run)}: {key} {stat} differs from the data")
                    break
            n_checked += 1
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        return Check("stats", False, "; ".join(problems[:3]) + more)
    return Check("stats", True, f"min, max, mean, std and count of {n_checked} features equal the data")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_intact(data: bytes | None) -> bool:
    """Whether ``data`` is a whole PNG whose every chunk matches its CRC (a flipped byte anywhere fails)."""
    import struct
    import zlib

    if not data or not data.startswith(_PNG_SIGNATURE):
        return False
    i = len(_PNG_SIGNATURE)
    while i + 12 <= len(data):
        (n,) = struct.unpack(">I", data[i : i + 4])
        body = data[i + 4 : i + 8 + n]
        if len(body) != n + 4 or struct.unpack(">I", data[i + 8 + n : i + 12 + n])[0] != zlib.crc32(body):
            return False
        i += 12 + n
        if body[:4] == b"IEND":
            return i == len(data)
    return False


def check_images(run: Path) -> Check:
    """Every stored PNG frame is intact (the stats of images are LeRobot's samples, so they cannot show a damaged frame)."""
    import pyarrow.parquet as pq

    n, problems = 0, []
    for d in dataset_dirs(run):
        keys = [k for k, v in _info(d)["features"].items() if v["dtype"] == "image"]
        if not keys:
            continue
        for f in sorted((d / "data").glob("*/*.parquet")):
            table = pq.read_table(f, columns=keys + ["index"])
            index = table["index"].to_numpy()
            for k in keys:
                blobs = table[k].combine_chunks().field("bytes").to_pylist()
                bad = [j for j, b in enumerate(blobs) if not png_intact(b)]
                n += len(blobs)
                if bad:
                    problems.append(f"{f.relative_to(run)}: {k} of {len(bad)} frames damaged (index {int(index[bad[0]])}, ...)")
    if problems:
        return Check("images", False, "; ".join(problems))
    return Check("images", True, f"{n:,} PNG frames intact" if n else "no PNG image columns")


def check_partition(run: Path) -> Check:
    from hmer_data.collect.features import FULL_INDEX, PHASES, RESET_TASK, SEED, TRAJECTORY_INDEX
    from hmer_data.dataset_io import read_columns
    from hmer_data.keys import ACTION

    full = run / "full"
    if not (full / "meta" / "info.json").is_file():
        return Check("partition", False, f"no full dataset in {run}")
    shared = [ACTION, SEED, TRAJECTORY_INDEX] + ([RESET_TASK] if RESET_TASK in _info(full)["features"] else [])
    ref = read_columns(full, shared)
    n = len(ref[ACTION])
    owner = np.full(n, -1)
    problems = []
    for i, phase in enumerate(PHASES):
        root = run / phase
        if not (root / "meta" / "info.json").is_file():
            problems.append(f"no {phase} dataset")
            continue
        cols = read_columns(root, [FULL_INDEX, *shared])
        idx = cols[FULL_INDEX].astype(np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            problems.append(f"{phase}/data: full_index outside full's {n} frames")
            continue
        hits = np.bincount(idx, minlength=n)
        twice = np.flatnonzero((hits > 1) | ((hits > 0) & (owner >= 0)))
        if len(twice):
            problems.append(f"{phase}/data: {len(twice)} frames of full also in another phase dataset or twice (full index {int(twice[0])}, ...)")
        owner[idx] = i
        for k in shared:
            if not np.array_equal(cols[k], ref[k][idx]):
                problems.append(f"{phase}/data: {k} differs from full's at the same full_index")
    orphans = np.flatnonzero(owner < 0)
    if len(orphans):
        problems.append(f"{len(orphans)} frames of full are in no phase dataset (full index {int(orphans[0])}, ...)")
    if problems:
        return Check("partition", False, "; ".join(problems))
    return Check("partition", True, f"each of full's {n:,} frames is in exactly one of {', '.join(PHASES)}, with the same {', '.join(shared)}")


def check_resimulation(run: Path, episodes: int) -> Check:
    from hmer_data.collect.features import LOW_DIM_OBS, RESET_TASK, SEED
    from hmer_data.collect.recorder import make_env
    from hmer_data.collect.render import replay
    from hmer_data.dataset_io import read_columns
    from hmer_data.keys import ACTION

    full = run / "full"
    feats = _info(full)["features"]
    keys = [ACTION, SEED, "episode_index", *LOW_DIM_OBS] + ([RESET_TASK] if RESET_TASK in feats else [])
    n_eps = int(_info(full).get("total_episodes", 0))
    chosen = sorted({int(round(x)) for x in np.linspace(0, n_eps - 1, min(episodes, n_eps))}) if n_eps else []
    cols = read_columns(full, keys, episodes=chosen)  # only their rows: the full dataset's observations are GBs
    ep = cols["episode_index"]
    record = json.loads((run / RECORD).read_text()).get("config", {}) if (run / RECORD).is_file() else {}
    env = make_env(record.get("max_episode_steps"))
    try:
        for e in chosen:
            rows = np.flatnonzero(ep == e)
            if len(rows) == 0:
                return Check("resimulation", False, f"full/data holds no rows of episode {e} (meta/info.json counts {n_eps})")
            start = int(cols[RESET_TASK][rows[0]]) if RESET_TASK in cols else "full"
            seed = int(cols[SEED][rows[0]])
            try:
                seen = replay(env, seed, cols[ACTION][rows], reset_task=start)
            except Exception as err:
                return Check("resimulation", False, f"full episode {e} (seed {seed}): {err}")
            for k in LOW_DIM_OBS:
                got = np.stack([o[k] for o in seen])
                if not np.array_equal(got, cols[k][rows]):
                    t = int(np.flatnonzero((got != cols[k][rows]).reshape(len(rows), -1).any(1))[0])
                    return Check("resimulation", False, f"full episode {e} (seed {seed}) differs from full/data in {k} at step {t}")
    finally:
        env.close()
    return Check("resimulation", True, f"full episodes {chosen} re-simulated bit for bit from their seeds")


def verify(cfg: VerifyConfig, report: Callable[[Check], None] | None = None) -> list[Check]:
    """Run every check on ``cfg.run``; ``report(check)`` as each finishes. A check that raises is a failure naming why."""
    run = Path(cfg.run)
    from hmer_data.collect.config import ConfigError

    if not run.is_dir():
        raise ConfigError(f"--run {run} is not a folder")
    if not dataset_dirs(run):
        raise ConfigError(f"--run {run} holds no dataset folders (no */meta/info.json)")
    checks: list[Check] = []

    def run_check(name: str, fn: Callable[[], Check]) -> None:
        try:
            c = fn()
        except Exception as e:
            c = Check(name, False, f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}")
        checks.append(c)
        if report is not None:
            report(c)

    record: dict[str, Any] = {}

    def check_record() -> Check:
        nonlocal record
        path = run / RECORD
        if not path.is_file():
            return Check("record", False, f"no {RECORD} in {run}")
        record = json.loads(path.read_text())
        if record.get("status") != "complete":
            return Check("record", False, f"{RECORD} says the run is {record.get('status')!r}, not complete")
        s = record.get("summary", {})
        return Check("record", True, f"complete: {s.get('trajectories_kept')} trajectories from seeds {s.get('seed_range')}")

    run_check("record", check_record)
    if cfg.checksums:
        run_check("checksums", lambda: check_checksums(run))
    run_check("counts", lambda: check_counts(run, record))
    run_check("stats", lambda: check_stats(run))
    run_check("images", lambda: check_images(run))
    run_check("partition", lambda: check_partition(run))
    if cfg.resimulate > 0:
        run_check("resimulation", lambda: check_resimulation(run, cfg.resimulate))
    return checks
