"""Write recorded trajectories as LeRobot v3.0 datasets: one shard's nav, pick, place and full."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hmer_data.collect.features import (
    ATTEMPT,
    EXPERT_INDEX,
    FPS,
    FSM_STATE,
    FULL_FRAME_INDEX,
    FULL_INDEX,
    IMAGE_RENDERED,
    LOW_DIM_OBS,
    NEXT_DONE,
    NEXT_EXPERT_REWARDS,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OUTCOME_COMPLETED,
    PHASES,
    PRIV_BASE_POSE,
    PRIV_CARGO_POSE,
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
    features_for,
)
from hmer_data.collect.recorder import Trajectory
from hmer_data.collect.upstream import fast_embed
from hmer_data.keys import ACTION, EXPERTS, MANOEUVRE, MANOEUVRES, OBS_ENV_STATE, OBS_IMAGE_FRONT, Expert
from hmer_data.progress import quiet_library_bars
from hmer_data.records import ENV_STATE_KEYS, environment_state

logger = logging.getLogger(__name__)


def _i(v: int) -> np.ndarray:
    return np.array([v], dtype=np.int64)


def _b(v: bool) -> np.ndarray:
    return np.array([bool(v)], dtype=bool)


def _f(v: float) -> np.ndarray:
    return np.array([v], dtype=np.float32)


def _tags(traj: Trajectory, t: int, trajectory_index: int, segment_index: int, outcome: int, attempt: int) -> dict[str, np.ndarray]:
    return {
        TRAJECTORY_INDEX: _i(trajectory_index),
        SEED: _i(traj.seed),
        EXPERT_INDEX: _i(int(traj.expert[t])),
        SEGMENT_INDEX: _i(segment_index),
        SEGMENT_OUTCOME: _i(outcome),
        RECOVERY: _b(traj.recovery[t]),
        ATTEMPT: _i(attempt),
        FSM_STATE: _i(int(traj.fsm_state[t])),
        TRAJECTORY_SUCCESS: _b(traj.success),
        RESET_TASK: _i(RESET_TASKS.index(traj.reset_task)),
    }


def _attempts(traj: Trajectory, start: int, stop: int) -> list[int]:
    """Per step of a segment: how many recovery motions ended earlier in the segment."""
    out, n = [], 0
    for t in range(start, stop):
        if t > start and traj.recovery[t - 1] and not traj.recovery[t]:
            n += 1
        out.append(n)
    return out


def frame_tags(traj: Trajectory, trajectory_index: int) -> list[dict[str, np.ndarray]]:
    """The tags of every step of a trajectory (segment index, outcome, attempt, ...)."""
    tags: list[dict[str, np.ndarray]] = [{}] * traj.steps
    for k, seg in enumerate(traj.segments):
        for t, a in zip(range(seg.start, seg.stop), _attempts(traj, seg.start, seg.stop), strict=True):
            tags[t] = _tags(traj, t, trajectory_index, k, seg.outcome, a)
    return tags


def full_frames(traj: Trajectory, trajectory_index: int, images: np.ndarray | None = None):
    """Frames of the ``full`` dataset for one trajectory (a generator of add_frame dicts)."""
    tags = frame_tags(traj, trajectory_index)
    last = traj.steps - 1
    for t in range(traj.steps):
        frame: dict[str, Any] = {k: traj.obs[k][t] for k in LOW_DIM_OBS}
        if images is not None:
            frame[OBS_IMAGE_FRONT] = images[t]
        frame.update(
            {
                ACTION: traj.action[t],
                NEXT_REWARD: _f(traj.reward[t]),
                NEXT_EXPERT_REWARDS: traj.expert_rewards[t],
                NEXT_DONE: _b(t == last),
                NEXT_SUCCESS: _b(traj.next_success[t]),
                **tags[t],
                IMAGE_RENDERED: _b(traj.image_rendered[t]),
                PRIV_BASE_POSE: traj.base_pose[t],
                PRIV_CARGO_POSE: traj.cargo_pose[t],
                "task": TASK_STRINGS["full"],
            }
        )
        yield frame


def phase_episodes(traj: Trajectory, trajectory_index: int, frame_offset: int):
    """``(expert, frames)`` for each expert segment: one phase-dataset episode each."""
    tags = frame_tags(traj, trajectory_index)
    e_col = EXPERTS.index
    for seg in traj.segments:
        frames = []
        for t in range(seg.start, seg.stop):
            last = t == seg.stop - 1
            frame: dict[str, Any] = dict(traj.inputs[t])
            frame[OBS_ENV_STATE] = environment_state(seg.expert, frame)
            for k in ENV_STATE_KEYS[Expert(seg.expert)]:  # stored once, inside the environment state
                del frame[k]
            if seg.expert == Expert.PICK:
                frame[IMAGE_RENDERED] = _b(traj.image_rendered[t])
            if MANOEUVRES[Expert(seg.expert)]:
                frame[MANOEUVRE] = _i(int(traj.manoeuvre[t]))
            frame.update(
                {
                    ACTION: traj.action[t],
                    NEXT_REWARD: _f(traj.expert_rewards[t, e_col(seg.expert)]),
                    NEXT_DONE: _b(last),
                    NEXT_SUCCESS: _b(last and seg.outcome == OUTCOME_COMPLETED),
                    **tags[t],
                    FULL_INDEX: _i(frame_offset + t),
                    FULL_FRAME_INDEX: _i(t),
                    "task": TASK_STRINGS[seg.expert],
                }
            )
            frames.append(frame)
        yield seg.expert, frames


class DatasetSet:
    """The four datasets of one shard (or of a re-render), created lazily and always finalized."""

    def __init__(self, root: Path, repo_prefix: str, full_images: bool, video: bool):
        quiet_library_bars()
        self.root, self.repo_prefix = root, repo_prefix
        self.full_images, self.video = full_images, video
        self.open: dict[str, Any] = {}
        self.counts = {name: {"episodes": 0, "frames": 0} for name in (*PHASES, "full")}

    def _get(self, name: str):
        if name not in self.open:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            self.open[name] = LeRobotDataset.create(
                repo_id=f"{self.repo_prefix}_{name}",
                fps=FPS,
                features=features_for(name, images=self.full_images, video=self.video),
                root=self.root / name,
                robot_type=ROBOT_TYPE,
                use_videos=self.video,
            )
        return self.open[name]

    def add_episode(self, name: str, frames) -> None:
        ds = self._get(name)
        n = 0
        for frame in frames:
            ds.add_frame(frame)
            n += 1
        if n:
            with fast_embed():
                ds.save_episode()
            self.counts[name]["episodes"] += 1
            self.counts[name]["frames"] += n

    def finalize(self) -> None:
        errors = []
        for ds in self.open.values():
            try:
                ds.finalize()
            except Exception as e:  # finalize every dataset even if one fails
                errors.append(e)
        self.open.clear()
        if errors:
            raise errors[0]


def write_trajectories(
    root: Path, repo_prefix: str, trajs: Sequence[Trajectory], trajectory_offset: int, frame_offset: int, video: bool
) -> dict:
    """Write kept trajectories (in seed order) into ``root/{nav,pick,place,full}``; returns counts."""
    full_images = any(t.full_images is not None for t in trajs)
    out = DatasetSet(root, repo_prefix, full_images=full_images, video=video)
    try:
        frames = frame_offset
        for k, traj in enumerate(trajs):
            tidx = trajectory_offset + k
            out.add_episode("full", full_frames(traj, tidx, traj.full_images))
            for expert, ep in phase_episodes(traj, tidx, frames):
                out.add_episode(expert, ep)
            frames += traj.steps
    finally:
        out.finalize()
    return out.counts
