"""Read a LeRobot dataset's non-image columns straight from its parquet files, as numpy arrays.

``datasets``' numpy formatter converts list columns row by row (seconds for a few thousand LiDAR
rows); pyarrow flattens them in one go. Rows come in global ``index`` order.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np


def read_columns(root: str | Path, keys: Iterable[str], episodes: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """``{key: array}`` with one row per frame; vector features come out as (frames, dim).

    ``episodes``: only the rows of these episode indices (row groups of other episodes are skipped,
    so a few episodes of a large dataset are read without reading it all).
    """
    import pyarrow.parquet as pq

    keys = list(keys)
    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"no data files under {Path(root) / 'data'}")
    filters = None if episodes is None else [("episode_index", "in", sorted({int(e) for e in episodes}))]
    table = pq.read_table([str(f) for f in files], columns=keys, filters=filters)
    return {k: column_array(table[k]) for k in keys}


def column_array(column) -> np.ndarray:
    """One pyarrow column as a numpy array in one go: (rows, dim) for a list column, (rows,) otherwise."""
    import pyarrow as pa

    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


def packed_keys(features: dict) -> dict[str, str]:
    """``{record key: expert}`` for the record fields a phase dataset stores only inside ``observation.environment_state``.

    Runs recorded before that stored each field in its own column as well: for them this is empty.
    """
    from hmer_data.keys import OBS_ENV_STATE, Expert
    from hmer_data.planner.pipeline import ENV_STATE_KEYS

    if OBS_ENV_STATE not in features:
        return {}
    names = features[OBS_ENV_STATE].get("names") or []
    for e in Expert:
        keys = ENV_STATE_KEYS[e]
        prefixes = tuple(f"{k.removeprefix('observation.')}." for k in keys)
        if names and all(n.startswith(prefixes) for n in names) and {n.split(".")[0] for n in names} == {p[:-1] for p in prefixes}:
            return {k: e.value for k in keys if k not in features}
    return {}


def unpack_record_fields(table, features: dict):
    """``table`` (pyarrow) with the record fields that are packed in ``observation.environment_state`` added as columns."""
    import pyarrow as pa

    from hmer_data.keys import OBS_ENV_STATE
    from hmer_data.planner.pipeline import split_environment_state

    packed = packed_keys(features)
    if not packed or OBS_ENV_STATE not in table.column_names:
        return table
    col = table[OBS_ENV_STATE].combine_chunks()
    flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False).reshape(len(col), -1)
    parts = split_environment_state(next(iter(packed.values())), flat)
    for k in packed:
        v = parts[k].reshape(len(col), -1)
        table = table.append_column(k, pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]))
    return table


def read_record_table(files, keys, features: dict):
    """The columns ``keys`` of a phase dataset's parquet ``files`` as one pyarrow table, packed record fields included."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hmer_data.keys import OBS_ENV_STATE

    packed = packed_keys(features)
    read = [k for k in keys if k not in packed] + ([OBS_ENV_STATE] if any(k in packed for k in keys) and OBS_ENV_STATE not in keys else [])
    table = pa.concat_tables([pq.read_table(f, columns=read) for f in files])
    return unpack_record_fields(table, features).select(list(keys))


def with_packed_features(features: dict) -> dict:
    """``features`` plus the specs of the record fields packed in ``observation.environment_state`` (as if stored apart)."""
    from hmer_data.collect.features import record_feature

    packed = packed_keys(features)
    return {**features, **{k: record_feature(e, k) for k, e in packed.items()}}


def unpack_stats(stats: dict, features: dict) -> dict:
    """LeRobot-style ``stats`` plus an entry for each record field packed in ``observation.environment_state``.

    The environment state's statistics are per entry, so each field's are its slice of them, exactly
    (min, max, mean, std and quantiles; the count is the frames').
    """
    from hmer_data.keys import OBS_ENV_STATE
    from hmer_data.planner.pipeline import ENV_STATE_KEYS, RECORD_KEYS

    packed = packed_keys(features)
    if not packed or OBS_ENV_STATE not in stats:
        return stats
    expert = next(iter(packed.values()))
    from hmer_data.keys import Expert

    out, start = dict(stats), 0
    for k in ENV_STATE_KEYS[Expert(expert)]:
        n = int(np.prod(RECORD_KEYS[Expert(expert)][k]))
        if k in packed:
            out[k] = {s: (v if s == "count" else list(np.asarray(v, dtype=np.float64).reshape(-1)[start : start + n])) for s, v in stats[OBS_ENV_STATE].items()}
        start += n
    return out
