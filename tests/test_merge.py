"""The collection's merges: against LeRobot's own ``aggregate_datasets`` on the same shards, and the
linked merge of shards numbered in the run against LeRobot's writer writing the run as one dataset.

Three recorded trajectories are written three ways once per module: each as a dataset of its own
(rows from 0: what ``merge_datasets`` and ``aggregate_datasets`` take), each as a part numbered
where it begins in the run (what the collection's table writer writes and ``link_datasets``
takes), and all three as one dataset by LeRobot's own writer (what a merge should amount to).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hmer_data.collect.features import DATASETS
from hmer_data.collect.merge import MergeError, link_datasets, merge_datasets
from hmer_data.dataset_io import column_array

SEEDS = (0, 1, 2)

# Columns that say which file an episode's rows are in: the two merges group files differently.
FILE_POINTERS = ("data/chunk_index", "data/file_index", "meta/episodes/chunk_index", "meta/episodes/file_index")


def _table(root, sub):
    return pa.concat_tables([pq.read_table(f) for f in sorted((root / sub).glob("*/*.parquet"))])


def _aggregate(roots, dst):
    from lerobot.datasets.aggregate import aggregate_datasets

    from hmer_data.collect.upstream import restate_index_stats

    aggregate_datasets(repo_ids=["x"] * len(roots), aggr_repo_id="x", roots=roots, aggr_root=dst)
    restate_index_stats(dst)


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """``{"own": [roots], "numbered": [roots], "whole": root}`` per dataset name (see the module doc)."""
    from hmer_data.collect.recorder import TrajectoryRecorder, make_env
    from hmer_data.collect.writer import write_trajectories

    base = tmp_path_factory.mktemp("parts")
    env = make_env()
    try:
        rec = TrajectoryRecorder(env)
        trajs = [rec.record(s) for s in SEEDS]
    finally:
        env.close()
    assert all(t.success for t in trajs)
    offsets = {n: [0, 0] for n in DATASETS}
    frames = 0
    for k, t in enumerate(trajs):
        write_trajectories(base / f"own-{k}", "x", [t], k, frames, video=False)
        write_trajectories(base / f"numbered-{k}", "x", [t], k, frames, video=False, offsets={n: tuple(v) for n, v in offsets.items()})
        for n, (e, f) in t.dataset_counts().items():
            offsets[n][0] += e
            offsets[n][1] += f
        frames += t.steps
    write_trajectories(base / "whole", "x", trajs, 0, 0, video=False, writer="lerobot")
    from hmer_data.collect.upstream import restate_index_stats

    for name in DATASETS:  # as every merge states them: exact, from the data
        restate_index_stats(base / "whole" / name)
    return {
        name: {
            "own": [base / f"own-{k}" / name for k in range(len(SEEDS))],
            "numbered": [base / f"numbered-{k}" / name for k in range(len(SEEDS))],
            "whole": base / "whole" / name,
        }
        for name in DATASETS
    }


@pytest.mark.parametrize("name", DATASETS)
def test_merge_equals_lerobots_aggregation_frame_for_frame(parts, tmp_path, name):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    roots = parts[name]["own"]
    assert len(roots) >= 2  # a merge of several shards, each with its own index numbering
    ours = tmp_path / "ours"
    merge_datasets(roots, ours)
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


@pytest.mark.parametrize("name", DATASETS)
def test_linked_parts_are_the_run_written_as_one_dataset(parts, tmp_path, name):
    """Parts numbered in the run, linked: what LeRobot's writer writes when it records the run in one go."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ours, theirs = tmp_path / "linked", parts[name]["whole"]
    counts = link_datasets(parts[name]["numbered"], ours)
    a, b = _table(ours, "data"), _table(theirs, "data")
    assert a.column_names == b.column_names and a.num_rows == b.num_rows == counts["frames"]
    for c in b.column_names:
        if pa.types.is_struct(b[c].type):  # images: the same PNG bytes
            assert [x["bytes"] for x in a[c].to_pylist()] == [y["bytes"] for y in b[c].to_pylist()], c
        else:
            x, y = column_array(a[c]), column_array(b[c])
            assert x.dtype == y.dtype and np.array_equal(x, y), c
    ea, eb = _table(ours, "meta/episodes"), _table(theirs, "meta/episodes")
    assert ea.column_names == eb.column_names
    assert [c for c in eb.column_names if c not in FILE_POINTERS and not ea[c].equals(eb[c])] == []
    # every data file is one of the parts' own files, not a copy
    inodes = {f.stat().st_ino for r in parts[name]["numbered"] for f in (r / "data").glob("*/*.parquet")}
    assert {f.stat().st_ino for f in (ours / "data").glob("*/*.parquet")} == inodes
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (ours, theirs))
    assert sa.keys() == sb.keys()
    for k in sb:  # aggregated per part then over the parts, against over the episodes in one go: float32 rounding apart
        for s in sb[k]:
            assert np.allclose(sa[k][s], sb[k][s], rtol=1e-6, atol=1e-9), (k, s)
    ia, ib = (json.loads((r / "meta" / "info.json").read_text()) for r in (ours, theirs))
    assert ia == ib
    da, db = LeRobotDataset("x", root=ours), LeRobotDataset("x", root=theirs)
    assert len(da) == len(db) and da.num_episodes == db.num_episodes
    for i in sorted({0, len(db) // 2, len(db) - 1}):
        x, y = da[i], db[i]
        for k in y:
            assert bool((x[k] == y[k]).all()) if hasattr(y[k], "shape") else x[k] == y[k], (i, k)


def test_each_merge_refuses_the_other_merges_parts(parts, tmp_path):
    with pytest.raises(MergeError, match=r"own-1/nav: its rows begin at episode 0, frame 0; the parts before it end at"):
        link_datasets(parts["nav"]["own"], tmp_path / "a")
    with pytest.raises(MergeError, match=r"numbered-1/nav: its rows begin at episode 2, frame \d+, not 0"):
        merge_datasets(parts["nav"]["numbered"], tmp_path / "b")
    with pytest.raises(MergeError, match=r"numbered-2/nav: its rows begin at episode 4"):  # a part left out
        link_datasets([parts["nav"]["numbered"][0], parts["nav"]["numbered"][2]], tmp_path / "c")


def test_merge_refuses_datasets_of_other_features_and_an_existing_output(parts, tmp_path):
    with pytest.raises(MergeError, match="features"):
        merge_datasets([parts["nav"]["own"][0], parts["pick"]["own"][0]], tmp_path / "x")
    (tmp_path / "y").mkdir()
    with pytest.raises(MergeError, match="exists"):
        merge_datasets([parts["nav"]["own"][0]], tmp_path / "y")
    with pytest.raises(MergeError, match="nothing"):
        merge_datasets([], tmp_path / "z")


def test_merge_renumbers_tasks_that_differ_between_sources(parts, tmp_path):
    """A source whose task table numbers tasks otherwise gets the merged numbers in data and stats."""
    import pandas as pd

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(parts["pick"]["own"][0], a)
    shutil.copytree(parts["pick"]["own"][1], b)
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
