"""The ground floor of dataset I/O: the datasets' names and tag keys, and their readers.

Everything that reads a collected run (the contract check, BC, DAgger, the collection's own
verification and cards, replay) reads it through these functions and names its columns with these
keys, so nothing that reads a dataset needs the code that made it. Only the key vocabulary
(``hmer_data.keys``) and the record contract (``hmer_data.records``) lie below.

The readers take parquet columns straight into numpy: ``datasets``' numpy formatter converts list
columns row by row (seconds for a few thousand LiDAR rows); pyarrow flattens them in one go. Rows
come in global ``index`` order.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hmer_data.keys import EXPERTS, OBS_ENV_STATE, Expert
from hmer_data.records import ENV_STATE_KEYS, RECORD_KEYS, ContractError, check_contract, recorded_contract, split_environment_state

PROVENANCE_FILE = "hmer_provenance.json"  # meta/<this>: what made the dataset (``hmer_data.provenance``)


class DatasetError(ValueError):
    """A dataset that cannot be read as this package's: missing, malformed, or of another contract."""


# -- meta/info.json, checked before anything reads inside it: a hand-edited, truncated or foreign
# info.json would otherwise surface deep in a reader as a KeyError or TypeError.

INFO = Path("meta") / "info.json"


class DatasetInfoError(DatasetError):
    """A dataset's ``meta/info.json`` that is missing, not JSON, or not shaped as LeRobot writes it."""


def read_info(root: Path) -> dict[str, Any]:
    """The parsed ``root/meta/info.json``, with its ``features`` each a ``{dtype, shape}`` mapping.

    Raises :class:`DatasetInfoError` (a one-line message naming the file) on anything else.
    """
    path = Path(root) / INFO
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetInfoError(f"{path} does not exist: {root} is not a LeRobot dataset") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetInfoError(f"{path} cannot be read: {e}") from None
    try:
        info = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetInfoError(f"{path} is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    if not isinstance(info, dict):
        raise DatasetInfoError(f"{path} must hold a JSON object, not {type(info).__name__}")
    features = info.get("features")
    if not isinstance(features, dict):
        got = "nothing" if features is None else type(features).__name__
        raise DatasetInfoError(f"{path}: 'features' must map each feature name to its dtype and shape, got {got}")
    for name, spec in features.items():
        if not (isinstance(spec, dict) and isinstance(spec.get("dtype"), str) and _is_shape(spec.get("shape"))):
            raise DatasetInfoError(f"{path}: feature {name!r} must have a string 'dtype' and a list of integers as 'shape', got {spec!r}")
    for key in ("total_episodes", "total_frames"):
        if key in info and not _is_count(info[key]):
            raise DatasetInfoError(f"{path}: {key!r} must be a non-negative integer, got {info[key]!r}")
    return info


def _is_shape(shape: Any) -> bool:
    return isinstance(shape, list | tuple) and all(_is_count(n) for n in shape)


def _is_count(n: Any) -> bool:
    return isinstance(n, int) and not isinstance(n, bool) and n >= 0


def dataset_contract(root: str | Path) -> int | None:
    """The ``contract_version`` a dataset's provenance records; None where it records none (older, or a shard)."""
    try:
        return recorded_contract(Path(root) / "meta" / PROVENANCE_FILE)
    except ContractError as e:
        raise DatasetError(str(e)) from None


def check_dataset_contract(root: str | Path) -> None:
    """Refuse a dataset collected under another contract (``records.CONTRACT_VERSION``), naming it."""
    try:
        check_contract(dataset_contract(root), str(root), "dataset")
    except ContractError as e:
        raise DatasetError(str(e)) from None


FPS = 10
ROBOT_TYPE = "hmer_forklift"
PHASES: tuple[str, ...] = EXPERTS  # nav, pick, place
DATASETS: tuple[str, ...] = (*PHASES, "full")

# -- tag keys (per frame, every dataset) -------------------------------------------------------------
TRAJECTORY_INDEX = "trajectory_index"  # index of the source trajectory = episode_index of `full`
SEED = "seed"  # the env seed of the source trajectory: reset(seed=...) reproduces it
EXPERT_INDEX = "expert_index"  # acting expert, index into EXPERTS
SEGMENT_INDEX = "segment_index"  # index of the expert segment within its trajectory
SEGMENT_OUTCOME = "segment_outcome"  # index into SEGMENT_OUTCOMES
RECOVERY = "recovery"  # this step is a recovery motion (the planner's BACKOFF)
ATTEMPT = "attempt"  # recoveries completed earlier in the same segment
FSM_STATE = "fsm_state"  # planner state that produced the action, index into FSM_STATES
TRAJECTORY_SUCCESS = "trajectory_success"  # the source trajectory ended in task success
RESET_TASK = "reset_task"  # index into RESET_TASKS: reset(seed=seed, options={"task": RESET_TASKS[i]}) started it
FULL_INDEX = "full_index"  # global `index` of the same step in the `full` dataset
FULL_FRAME_INDEX = "full_frame_index"  # `frame_index` of the same step in its `full` episode
IMAGE_RENDERED = (
    "camera_rendered"  # the fork camera was rendered for this observation (no "image" in the key: LeRobot treats such keys as images)
)
NEXT_REWARD = "next.reward"
NEXT_DONE = "next.done"
NEXT_SUCCESS = "next.success"
NEXT_EXPERT_REWARDS = "next.expert_rewards"  # full only: all three experts' rewards
PRIV_BASE_POSE = "privileged.base_pose"
PRIV_CARGO_POSE = "privileged.cargo_pose"

SEGMENT_OUTCOMES = ("completed", "failed", "recovery")
"""``completed``: the expert's segment ended with its job done (the planner moved on to another expert
or the task succeeded); ``recovery``: the segment ended in a recovery motion (the expert failed and
the planner backed off before handing over); ``failed``: the trajectory ended without success in it."""
OUTCOME_COMPLETED, OUTCOME_FAILED, OUTCOME_RECOVERY = range(3)


def read_columns(root: str | Path, keys: Iterable[str], episodes: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """``{key: array}`` with one row per frame; vector features come out as (frames, dim).

    ``episodes``: only the rows of these episode indices (row groups of other episodes are skipped,
    so a few episodes of a large dataset are read without reading it all).
    """
    keys = list(keys)
    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"no data files under {Path(root) / 'data'}")
    filters = None if episodes is None else [("episode_index", "in", sorted({int(e) for e in episodes}))]
    table = pq.read_table([str(f) for f in files], columns=keys, filters=filters)
    return {k: column_array(table[k]) for k in keys}


def column_array(column) -> np.ndarray:
    """One pyarrow column as a numpy array in one go: (rows, dim) for a list column, (rows,) otherwise."""
    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


def packed_keys(features: dict) -> dict[str, str]:
    """``{record key: expert}`` for the record fields a phase dataset stores only inside ``observation.environment_state``.

    Runs recorded before that stored each field in its own column as well: for them this is empty.
    """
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
    packed = packed_keys(features)
    read = [k for k in keys if k not in packed] + ([OBS_ENV_STATE] if any(k in packed for k in keys) and OBS_ENV_STATE not in keys else [])
    table = pa.concat_tables([pq.read_table(f, columns=read) for f in files])
    return unpack_record_fields(table, features).select(list(keys))


def unpack_stats(stats: dict, features: dict) -> dict:
    """LeRobot-style ``stats`` plus an entry for each record field packed in ``observation.environment_state``.

    The environment state's statistics are per entry, so each field's are its slice of them, exactly
    (min, max, mean, std and quantiles; the count is the frames').
    """
    packed = packed_keys(features)
    if not packed or OBS_ENV_STATE not in stats:
        return stats
    expert = next(iter(packed.values()))
    out, start = dict(stats), 0
    for k in ENV_STATE_KEYS[Expert(expert)]:
        n = int(np.prod(RECORD_KEYS[Expert(expert)][k]))
        if k in packed:
            out[k] = {
                s: (v if s == "count" else list(np.asarray(v, dtype=np.float64).reshape(-1)[start : start + n]))
                for s, v in stats[OBS_ENV_STATE].items()
            }
        start += n
    return out


def decode_png(data: bytes) -> np.ndarray:
    """One stored PNG frame as an RGB uint8 array (LeRobot stores "image" features as PNG bytes)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError("a stored image could not be decoded")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_many(blobs: list[bytes] | np.ndarray, threads: int = 2, chunk: int = 4096) -> np.ndarray:
    """Stored PNG frames, decoded on ``threads`` threads (cv2 releases the GIL), stacked: [N, H, W, 3].

    Decoded ``chunk`` frames at a time into the one output array: stacking a list of every frame
    held the images twice (the picker's 130,000 frames of 1,000 trajectories: 5.5 GB for 2.8).
    """
    if len(blobs) == 0:
        return np.zeros((0, 0, 0, 3), np.uint8)
    first = decode_png(blobs[0])
    out = np.empty((len(blobs), *first.shape), first.dtype)
    with ThreadPoolExecutor(max(1, threads)) as pool:
        for start in range(0, len(blobs), chunk):
            for i, img in enumerate(pool.map(decode_png, blobs[start : start + chunk]), start):
                out[i] = img
    return out
