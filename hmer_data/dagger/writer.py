"""A DAgger round's labelled frames as LeRobot v3.0 datasets, one per expert, schema of the phase datasets.

Each expert's round dataset has the columns of its phase dataset (``collect.features.phase_features``:
the record, ``action``, ``next.*`` and the tags), where ``action`` is the demonstrator's label,
plus ``dagger_round``, ``executed_by`` (``rollout.EXECUTED_BY``) and ``executed_action`` (what the
env executed). So BC trains on a round dataset as on a phase dataset (``hmer-train-bc --dataset RUN
ROUND ...``) and a plain ``LeRobotDataset`` loads it. Tags without a meaning here are fixed: one
segment per episode, no recovery, ``full_index`` -1 (a round has no ``full`` dataset).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from hmer_data.collect.features import (
    ATTEMPT,
    EXPERT_INDEX,
    FPS,
    FSM_STATE,
    FSM_STATES,
    FULL_FRAME_INDEX,
    FULL_INDEX,
    IMAGE_RENDERED,
    NEXT_DONE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OUTCOME_COMPLETED,
    OUTCOME_FAILED,
    RECOVERY,
    RESET_TASK,
    RESET_TASKS,
    ROBOT_TYPE,
    SEED,
    SEGMENT_INDEX,
    SEGMENT_OUTCOME,
    TASK_STRINGS,
    TRAJECTORY_INDEX,
    TRAJECTORY_SUCCESS,
    phase_features,
)
from hmer_data.collect.upstream import fast_embed
from hmer_data.dagger.rollout import DaggerEpisode
from hmer_data.dataset_io import PROVENANCE_FILE
from hmer_data.keys import ACTION, ACTION_NAMES, EXPERTS, MANOEUVRE, MANOEUVRES, OBS_ENV_STATE, Expert
from hmer_data.records import ENV_STATE_KEYS, environment_state

DAGGER_ROUND = "dagger_round"
EXECUTED_BY = "executed_by"
EXECUTED_ACTION = "executed_action"

# The FSM state whose expert a sub-task exercises (the fsm_state tag).
FSM_STATE_OF = {"nav": "nav_to_pick", "transport": "nav_to_slot", "pick": "pick", "place": "place"}


def round_features(expert: str) -> dict[str, dict[str, Any]]:
    """The phase dataset's features plus the DAgger columns."""
    return {
        **phase_features(expert),
        DAGGER_ROUND: {"dtype": "int64", "shape": (1,), "names": None},
        EXECUTED_BY: {"dtype": "int64", "shape": (1,), "names": None},
        EXECUTED_ACTION: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
    }


def _i(v: int) -> np.ndarray:
    return np.array([v], dtype=np.int64)


def episode_frames(ep: DaggerEpisode, round_index: int, trajectory_index: int):
    expert = ep.expert
    success = bool(ep.outcome.get("success", False))
    for t in range(ep.steps):
        last = t == ep.steps - 1
        frame: dict[str, Any] = dict(ep.records[t])
        frame[OBS_ENV_STATE] = environment_state(expert, frame)
        for k in ENV_STATE_KEYS[Expert(expert)]:  # stored once, inside the environment state
            del frame[k]
        if expert == Expert.PICK:
            frame[IMAGE_RENDERED] = np.array([ep.image_rendered[t]])
        if MANOEUVRES[Expert(expert)]:
            frame[MANOEUVRE] = _i(ep.label_manoeuvres[t])
        frame.update(
            {
                ACTION: ep.labels[t],
                NEXT_REWARD: np.array([ep.rewards[t]], np.float32),
                NEXT_DONE: np.array([last]),
                NEXT_SUCCESS: np.array([last and success]),
                TRAJECTORY_INDEX: _i(trajectory_index),
                SEED: _i(ep.seed),
                EXPERT_INDEX: _i(EXPERTS.index(expert)),
                SEGMENT_INDEX: _i(0),
                SEGMENT_OUTCOME: _i(OUTCOME_COMPLETED if success else OUTCOME_FAILED),
                RECOVERY: np.array([False]),
                ATTEMPT: _i(0),
                FSM_STATE: _i(FSM_STATES.index(FSM_STATE_OF[ep.task])),
                TRAJECTORY_SUCCESS: np.array([success]),
                RESET_TASK: _i(RESET_TASKS.index(ep.reset_task)),
                FULL_INDEX: _i(-1),
                FULL_FRAME_INDEX: _i(t),
                DAGGER_ROUND: _i(round_index),
                EXECUTED_BY: _i(int(ep.by_demonstrator[t])),
                EXECUTED_ACTION: ep.executed[t],
                "task": TASK_STRINGS[expert],
            }
        )
        yield frame


def write_round(root: Path, repo_prefix: str, episodes: list[DaggerEpisode], round_index: int, provenance: dict[str, Any]) -> dict:
    """Write ``episodes`` into ``root/<expert>`` (one dataset per expert present); returns the counts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hmer_data.progress import quiet_library_bars

    quiet_library_bars()
    counts: dict[str, dict[str, int]] = {}
    for expert in EXPERTS:
        eps = [e for e in episodes if e.expert == expert and e.steps > 0]
        if not eps:
            continue
        ds = LeRobotDataset.create(
            repo_id=f"{repo_prefix}_round{round_index}_{expert}",
            fps=FPS,
            features=round_features(expert),
            root=root / expert,
            robot_type=ROBOT_TYPE,
            use_videos=False,
        )
        try:
            for k, ep in enumerate(eps):
                for frame in episode_frames(ep, round_index, k):
                    ds.add_frame(frame)
                with fast_embed():
                    ds.save_episode()
        finally:
            ds.finalize()
        meta = {**provenance, "episodes": [e.summary() for e in eps]}
        (root / expert / "meta" / PROVENANCE_FILE).write_text(json.dumps(meta, indent=1, default=str))
        counts[expert] = {"episodes": len(eps), "frames": sum(e.steps for e in eps)}
    return counts
