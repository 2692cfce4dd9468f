"""Write a LeRobot v3.0 dataset from whole episodes of columns: one Arrow table per episode.

LeRobot's writer takes one frame at a time (``add_frame``: validation, a PNG file per image) and,
per episode, builds a ``datasets.Dataset`` (hashing its table for a fingerprint), reads the PNG
files back to embed them, and computes the statistics in Python loops over dimensions; on a
collection shard that cost as much as simulating it (``benchmarks/collect_throughput.py``). Here an
episode arrives as arrays: images are encoded to PNG in memory (PIL, the compression level LeRobot
uses for image features), the table is built in Arrow with the schema LeRobot derives from the
features, and the statistics are LeRobot's own (``episode_stats``, the same numbers). The
metadata is LeRobot's: ``LeRobotDatasetMetadata`` creates the dataset and holds its tasks and
counts, the running stats are ``aggregate_stats``'s, and the episodes table has the rows and
layout of LeRobot's metadata writer; only ``info.json``, ``stats.json`` and the episodes table
are written once at the end instead of after every episode. A dataset written here holds what
LeRobot's writer would write, frame for frame and episode for episode
(``tests/test_table_writer.py``, the PNG bytes included); only the parquet files' encoding
options differ.

Videos are not written here (``video=True`` datasets go through LeRobot's writer).
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hmer_data.collect.episode_stats import episode_stats

PNG_COMPRESS_LEVEL = 6  # LeRobotDataset.add_frame's level for "image" features
IMAGE_NAME = "frame-{frame_index:06d}.png"  # the file name LeRobot's embedded images keep


class TableWriterError(ValueError):
    pass


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return buf.getvalue()


def _arrow_column(values: np.ndarray, field, feature: Mapping[str, Any]):
    import pyarrow as pa

    if feature["dtype"] == "image":
        png = [_png(np.asarray(img)) for img in values]
        names = [IMAGE_NAME.format(frame_index=t) for t in range(len(png))]
        arr = pa.StructArray.from_arrays([pa.array(png, pa.binary()), pa.array(names, pa.string())], names=["bytes", "path"])
        return arr.cast(field.type)
    if pa.types.is_fixed_size_list(field.type):
        flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=field.type.value_type)
        return pa.FixedSizeListArray.from_arrays(flat, type=field.type)
    return pa.array(values, type=field.type)


class TableDataset:
    """One dataset, written an episode at a time; :meth:`finalize` closes its files (always call it)."""

    def __init__(
        self,
        root: Path,
        repo_id: str,
        fps: int,
        features: dict[str, dict],
        robot_type: str,
        data_files_size_in_mb: int | None = None,
        episode_offset: int = 0,
        frame_offset: int = 0,
    ):
        """A new dataset at ``root``, or a part of a larger one.

        ``episode_offset``, ``frame_offset``: where this part's episodes and frames begin in the
        larger dataset (a collection shard: its ``episode_index``, ``index`` and the episodes'
        ``dataset_from_index`` are numbered in the run, so that the run's datasets can take its
        files as they are). A part that does not begin at 0 is not a dataset of its own.
        """
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
        from lerobot.datasets.feature_utils import get_hf_features_from_features

        if any(f.get("dtype") == "video" for f in features.values()):
            raise TableWriterError("video features are written by LeRobot's own writer")
        self.root = Path(root)
        self.meta = LeRobotDatasetMetadata.create(
            repo_id=repo_id,
            fps=fps,
            features=features,
            robot_type=robot_type,
            root=root,
            use_videos=False,
            data_files_size_in_mb=data_files_size_in_mb,
        )
        self.features = self.meta.features  # with LeRobot's default columns (timestamp, index, ...)
        self.schema = get_hf_features_from_features(self.features).arrow_schema
        self._writer = None
        self._path: Path | None = None
        self._chunk = self._file = 0
        self._file_frames = 0  # frames in the open data file
        self._frames = 0  # written by this part
        self.episode_offset, self.frame_offset = int(episode_offset), int(frame_offset)
        self._episodes: list[dict[str, Any]] = []  # rows of the episodes table

    def _data_path(self) -> Path:
        return self.root / self.meta.data_path.format(chunk_index=self._chunk, file_index=self._file)

    def _open_for(self, frames: int) -> None:
        """Open the data file the next episode goes to, starting a new one at LeRobot's size limit."""
        import pyarrow as pa
        import pyarrow.parquet as pq
        from lerobot.datasets.utils import update_chunk_file_indices

        if self._writer is not None and self._file_frames:
            size_mb = self._path.stat().st_size / 1024**2
            if size_mb + size_mb / self._file_frames * frames >= self.meta.data_files_size_in_mb:
                self._writer.close()
                self._writer = None
                self._chunk, self._file = update_chunk_file_indices(self._chunk, self._file, self.meta.chunks_size)
                self._file_frames = 0
        if self._writer is None:
            self._path = self._data_path()
            self._path.parent.mkdir(parents=True, exist_ok=True)
            # Dictionary encoding for the integer and boolean columns only, as the merge writes them
            # (on float scans it makes the file larger and the write slower).
            small = [f.name for f in self.schema if pa.types.is_integer(f.type) or pa.types.is_boolean(f.type)]
            self._writer = pq.ParquetWriter(self._path, schema=self.schema, compression="snappy", use_dictionary=small)

    def add_episode(self, columns: Mapping[str, np.ndarray], task: str) -> int:
        """Append one episode: ``columns`` holds every feature but LeRobot's own, one row per frame."""
        import pyarrow as pa

        own = ("timestamp", "frame_index", "episode_index", "index", "task_index")
        missing = [k for k in self.features if k not in own and k not in columns]
        extra = [k for k in columns if k not in self.features or k in own]
        if missing or extra:
            raise TableWriterError(f"{self.root.name}: episode columns missing {missing}, unexpected {extra}")
        n = len(next(iter(columns.values())))
        if n == 0:
            return 0
        episode = self.episode_offset + self.meta.total_episodes
        first = self.frame_offset + self._frames
        self.meta.save_episode_tasks([task])
        # As LeRobot's buffer holds them: timestamps are Python floats (float64) until stored.
        cols: dict[str, np.ndarray] = {
            "timestamp": np.arange(n) / self.meta.fps,
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, episode, dtype=np.int64),
            "index": np.arange(first, first + n, dtype=np.int64),
            "task_index": np.full(n, self.meta.get_task_index(task), dtype=np.int64),
        }
        for key, ft in self.features.items():
            if key in own:
                continue
            v = np.ascontiguousarray(columns[key])  # C-ordered as LeRobot stacks frames: reductions follow the layout
            if len(v) != n:
                raise TableWriterError(f"{self.root.name}: column {key} has {len(v)} rows, others {n}")
            if ft["dtype"] != "image":
                shape = () if tuple(ft["shape"]) == (1,) else tuple(ft["shape"])
                v = v.astype(ft["dtype"], copy=False).reshape((n, *shape))
            elif v.shape[1:] != tuple(ft["shape"]) or v.dtype != np.uint8:
                raise TableWriterError(
                    f"{self.root.name}: images {key} are {v.dtype} {v.shape[1:]}, the feature is uint8 {tuple(ft['shape'])}"
                )
            cols[key] = v
        ordered = {k: cols[k] for k in self.features}
        stats = episode_stats(ordered, self.features)
        arrays = [_arrow_column(ordered[f.name], f, self.features[f.name]) for f in self.schema]
        table = pa.Table.from_arrays(arrays, schema=self.schema)
        self._open_for(n)
        self._writer.write_table(table)
        metadata = {
            "data/chunk_index": self._chunk,
            "data/file_index": self._file,
            "dataset_from_index": first,
            "dataset_to_index": first + n,
        }
        self._save_episode_metadata(episode, n, task, stats, metadata)
        self._frames += n
        self._file_frames += n
        return n

    def _save_episode_metadata(self, episode: int, n: int, task: str, stats: dict, metadata: dict) -> None:
        """What ``LeRobotDatasetMetadata.save_episode`` records, with the episodes table written once at the end.

        LeRobot rewrites ``info.json`` and ``stats.json`` after every episode (a third of this
        writer's time on a shard's nav dataset) and numbers the episodes' frames from 0; the
        row, the running stats (``aggregate_stats``) and the counts are its own.
        """
        from lerobot.datasets.compute_stats import aggregate_stats
        from lerobot.utils.utils import flatten_dict

        meta = self.meta
        self._episodes.append({"episode_index": episode, "tasks": [task], "length": n, **metadata, **flatten_dict({"stats": stats})})
        meta.info.total_episodes += 1
        meta.info.total_frames += n
        meta.info.total_tasks = len(meta.tasks)
        meta.info.splits = {"train": f"0:{meta.info.total_episodes}"}
        meta.stats = aggregate_stats([meta.stats, stats]) if meta.stats is not None else stats

    def _write_episodes(self) -> None:
        """The episodes table, as LeRobot's metadata writer lays it out (one file: a shard's few hundred rows)."""
        import pyarrow as pa
        import pyarrow.parquet as pq
        from lerobot.datasets.utils import DEFAULT_EPISODES_PATH

        columns: dict[str, list] = {}
        for row in self._episodes:
            for key, value in {**row, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}.items():
                columns.setdefault(key, []).append(value.tolist() if isinstance(value, np.ndarray) else value)
        path = self.root / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pydict(columns), path, compression="snappy", use_dictionary=True)

    def finalize(self) -> None:
        from lerobot.datasets.io_utils import write_info, write_stats

        try:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
            if self._episodes:
                self._write_episodes()
            write_info(self.meta.info, self.root)
            if self.meta.stats is not None:
                write_stats(self.meta.stats, self.root)
        finally:
            self.meta.finalize()
