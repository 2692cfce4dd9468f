"""The collection's table writer against LeRobot's own: the same statistics, the same datasets.

``hmer_data.collect.table_writer`` writes whole episodes as Arrow tables and computes LeRobot's
per-episode statistics with vectorised loops; what it writes must be what LeRobot's
``add_frame``/``save_episode`` write from the same episodes: every column, the episodes table with
its statistics, ``info.json``, ``stats.json`` and the tasks (images compared as pixels).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from hmer_data.collect.episode_stats import BINS, Edges, episode_stats

RNG = np.random.default_rng(7)


def _same_stats(ours: dict, theirs: dict) -> None:
    assert list(ours) == list(theirs)
    for key in theirs:
        assert list(ours[key]) == list(theirs[key]), key
        for stat, ref in theirs[key].items():
            got = ours[key][stat]
            assert got.dtype == ref.dtype and got.shape == ref.shape, (key, stat, got.dtype, ref.dtype, got.shape, ref.shape)
            assert np.array_equal(got, ref), (key, stat, got, ref)


def _columns() -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    n = 173
    cols = {
        "normal": RNG.normal(size=(n, 9)).astype(np.float32),
        "scan": np.clip(RNG.exponential(3.0, size=(n, 40)), 0, 8).astype(np.float32),  # many values at the 8 m cap
        "mixed": np.concatenate([RNG.normal(size=(n, 2)), np.zeros((n, 1)), np.full((n, 1), 5.0)], axis=1).astype(np.float32),
        "scalar": RNG.normal(size=n).astype(np.float32),
        "count": RNG.integers(0, 6, size=n),
        "flag": RNG.random(n) < 0.2,
        "timestamp": np.arange(n) / 10,
        "tiny": (RNG.normal(size=(n, 3)) * 1e-7).astype(np.float32),
    }
    feats = {k: {"dtype": str(v.dtype), "shape": v.shape[1:] or (1,), "names": None} for k, v in cols.items()}
    return cols, feats


def test_episode_stats_are_lerobots_bit_for_bit():
    from lerobot.datasets.compute_stats import compute_episode_stats

    cols, feats = _columns()
    _same_stats(episode_stats(cols, feats), compute_episode_stats(dict(cols), feats))
    one = {k: v[:1] for k, v in cols.items()}  # LeRobot's other formula below two rows
    _same_stats(episode_stats(one, feats), compute_episode_stats(dict(one), feats))


@pytest.mark.parametrize("frames,size,values", [(120, 84, (0, 256)), (7, 16, (100, 104)), (30, 8, (9, 10)), (1, 84, (0, 256))])
def test_image_stats_are_lerobots_from_its_png_files(tmp_path, frames, size, values):
    """LeRobot samples an episode's images from its PNG files; ours from memory: the same numbers."""
    from lerobot.datasets.compute_stats import compute_episode_stats
    from PIL import Image

    images = RNG.integers(*values, size=(frames, size, size, 3)).astype(np.uint8)
    paths = []
    for t, img in enumerate(images):
        paths.append(str(tmp_path / f"frame-{t:06d}.png"))
        Image.fromarray(img).save(paths[-1])
    feats = {"cam": {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}}
    _same_stats(episode_stats({"cam": images}, feats), compute_episode_stats({"cam": paths}, feats))


def test_histogram_edges_are_numpys_per_dimension():
    for dtype in (np.float32, np.float64):
        lo = np.concatenate([RNG.normal(size=20), [0.0, 5.0, -2.5, 1e-30]]).astype(dtype)
        hi = np.concatenate([lo[:20] + RNG.random(20) * 10, [0.0, 5.0, -2.5, 2e-30]]).astype(dtype)
        edges = Edges(lo, hi).at(np.repeat(np.arange(BINS + 1)[:, None], len(lo), axis=1))  # (BINS + 1, dims)
        for i in range(len(lo)):
            ref = np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, BINS + 1)
            assert edges.dtype == ref.dtype and np.array_equal(edges[:, i], ref), (dtype, i)


def _record(tmp_path: Path):
    from hmer_data.collect.recorder import TrajectoryRecorder, make_env

    env = make_env(max_episode_steps=300)  # the navigator's segment and most of the picker's (camera images)
    try:
        return TrajectoryRecorder(env, full_images=True).record(0)
    finally:
        env.close()


def _tables(root: Path, sub: str):
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa.concat_tables([pq.read_table(f) for f in sorted((root / sub).glob("*/*.parquet"))])


def _pixels(cell: dict) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(cell["bytes"])))


def test_tables_writer_writes_what_lerobots_writer_writes(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hmer_data.collect.writer import write_trajectories

    traj = _record(tmp_path)
    counts = {w: write_trajectories(tmp_path / w, "local/w", [traj], 0, 0, video=False, writer=w) for w in ("tables", "lerobot")}
    assert counts["tables"] == counts["lerobot"] and counts["tables"]["pick"]["frames"] > 0
    for name, c in counts["tables"].items():
        if not c["episodes"]:
            continue
        ours, theirs = tmp_path / "tables" / name, tmp_path / "lerobot" / name
        for sub in ("data", "meta/episodes"):
            a, b = _tables(ours, sub), _tables(theirs, sub)
            assert a.schema.equals(b.schema, check_metadata=False), (name, sub)
            meta = [json.loads((t.schema.metadata or {}).get(b"huggingface", b"{}")) for t in (a, b)]
            assert meta[0].get("info") == meta[1].get("info"), (name, sub)  # LeRobot's data adds a random fingerprint
            for col in b.column_names:
                if pa.types.is_struct(b[col].type):  # images: the same pixels and names
                    for x, y in zip(a[col].to_pylist(), b[col].to_pylist(), strict=True):
                        assert x["path"] == y["path"] and np.array_equal(_pixels(x), _pixels(y)), (name, col)
                else:
                    assert a[col].equals(b[col]), (name, sub, col)
        for f in ("info.json", "stats.json"):
            assert json.loads((ours / "meta" / f).read_text()) == json.loads((theirs / "meta" / f).read_text()), (name, f)
        assert pq.read_table(ours / "meta" / "tasks.parquet").equals(pq.read_table(theirs / "meta" / "tasks.parquet"))
        # and it loads with plain LeRobotDataset, frame for frame the same
        da, db = (LeRobotDataset(f"local/w_{name}", root=r) for r in (ours, theirs))
        assert len(da) == len(db) == c["frames"]
        for i in (0, len(da) // 2, len(da) - 1):
            x, y = da[i], db[i]
            assert x.keys() == y.keys()
            for k in y:
                assert (x[k] == y[k]) if isinstance(y[k], str) else np.array_equal(np.asarray(x[k]), np.asarray(y[k])), (name, i, k)


def test_tables_writer_starts_a_new_file_at_the_size_limit(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hmer_data.collect.table_writer import TableDataset

    feats = {
        "observation.images.front": {"dtype": "image", "shape": (84, 84, 3), "names": ["height", "width", "channels"]},
        "x": {"dtype": "float32", "shape": (3,), "names": None},
    }
    ds = TableDataset(tmp_path / "d", "local/d", 10, feats, "forklift", data_files_size_in_mb=1)
    episodes = []
    try:
        for n in (30, 40, 35, 20):  # noise images do not compress: ~21 kB a frame, past 1 MB every two episodes
            cols = {
                "observation.images.front": RNG.integers(0, 256, size=(n, 84, 84, 3)).astype(np.uint8),
                "x": RNG.normal(size=(n, 3)).astype(np.float32),
            }
            ds.add_episode(cols, "t")
            episodes.append(cols)
    finally:
        ds.finalize()
    assert len(list((tmp_path / "d" / "data").glob("*/*.parquet"))) > 1
    loaded = LeRobotDataset("local/d", root=tmp_path / "d")
    frames = [(c, t) for c in episodes for t in range(len(c["x"]))]
    assert len(loaded) == len(frames)
    for i in (0, 29, 30, 69, 70, len(frames) - 1):
        c, t = frames[i]
        item = loaded[i]
        assert np.array_equal(item["x"].numpy(), c["x"][t])
        assert np.array_equal(
            (item["observation.images.front"].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8), c["observation.images.front"][t]
        )


def test_tables_writer_refuses_what_it_cannot_write(tmp_path):
    from hmer_data.collect.table_writer import TableDataset, TableWriterError

    feats = {"x": {"dtype": "float32", "shape": (3,), "names": None}, "y": {"dtype": "int64", "shape": (1,), "names": None}}
    ds = TableDataset(tmp_path / "d", "local/d", 10, feats, "forklift")
    try:
        with pytest.raises(TableWriterError, match=r"missing \['y'\]"):
            ds.add_episode({"x": np.zeros((4, 3), np.float32)}, "t")
        with pytest.raises(TableWriterError, match="unexpected"):
            ds.add_episode({"x": np.zeros((4, 3), np.float32), "y": np.zeros(4), "index": np.arange(4)}, "t")
        with pytest.raises(TableWriterError, match="rows"):
            ds.add_episode({"x": np.zeros((4, 3), np.float32), "y": np.zeros(5)}, "t")
    finally:
        ds.finalize()
    video = {"cam": {"dtype": "video", "shape": (8, 8, 3), "names": ["height", "width", "channels"]}}
    with pytest.raises(TableWriterError, match="video"):
        TableDataset(tmp_path / "v", "local/v", 10, video, "forklift")
