"""LeRobot's per-episode statistics, the same numbers, with its per-dimension loops vectorised.

LeRobot 0.6 (``lerobot.datasets.compute_stats``) computes each feature's quantiles from a
5,000-bin histogram per dimension: ``np.linspace``, ``np.histogram`` and, for each of five
quantiles, a ``cumsum`` and a ``searchsorted``, all in a Python loop over the dimensions. On the
navigator's environment state (hundreds of dimensions) that loop was the largest single cost of
writing a shard, larger than building its tables. Here the same edges, counts and interpolation
are computed for all dimensions at once, in the same floating-point types and order of operations,
so every statistic equals LeRobot's bit for bit (``tests/test_table_writer.py`` compares them on
random and recorded data).

Only what ``compute_episode_stats`` does for one episode is reproduced: one batch per feature
(LeRobot's running statistics are updated once per episode), images sampled, channel-first and
scaled to [0, 1] as LeRobot samples them from its PNG files.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot.datasets.compute_stats.DEFAULT_QUANTILES
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
BINS = 5000  # RunningQuantileStats' num_quantile_bins


def _vector_stats(batch: np.ndarray) -> dict[str, np.ndarray]:
    """``RunningQuantileStats().update(batch); get_statistics()`` for a (rows, dims) batch."""
    raw = batch
    batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
    n, dims = batch.shape
    batch_mean, batch_mean_sq = np.mean(batch, axis=0), np.mean(batch**2, axis=0)
    if raw.dtype == np.uint8:  # images: counts of the 256 values give min, max and every bin
        weights = np.stack([np.bincount(raw[:, i], minlength=256) for i in range(dims)], axis=1)
        present = weights > 0
        lo = np.argmax(present, axis=0).astype(batch.dtype)
        hi = (255 - np.argmax(present[::-1], axis=0)).astype(batch.dtype)
    else:
        weights = None
        lo, hi = np.min(batch, axis=0), np.max(batch, axis=0)
    # LeRobot's first update sets the running means, then adds (batch mean - mean) * n / n to them.
    mean, mean_sq = batch_mean.copy(), batch_mean_sq.copy()
    mean += (batch_mean - mean) * (n / n)
    mean_sq += (batch_mean_sq - mean_sq) * (n / n)
    edges = Edges(lo, hi)
    if weights is not None:  # a value's bin depends on the value alone: 256 of them
        bins = _bin_of(np.clip(np.arange(256, dtype=batch.dtype)[:, None], lo, hi), edges)  # absent values weigh 0
    else:
        ordered = np.sort(batch, axis=0)
    stats = {
        "min": lo.copy(),
        "max": hi.copy(),
        "mean": mean.copy(),
        "std": np.sqrt(np.maximum(0, mean_sq - mean**2)),
        "count": np.array([n]),
    }
    # LeRobot: per quantile q, the first bin whose cumulative count reaches q * n, interpolated
    # inside it. That bin holds the ceil(q * n)-th smallest value; the counts before and in it are
    # exact integers. All five quantiles at once (rows), every dimension at once (columns).
    targets = np.array([q * n for q in QUANTILES])[:, None]
    needs = np.array([max(math.ceil(q * n), 1) for q in QUANTILES])
    if weights is None:
        # Bins rise with the values: bin(x) < b exactly where x < edges[b], and the last bin is
        # closed, so the counts come from the sorted values and two edges per dimension.
        b = _bin_of(ordered[needs - 1], edges)
        e_lo, e_hi = edges.at(b), edges.at(b + 1)
        before = (ordered[None] < e_lo[:, None]).sum(axis=1)
        upto = np.where(b == BINS - 1, n, (ordered[None] < e_hi[:, None]).sum(axis=1))
    else:
        cum = np.cumsum(weights, axis=0)
        b = bins[np.argmax(cum[None] >= needs[:, None, None], axis=1), np.arange(dims)]
        e_lo, e_hi = edges.at(b), edges.at(b + 1)
        before = (weights[None] * (bins[None] < b[:, None])).sum(axis=1)
        upto = before + (weights[None] * (bins[None] == b[:, None])).sum(axis=1)
    before, in_bin = before.astype(np.float64), (upto - before).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(b == 0, edges.at(np.zeros_like(b)), e_lo + (targets - before) / in_bin * (e_hi - e_lo))
    for k, key in enumerate(QUANTILE_KEYS):
        # LeRobot builds the array from one scalar per dimension: an edge (the data's float type)
        # or an interpolated value (float64); float64 when any dimension was interpolated.
        stats[key] = value[k] if np.any(b[k] > 0) else value[k].astype(edges.dtype)
    return stats


class Edges:
    """Each dimension's ``np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, BINS + 1)``, bit for bit, edge by edge.

    In the data's float type (NumPy 2 keeps a Python float weak), with linspace's own operations:
    edge j is ``j * step + start`` (``(j / BINS) * delta + start`` where the step is zero), the last
    one ``stop``. Each dimension takes its own scalar call's formula (one linspace over arrays takes
    the zero-step formula for every row once one row needs it, and rounds the others differently).
    Only the edges asked for are computed: not a (dims, BINS + 1) table per feature.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        self.start, self.stop = lo - 1e-10, hi + 1e-10
        self.delta = self.stop - self.start
        self.step = self.delta / BINS
        self.zero = self.step == 0
        self.dtype = self.delta.dtype

    def at(self, j: np.ndarray) -> np.ndarray:
        """Edge ``j[..., i]`` of dimension i (``j``'s last axis runs over the dimensions)."""
        r = np.asarray(j).astype(self.dtype)
        with np.errstate(invalid="ignore", over="ignore"):
            y = np.where(self.zero, (r / BINS) * self.delta, r * self.step)
            y += self.start
        return np.where(np.asarray(j) == BINS, self.stop, y)


def _bin_of(batch: np.ndarray, edges: Edges) -> np.ndarray:
    """The bin ``np.histogram(batch[:, i], bins=edges[i])`` counts each value in, for all dimensions at once.

    The largest j < BINS with edges[j] <= x (the last bin is closed; every value lies inside its
    column's edges): a first guess from the edges' even spacing, then moved until it holds, the
    comparisons made in the data's type as ``np.histogram`` makes them.
    """
    lo = edges.at(np.zeros(batch.shape[1], dtype=np.intp))
    span = (edges.stop - lo).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        guess = np.floor((batch - lo).astype(np.float64) / span * BINS)
    guess = np.where(span > 0, guess, BINS - 1)
    idx = np.clip(np.nan_to_num(guess, nan=BINS - 1), 0, BINS - 1).astype(np.intp)
    while True:
        down = edges.at(idx) > batch
        if not down.any():
            break
        idx -= down
    while True:
        up = (idx < BINS - 1) & (edges.at(np.minimum(idx + 1, BINS)) <= batch)
        if not up.any():
            break
        idx += up
    return idx


def _few_rows_stats(batch: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's stats of fewer than two rows: quantiles set to the mean."""
    stats = {
        "min": np.min(batch, axis=0),
        "max": np.max(batch, axis=0),
        "mean": np.mean(batch, axis=0),
        "std": np.std(batch, axis=0),
        "count": np.array([batch.shape[0]]),
    }
    for key in QUANTILE_KEYS:
        stats[key] = stats["mean"].copy()
    return stats


def feature_stats(array: np.ndarray, image: bool = False) -> dict[str, np.ndarray]:
    """``get_feature_stats`` as ``compute_episode_stats`` calls it: per dimension, or per channel of images.

    ``array``: (frames,) or (frames, dims) values, or (samples, channels, height, width) images.
    """
    if image:
        n, channels = array.shape[:2]
        rows = array.transpose(0, 2, 3, 1).reshape(-1, channels)
        stats = _vector_stats(rows) if rows.shape[0] >= 2 else _few_rows_stats(rows)
        stats["count"] = np.array([n])
        return {k: v if k == "count" else v.reshape(1, -1, 1, 1) for k, v in stats.items()}
    rows = array.reshape(-1, 1) if array.ndim == 1 else array
    stats = _vector_stats(rows) if rows.shape[0] >= 2 else _few_rows_stats(rows)
    stats["count"] = np.array([array.shape[0]])
    if array.ndim == 1:
        return {k: v if k == "count" else v.reshape(1) for k, v in stats.items()}
    return stats


def sample_indices(length: int) -> list[int]:
    """The frames whose images LeRobot's stats sample (``compute_stats.sample_indices``)."""
    num = max(min(100, length), min(int(length**0.75), 10_000))
    return np.round(np.linspace(0, length - 1, num)).astype(int).tolist()


def _downsample(img: np.ndarray, target_size: int = 150, max_size_threshold: int = 300) -> np.ndarray:
    """``compute_stats.auto_downsample_height_width`` (channel-first)."""
    _, height, width = img.shape
    if max(width, height) < max_size_threshold:
        return img
    factor = int(width / target_size) if width > height else int(height / target_size)
    return img[:, ::factor, ::factor]


def image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of an episode's (frames, H, W, C) uint8 images as LeRobot computes them from its PNG files."""
    # C-ordered, as LeRobot fills its array: the reductions below follow the memory layout.
    sampled = np.ascontiguousarray(np.stack([_downsample(images[i].transpose(2, 0, 1)) for i in sample_indices(len(images))]))
    stats = feature_stats(sampled, image=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}


def episode_stats(columns: Mapping[str, Any], features: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    """``compute_episode_stats`` of one episode's columns, in the order of ``columns``."""
    out = {}
    for key, data in columns.items():
        dtype = features[key]["dtype"]
        if dtype in ("string", "language"):
            continue
        if dtype in ("image", "video"):
            out[key] = image_stats(np.asarray(data))
        else:
            out[key] = feature_stats(np.asarray(data))
    return out
