"""Merge LeRobot v3.0 datasets of the same features into one, every value read and written once.

The collection writes each shard as its own small dataset; the run's datasets are their
concatenation. LeRobot's ``aggregate_datasets`` does the same through pandas: each data file read
into a DataFrame and back, the episodes read through the ``datasets`` library, the image columns
converted to Python objects and re-encoded; on 1,000 trajectories that merge took 30% of the
collection's wall time. Here each source data file is read as an Arrow table, its ``index``,
``episode_index`` and ``task_index`` columns shifted, and written as one file of the result (one
row group per episode, as LeRobot's writer does); the episodes' metadata is shifted the same way
(per-episode stats of the shifted columns included), and the tasks, ``info.json`` and
``stats.json`` follow from the sources' own. Source files are rewritten by a small thread pool
(Arrow's parquet reader and writer release the GIL).

The result loads with plain ``LeRobotDataset`` and holds what ``aggregate_datasets`` writes, frame
for frame and episode for episode (tests); only the grouping into files differs (one data file per
source file, not packed up to 100 MB). Datasets with videos are left to ``aggregate_datasets``,
which concatenates the mp4s.

A collection's table writer numbers each shard's rows where they begin in the run
(``ShardPlan.datasets``); such parts need no rewriting at all: :func:`link_datasets` hard-links
their data files into the result (a copy where the file system cannot link) and writes only the
metadata, so the merge's cost no longer grows with the data and no byte is stored twice on disk.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hmer_data.dataset_io import read_info

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PER_FILE = 2000  # rows of the episodes metadata per file (a few MB at our features)
_SHIFTED_STATS = ("min", "max", "mean", "q01", "q10", "q50", "q90", "q99")  # stats a constant shift moves (not std, count)


class MergeError(ValueError):
    pass


@dataclass(frozen=True)
class _Source:
    root: Path
    episodes: int
    frames: int
    episode_offset: int
    frame_offset: int
    task_map: np.ndarray  # source task_index -> merged task_index
    data_files: tuple[tuple[int, int], ...]  # the source's (chunk, file) data files, in order
    first_file: int  # the merged file number of its first data file


def _tasks(root: Path) -> list[str]:
    import pyarrow.parquet as pq

    t = pq.read_table(root / "meta" / "tasks.parquet").to_pydict()
    order = np.argsort(t["task_index"])
    return [t["task"][i] for i in order]


def _chunk_file(n: int, chunks_size: int) -> tuple[int, int]:
    return n // chunks_size, n % chunks_size


def _plan(roots: Sequence[Path]) -> tuple[list[_Source], list[str], dict]:
    import pyarrow.parquet as pq

    infos = [read_info(r) for r in roots]
    base = infos[0]
    for r, info in zip(roots, infos, strict=True):
        for key in ("features", "fps", "robot_type", "codebase_version"):
            if info.get(key) != base.get(key):
                raise MergeError(f"{r}: its {key} differs from {roots[0]}'s; only datasets of the same features merge")
    tasks: list[str] = []
    sources = []
    ep_off = frame_off = n_files = 0
    for r, info in zip(roots, infos, strict=True):
        r = Path(r)
        names = _tasks(r)
        for t in names:
            if t not in tasks:
                tasks.append(t)
        files = sorted(
            {
                (int(c), int(f))
                for p in sorted((r / "meta" / "episodes").glob("*/*.parquet"))
                for c, f in zip(*pq.read_table(p, columns=["data/chunk_index", "data/file_index"]).to_pydict().values(), strict=True)
            }
        )
        sources.append(
            _Source(
                r,
                int(info["total_episodes"]),
                int(info["total_frames"]),
                ep_off,
                frame_off,
                np.asarray([tasks.index(t) for t in names], dtype=np.int64),
                tuple(files),
                n_files,
            )
        )
        ep_off += int(info["total_episodes"])
        frame_off += int(info["total_frames"])
        n_files += len(files)
    return sources, tasks, base


def _shift_column(table, name: str, values: np.ndarray):
    import pyarrow as pa

    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, type=table.schema.field(i).type))


def _copy_data(src: _Source, dst: Path, chunks_size: int) -> None:
    """Rewrite ``src``'s data files into ``dst`` with the merged indices."""
    import pyarrow.parquet as pq

    for k, (c, f) in enumerate(src.data_files):
        table = pq.read_table(src.root / DATA_PATH.format(chunk_index=c, file_index=f))
        table = _shift_column(table, "episode_index", table["episode_index"].to_numpy() + src.episode_offset)
        table = _shift_column(table, "index", table["index"].to_numpy() + src.frame_offset)
        table = _shift_column(table, "task_index", src.task_map[table["task_index"].to_numpy()])
        dc, df = _chunk_file(src.first_file + k, chunks_size)
        path = dst / DATA_PATH.format(chunk_index=dc, file_index=df)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        _write_by_episode(table, tmp)
        tmp.rename(path)


def _first_rows(src: _Source) -> tuple[int, int]:
    """``(episode_index, dataset_from_index)`` of ``src``'s first episode."""
    import pyarrow.parquet as pq

    first = sorted((src.root / "meta" / "episodes").glob("*/*.parquet"))[0]
    t = pq.read_table(first, columns=["episode_index", "dataset_from_index"]).slice(0, 1).to_pydict()
    return int(t["episode_index"][0]), int(t["dataset_from_index"][0])


def link_or_copy(source: Path, path: Path) -> None:
    """Make ``path`` a hard link to ``source``: the same bytes, no second copy on disk.

    Where the file system cannot link, a copy, written aside and renamed: whole or absent.
    """
    import shutil

    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, path)
    except OSError:  # another file system, or one without hard links
        tmp = path.with_name(path.name + ".tmp")
        shutil.copy2(source, tmp)
        tmp.rename(path)


def _link_data(src: _Source, dst: Path, chunks_size: int) -> None:
    """Hard-link ``src``'s data files into ``dst`` under the merged file numbers."""
    for k, (c, f) in enumerate(src.data_files):
        dc, df = _chunk_file(src.first_file + k, chunks_size)
        link_or_copy(src.root / DATA_PATH.format(chunk_index=c, file_index=f), dst / DATA_PATH.format(chunk_index=dc, file_index=df))


def _write_by_episode(table, path: Path) -> None:
    """Write ``table`` with one row group per episode, as LeRobot's writer does.

    Dictionary encoding only for the integer and boolean columns: on float scans it made a nav
    shard's file 40% larger (87 against 62 MiB) and its write 4x slower.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    ep = table["episode_index"].to_numpy()
    starts = np.concatenate(([0], np.flatnonzero(np.diff(ep)) + 1))
    stops = np.append(starts[1:], len(ep))
    small = [f.name for f in table.schema if pa.types.is_integer(f.type) or pa.types.is_boolean(f.type)]
    with pq.ParquetWriter(str(path), table.schema, compression="snappy", use_dictionary=small) as w:
        for a, b in zip(starts, stops, strict=True):
            w.write_table(table.slice(a, b - a))


def _episodes(src: _Source, chunks_size: int, tasks: list[str], shift: bool = True):
    """``src``'s episodes metadata with the merged indices (its rows, in episode order).

    ``shift``: the source numbers its rows from 0 (shift them by its offsets); else they are
    numbered in the result already and only the data files' numbers change.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.concat_tables([pq.read_table(p) for p in sorted((src.root / "meta" / "episodes").glob("*/*.parquet"))])
    pos = {cf: src.first_file + k for k, cf in enumerate(src.data_files)}
    merged = [pos[(int(c), int(f))] for c, f in zip(table["data/chunk_index"].to_numpy(), table["data/file_index"].to_numpy(), strict=True)]
    chunk_file = np.asarray([_chunk_file(n, chunks_size) for n in merged], dtype=np.int64).reshape(-1, 2)
    table = _shift_column(table, "data/chunk_index", chunk_file[:, 0])
    table = _shift_column(table, "data/file_index", chunk_file[:, 1])
    if not shift:
        return table
    for name, off in (("episode_index", src.episode_offset), ("dataset_from_index", src.frame_offset), ("dataset_to_index", src.frame_offset)):
        table = _shift_column(table, name, table[name].to_numpy() + off)
    for name, off in (("episode_index", src.episode_offset), ("index", src.frame_offset)):
        for stat in _SHIFTED_STATS:
            col = f"stats/{name}/{stat}"
            if col in table.column_names:
                table = _shift_list_column(table, col, off)
    return _restate_task_stats(table, tasks)


def _shift_list_column(table, name: str, offset: int):
    import pyarrow as pa

    from hmer_data.dataset_io import column_array

    i = table.schema.get_field_index(name)
    field = table.schema.field(i)
    values = column_array(table[name])
    if values.ndim == 1:
        return table.set_column(i, field, pa.array(values + offset, type=field.type))
    shifted = (values + offset).astype(values.dtype)
    arr = pa.FixedSizeListArray.from_arrays(pa.array(shifted.reshape(-1)), shifted.shape[1]) if pa.types.is_fixed_size_list(field.type) else None
    if arr is None:
        offsets = pa.array(np.arange(0, shifted.size + 1, shifted.shape[1], dtype=np.int32))
        arr = pa.ListArray.from_arrays(offsets, pa.array(shifted.reshape(-1), type=field.type.value_type))
    return table.set_column(i, field, arr.cast(field.type))


def _restate_task_stats(table, tasks: list[str]):
    """Per-episode stats of ``task_index`` under the merged task numbers, from each episode's task list.

    As ``aggregate_datasets`` states them (over the episode's tasks, not its frames), so that the
    two merges agree.
    """
    import pyarrow as pa

    quantiles = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
    ids = [np.asarray([tasks.index(t) for t in names], dtype=np.float64) for names in table["tasks"].to_pylist()]
    for stat in ("min", "max", "mean", "std", *quantiles):
        col = f"stats/task_index/{stat}"
        if col not in table.column_names:
            continue
        if stat in quantiles:
            v = [np.quantile(x, quantiles[stat]) for x in ids]
        else:
            v = [getattr(x, stat)() for x in ids]
        i = table.schema.get_field_index(col)
        field = table.schema.field(i)
        offsets = pa.array(np.arange(len(v) + 1, dtype=np.int32))
        table = table.set_column(i, field, pa.ListArray.from_arrays(offsets, pa.array(np.asarray(v, dtype=np.float64))).cast(field.type))
    return table


def has_videos(root: Path) -> bool:
    """Whether the dataset at ``root`` stores a feature as video (those merge with ``aggregate_datasets``)."""
    features = read_info(root)["features"]
    return any(f.get("dtype") == "video" for f in features.values())


def merge_datasets(roots: Sequence[Path], dst: Path, threads: int = 2) -> dict[str, int]:
    """Write the concatenation of the datasets ``roots`` (in order) to ``dst``; returns its counts.

    ``dst`` must not exist. Refused (MergeError) unless every source has the same features, fps and
    robot type, and numbers its rows from 0 (a dataset of its own), and for datasets with videos
    (whose mp4s this merge does not concatenate).
    """
    return _merge(roots, dst, threads, link=False)


def link_datasets(roots: Sequence[Path], dst: Path) -> dict[str, int]:
    """The concatenation of dataset parts ``roots`` whose rows are numbered in it already, without rewriting them.

    Each part's ``episode_index`` and ``index`` must begin where the parts before it end (refused
    otherwise, MergeError), and every part must hold the same tasks in the same order. The data
    files are hard-linked into ``dst`` (copied where the file system cannot link); the episodes'
    metadata, tasks, ``info.json`` and ``stats.json`` are written as :func:`merge_datasets` writes them.
    """
    return _merge(roots, dst, 1, link=True)


def _merge(roots: Sequence[Path], dst: Path, threads: int, link: bool) -> dict[str, int]:
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import load_info, load_stats, write_info, write_stats, write_tasks

    from hmer_data.collect.upstream import restate_index_stats

    if not roots:
        raise MergeError("nothing to merge")
    dst = Path(dst)
    if any(has_videos(r) for r in roots):
        raise MergeError(f"{roots[0]} stores videos: merge it with lerobot's aggregate_datasets")
    if dst.exists():
        raise MergeError(f"{dst} exists")
    sources, tasks, base = _plan([Path(r) for r in roots])
    for src in sources:
        first = _first_rows(src)
        if link:
            if first != (src.episode_offset, src.frame_offset):
                raise MergeError(
                    f"{src.root}: its rows begin at episode {first[0]}, frame {first[1]}; the parts before it end at "
                    f"{src.episode_offset}, {src.frame_offset} (only parts numbered in the result are linked)"
                )
            if not np.array_equal(src.task_map, np.arange(len(src.task_map))):
                raise MergeError(f"{src.root}: its tasks differ from {sources[0].root}'s; parts that are linked share them")
        elif first != (0, 0):
            raise MergeError(f"{src.root}: its rows begin at episode {first[0]}, frame {first[1]}, not 0: a part of a larger dataset (link_datasets)")
    chunks_size = int(base.get("chunks_size", 1000))
    dst.mkdir(parents=True)
    place = _link_data if link else _copy_data
    with ThreadPoolExecutor(max(1, threads)) as pool:
        for _ in pool.map(lambda s: place(s, dst, chunks_size), sources):
            pass
        episodes = list(pool.map(lambda s: _episodes(s, chunks_size, tasks, shift=not link), sources))
    meta = pa.concat_tables([t.replace_schema_metadata(episodes[0].schema.metadata) for t in episodes])
    n_eps = meta.num_rows
    files = range(0, n_eps, EPISODES_PER_FILE)
    for k, start in enumerate(files):
        part = meta.slice(start, EPISODES_PER_FILE)
        c, f = _chunk_file(k, chunks_size)
        n = part.num_rows
        part = _shift_column(part, "meta/episodes/chunk_index", np.full(n, c))
        part = _shift_column(part, "meta/episodes/file_index", np.full(n, f))
        path = dst / EPISODES_PATH.format(chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(part, path)
    write_tasks(pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task")), dst)
    info = load_info(sources[0].root)
    info.total_episodes = sum(s.episodes for s in sources)
    info.total_frames = sum(s.frames for s in sources)
    info.total_tasks = len(tasks)
    info.splits = {"train": f"0:{info.total_episodes}"}
    write_info(info, dst)
    write_stats(aggregate_stats([load_stats(s.root) for s in sources]), dst)
    restate_index_stats(dst)
    return {"episodes": info.total_episodes, "frames": info.total_frames, "files": sources[-1].first_file + len(sources[-1].data_files)}
