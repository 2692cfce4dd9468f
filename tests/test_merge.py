"""The collection's merge against LeRobot's own ``aggregate_datasets`` on the same shards."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hmer_data.collect.features import DATASETS
from hmer_data.collect.merge import MergeError, merge_datasets
from hmer_data.collect.shards import shards_root
from hmer_data.dataset_io import column_array

# Columns that say which file an episode's rows are in: the two merges group files differently.
FILE_POINTERS = ("data/chunk_index", "data/file_index", "meta/episodes/chunk_index", "meta/episodes/file_index")


def _table(root, sub):
    return pa.concat_tables([pq.read_table(f) for f in sorted((root / sub).glob("*/*.parquet"))])


def _aggregate(roots, dst):
    from lerobot.datasets.aggregate import aggregate_datasets

    from hmer_data.collect.upstream import restate_index_stats

    aggregate_datasets(repo_ids=["x"] * len(roots), aggr_repo_id="x", roots=roots, aggr_root=dst)
    restate_index_stats(dst)


@pytest.mark.parametrize("name", DATASETS)
def test_merge_equals_lerobots_aggregation_frame_for_frame(bc_run, tmp_path, name):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    roots = sorted(p / name for p in shards_root(bc_run).iterdir() if (p / name / "meta" / "info.json").is_file())
    assert len(roots) >= 2  # a merge of several shards, each with its own index numbering
    ours = bc_run / name  # what hmer-collect merged
    theirs = tmp_path / "theirs"
    _aggregate(roots, theirs)

    a, b = _table(ours, "data"), _table(theirs, "data")
    assert a.column_names == b.column_names and a.num_rows == b.num_rows
    for c in b.column_names:
        x, y = column_array(a[c]), column_array(b[c])
        assert x.dtype == y.dtype and np.array_equal(x, y), c
    # the feature types are the recorder's (aggregate_datasets turns fixed-size lists into lists)
    src = pq.read_schema(next((roots[0] / "data").glob("*/*.parquet")))
    assert a.schema.equals(src, check_metadata=False)

    ea, eb = _table(ours, "meta/episodes"), _table(theirs, "meta/episodes")
    assert ea.column_names == eb.column_names
    assert [c for c in eb.column_names if c not in FILE_POINTERS and not ea[c].equals(eb[c])] == []
    assert np.array_equal(column_array(ea["episode_index"]), np.arange(ea.num_rows))

    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (ours, theirs))
    assert sa.keys() == sb.keys()
    for k in sb:
        for s in sb[k]:
            assert np.allclose(sa[k][s], sb[k][s], rtol=1e-6, atol=1e-9), (k, s)
    ia, ib = (json.loads((r / "meta" / "info.json").read_text()) for r in (ours, theirs))
    assert ia == ib
    assert pq.read_table(ours / "meta" / "tasks.parquet").equals(pq.read_table(theirs / "meta" / "tasks.parquet"))

    da, db = LeRobotDataset("x", root=ours), LeRobotDataset("x", root=theirs)
    assert len(da) == len(db) and da.num_episodes == db.num_episodes
    for i in sorted({0, len(db) // 2, len(db) - 1}):
        x, y = da[i], db[i]
        assert x.keys() == y.keys()
        for k in y:
            assert bool((x[k] == y[k]).all()) if hasattr(y[k], "shape") else x[k] == y[k], (i, k)


def test_merge_refuses_datasets_of_other_features_and_an_existing_output(bc_run, tmp_path):
    shard = sorted(shards_root(bc_run).iterdir())[0]
    with pytest.raises(MergeError, match="features"):
        merge_datasets([shard / "nav", shard / "pick"], tmp_path / "x")
    (tmp_path / "y").mkdir()
    with pytest.raises(MergeError, match="exists"):
        merge_datasets([shard / "nav"], tmp_path / "y")
    with pytest.raises(MergeError, match="nothing"):
        merge_datasets([], tmp_path / "z")


def test_merge_renumbers_tasks_that_differ_between_sources(bc_run, tmp_path):
    """A source whose task table numbers tasks otherwise gets the merged numbers in data and stats."""
    import pandas as pd

    shards = sorted(shards_root(bc_run).iterdir())
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(shards[0] / "pick", a)
    shutil.copytree(shards[1] / "pick", b)
    # b gets a second task ahead of its own, so its own becomes task 1 there
    own = pq.read_table(b / "meta" / "tasks.parquet").to_pydict()["task"][0]
    pd.DataFrame({"task_index": [0, 1]}, index=pd.Index(["another task", own], name="task")).to_parquet(b / "meta" / "tasks.parquet")
    for f in (b / "data").glob("*/*.parquet"):
        t = pq.read_table(f)
        i = t.schema.get_field_index("task_index")
        pq.write_table(t.set_column(i, t.schema.field(i), pa.array(np.ones(t.num_rows, dtype=np.int64))), f)
    out = tmp_path / "m"
    merge_datasets([a, b], out)
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pydict()
    assert tasks["task"] == [own, "another task"]
    data = _table(out, "data")
    assert set(column_array(data["task_index"]).tolist()) == {0}  # every frame is the one real task
    eps = _table(out, "meta/episodes")
    assert np.all(column_array(eps["stats/task_index/max"]) == 0)
