"""The record contract: which fields each expert's record holds, and how a phase dataset packs them.

A *record* is what an expert acts on, one per control step (``hmer_data.planner.pipeline`` makes
them); the phase datasets store exactly these fields and the learned experts read exactly them.
This module says only what the fields are, so that the dataset readers, the writers and the
contract check need nothing from the planner to read a dataset.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hmer_data.keys import (
    CLEARANCE_NAMES,
    GOAL_NAMES,
    IMAGE_SHAPE,
    LIDAR_BEAMS,
    NAV_GOAL_NAMES,
    NAV_MANOEUVRES,
    OBS_CLEARANCE,
    OBS_GOAL,
    OBS_IMAGE_FRONT,
    OBS_LIDAR,
    OBS_LIDAR_DYNAMIC,
    OBS_NAV_GOAL,
    OBS_OBSTACLES,
    OBS_PATH,
    OBS_PLACE_MEMORY,
    OBS_POSE_ERROR,
    OBS_POSE_ERROR_FILTERED,
    OBS_PREV_MANOEUVRE,
    OBS_STATE,
    OBS_TARGET,
    OBSTACLE_NAMES,
    PATH_NAMES,
    PICK_MANOEUVRES,
    PLACE_MEMORY_NAMES,
    POSE_ERROR_NAMES,
    STATE_NAMES,
    TARGET_NAMES,
    Expert,
)

CONTRACT_VERSION = 9
"""The collection contract a dataset is collected under and a checkpoint trained on: the env, the
record fields below and the demonstrator that labels them. Every output's provenance records it
(``contract_version``); the readers refuse a dataset of another version, whose labels are another
demonstrator's. The results' folder names (``v4``, ``bc-v9-100``, ...) are these versions; docs/design.md
("Contract versions") says what each one changed. The env's own API version is ``ENV_VERSION``."""

SAME_RECORDS_SINCE = 6
"""The first contract whose records have today's fields and shapes (v6 made the navigator's wait a
manoeuvre; v7-v9 changed the demonstrator only): a checkpoint trained under it or later reads
today's records, and runs under today's planner."""


class ContractError(ValueError):
    """A dataset or checkpoint of a contract version this code does not read."""


def recorded_contract(provenance: Path) -> int | None:
    """The ``contract_version`` a provenance file records; None where there is none, or it records none (older)."""
    if not provenance.is_file():
        return None
    try:
        prov = json.loads(provenance.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ContractError(f"{provenance}: not readable JSON ({e})") from None
    return prov.get("contract_version") if isinstance(prov, dict) else None


def check_contract(found: object, where: str, what: str = "dataset") -> None:
    """Refuse ``found`` (a recorded ``contract_version``; None: recorded before versions were) unless this code reads it.

    A dataset must be of ``CONTRACT_VERSION`` itself; a checkpoint of ``SAME_RECORDS_SINCE`` or later.
    """
    if found is None:
        return
    oldest = CONTRACT_VERSION if what == "dataset" else SAME_RECORDS_SINCE
    if not isinstance(found, int) or isinstance(found, bool) or not oldest <= found <= CONTRACT_VERSION:
        accepted = f"v{CONTRACT_VERSION}" if oldest == CONTRACT_VERSION else f"v{oldest}-v{CONTRACT_VERSION}"
        raise ContractError(
            f"{where}: a {what} of contract v{found}; this version of hmer-data reads {accepted} "
            "(docs/design.md, \"Contract versions\"): use the hmer-data of its version, or make it again with this one"
        )


# Each expert's record: feature key -> shape. The phase datasets store exactly these keys, and the
# learned experts read them (``policies.policy.INPUTS``).
RECORD_KEYS: dict[Expert, dict[str, tuple[int, ...]]] = {
    Expert.NAV: {
        OBS_LIDAR: (LIDAR_BEAMS,),
        OBS_LIDAR_DYNAMIC: (LIDAR_BEAMS,),
        OBS_PATH: (len(PATH_NAMES),),
        OBS_NAV_GOAL: (len(NAV_GOAL_NAMES),),
        OBS_CLEARANCE: (len(CLEARANCE_NAMES),),
        OBS_OBSTACLES: (len(OBSTACLE_NAMES),),
        OBS_PREV_MANOEUVRE: (len(NAV_MANOEUVRES),),
        OBS_GOAL: (len(GOAL_NAMES),),
        OBS_STATE: (len(STATE_NAMES),),
    },
    Expert.PICK: {
        OBS_IMAGE_FRONT: IMAGE_SHAPE,
        OBS_TARGET: (len(TARGET_NAMES),),
        OBS_PREV_MANOEUVRE: (len(PICK_MANOEUVRES),),
        OBS_STATE: (len(STATE_NAMES),),
    },
    Expert.PLACE: {
        OBS_POSE_ERROR: (len(POSE_ERROR_NAMES),),
        OBS_POSE_ERROR_FILTERED: (len(POSE_ERROR_NAMES),),
        OBS_STATE: (len(STATE_NAMES),),
        OBS_PLACE_MEMORY: (len(PLACE_MEMORY_NAMES),),
    },
}

# LeRobot's policies read the ego state, the images and one flat vector of the environment's state
# and ignore every other key; so that they see what the expert perceives, the rest of the record
# (in this order) is stored concatenated as OBS_ENV_STATE, and only there: a phase dataset holds
# these fields once, inside it, and our readers cut them apart (``split_environment_state``).
# The previous manoeuvre is left out: it is a controller's own output fed back, and a LeRobot
# policy predicts no manoeuvre to feed back (in our LeRobot env it would stay at its reset value).
ENV_STATE_KEYS: dict[Expert, tuple[str, ...]] = {
    e: tuple(k for k in keys if k not in (OBS_STATE, OBS_IMAGE_FRONT, OBS_PREV_MANOEUVRE)) for e, keys in RECORD_KEYS.items()
}


def environment_state(expert: Expert, record: dict[str, np.ndarray]) -> np.ndarray:
    """The record's fields other than the ego state and the image, concatenated (``ENV_STATE_KEYS``), float32."""
    return np.concatenate([np.asarray(record[k], dtype=np.float32).reshape(-1) for k in ENV_STATE_KEYS[Expert(expert)]])


def environment_states(expert: Expert, records: dict[str, np.ndarray]) -> np.ndarray:
    """``environment_state`` of many records at once: ``{key: [N, *shape]}`` -> ``[N, D]``, the same values."""
    keys = ENV_STATE_KEYS[Expert(expert)]
    n = len(records[keys[0]])
    return np.concatenate([np.asarray(records[k], dtype=np.float32).reshape(n, -1) for k in keys], axis=1)


def split_environment_state(expert: Expert, env_state: np.ndarray) -> dict[str, np.ndarray]:
    """The fields ``environment_state`` concatenates, cut apart again, bit for bit: ``[..., D]`` -> ``{key: [..., *shape]}``."""
    es = np.asarray(env_state, dtype=np.float32)
    out, start = {}, 0
    for k in ENV_STATE_KEYS[Expert(expert)]:
        shape = RECORD_KEYS[Expert(expert)][k]
        n = int(np.prod(shape))
        out[k] = es[..., start : start + n].reshape(*es.shape[:-1], *shape)
        start += n
    if start != es.shape[-1]:
        raise ValueError(f"an environment state of the {Expert(expert).value} expert has {start} entries, got {es.shape[-1]}")
    return out


def stored(expert: Expert, record: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A record as the phase dataset stores it (copies); the writers add its ``environment_state``."""
    return {k: np.array(record[k], copy=True) for k in RECORD_KEYS[Expert(expert)]}
