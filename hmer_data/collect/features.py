"""The feature schemas of the four datasets, their task strings and the codes of their tags.

One place defines what each dataset holds; the recorder, the writer, the cards and the tests all
read it from here. Phase datasets hold exactly their expert's record (``hmer_data.planner.pipeline``),
the action, that expert's ``next.*`` signals and the per-frame tags; ``full`` holds everything.
"""

from __future__ import annotations

from typing import Any

from hmer_data.dataset_io import (  # noqa: F401  (the ground floor's tag keys and dataset names, named here too)
    ATTEMPT,
    DATASETS,
    EXPERT_INDEX,
    FPS,
    FSM_STATE,
    FULL_FRAME_INDEX,
    FULL_INDEX,
    IMAGE_RENDERED,
    NEXT_DONE,
    NEXT_EXPERT_REWARDS,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OUTCOME_COMPLETED,
    OUTCOME_FAILED,
    OUTCOME_RECOVERY,
    PHASES,
    PRIV_BASE_POSE,
    PRIV_CARGO_POSE,
    RECOVERY,
    RESET_TASK,
    ROBOT_TYPE,
    SEED,
    SEGMENT_INDEX,
    SEGMENT_OUTCOME,
    SEGMENT_OUTCOMES,
    TRAJECTORY_INDEX,
    TRAJECTORY_SUCCESS,
    packed_keys,
)
from hmer_data.envs.forklift_env import SUBTASKS
from hmer_data.keys import (
    ACTION,
    ACTION_NAMES,
    CLEARANCE_NAMES,
    EXPERTS,
    GOAL_NAMES,
    IMAGE_SHAPE,
    LIDAR_BEAMS,
    MANOEUVRE,
    MANOEUVRES,
    NAV_GOAL_NAMES,
    OBS_CLEARANCE,
    OBS_ENV_STATE,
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
    PLACE_MEMORY_NAMES,
    POSE_ERROR_NAMES,
    STATE_NAMES,
    TARGET_NAMES,
    Expert,
)
from hmer_data.planner.fsm import FsmState
from hmer_data.records import ENV_STATE_KEYS, RECORD_KEYS

FSM_STATES: tuple[str, ...] = tuple(s.value for s in FsmState)
RESET_TASKS: tuple[str, ...] = SUBTASKS
"""The env's reset tasks (``ForkliftWarehouseEnv.reset``): ``full`` starts at the dock, ``nav`` anywhere in
the aisles at any heading. A collected trajectory is the whole task from either start."""


def reset_options(reset_task: str | int) -> dict[str, str] | None:
    """The ``options`` of the env reset that began a trajectory of ``reset_task`` (a name or a RESET_TASK code)."""
    name = RESET_TASKS[int(reset_task)] if not isinstance(reset_task, str) else reset_task
    return None if name == "full" else {"task": name}
BASE_POSE_NAMES = ("x", "y", "yaw")  # world frame [m, m, rad]
CARGO_POSE_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz")  # pallet body in the world frame [m], unit quaternion

TASK_STRINGS = {
    Expert.NAV.value: "nav: drive to the goal pose given in observation.goal without touching anything",
    Expert.PICK.value: "pick: insert the forks into the pallet pockets, lift the load and latch the clamp",
    Expert.PLACE.value: "place: set the carried load down in the target slot and withdraw the forks",
    "full": "full: pick the pallet in the pick zone and place it in the target rack slot",
}


def _vec(names: tuple[str, ...], dtype: str = "float32") -> dict[str, Any]:
    return {"dtype": dtype, "shape": (len(names),), "names": list(names)}


def _scalar(dtype: str) -> dict[str, Any]:
    return {"dtype": dtype, "shape": (1,), "names": None}


def image_feature(shape: tuple[int, int, int] = IMAGE_SHAPE, video: bool = False) -> dict[str, Any]:
    return {"dtype": "video" if video else "image", "shape": tuple(shape), "names": ["height", "width", "channels"]}


_BEAMS = [f"beam_{k}deg" for k in range(LIDAR_BEAMS)]
OBS_FEATURES = {
    OBS_LIDAR: {"dtype": "float32", "shape": (LIDAR_BEAMS,), "names": _BEAMS},
    OBS_STATE: _vec(STATE_NAMES),
    OBS_GOAL: _vec(GOAL_NAMES),
    OBS_POSE_ERROR: _vec(POSE_ERROR_NAMES),
}
# The pipeline's fields (``planner.pipeline``), stored in the phase datasets.
RECORD_FEATURES = {
    **OBS_FEATURES,
    OBS_LIDAR_DYNAMIC: {"dtype": "float32", "shape": (LIDAR_BEAMS,), "names": _BEAMS},
    OBS_PATH: _vec(PATH_NAMES),
    OBS_NAV_GOAL: _vec(NAV_GOAL_NAMES),
    OBS_CLEARANCE: _vec(CLEARANCE_NAMES),
    OBS_OBSTACLES: _vec(OBSTACLE_NAMES),
    OBS_POSE_ERROR_FILTERED: _vec(POSE_ERROR_NAMES),
    OBS_PLACE_MEMORY: _vec(PLACE_MEMORY_NAMES),
    OBS_TARGET: _vec(TARGET_NAMES),
}
LOW_DIM_OBS: tuple[str, ...] = (OBS_LIDAR, OBS_STATE, OBS_GOAL, OBS_POSE_ERROR)

TAG_FEATURES = {
    TRAJECTORY_INDEX: _scalar("int64"),
    SEED: _scalar("int64"),
    EXPERT_INDEX: _scalar("int64"),
    SEGMENT_INDEX: _scalar("int64"),
    SEGMENT_OUTCOME: _scalar("int64"),
    RECOVERY: _scalar("bool"),
    ATTEMPT: _scalar("int64"),
    FSM_STATE: _scalar("int64"),
    TRAJECTORY_SUCCESS: _scalar("bool"),
    RESET_TASK: _scalar("int64"),
}
NEXT_FEATURES = {NEXT_REWARD: _scalar("float32"), NEXT_DONE: _scalar("bool"), NEXT_SUCCESS: _scalar("bool")}


def record_feature(expert: str, key: str) -> dict[str, Any]:
    """The feature of one record field of ``expert`` (the previous manoeuvre is named by the expert's own manoeuvres)."""
    if key == OBS_PREV_MANOEUVRE:
        return _vec(MANOEUVRES[Expert(expert)])
    return RECORD_FEATURES[key]


def with_packed_features(features: dict) -> dict:
    """``features`` plus the specs of the record fields packed in ``observation.environment_state`` (as if stored apart)."""
    packed = packed_keys(features)
    return {**features, **{k: record_feature(e, k) for k, e in packed.items()}}


def manoeuvre_feature(expert: str) -> dict[str, Any]:
    """The ``manoeuvre`` column of the nav and pick datasets: a class index, its classes' names in ``names``."""
    names = list(MANOEUVRES[Expert(expert)])
    return {"dtype": "int64", "shape": (1,), "names": names}


def env_state_feature(expert: str) -> dict[str, Any]:
    """``observation.environment_state`` of a phase dataset: its parts' names prefixed by their key, e.g. ``pose_error.dx``."""
    names = [f"{k.removeprefix('observation.')}.{n}" for k in ENV_STATE_KEYS[Expert(expert)] for n in record_feature(expert, k)["names"]]
    return {"dtype": "float32", "shape": (len(names),), "names": names}


def phase_features(expert: str, video: bool = False) -> dict[str, dict[str, Any]]:
    """Features of one phase dataset: the expert's record (``planner.pipeline``), action, next.*, tags."""
    if expert not in PHASES:
        raise KeyError(f"{expert!r} is not one of {PHASES}")
    # The fields of ENV_STATE_KEYS are stored once, inside observation.environment_state (where
    # LeRobot's policies read them); dataset_io cuts them apart for our readers.
    packed = ENV_STATE_KEYS[Expert(expert)]
    inputs = {
        k: image_feature(video=video) if k == OBS_IMAGE_FRONT else record_feature(expert, k) for k in RECORD_KEYS[Expert(expert)] if k not in packed
    }
    inputs[OBS_ENV_STATE] = env_state_feature(expert)
    if expert == Expert.PICK:
        inputs[IMAGE_RENDERED] = _scalar("bool")
    decision = {MANOEUVRE: manoeuvre_feature(expert)} if MANOEUVRES[Expert(expert)] else {}
    return {
        **inputs,
        ACTION: _vec(ACTION_NAMES),
        **decision,
        **NEXT_FEATURES,
        **TAG_FEATURES,
        FULL_INDEX: _scalar("int64"),
        FULL_FRAME_INDEX: _scalar("int64"),
    }


def full_features(images: bool = False, video: bool = False, image_shape: tuple[int, int, int] = IMAGE_SHAPE) -> dict[str, dict[str, Any]]:
    """Features of ``full``: every low-dimensional observation, all experts' rewards, ground truth."""
    feats: dict[str, dict[str, Any]] = dict(OBS_FEATURES)
    if images:
        feats[OBS_IMAGE_FRONT] = image_feature(image_shape, video)
    feats.update(
        {
            ACTION: _vec(ACTION_NAMES),
            NEXT_REWARD: _scalar("float32"),  # the env's own task reward (1 on the success step)
            NEXT_EXPERT_REWARDS: _vec(EXPERTS),
            NEXT_DONE: _scalar("bool"),
            NEXT_SUCCESS: _scalar("bool"),
            **TAG_FEATURES,
            IMAGE_RENDERED: _scalar("bool"),
            PRIV_BASE_POSE: _vec(BASE_POSE_NAMES),
            PRIV_CARGO_POSE: _vec(CARGO_POSE_NAMES),
        }
    )
    return feats


def features_for(name: str, images: bool = False, video: bool = False) -> dict[str, dict[str, Any]]:
    return full_features(images, video) if name == "full" else phase_features(name, video)
