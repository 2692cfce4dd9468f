"""Behavioural-cloning data: a phase dataset (or ``full`` for Flat) read into memory once.

The datasets are read straight from their parquet files with pyarrow: the columns a policy needs,
the action and the tags that filter and split the frames. Low-dimensional columns become float32
arrays. Images stay PNG bytes (about 4 KiB a frame) and are decoded either all at once, when the
decoded frames fit ``image_cache_gb``, or batch by batch in a background thread that runs ahead of
the optimizer (OpenCV releases the GIL while it decodes), so the optimizer is not kept waiting
either way.

Which frames a BC expert learns from (DESIGN.md): the phase dataset's frames minus the planner's
recovery motions (``recovery``: BackOff steps are not the expert's behaviour). Every other frame
is one its expert acted on, exactly as stored, and is kept: among them the picker's first frame
after each hand-over, whose image the camera has not rendered yet (``camera_rendered`` false: the
planner asks for the camera once the picker acts) and on which the pallet is not measured yet.
Leaving those out made the hand-over state one no learned picker had seen. Flat learns every
step of ``full``: it has no planner, so the recoveries are part of the behaviour it has to imitate.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from hmer_data.dataset_io import (
    RECOVERY,
    TRAJECTORY_INDEX,
    DatasetError,
    check_dataset_contract,
    decode_many,
    decode_png,
    packed_keys,
    read_info,
    read_record_table,
    unpack_stats,
)
from hmer_data.keys import ACTION, ACTION_NAMES, MANOEUVRE, OBS_IMAGE_FRONT
from hmer_data.policies.policy import FLAT, INPUTS, POLICY_KINDS, policy_config

DATASET_OF = {"nav": "nav", "pick": "pick", "place": "place", FLAT: "full"}
RENDERED = "full_images"  # where `hmer-collect render` puts full with images by default


class BCDataError(DatasetError):
    """A dataset that cannot train the requested expert: reported as a one-line error."""


def dataset_dir(run_or_dataset: Path, kind: str) -> Path:
    """``RUN/<dataset of kind>``, or the folder itself if it is a dataset."""
    if kind not in POLICY_KINDS:
        raise BCDataError(f"--expert must be one of {', '.join(POLICY_KINDS)}, got {kind!r}")
    run_or_dataset = Path(run_or_dataset)
    candidates = [run_or_dataset / DATASET_OF[kind], run_or_dataset]
    if kind == FLAT:  # images in full itself (--full-images), else added by `hmer-collect render`
        full = run_or_dataset / "full" / "meta" / "info.json"
        if not (full.is_file() and OBS_IMAGE_FRONT in read_info(full.parent.parent)["features"]):
            candidates.insert(0, run_or_dataset / RENDERED)
    for d in candidates:
        if (d / "meta" / "info.json").is_file():
            return d
    raise BCDataError(
        f"{run_or_dataset} holds no LeRobot dataset for {kind!r} (expected {run_or_dataset / DATASET_OF[kind]}/meta/info.json)"
    )


def dataset_dirs(run_or_dataset: Path, kind: str) -> list[Path]:
    """The dataset folders ``kind`` learns from.

    The merged dataset, or, while a run is still being collected (no merged dataset yet), every
    committed shard's (``RUN/shards/shard-*/<dataset>``).
    """
    run_or_dataset = Path(run_or_dataset)
    try:
        return [dataset_dir(run_or_dataset, kind)]
    except BCDataError:
        found = run_or_dataset.glob("shards/shard-*/" + DATASET_OF[kind])
        shards = sorted(d for d in found if (d / "meta" / "info.json").is_file())
        if not shards:
            raise
        return shards


def pooled_stats(stats: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std over several datasets from each one's LeRobot stats (mean, std, count)."""
    if len(stats) == 1:
        return stats[0]
    out: dict[str, Any] = {}
    for key in stats[0]:
        if not all(key in st and "count" in st[key] for st in stats):
            continue
        n = np.array([np.asarray(st[key]["count"], dtype=np.float64).reshape(-1)[0] for st in stats])
        m = np.stack([np.asarray(st[key]["mean"], dtype=np.float64) for st in stats])
        sd = np.stack([np.asarray(st[key]["std"], dtype=np.float64) for st in stats])
        w = (n / n.sum()).reshape(-1, *([1] * (m.ndim - 1)))
        mean = (w * m).sum(0)
        var = (w * (sd**2 + m**2)).sum(0) - mean**2
        out[key] = {"mean": mean.tolist(), "std": np.sqrt(np.maximum(var, 0.0)).tolist(), "count": [int(n.sum())]}
    return out


def has_manoeuvre(kind: str) -> bool:
    """Whether ``kind``'s policy decides a manoeuvre, learned from the dataset's ``manoeuvre`` column."""
    return bool(policy_config(kind)["manoeuvres"])


def check_features(info: dict[str, Any], kind: str, where: Path) -> None:
    feats = info.get("features", {})
    packed = packed_keys(feats)  # stored inside observation.environment_state, in their own shapes
    labels = {ACTION: (len(ACTION_NAMES),), **({MANOEUVRE: (1,)} if has_manoeuvre(kind) else {})}
    for key, shape in {**INPUTS[kind], **labels}.items():
        if key == MANOEUVRE and key not in feats:
            raise BCDataError(
                f"{where} lacks {key!r}: it was collected before the {kind} expert's manoeuvre was its own action "
                "(re-collect it with this version of hmer-collect)"
            )
        if key in packed:
            continue
        if key not in feats:
            hint = " (collect with --full-images, or add images with `hmer-collect render`)" if key == OBS_IMAGE_FRONT else ""
            raise BCDataError(f"{where} lacks {key!r}, which the {kind} expert needs{hint}")
        if tuple(feats[key]["shape"]) != tuple(shape):
            raise BCDataError(f"{where}: {key!r} has shape {tuple(feats[key]['shape'])}, the {kind} expert needs {tuple(shape)}")
        if key == OBS_IMAGE_FRONT and feats[key]["dtype"] != "image":
            raise BCDataError(f"{where}: {key!r} is stored as {feats[key]['dtype']}; BC reads lossless 'image' frames")


def _vectors(col: pa.ChunkedArray, dim: int) -> np.ndarray:
    arr = col.combine_chunks()
    # LeRobot stores a feature of shape (1,) as a plain column, longer ones as lists.
    flat = (arr.flatten() if pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) else arr).to_numpy(zero_copy_only=False)
    return np.ascontiguousarray(flat.reshape(len(col), dim), dtype=np.float32)


class RowView:
    """The rows ``rows`` of ``base`` as an array-like: ``view[i]`` is ``base[rows[i]]``.

    The fields that added frames share with their originals (``train.augment``'s scans and images)
    are held once this way: the navigator's copies at other speeds, gaps and previous manoeuvres add
    1.25 frames per recorded one, and copying their scans would more than double its 14 GB of inputs
    on the 10,000-trajectory run.
    """

    def __init__(self, base: np.ndarray, rows: np.ndarray) -> None:
        self.base, self.rows = base, rows

    @classmethod
    def of(cls, values: np.ndarray | RowView) -> RowView:
        return values if isinstance(values, RowView) else cls(values, np.arange(len(values)))

    def extended(self, picked: np.ndarray) -> RowView:
        """The view with its rows ``picked`` appended."""
        return RowView(self.base, np.concatenate([self.rows, self.rows[picked]]))

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, ix):
        return self.base[self.rows[ix]]

    @property
    def dtype(self) -> np.dtype:
        return self.base.dtype

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.rows), *self.base.shape[1:])


@dataclass
class BCData:
    """The frames one expert learns from, in dataset order."""

    kind: str
    source: Path
    inputs: dict[str, np.ndarray | RowView]  # low-dim: float32 [N, d]; image: uint8 [N, H, W, C] or object [N] of PNG bytes
    actions: np.ndarray  # float32 [N, 4]
    trajectory: np.ndarray  # int64 [N]: source trajectory (the split is by trajectory)
    manoeuvres: np.ndarray | None  # int64 [N]: the demonstrator's manoeuvre (nav, pick), None for the others
    stats: dict[str, Any]  # the dataset's meta/stats.json
    info: dict[str, Any]
    dropped: dict[str, int] = field(default_factory=dict)  # frames left out, by reason
    added: dict[str, int] = field(default_factory=dict)  # frames added for training (``train.augment``), by kind
    copy_of: np.ndarray | None = None  # int64 [N]: the frame an added frame copies, -1 for a recorded one

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def images_decoded(self) -> bool:
        return OBS_IMAGE_FRONT not in self.inputs or self.inputs[OBS_IMAGE_FRONT].dtype == np.uint8

    def split(self, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Train and validation frame indices, split by source trajectory."""
        trajs = np.unique(self.trajectory)
        if len(trajs) < 2 and val_fraction > 0:
            raise BCDataError(f"{self.source} holds {len(trajs)} trajectory; a validation split by trajectory needs at least 2")
        rng = np.random.default_rng(seed)
        n_val = min(len(trajs) - 1, max(1, round(val_fraction * len(trajs)))) if val_fraction > 0 else 0
        val_trajs = rng.permutation(trajs)[:n_val]
        is_val = np.isin(self.trajectory, val_trajs)
        return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def load_bc_data(
    run_or_dataset: Path | Sequence[Path],
    kind: str,
    include_recovery: bool | None = None,
    image_cache_gb: float = 8.0,
    max_trajectories: int | None = None,
    threads: int = 2,
) -> BCData:
    """Read the frames ``kind`` learns from, out of one run (or dataset) or several.

    ``include_recovery`` defaults to True for flat only. With several sources (runs, round
    datasets of ``hmer-dagger``) their frames are concatenated, their statistics pooled, and each
    source's trajectories renumbered after the previous source's, so that the validation split by
    trajectory never mixes them. ``max_trajectories`` applies per demonstration source; a source
    that is an ``hmer-dagger`` round (it has a ``dagger_round`` column) is always used whole, so
    "the first 100 demonstrations plus every round" means what it says.

    Two passes over the files, so that the frames are held once: the tags first (which frames are
    kept), then the inputs file by file into arrays of the kept size. The navigator's inputs of the
    10,000-trajectory run are about 14 GB; reading them whole and then selecting held them three times.
    """
    sources = [Path(run_or_dataset)] if isinstance(run_or_dataset, (str, Path)) else [Path(p) for p in run_or_dataset]
    if not sources:
        raise BCDataError("no dataset given")
    include_recovery = (kind == FLAT) if include_recovery is None else include_recovery
    keys = list(INPUTS[kind])
    all_roots: list[Path] = []
    plans: list[tuple[list[tuple[Path, dict[str, Any]]], np.ndarray]] = []  # per source: (file, features), kept rows
    trajectories: list[np.ndarray] = []
    manoeuvres: list[np.ndarray] = []  # the kept frames' manoeuvre labels, read with the tags
    dropped: dict[str, int] = {}
    infos: dict[Path, dict[str, Any]] = {}  # each dataset's meta/info.json, read (and checked) once
    offset = 0
    for source in sources:
        roots = dataset_dirs(source, kind)
        all_roots += roots
        where = roots[0] if len(roots) == 1 else source
        for r in roots:
            check_dataset_contract(r)
            infos[r] = read_info(r)
            check_features(infos[r], kind, r)
        files = [(f, infos[r]["features"]) for r in roots for f in sorted((r / "data").glob("*/*.parquet"))]
        if not files:
            raise BCDataError(f"{where} has no data files")
        tags = [TRAJECTORY_INDEX, RECOVERY, *([MANOEUVRE] if has_manoeuvre(kind) else [])]
        table = pa.concat_tables([read_record_table([f], tags, feats) for f, feats in files])
        keep = np.ones(table.num_rows, bool)
        trajectory = table[TRAJECTORY_INDEX].to_numpy().astype(np.int64)
        is_round = all("dagger_round" in infos[r]["features"] for r in roots)
        if max_trajectories is not None and not is_round:
            m = np.isin(trajectory, np.unique(trajectory)[:max_trajectories])
            _count(dropped, "beyond_max_trajectories", keep & ~m)
            keep &= m
        if not include_recovery:
            m = ~table[RECOVERY].to_numpy(zero_copy_only=False).astype(bool)
            _count(dropped, "recovery", keep & ~m)
            keep &= m
        if has_manoeuvre(kind):
            manoeuvre = _vectors(table[MANOEUVRE], 1).reshape(-1).astype(np.int64)
            m = manoeuvre >= 0  # NO_MANOEUVRE: a frame no expert decided (the planner's recovery)
            _count(dropped, "no_manoeuvre", keep & ~m)
            keep &= m
            manoeuvres.append(manoeuvre[keep])
        # Renumber this source's trajectories after the previous sources' (0, 1, ... in order).
        _, dense = np.unique(trajectory, return_inverse=True)
        trajectories.append(dense.astype(np.int64)[keep] + offset)
        offset += int(dense.max()) + 1 if len(dense) else 0
        plans.append((files, keep))
    root = all_roots[0] if len(all_roots) == 1 else (sources[0] if len(sources) == 1 else Path(", ".join(str(s) for s in sources)))
    stats = pooled_stats(
        [unpack_stats(_stats(r), infos[r]["features"]) if (r / "meta" / "stats.json").is_file() else {} for r in all_roots]
    )
    trajectory = np.concatenate(trajectories)
    n = len(trajectory)
    if n == 0:
        raise BCDataError(f"{root}: no frames left to learn from (dropped: {dropped})")

    dims = {**{k: INPUTS[kind][k][0] for k in keys if k != OBS_IMAGE_FRONT}, ACTION: len(ACTION_NAMES)}
    columns = {k: np.empty(n, object) if k == OBS_IMAGE_FRONT else np.empty((n, dims[k]), np.float32) for k in [*keys, ACTION]}
    at = 0
    for files, keep in plans:
        start = 0
        for f, feats in files:
            table = read_record_table([f], [*keys, ACTION], feats)
            rows = keep[start : start + table.num_rows]
            start += table.num_rows
            m = int(rows.sum())
            # Columns become arrays file by file: sources may store the same feature as list or fixed-size list.
            for k in columns:
                columns[k][at : at + m] = (_blobs(table[k]) if k == OBS_IMAGE_FRONT else _vectors(table[k], dims[k]))[rows]
            at += m
    inputs: dict[str, np.ndarray] = {}
    for k in keys:
        if k == OBS_IMAGE_FRONT:
            decoded_bytes = n * int(np.prod(INPUTS[kind][k]))
            inputs[k] = decode_many(columns[k], threads) if decoded_bytes <= image_cache_gb * 2**30 else columns[k]
        else:
            inputs[k] = columns[k]
    return BCData(
        kind=kind,
        source=root,
        inputs=inputs,
        actions=columns[ACTION],
        trajectory=trajectory,
        manoeuvres=np.concatenate(manoeuvres) if has_manoeuvre(kind) else None,
        stats=stats,
        info=infos[all_roots[0]],
        dropped=dropped,
    )


def _stats(root: Path) -> dict[str, Any]:
    path = root / "meta" / "stats.json"
    try:
        stats = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise BCDataError(f"{path} is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    if not isinstance(stats, dict) or not all(isinstance(v, dict) for v in stats.values()):
        raise BCDataError(f"{path} must map each feature name to its statistics")
    return stats


def _blobs(col: pa.ChunkedArray) -> np.ndarray:
    """The PNG bytes of an image column, as an object array."""
    return col.combine_chunks().field("bytes").to_numpy(zero_copy_only=False)


def _count(dropped: dict[str, int], reason: str, mask: np.ndarray) -> None:
    dropped[reason] = dropped.get(reason, 0) + int(mask.sum())


def batches(
    data: BCData, indices: np.ndarray, batch_size: int, rng: np.random.Generator | None, prefetch: int = 3, skip: int = 0
) -> Iterator[dict[str, torch.Tensor]]:
    """Mini-batches over ``indices`` (shuffled when ``rng`` is given), assembled in a background thread.

    ``skip`` leaves out the first batches of the order without assembling them: an epoch resumed
    part way draws the same order and goes on where it stopped.
    """
    order = rng.permutation(indices) if rng is not None else np.asarray(indices)
    chunks = [order[i : i + batch_size] for i in range(skip * batch_size, len(order), batch_size)]

    def make(ix: np.ndarray) -> dict[str, torch.Tensor]:
        ix = np.sort(ix)  # sequential reads of the big arrays; the batch's order does not matter
        out = {}
        for k, arr in data.inputs.items():
            out[k] = torch.from_numpy(arr[ix] if arr.dtype != object else np.stack([decode_png(b) for b in arr[ix]]))
        out[ACTION] = torch.from_numpy(data.actions[ix])
        if data.manoeuvres is not None:
            out[MANOEUVRE] = torch.from_numpy(data.manoeuvres[ix])
        return out

    q: queue.Queue = queue.Queue(maxsize=prefetch)
    stop = threading.Event()

    def producer() -> None:
        try:
            for ix in chunks:
                if stop.is_set():
                    return
                q.put(make(ix))
        except BaseException as e:  # hand the error to the consumer
            q.put(e)
            return
        q.put(None)

    t = threading.Thread(target=producer, daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while t.is_alive():  # drain so the producer can finish
            with contextlib.suppress(queue.Empty):
                q.get(timeout=0.1)
