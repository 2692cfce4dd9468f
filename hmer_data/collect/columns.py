"""Read a LeRobot dataset's non-image columns straight from its parquet files, as numpy arrays.

``datasets``' numpy formatter converts list columns row by row (seconds for a few thousand LiDAR
rows); pyarrow flattens them in one go. Rows come in global ``index`` order.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np


def read_columns(root: str | Path, keys: Iterable[str]) -> dict[str, np.ndarray]:
    """``{key: array}`` with one row per frame; vector features come out as (frames, dim)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    keys = list(keys)
    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"no data files under {Path(root) / 'data'}")
    table = pq.read_table([str(f) for f in files], columns=keys)
    out: dict[str, np.ndarray] = {}
    for k in keys:
        col = table[k].combine_chunks()
        if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
            flat = col.flatten().to_numpy(zero_copy_only=False)
            out[k] = flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
        else:
            out[k] = col.to_numpy(zero_copy_only=False)
    return out
