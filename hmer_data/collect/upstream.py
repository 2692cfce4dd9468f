"""Workarounds for costs in LeRobot 0.6 and ``datasets`` 4.x, in force only while our code calls them.

Each is a context manager that swaps one upstream function (or setting) for an equivalent one and
restores it on exit; the datasets they produce are the same (the collection tests compare whole runs).
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["datasets_cache_in", "fast_embed", "linear_features", "restate_index_stats"]


def _embed_images_batched(dataset):
    """``lerobot.datasets.io_utils.embed_images``, on whole tables instead of row by row.

    LeRobot 0.6 embeds image bytes with ``datasets.map(embed_table_storage, batched=False)``: about
    10 ms a row for datasets with ~25 columns, on every dataset, images or not, which costs more than
    simulating the step. The batched call does the same per-table work once; a dataset without
    image columns has nothing to embed.
    """
    from datasets.table import embed_table_storage

    import datasets

    if not any(isinstance(f, datasets.Image) for f in dataset.features.values()):
        return dataset
    fmt = dataset.format
    out = dataset.with_format("arrow").map(embed_table_storage, batched=True, batch_size=1000)
    return out.with_format(**fmt)


@contextmanager
def fast_embed() -> Iterator[None]:
    """Use :func:`_embed_images_batched` in LeRobot's dataset writer and parquet helpers meanwhile.

    ``aggregate_datasets`` re-embeds every image row of a file it appends to. Merging two
    50-trajectory shards of ``pick`` took 93.6 s with the row-by-row embed and 7.3 s with this one.
    """
    from lerobot.datasets import dataset_writer, io_utils

    originals = (dataset_writer.embed_images, io_utils.embed_images)
    dataset_writer.embed_images = io_utils.embed_images = _embed_images_batched
    try:
        yield
    finally:
        dataset_writer.embed_images, io_utils.embed_images = originals


@contextmanager
def datasets_cache_in(path: Path) -> Iterator[None]:
    """Point the ``datasets`` cache into the merge folder meanwhile.

    ``aggregate_datasets`` reads image datasets through ``datasets.Dataset.from_parquet``, which
    copies every file it reads into the user's cache (~1 GB per 1,000 trajectories of ``pick``,
    never cleaned); here the copies go with the merge folder.
    """
    import datasets

    old = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = path
    try:
        yield
    finally:
        datasets.config.HF_DATASETS_CACHE = old


@contextmanager
def scratch_datasets_cache(parent: Path | None = None) -> Iterator[None]:
    """Meanwhile, the ``datasets`` cache in a folder of its own, removed afterwards.

    ``LeRobotDataset`` copies every parquet file it loads into that cache and never removes the
    copies: loading the 10,000-trajectory run's datasets once left about 20 GB in
    ~/.cache/huggingface/datasets.
    """
    folder = Path(tempfile.mkdtemp(prefix=".datasets-cache-", dir=parent))
    try:
        with datasets_cache_in(folder):
            yield
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _linear_features_init(*args, **kwargs) -> None:
    """``datasets.Features.__init__`` with its bookkeeping done once instead of once per column.

    The original assigns every column through ``__setitem__``, and each assignment recomputes
    ``_column_requires_decoding`` for all columns: quadratic in the number of columns. LeRobot's
    episode metadata has one column per statistic of every feature (229-269 columns in our
    datasets), so each ``load_episodes`` took 0.6-0.9 s, and ``aggregate_datasets`` calls it for
    every shard of every dataset and deep-copies Features many times over.
    """
    from datasets.features.features import List, _visit, require_decoding

    if not args:
        raise TypeError("descriptor '__init__' of 'Features' object needs an argument")
    self, *args = args
    dict.__init__(self, *args, **kwargs)

    def _check_old_list(feature):  # datasets < 4 wrote [feature] for List(feature)
        if isinstance(feature, list):
            return List(_visit(feature[0], _check_old_list))
        return feature

    for column_name, feature in list(dict.items(self)):
        dict.__setitem__(self, column_name, _visit(feature, _check_old_list))
    self._column_requires_decoding = {col: require_decoding(feature) for col, feature in dict.items(self)}


@contextmanager
def linear_features() -> Iterator[None]:
    """Build ``datasets.Features`` in linear time meanwhile (:func:`_linear_features_init`)."""
    from datasets.features.features import Features

    original = Features.__init__
    Features.__init__ = _linear_features_init
    try:
        yield
    finally:
        Features.__init__ = original


# LeRobot computes the stats of ``index`` and ``episode_index`` in each shard, before a merge
# shifts them, and combining those shard-local stats (``aggregate_stats``) leaves them wrong: after
# a merge of 100 trajectories in two shards, full's episode_index had max 49 of 99. Both columns
# are known exactly.
GLOBAL_INDEX_COLUMNS = ("index", "episode_index")


def restate_index_stats(root: Path) -> None:
    """Recompute the stats of ``GLOBAL_INDEX_COLUMNS`` in ``root/meta/stats.json`` from the merged data."""
    import json

    import numpy as np

    from hmer_data.dataset_io import read_columns

    path = Path(root) / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    cols = read_columns(root, GLOBAL_INDEX_COLUMNS)
    for k in GLOBAL_INDEX_COLUMNS:
        x = cols[k].astype(np.float64)
        entry = {"min": [x.min()], "max": [x.max()], "mean": [x.mean()], "std": [x.std()], "count": [len(x)]}
        for q in (k2 for k2 in stats.get(k, {}) if k2.startswith("q") and k2[1:].isdigit()):
            entry[q] = [float(np.quantile(x, int(q[1:]) / 100))]
        stats[k] = {s: [float(v) if s != "count" else int(v) for v in vals] for s, vals in entry.items()}
    path.write_text(json.dumps(stats, indent=4))
