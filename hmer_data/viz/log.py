"""The Rerun entity layout of one forklift episode, shared by the dataset replay and live evaluation.

:class:`EpisodeLogger` logs one step at a time from plain values (poses, LiDAR ranges, named
state and action values, a camera image, event lines), so ``hmer-viz`` (a recorded episode) and
``hmer-eval --rerun`` (an episode as it runs) write the same entities. Every path is relative to
an optional prefix (``""`` for a replay, ``"<method>/seed_<seed>"`` for an evaluation episode):

- ``world/static/<box name>``, ``world/slots/bay_<k>``, ``world/pick_zone``: the warehouse, static;
- ``world/forklift`` (transform) with ``world/forklift/chassis`` and ``world/forklift/forks``;
- ``world/cargo`` (transform) with ``world/cargo/pallet`` and ``world/cargo/bale``;
- ``world/trajectory``: the driven path so far, re-logged as one growing line strip every
  ``trajectory_every`` frames and at the last frame (not every frame: that would make a recording
  grow with the square of the episode's length);
- ``world/planned_path``: the navigator's planned path, logged when it is (re)planned and cleared
  when navigation hands over (live evaluation only; a dataset does not store plans);
- ``world/lidar``: LiDAR returns in the world frame;
- ``camera/front``: the fork camera image (when rendered);
- ``plots/state/<name>`` and ``plots/action/<name>``: time series;
- ``manoeuvre``: the acting expert's manoeuvre (nav, pick), a text log line per step and
  ``plots/manoeuvre/<expert>`` its class index, so a timeline shows which manoeuvre each action came from;
- ``events``: a text log (acting expert, planner events, recoveries, the outcome).

Timelines: ``frame`` (the episode's frame index) and ``time`` (frame / fps, seconds).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from hmer_data.envs import layout as L

CHASSIS_HALF_HEIGHT = 0.5  # schematic: the datasets do not describe the body's height [m]
PALLET_HALF_HEIGHT = L.PALLET_DECK_Z[1] / 2

# Time series shown by default: from observation.state (whatever subset a dataset stores).
STATE_SERIES = ("fork_height", "v", "omega", "clamp")
TRAJECTORY_EVERY = 10  # frames between two logs of the driven path

TRAJECTORY_COLOR = (255, 80, 80)
PLANNED_PATH_COLOR = (60, 120, 255)
LIDAR_COLOR = (0, 220, 120)
LOCALISATION_COLOR = (220, 0, 220)  # where a perturbed localisation believes the forklift is


def join(prefix: str, path: str) -> str:
    """``prefix/path`` (just ``path`` without a prefix)."""
    return f"{prefix.strip('/')}/{path}" if prefix.strip("/") else path


def _episode_views(prefix: str, name: str | None = None) -> Any:
    import rerun.blueprint as rrb

    p = "/" + prefix.strip("/") if prefix.strip("/") else ""
    return rrb.Horizontal(
        rrb.Spatial3DView(origin=f"{p}/world", name="warehouse"),
        rrb.Vertical(
            rrb.Spatial2DView(origin=f"{p}/camera", name="fork camera"),
            rrb.TimeSeriesView(origin=f"{p}/plots/state", name="state"),
            rrb.TimeSeriesView(origin=f"{p}/plots/action", name="action"),
            rrb.TextLogView(origin=f"{p}/events", name="events"),
        ),
        column_shares=[3, 2],
        name=name,
    )


def blueprint(episodes: Sequence[tuple[str, str]] | None = None) -> Any:
    """The default layout: 3D world, camera, time series and the events log.

    ``episodes``: ``(prefix, tab name)`` per episode logged under a prefix, one tab each; None for
    one episode at the root.
    """
    import rerun.blueprint as rrb

    if not episodes:
        return rrb.Blueprint(_episode_views(""), collapse_panels=False)
    return rrb.Blueprint(rrb.Tabs(*(_episode_views(p, name) for p, name in episodes)), collapse_panels=False)


def log_static_scene(rec: Any, prefix: str = "", layout: L.WarehouseLayout = L.V0_LAYOUT) -> None:
    """Walls, racks, dock and rack blocks as boxes; slots and the pick zone as floor rectangles."""
    import rerun as rr

    rec.log(join(prefix, "world"), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for b in layout.static_boxes():
        color = (150, 150, 160) if b.name.startswith("wall") else (200, 120, 60)
        rec.log(join(prefix, f"world/static/{b.name}"), rr.Boxes3D(centers=[b.center], half_sizes=[b.half], colors=[color]), static=True)

    def rect(cx: float, cy: float, hx: float, hy: float) -> list[list[float]]:
        z = 0.005
        return [[cx - hx, cy - hy, z], [cx + hx, cy - hy, z], [cx + hx, cy + hy, z], [cx - hx, cy + hy, z], [cx - hx, cy - hy, z]]

    for k in range(layout.n_bays):
        x, y, _ = layout.slot_pose(k)
        rec.log(
            join(prefix, f"world/slots/bay_{k}"),
            rr.LineStrips3D(
                [rect(x, y, layout.bay_width / 2, (layout.bay_back_y - layout.bay_front_y) / 2)],
                colors=[(60, 160, 255)],
                labels=[f"bay {k}"],
            ),
            static=True,
        )
    (cx, cy), (hx, hy) = layout.pick_zone_center, layout.pick_zone_half
    rec.log(
        join(prefix, "world/pick_zone"), rr.LineStrips3D([rect(cx, cy, hx, hy)], colors=[(255, 210, 0)], labels=["pick zone"]), static=True
    )
    # Parts of the moving bodies that never change shape: logged once, posed by their transforms.
    x0, x1 = L.CHASSIS_X
    rec.log(
        join(prefix, "world/forklift/chassis"),
        rr.Boxes3D(
            centers=[[(x0 + x1) / 2, 0.0, CHASSIS_HALF_HEIGHT]],
            half_sizes=[[(x1 - x0) / 2, L.CHASSIS_HALF_WIDTH, CHASSIS_HALF_HEIGHT]],
            colors=[(240, 180, 0)],
        ),
        static=True,
    )
    rec.log(
        join(prefix, "world/cargo/pallet"),
        rr.Boxes3D(centers=[[0.0, 0.0, PALLET_HALF_HEIGHT]], half_sizes=[[*L.PALLET_HALF, PALLET_HALF_HEIGHT]], colors=[(160, 110, 60)]),
        static=True,
    )
    rec.log(
        join(prefix, "world/cargo/bale"),
        rr.Boxes3D(centers=[[0.0, 0.0, L.PALLET_DECK_Z[1] + L.BALE_HALF[2]]], half_sizes=[L.BALE_HALF], colors=[(235, 235, 225)]),
        static=True,
    )


class EpisodeLogger:
    """Logs the steps of one episode under ``prefix`` (see the module docstring for the layout).

    ``lidar_max_range`` defaults to the env's (beams at max range are no returns and are dropped).
    Call :meth:`step` once per frame, in order, then :meth:`finish`.
    """

    def __init__(
        self,
        rec: Any,
        prefix: str = "",
        fps: float = 10.0,
        lidar_max_range: float | None = None,
        trajectory_every: int = TRAJECTORY_EVERY,
    ):
        if lidar_max_range is None:
            from hmer_data.envs.forklift_env import EnvConfig

            lidar_max_range = EnvConfig().lidar_max_range
        if trajectory_every <= 0:
            raise ValueError(f"trajectory_every must be positive, got {trajectory_every}")
        self.rec, self.prefix, self.fps = rec, prefix, float(fps)
        self.lidar_max_range = float(lidar_max_range)
        self.trajectory_every = trajectory_every
        self.path: list[list[float]] = []
        self.frame: int | None = None
        self._path_logged = 0  # points of the driven path in its last log
        self._planned = False

    def _p(self, path: str) -> str:
        return join(self.prefix, path)

    def _set_time(self, frame: int) -> None:
        self.rec.set_time("frame", sequence=frame)
        self.rec.set_time("time", duration=frame / self.fps)

    def header(self, text: str) -> None:
        """A static first line of the events log (what the episode is)."""
        import rerun as rr

        self.rec.log(self._p("events"), rr.TextLog(text), static=True)

    def events(self, lines: Iterable[tuple[str, str]]) -> None:
        """``(level, text)`` lines into the events log at the current frame."""
        import rerun as rr

        for level, text in lines:
            self.rec.log(self._p("events"), rr.TextLog(text, level=level))

    def step(
        self,
        frame: int,
        *,
        base_pose: Sequence[float] | np.ndarray | None = None,
        cargo_pose: Sequence[float] | np.ndarray | None = None,
        lidar: np.ndarray | None = None,
        state: Mapping[str, float] | None = None,
        action: Mapping[str, float] | None = None,
        image: np.ndarray | None = None,
        events: Iterable[tuple[str, str]] = (),
        manoeuvre: tuple[str, int, str] | None = None,
        localised_pose: Sequence[float] | np.ndarray | None = None,
    ) -> None:
        """Log frame ``frame``.

        ``base_pose`` is (x, y, yaw), ``cargo_pose`` (x, y, z, qw, qx, qy, qz: MuJoCo's quaternion
        order), ``lidar`` the scan's ranges, ``state`` and ``action`` named values, ``image`` RGB,
        ``manoeuvre`` (expert, class index, class name) of the step's decision, ``localised_pose``
        (x, y, yaw) where a perturbed localisation puts the forklift (an arrow, and its error).
        """
        import rerun as rr

        from hmer_data.planner.motion import body_to_world, lidar_points_body

        self.frame = int(frame)
        self._set_time(self.frame)
        state = state or {}
        if base_pose is not None:
            x, y, yaw = (float(v) for v in base_pose)
            self.rec.log(
                self._p("world/forklift"),
                rr.Transform3D(translation=[x, y, 0.0], rotation=rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)),
            )
            self.path.append([x, y, 0.02])
            if len(self.path) % self.trajectory_every == 0:
                self._log_trajectory()
            if "fork_height" in state:
                z = L.CARRIAGE_Z0 + float(state["fork_height"]) + L.TINE_HALF_THICK
                cx = L.CARRIAGE_X + L.BACKREST_FACE_X + L.TINE_LENGTH / 2
                self.rec.log(
                    self._p("world/forklift/forks"),
                    rr.Boxes3D(
                        centers=[[cx, -L.TINE_Y, z], [cx, L.TINE_Y, z]],
                        half_sizes=[[L.TINE_LENGTH / 2, L.TINE_HALF_WIDTH, L.TINE_HALF_THICK]] * 2,
                        colors=[(90, 90, 90)],
                    ),
                )
            if lidar is not None:
                world = body_to_world((x, y, yaw), lidar_points_body(np.asarray(lidar), self.lidar_max_range))
                pts = np.column_stack([world, np.full(len(world), L.LIDAR_POS[2])])
                self.rec.log(self._p("world/lidar"), rr.Points3D(pts, colors=[LIDAR_COLOR], radii=[0.04]))
        if localised_pose is not None:
            lx, ly, lyaw = (float(v) for v in localised_pose)
            self.rec.log(
                self._p("world/localisation"),
                rr.Arrows3D(
                    origins=[[lx, ly, 0.1]], vectors=[[1.5 * math.cos(lyaw), 1.5 * math.sin(lyaw), 0.0]], colors=[LOCALISATION_COLOR]
                ),
            )
            if base_pose is not None:
                self.rec.log(
                    self._p("plots/localisation_error_m"), rr.Scalars(math.hypot(lx - float(base_pose[0]), ly - float(base_pose[1])))
                )
        if cargo_pose is not None:
            px, py, pz, qw, qx, qy, qz = (float(v) for v in cargo_pose)
            self.rec.log(self._p("world/cargo"), rr.Transform3D(translation=[px, py, pz], quaternion=rr.Quaternion(xyzw=[qx, qy, qz, qw])))
        if image is not None:
            self.rec.log(self._p("camera/front"), rr.Image(np.asarray(image)))
        for name in STATE_SERIES:
            if name in state:
                self.rec.log(self._p(f"plots/state/{name}"), rr.Scalars(float(state[name])))
        for name, value in (action or {}).items():
            self.rec.log(self._p(f"plots/action/{name}"), rr.Scalars(float(value)))
        if manoeuvre is not None:
            expert, k, name = manoeuvre
            self.rec.log(self._p("manoeuvre"), rr.TextLog(f"{expert}: {name}", level="INFO"))
            self.rec.log(self._p(f"plots/manoeuvre/{expert}"), rr.Scalars(float(k)))
        self.events(events)

    def _log_trajectory(self) -> None:
        import rerun as rr

        self.rec.log(self._p("world/trajectory"), rr.LineStrips3D([self.path], colors=[TRAJECTORY_COLOR], radii=[0.03]))
        self._path_logged = len(self.path)

    def planned_path(self, xy: np.ndarray | None) -> None:
        """Log a newly planned path ((N, 2) world points) at the current frame; None clears it."""
        import rerun as rr

        if xy is None:
            if self._planned:
                self.rec.log(self._p("world/planned_path"), rr.Clear(recursive=False))
                self._planned = False
            return
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        pts = np.column_stack([xy, np.full(len(xy), 0.04)])
        self.rec.log(self._p("world/planned_path"), rr.LineStrips3D([pts], colors=[PLANNED_PATH_COLOR], radii=[0.025]))
        self._planned = True

    def finish(self, events: Iterable[tuple[str, str]] = ()) -> None:
        """At the last logged frame: the complete driven path and closing event lines."""
        if self.frame is None:
            return
        self._set_time(self.frame)
        if len(self.path) > self._path_logged:
            self._log_trajectory()
        self.events(events)
