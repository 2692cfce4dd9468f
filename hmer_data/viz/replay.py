"""Replay one episode of an hmer-collect dataset into a Rerun recording.

The episode is read straight from the dataset's parquet files with pyarrow (``meta/info.json``,
``meta/episodes/**.parquet`` and the data file that holds the episode): no torch and no Hugging
Face ``datasets`` cache, so a replay starts in about a second. PNG images stored in the parquet are
decoded with Pillow; camera frames stored as video are not decoded (see ``load_episode``).

A phase dataset (nav, pick, place) carries no ``privileged.*`` ground truth. When the sibling
``full`` dataset of the same run sits next to it (``RUN/full``), the base and cargo poses of each
step are looked up there through the step's ``full_index``; otherwise the scene shows only what the
dataset holds.

The entity layout is the one of ``hmer_data/viz/log.py`` (``world/...``, ``camera/front``,
``plots/state/*``, ``plots/action/*``, ``events``), at the root of the recording; ``events`` holds the
acting expert, segment outcomes, planner states and recoveries, logged when they change.

Timelines: ``frame`` (the episode's frame index) and ``time`` (frame / fps, seconds).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hmer_data.collect.features import (
    EXPERT_INDEX,
    FSM_STATE,
    FSM_STATES,
    FULL_INDEX,
    PRIV_BASE_POSE,
    PRIV_CARGO_POSE,
    RECOVERY,
    SEGMENT_INDEX,
    SEGMENT_OUTCOME,
    SEGMENT_OUTCOMES,
    with_packed_features,
)
from hmer_data.dataset_io import unpack_record_fields
from hmer_data.keys import ACTION, ACTION_NAMES, EXPERTS, MANOEUVRE, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_STATE
from hmer_data.viz.log import STATE_SERIES, TRAJECTORY_EVERY, EpisodeLogger, blueprint, log_static_scene


class VizError(Exception):
    """Bad input to a replay (missing dataset, missing episode): reported as a one-line error."""


@dataclass
class Episode:
    """One episode's columns as numpy arrays (one row per frame) and the dataset's metadata."""

    root: Path
    name: str
    index: int
    fps: float
    features: dict[str, dict[str, Any]]
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    images: list[bytes | None] | None = None
    pose_source: str = "none"  # "dataset", "full" (joined through full_index) or "none"

    @property
    def length(self) -> int:
        """Number of frames."""
        return len(self.columns["frame_index"])

    def names(self, key: str) -> list[str]:
        """The component names of a vector feature (``[]`` if it has none)."""
        return list(self.features.get(key, {}).get("names") or [])


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobot v3.0 dataset, with a clear error for anything else."""
    info_path = root / "meta" / "info.json"
    if not root.is_dir():
        raise VizError(f"dataset folder {root} does not exist")
    if not info_path.is_file():
        raise VizError(f"{root} is not a LeRobot dataset (no meta/info.json); pass RUN/full, RUN/nav, RUN/pick or RUN/place")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise VizError(f"cannot read {info_path}: {e}") from e
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise VizError(f"{root} is a LeRobot {info.get('codebase_version')!r} dataset; only v3.0 is supported")
    return info


def _episode_row(root: Path, episode: int, total: int) -> dict[str, Any]:
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        t = pq.read_table(f, columns=["episode_index", "length", "data/chunk_index", "data/file_index"])
        t = t.filter(pc.equal(t["episode_index"], episode))
        if t.num_rows:
            return t.to_pylist()[0]
    raise VizError(f"episode {episode} is not in {root} (it has {total} episodes: 0..{total - 1})")


def _to_numpy(col: Any) -> np.ndarray:
    import pyarrow as pa

    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


def load_episode(root: Path, episode: int) -> Episode:
    """Read episode ``episode`` of the dataset at ``root`` (one of a run's nav, pick, place, full).

    Vector features become (T, D) arrays, scalars (T,) arrays. PNG images are kept as bytes (decoded
    when logged). Video-encoded images are left out (``images`` stays None).
    """
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    root = Path(root)
    info = read_info(root)
    total = int(info.get("total_episodes", 0))
    if episode < 0:
        raise VizError(f"--episode must be >= 0, got {episode}")
    row = _episode_row(root, episode, total)
    data_file = root / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    if not data_file.is_file():
        raise VizError(f"data file {data_file} of episode {episode} is missing")
    table = pq.read_table(data_file)
    table = table.filter(pc.equal(table["episode_index"], episode)).sort_by("frame_index")
    table = unpack_record_fields(table, info["features"])  # the scans etc. a phase dataset keeps inside its environment state
    features = with_packed_features(info["features"])
    ep = Episode(root=root, name=root.name, index=episode, fps=float(info.get("fps", 10)), features=features)
    for key in table.column_names:
        if features.get(key, {}).get("dtype") in ("image", "video"):
            continue
        ep.columns[key] = _to_numpy(table[key])
    if features.get(OBS_IMAGE_FRONT, {}).get("dtype") == "image" and OBS_IMAGE_FRONT in table.column_names:
        ep.images = [(v or {}).get("bytes") for v in table[OBS_IMAGE_FRONT].to_pylist()]
    if PRIV_BASE_POSE in ep.columns:
        ep.pose_source = "dataset"
    elif FULL_INDEX in ep.columns:
        _join_full(ep)
    return ep


def _join_full(ep: Episode) -> None:
    """Fill ``privileged.*`` of a phase episode from the run's ``full`` dataset, if it is there."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    full = ep.root.parent / "full"
    if not (full / "meta" / "info.json").is_file():
        return
    want = pa.array(ep.columns[FULL_INDEX].astype(np.int64))
    found: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for f in sorted((full / "data").glob("*/*.parquet")):
        names = pq.read_schema(f).names
        if PRIV_BASE_POSE not in names or PRIV_CARGO_POSE not in names:
            return
        t = pq.read_table(f, columns=["index", PRIV_BASE_POSE, PRIV_CARGO_POSE])
        t = t.filter(pc.is_in(t["index"], value_set=want))
        if t.num_rows:
            idx, base, cargo = _to_numpy(t["index"]), _to_numpy(t[PRIV_BASE_POSE]), _to_numpy(t[PRIV_CARGO_POSE])
            found.update({int(i): (base[k], cargo[k]) for k, i in enumerate(idx)})
    if not all(int(i) in found for i in ep.columns[FULL_INDEX]):
        return
    ep.columns[PRIV_BASE_POSE] = np.stack([found[int(i)][0] for i in ep.columns[FULL_INDEX]])
    ep.columns[PRIV_CARGO_POSE] = np.stack([found[int(i)][1] for i in ep.columns[FULL_INDEX]])
    ep.pose_source = "full"


# ---------------------------------------------------------------------------------------------
# Logging (the entities themselves: hmer_data/viz/log.py).
def _state_value(ep: Episode, name: str, i: int) -> float | None:
    names = ep.names(OBS_STATE)
    if OBS_STATE not in ep.columns or name not in names:
        return None
    return float(ep.columns[OBS_STATE][i, names.index(name)])


def _events(ep: Episode, i: int, prev: dict[str, Any]) -> list[tuple[str, str]]:
    """(level, text) lines for what changed at frame ``i``: expert, segment, FSM state, recovery."""
    c, out = ep.columns, []
    expert = int(c[EXPERT_INDEX][i]) if EXPERT_INDEX in c else None
    segment = int(c[SEGMENT_INDEX][i]) if SEGMENT_INDEX in c else None
    if (expert, segment) != (prev.get("expert"), prev.get("segment")):
        name = EXPERTS[expert] if expert is not None and 0 <= expert < len(EXPERTS) else "?"
        text = f"expert {name}"
        if segment is not None:
            text += f", segment {segment}"
        if SEGMENT_OUTCOME in c:
            o = int(c[SEGMENT_OUTCOME][i])
            text += f" (outcome: {SEGMENT_OUTCOMES[o] if 0 <= o < len(SEGMENT_OUTCOMES) else o})"
        out.append(("INFO", text))
    if FSM_STATE in c:
        s = int(c[FSM_STATE][i])
        if s != prev.get("fsm"):
            out.append(("DEBUG", f"planner state {FSM_STATES[s] if 0 <= s < len(FSM_STATES) else s}"))
        prev["fsm"] = s
    if RECOVERY in c:
        r = bool(c[RECOVERY][i])
        if r != prev.get("recovery", False):
            out.append(("WARN", "recovery motion starts" if r else "recovery motion ends"))
        prev["recovery"] = r
    prev["expert"], prev["segment"] = expert, segment
    return out


def _manoeuvre(ep: Episode, i: int) -> tuple[str, int, str] | None:
    """(expert, class index, name) of frame ``i``'s manoeuvre, where the dataset stores one."""
    if MANOEUVRE not in ep.columns:
        return None
    k, names = int(np.asarray(ep.columns[MANOEUVRE][i]).reshape(-1)[0]), ep.names(MANOEUVRE)
    if not 0 <= k < len(names):  # NO_MANOEUVRE: a recovery motion of the planner
        return None
    e = int(ep.columns[EXPERT_INDEX][i]) if EXPERT_INDEX in ep.columns else -1
    return (EXPERTS[e] if 0 <= e < len(EXPERTS) else ep.name), k, names[k]


def log_episode(rec: Any, ep: Episode, lidar_max_range: float | None = None, trajectory_every: int = TRAJECTORY_EVERY) -> None:
    """Log every frame of ``ep`` on the ``frame`` and ``time`` timelines.

    ``lidar_max_range`` defaults to the env's (beams at max range are no returns and are dropped).
    """
    from PIL import Image

    c = ep.columns
    log = EpisodeLogger(rec, fps=ep.fps, lidar_max_range=lidar_max_range, trajectory_every=trajectory_every)
    action_names = ep.names(ACTION) or list(ACTION_NAMES)
    state_names = [n for n in STATE_SERIES if n in ep.names(OBS_STATE)] if OBS_STATE in c else []
    log.header(f"{ep.name} episode {ep.index}: {ep.length} frames at {ep.fps:g} fps; poses: {ep.pose_source}")
    prev: dict[str, Any] = {}
    for i in range(ep.length):
        image = None
        if ep.images is not None and ep.images[i]:
            image = np.asarray(Image.open(io.BytesIO(ep.images[i])).convert("RGB"))
        log.step(
            int(c["frame_index"][i]),
            base_pose=c[PRIV_BASE_POSE][i] if PRIV_BASE_POSE in c else None,
            cargo_pose=c[PRIV_CARGO_POSE][i] if PRIV_CARGO_POSE in c else None,
            lidar=c[OBS_LIDAR][i] if OBS_LIDAR in c else None,
            state={n: _state_value(ep, n, i) for n in state_names},
            action={n: float(c[ACTION][i, k]) for k, n in enumerate(action_names)} if ACTION in c else None,
            image=image,
            events=_events(ep, i, prev),
            manoeuvre=_manoeuvre(ep, i),
        )
    log.finish()


def replay(dataset: Path, episode: int, save: Path | None = None, spawn: bool = True) -> Path | None:
    """Replay ``episode`` of ``dataset`` into ``save`` (an .rrd file) or a spawned viewer.

    Returns the written file, or None when streamed to a viewer. Raises ``VizError`` on bad input.
    """
    import os
    import shutil

    import rerun as rr

    ep = load_episode(Path(dataset), episode)
    if save is None:
        if not spawn:
            raise VizError("nothing to do: pass --save=FILE.rrd or allow spawning a viewer")
        headless = os.name == "posix" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        if headless or shutil.which("rerun") is None:
            raise VizError(
                "no viewer can open here (no display or no `rerun` executable); use --save=FILE.rrd and open it with `rerun FILE.rrd`"
            )
    rec = rr.RecordingStream(application_id="hmer_viz", recording_id=f"{ep.name}_episode_{episode}")
    bp = blueprint()
    if save is not None:
        save = Path(save)
        save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(save, default_blueprint=bp)
    else:
        rec.spawn(default_blueprint=bp)
    log_static_scene(rec)
    log_episode(rec, ep)
    rec.flush()
    rec.disconnect()
    return save
