"""Replay one episode of an hmer-collect dataset into a Rerun recording.

The episode is read straight from the dataset's parquet files with pyarrow (``meta/info.json``,
``meta/episodes/**.parquet`` and the data file that holds the episode): no torch and no Hugging
Face ``datasets`` cache, so a replay starts in about a second. PNG images stored in the parquet are
decoded with Pillow; camera frames stored as video are not decoded (see ``load_episode``).

A phase dataset (nav, pick, place) carries no ``privileged.*`` ground truth. When the sibling
``full`` dataset of the same run sits next to it (``RUN/full``), the base and cargo poses of each
step are looked up there through the step's ``full_index``; otherwise the scene shows only what the
dataset holds.

Entity layout (the test suite checks these paths):

- ``world/static/<box name>``, ``world/slots/bay_<k>``, ``world/pick_zone``: the warehouse, static;
- ``world/forklift`` (transform) with ``world/forklift/chassis`` and ``world/forklift/forks``;
- ``world/cargo`` (transform) with ``world/cargo/pallet`` and ``world/cargo/bale``;
- ``world/trajectory``: the driven path so far; ``world/lidar``: LiDAR returns in the world frame;
- ``camera/front``: the fork camera image;
- ``plots/state/<name>`` and ``plots/action/<name>``: time series;
- ``events``: the acting expert, segment outcomes and recoveries, logged when they change.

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
)
from hmer_data.envs import layout as L
from hmer_data.keys import ACTION, ACTION_NAMES, EXPERTS, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_STATE

CHASSIS_HALF_HEIGHT = 0.5  # schematic: the datasets do not describe the body's height [m]
PALLET_HALF_HEIGHT = L.PALLET_DECK_Z[1] / 2

# Time series shown by default: from observation.state (whatever subset a dataset stores).
STATE_SERIES = ("fork_height", "v", "omega", "clamp")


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
    features = info["features"]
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
# Logging.
def blueprint() -> Any:
    """The default layout: 3D world, camera, time series and the events log."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="warehouse"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera", name="fork camera"),
                rrb.TimeSeriesView(origin="plots/state", name="state"),
                rrb.TimeSeriesView(origin="plots/action", name="action"),
                rrb.TextLogView(origin="events", name="events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def log_static_scene(rec: Any, layout: L.WarehouseLayout = L.V0_LAYOUT) -> None:
    """Walls, racks, dock and rack blocks as boxes; slots and the pick zone as floor rectangles."""
    import rerun as rr

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for b in layout.static_boxes():
        color = (150, 150, 160) if b.name.startswith("wall") else (200, 120, 60)
        rec.log(f"world/static/{b.name}", rr.Boxes3D(centers=[b.center], half_sizes=[b.half], colors=[color]), static=True)

    def rect(cx: float, cy: float, hx: float, hy: float) -> list[list[float]]:
        z = 0.005
        return [[cx - hx, cy - hy, z], [cx + hx, cy - hy, z], [cx + hx, cy + hy, z], [cx - hx, cy + hy, z], [cx - hx, cy - hy, z]]

    for k in range(layout.n_bays):
        x, y, _ = layout.slot_pose(k)
        rec.log(
            f"world/slots/bay_{k}",
            rr.LineStrips3D(
                [rect(x, y, layout.bay_width / 2, (layout.bay_back_y - layout.bay_front_y) / 2)],
                colors=[(60, 160, 255)],
                labels=[f"bay {k}"],
            ),
            static=True,
        )
    (cx, cy), (hx, hy) = layout.pick_zone_center, layout.pick_zone_half
    rec.log("world/pick_zone", rr.LineStrips3D([rect(cx, cy, hx, hy)], colors=[(255, 210, 0)], labels=["pick zone"]), static=True)
    # Parts of the moving bodies that never change shape: logged once, posed by their transforms.
    x0, x1 = L.CHASSIS_X
    rec.log(
        "world/forklift/chassis",
        rr.Boxes3D(
            centers=[[(x0 + x1) / 2, 0.0, CHASSIS_HALF_HEIGHT]],
            half_sizes=[[(x1 - x0) / 2, L.CHASSIS_HALF_WIDTH, CHASSIS_HALF_HEIGHT]],
            colors=[(240, 180, 0)],
        ),
        static=True,
    )
    rec.log(
        "world/cargo/pallet",
        rr.Boxes3D(centers=[[0.0, 0.0, PALLET_HALF_HEIGHT]], half_sizes=[[*L.PALLET_HALF, PALLET_HALF_HEIGHT]], colors=[(160, 110, 60)]),
        static=True,
    )
    rec.log(
        "world/cargo/bale",
        rr.Boxes3D(centers=[[0.0, 0.0, L.PALLET_DECK_Z[1] + L.BALE_HALF[2]]], half_sizes=[L.BALE_HALF], colors=[(235, 235, 225)]),
        static=True,
    )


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


def log_episode(rec: Any, ep: Episode, lidar_max_range: float | None = None) -> None:
    """Log every frame of ``ep`` on the ``frame`` and ``time`` timelines.

    ``lidar_max_range`` defaults to the env's (beams at max range are no returns and are dropped).
    """
    import rerun as rr
    from PIL import Image

    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.planner.motion import body_to_world, lidar_points_body

    if lidar_max_range is None:
        lidar_max_range = EnvConfig().lidar_max_range

    c = ep.columns
    has_base, has_cargo = PRIV_BASE_POSE in c, PRIV_CARGO_POSE in c
    action_names = ep.names(ACTION) or list(ACTION_NAMES)
    series = [n for n in STATE_SERIES if n in ep.names(OBS_STATE)]
    rec.log(
        "events", rr.TextLog(f"{ep.name} episode {ep.index}: {ep.length} frames at {ep.fps:g} fps; poses: {ep.pose_source}"), static=True
    )
    path: list[list[float]] = []
    prev: dict[str, Any] = {}
    for i in range(ep.length):
        frame = int(c["frame_index"][i])
        rec.set_time("frame", sequence=frame)
        rec.set_time("time", duration=frame / ep.fps)
        if has_base:
            x, y, yaw = (float(v) for v in c[PRIV_BASE_POSE][i])
            rec.log("world/forklift", rr.Transform3D(translation=[x, y, 0.0], rotation=rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)))
            path.append([x, y, 0.02])
            rec.log("world/trajectory", rr.LineStrips3D([path], colors=[(255, 80, 80)], radii=[0.03]))
            h = _state_value(ep, "fork_height", i)
            if h is not None:
                z = L.CARRIAGE_Z0 + h + L.TINE_HALF_THICK
                cx = L.CARRIAGE_X + L.BACKREST_FACE_X + L.TINE_LENGTH / 2
                rec.log(
                    "world/forklift/forks",
                    rr.Boxes3D(
                        centers=[[cx, -L.TINE_Y, z], [cx, L.TINE_Y, z]],
                        half_sizes=[[L.TINE_LENGTH / 2, L.TINE_HALF_WIDTH, L.TINE_HALF_THICK]] * 2,
                        colors=[(90, 90, 90)],
                    ),
                )
            if OBS_LIDAR in c:
                body = lidar_points_body(c[OBS_LIDAR][i], lidar_max_range)
                world = body_to_world((x, y, yaw), body)
                pts = np.column_stack([world, np.full(len(world), L.LIDAR_POS[2])])
                rec.log("world/lidar", rr.Points3D(pts, colors=[(0, 220, 120)], radii=[0.04]))
        if has_cargo:
            px, py, pz, qw, qx, qy, qz = (float(v) for v in c[PRIV_CARGO_POSE][i])  # MuJoCo order: w, x, y, z
            rec.log("world/cargo", rr.Transform3D(translation=[px, py, pz], quaternion=rr.Quaternion(xyzw=[qx, qy, qz, qw])))
        if ep.images is not None and ep.images[i]:
            rec.log("camera/front", rr.Image(np.asarray(Image.open(io.BytesIO(ep.images[i])).convert("RGB"))))
        for name in series:
            rec.log(f"plots/state/{name}", rr.Scalars(_state_value(ep, name, i)))
        if ACTION in c:
            for k, name in enumerate(action_names):
                rec.log(f"plots/action/{name}", rr.Scalars(float(c[ACTION][i, k])))
        for level, text in _events(ep, i, prev):
            rec.log("events", rr.TextLog(text, level=level))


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
