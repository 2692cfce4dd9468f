"""Write recorded trajectories as LeRobot v3.0 datasets: one shard's nav, pick, place and full."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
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
from hmer_data.collect.table_writer import TableDataset
from hmer_data.collect.upstream import fast_embed
from hmer_data.keys import ACTION, EXPERTS, MANOEUVRE, MANOEUVRES, OBS_ENV_STATE, OBS_IMAGE_FRONT, Expert
from hmer_data.progress import quiet_library_bars
from hmer_data.records import ENV_STATE_KEYS, environment_states

logger = logging.getLogger(__name__)


def _attempts(traj: Trajectory, start: int, stop: int) -> np.ndarray:
    """Per step of a segment: how many recovery motions ended earlier in the segment."""
    rec = traj.recovery[start:stop]
    ended = np.zeros(len(rec), dtype=np.int64)
    ended[1:] = rec[:-1] & ~rec[1:]
    return np.cumsum(ended)


def frame_tags(traj: Trajectory, trajectory_index: int) -> dict[str, np.ndarray]:
    """The tags of every step of a trajectory (segment index, outcome, attempt, ...), one row per step."""
    T = traj.steps
    segment, outcome, attempt = (np.zeros(T, dtype=np.int64) for _ in range(3))
    for k, seg in enumerate(traj.segments):
        segment[seg.start : seg.stop] = k
        outcome[seg.start : seg.stop] = seg.outcome
        attempt[seg.start : seg.stop] = _attempts(traj, seg.start, seg.stop)
    return {
        TRAJECTORY_INDEX: np.full(T, trajectory_index, dtype=np.int64),
        SEED: np.full(T, traj.seed, dtype=np.int64),
        EXPERT_INDEX: traj.expert.astype(np.int64),
        SEGMENT_INDEX: segment,
        SEGMENT_OUTCOME: outcome,
        RECOVERY: traj.recovery.astype(bool),
        ATTEMPT: attempt,
        FSM_STATE: traj.fsm_state.astype(np.int64),
        TRAJECTORY_SUCCESS: np.full(T, bool(traj.success)),
        RESET_TASK: np.full(T, RESET_TASKS.index(traj.reset_task), dtype=np.int64),
    }


def _last(n: int) -> np.ndarray:
    done = np.zeros(n, dtype=bool)
    done[-1:] = True
    return done


def full_columns(traj: Trajectory, trajectory_index: int, images: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The ``full`` dataset's episode of one trajectory, as columns (one row per step)."""
    cols: dict[str, np.ndarray] = {k: traj.obs[k] for k in LOW_DIM_OBS}
    if images is not None:
        cols[OBS_IMAGE_FRONT] = images
    cols.update(
        {
            ACTION: traj.action,
            NEXT_REWARD: traj.reward,
            NEXT_EXPERT_REWARDS: traj.expert_rewards,
            NEXT_DONE: _last(traj.steps),
            NEXT_SUCCESS: traj.next_success,
            **frame_tags(traj, trajectory_index),
            IMAGE_RENDERED: traj.image_rendered,
            PRIV_BASE_POSE: traj.base_pose,
            PRIV_CARGO_POSE: traj.cargo_pose,
        }
    )
    return cols


def phase_episodes(traj: Trajectory, trajectory_index: int, frame_offset: int):
    """``(expert, columns)`` for each expert segment: one phase-dataset episode each."""
    tags = frame_tags(traj, trajectory_index)
    e_col = EXPERTS.index
    for seg in traj.segments:
        expert = Expert(seg.expert)
        rows = range(seg.start, seg.stop)
        n = len(rows)
        record = {k: np.stack([traj.inputs[t][k] for t in rows]) for k in traj.inputs[seg.start]}
        # The fields of ENV_STATE_KEYS are stored once, inside the environment state.
        cols: dict[str, np.ndarray] = {k: v for k, v in record.items() if k not in ENV_STATE_KEYS[expert]}
        cols[OBS_ENV_STATE] = environment_states(expert, record)
        if expert == Expert.PICK:
            cols[IMAGE_RENDERED] = traj.image_rendered[seg.start : seg.stop]
        if MANOEUVRES[expert]:
            cols[MANOEUVRE] = traj.manoeuvre[seg.start : seg.stop]
        done = _last(n)
        cols.update(
            {
                ACTION: traj.action[seg.start : seg.stop],
                NEXT_REWARD: traj.expert_rewards[seg.start : seg.stop, e_col(seg.expert)],
                NEXT_DONE: done,
                NEXT_SUCCESS: done & (seg.outcome == OUTCOME_COMPLETED),
                **{k: v[seg.start : seg.stop] for k, v in tags.items()},
                FULL_INDEX: np.arange(frame_offset + seg.start, frame_offset + seg.stop, dtype=np.int64),
                FULL_FRAME_INDEX: np.arange(seg.start, seg.stop, dtype=np.int64),
            }
        )
        yield seg.expert, cols


def _frames(columns: dict[str, np.ndarray], features: dict[str, dict], task: str):
    """The ``add_frame`` dicts of an episode's columns (LeRobot's own writer takes one frame at a time)."""
    n = len(next(iter(columns.values())))
    for t in range(n):
        frame: dict[str, Any] = {}
        for k, v in columns.items():
            ft = features[k]
            frame[k] = v[t] if ft["dtype"] in ("image", "video") else np.asarray(v[t], dtype=ft["dtype"]).reshape(tuple(ft["shape"]))
        frame["task"] = task
        yield frame


WRITERS = ("tables", "lerobot")
"""``tables``: whole episodes as Arrow tables (``table_writer``), the default; ``lerobot``: LeRobot's
own ``add_frame``/``save_episode``, frame by frame (the reference the tests compare with; videos)."""


def numbered_in_run(writer: str, video: bool, offsets: Mapping[str, tuple[int, int]] | None) -> bool:
    """Whether a shard written so numbers its rows (``episode_index``, ``index``) where they begin in the run.

    Only the table writer takes offsets; LeRobot's writer (also every dataset with videos) numbers
    each dataset from 0, and the merge then rewrites the shard's files with the run's numbers.
    """
    return writer == "tables" and not video and offsets is not None


class DatasetSet:
    """The four datasets of one shard (or of a re-render), created lazily and always finalized."""

    def __init__(
        self,
        root: Path,
        repo_prefix: str,
        full_images: bool,
        video: bool,
        writer: str = "tables",
        offsets: Mapping[str, tuple[int, int]] | None = None,
    ):
        """The datasets of ``root``, each opened at its first episode.

        ``offsets``: ``{dataset: (episode_offset, frame_offset)}`` to number the rows from (see
        :func:`numbered_in_run`).
        """
        if writer not in WRITERS:
            raise ValueError(f"writer must be one of {WRITERS}, got {writer!r}")
        quiet_library_bars()
        self.root, self.repo_prefix = root, repo_prefix
        self.full_images, self.video = full_images, video
        self.writer = "lerobot" if video else writer
        self.offsets = dict(offsets or {}) if numbered_in_run(writer, video, offsets) else {}
        self.open: dict[str, Any] = {}
        self.counts = {name: {"episodes": 0, "frames": 0} for name in (*PHASES, "full")}

    def _get(self, name: str):
        if name not in self.open:
            features = features_for(name, images=self.full_images, video=self.video)
            repo_id = f"{self.repo_prefix}_{name}"
            if self.writer == "tables":
                episodes, frames = self.offsets.get(name, (0, 0))
                self.open[name] = TableDataset(self.root / name, repo_id, FPS, features, ROBOT_TYPE, episode_offset=episodes, frame_offset=frames)
            else:
                from lerobot.datasets.lerobot_dataset import LeRobotDataset

                self.open[name] = LeRobotDataset.create(
                    repo_id=repo_id, fps=FPS, features=features, root=self.root / name, robot_type=ROBOT_TYPE, use_videos=self.video
                )
        return self.open[name]

    def add_episode(self, name: str, columns: dict[str, np.ndarray]) -> None:
        task = TASK_STRINGS[name]
        ds = self._get(name)
        if self.writer == "tables":
            n = ds.add_episode(columns, task)
        else:
            n = 0
            for frame in _frames(columns, ds.meta.features, task):
                ds.add_frame(frame)
                n += 1
            if n:
                with fast_embed():
                    ds.save_episode()
        if n:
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
    root: Path,
    repo_prefix: str,
    trajs: Sequence[Trajectory],
    trajectory_offset: int,
    frame_offset: int,
    video: bool,
    writer: str = "tables",
    offsets: Mapping[str, tuple[int, int]] | None = None,
) -> dict:
    """Write kept trajectories (in seed order) into ``root/{nav,pick,place,full}``; returns counts.

    ``offsets``: ``{dataset: (episode_offset, frame_offset)}`` where the rows begin in the run (see
    :func:`numbered_in_run`).
    """
    full_images = any(t.full_images is not None for t in trajs)
    out = DatasetSet(root, repo_prefix, full_images=full_images, video=video, writer=writer, offsets=offsets)
    try:
        frames = frame_offset
        for k, traj in enumerate(trajs):
            tidx = trajectory_offset + k
            out.add_episode("full", full_columns(traj, tidx, traj.full_images))
            for expert, ep in phase_episodes(traj, tidx, frames):
                out.add_episode(expert, ep)
            frames += traj.steps
    finally:
        out.finalize()
    return out.counts
