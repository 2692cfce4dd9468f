"""The observation pipeline: what each expert acts on, one record per step, for both controllers.

Sensors -> perception -> memory, run identically whether the rule-based or the learned controller
acts. Its output (the *record*) is exactly what the expert's phase dataset stores, and each
controller is a function of the record alone (``hmer_data.planner.demonstrator``): that makes
behavioural cloning well-posed and lets the demonstrator label any state a learner reaches.

The pipelines may read what a real forklift has (the static map, its localised pose, its sensors)
and keep memory that a perception stack would keep: a filtered value, the planner's global path,
distance travelled since an observable event. They never keep a controller's own decision state
(its phase, attempt counters).

- nav: the raw scan, the scan without returns from the static map (``lidar_dynamic``: moving
  obstacles) and the gaps to them where the navigator would meet them (``obstacles``), the planner's A* path ahead and its goal in the truck's frame, the map's clearance
  around the truck, the env's goal vector and the ego state. The path is planned on the static map
  from the localised pose, kept while the truck follows it, re-planned when it strays, and
  re-planned around a standing obstacle after the truck has stood ``replan_after_s`` in front of it.
- place: the raw and the low-pass filtered pose error of the load, the ego state, and the distance
  backed out since the clamp opened.
- pick: the fork camera image, the perceived pallet relative to the seated pose (camera bearing +
  LiDAR face fit, averaged on the map) with the LiDAR's range to the face, and the ego state.

The manoeuvre (nav: drive, turn, creep, align; pick: search, approach, back up, turn, insert, seat,
lift) is the expert's decision, not the pipeline's. The nav and pick records carry only the
*previous* step's manoeuvre (``previous_manoeuvre``), which the acting controller hands back after
each decision (``decided``): the demonstrator's own while it demonstrates, a learner's own while it
acts, the expert's first manoeuvre after each ``reset`` (a hand-over).

Every record value is float32 (images uint8), as the datasets store it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.envs.geometry import to_frame, wrap_angle
from hmer_data.envs.layout import V0_LAYOUT, Pose2D, WarehouseLayout
from hmer_data.keys import (
    IMAGE_SHAPE,
    LOCALISATION_POSE,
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
    PATH_AHEAD_M,
    PATH_NAMES,
    PICK_MANOEUVRES,
    POSE_ERROR_NAMES,
    STATE_NAMES,
    Expert,
    index,
)
from hmer_data.planner import motion, nav, pick
from hmer_data.planner.grid import OccupancyGrid, simplify

_V = index(STATE_NAMES, "v")
_OMEGA = index(STATE_NAMES, "omega")
_LOAD = index(STATE_NAMES, "load_kg")
_VALID = index(POSE_ERROR_NAMES, "valid")
_CLAMP = index(STATE_NAMES, "clamp")

class Pipeline(Protocol):
    expert: Expert

    def reset(self, goal: Pose2D | None) -> None: ...

    def update(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def decided(self, manoeuvre: int) -> None: ...


def _f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


class PreviousManoeuvre:
    """The controller's last manoeuvre, fed back into the next record (``observation.previous_manoeuvre``).

    Memory of the controller's output, not a decision: the pipeline never chooses it. After a reset
    (a hand-over) it is the expert's first manoeuvre, ``initial``.
    """

    def __init__(self, n: int, initial: int):
        self.eye = np.eye(n, dtype=np.float32)
        self.initial = self.previous = initial

    def reset(self) -> None:
        self.previous = self.initial

    def decided(self, manoeuvre: int) -> None:
        if not 0 <= manoeuvre < len(self.eye):
            raise ValueError(f"manoeuvre {manoeuvre} is not one of 0..{len(self.eye) - 1}")
        self.previous = int(manoeuvre)

    def one_hot(self) -> np.ndarray:
        return self.eye[self.previous].copy()


# -- navigation ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NavPipelineConfig:
    """The planner's side of navigation: path planning and the moving-obstacle view."""

    min_clearance: float = 0.9  # A*: axle never closer than this to the static map [m]
    pref_clearance: float = 2.2  # and penalised closer than this
    static_tol: float = 0.3  # returns this close to the static map are the map, not obstacles
    replan_off_path_m: float = 0.8  # re-plan when the axle is this far from the path
    stand_speed: float = 0.05  # [m/s, rad/s] below both the truck stands
    stand_near_m: float = 3.5  # ...in front of an obstacle when a dynamic return is this close
    replan_after_s: float = 6.0  # standing this long makes the obstacle part of the map
    room_probe_m: float = 0.6  # clearance is also read this far ahead of and behind the axle


class NavPipeline:
    """Record of the navigation expert (module docstring)."""

    expert = Expert.NAV

    def __init__(self, env_cfg: EnvConfig, layout: WarehouseLayout = V0_LAYOUT, cfg: NavPipelineConfig | None = None):
        self.env_cfg, self.layout = env_cfg, layout
        self.cfg = cfg or NavPipelineConfig()
        self.grid = OccupancyGrid(layout, resolution=0.2)
        self.dt = 1.0 / env_cfg.control_hz
        self.planned_paths: list[np.ndarray] = []
        self.events: list[str] = []
        self.manoeuvre = PreviousManoeuvre(len(NAV_MANOEUVRES), nav.DRIVE)
        self.reset(None)

    def reset(self, goal: Pose2D | None) -> None:
        self.goal = goal
        self.path: np.ndarray | None = None
        self.no_path = False
        self.standing = 0.0
        self.manoeuvre.reset()
        self.grid.clear_blocked()

    def decided(self, manoeuvre: int) -> None:
        self.manoeuvre.decided(manoeuvre)

    def dynamic_mask(self, pose: Pose2D, ranges: np.ndarray, loaded: bool) -> np.ndarray:
        """Beams whose return is not the static map (nor, while unloaded, the cargo in the pick zone)."""
        hit = ranges < self.env_cfg.lidar_max_range - 1e-3
        mask = np.zeros(len(ranges), dtype=bool)
        if not hit.any():
            return mask
        world = motion.body_to_world(pose, motion.lidar_points_body(ranges, self.env_cfg.lidar_max_range))
        keep = ~self.grid.is_static(world, self.cfg.static_tol)
        if not loaded:
            cx, cy = self.layout.pick_zone_center
            hx, hy = self.layout.pick_zone_half
            keep &= ~((np.abs(world[:, 0] - cx) < hx + 0.5) & (np.abs(world[:, 1] - cy) < hy + 0.5))
        mask[np.flatnonzero(hit)[keep]] = True
        return mask

    def _plan(self, axle, goal_axle, fallback: np.ndarray | None = None) -> None:
        """Plan from the axle; on failure keep ``fallback`` (the path being followed), else report no path."""
        c = self.cfg
        for min_clear in (c.min_clearance, c.min_clearance * 0.75):
            path = self.grid.astar(axle, goal_axle, min_clear, c.pref_clearance)
            if path is not None:
                self.path = simplify(path, spacing=0.25)
                self.path[-1] = goal_axle
                self.planned_paths.append(self.path.copy())
                return
        self.path, self.no_path = fallback, fallback is None

    def _follow(self, axle, goal_axle) -> None:
        """Drop the part of the path behind the truck; re-plan if the truck has left it."""
        assert self.path is not None
        d = np.hypot(self.path[:, 0] - axle[0], self.path[:, 1] - axle[1])
        i = int(np.argmin(d))
        self.path = self.path[i:]
        if d[i] > self.cfg.replan_off_path_m:
            self._plan(axle, goal_axle, fallback=self.path)

    def _ahead(self, axle, goal_axle, yaw: float) -> np.ndarray:
        """The path points PATH_AHEAD_M away from the axle (the goal when the path ends sooner), axle frame."""
        out = np.zeros(len(PATH_NAMES), dtype=np.float64)
        if self.path is None:
            return out
        dist = np.hypot(self.path[:, 0] - axle[0], self.path[:, 1] - axle[1])
        frame = (axle[0], axle[1], yaw)
        for k, reach in enumerate(PATH_AHEAD_M):
            far = np.flatnonzero(dist >= reach)
            px, py = (float(self.path[far[0], 0]), float(self.path[far[0], 1])) if len(far) else goal_axle
            out[2 * k : 2 * k + 2] = to_frame(frame, px, py)
        out[-1] = 1.0
        return out

    def update(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        assert self.goal is not None, "reset(goal) first"
        c = self.cfg
        pose: Pose2D = tuple(float(v) for v in obs[LOCALISATION_POSE])  # type: ignore[assignment]
        state, ranges = obs[OBS_STATE], obs[OBS_LIDAR]
        axle = motion.axle_of(pose)
        goal_axle = motion.axle_of(self.goal)
        dyn = self.dynamic_mask(pose, ranges, float(state[_LOAD]) > 50.0)
        dynamic = np.where(dyn, ranges, np.float32(self.env_cfg.lidar_max_range)).astype(np.float32)

        # Standing in front of a moving obstacle for long: block it into the map and plan around it.
        pts = motion.lidar_points_body(dynamic, self.env_cfg.lidar_max_range)
        near = len(pts) and bool(np.any(np.hypot(pts[:, 0] - motion.DRIVE_AXLE_X, pts[:, 1]) < c.stand_near_m))
        if near and abs(float(state[_V])) < c.stand_speed and abs(float(state[_OMEGA])) < c.stand_speed:
            self.standing += self.dt
        else:
            self.standing = 0.0
        if self.standing > c.replan_after_s:
            self.events.append("replan")
            self.grid.set_blocked(motion.body_to_world(pose, pts), radius=0.6)
            self.path, self.standing = None, 0.0

        if self.path is not None:
            self._follow(axle, goal_axle)
        if self.path is None and not self.no_path:
            self._plan(axle, goal_axle)
        gx, gy = to_frame((axle[0], axle[1], pose[2]), *goal_axle)
        dyaw = wrap_angle(self.goal[2] - pose[2])
        cy, sy = math.cos(pose[2]), math.sin(pose[2])
        r = c.room_probe_m
        clearance = (
            self.grid.clearance_at(*axle),
            self.grid.clearance_at(axle[0] + r * cy, axle[1] + r * sy),
            self.grid.clearance_at(axle[0] - r * cy, axle[1] - r * sy),
        )
        record = {
            OBS_LIDAR: _f32(ranges),
            OBS_LIDAR_DYNAMIC: dynamic,
            OBS_PATH: _f32(self._ahead(axle, goal_axle, pose[2])),
            OBS_NAV_GOAL: _f32((gx, gy, math.sin(dyaw), math.cos(dyaw))),
            OBS_CLEARANCE: _f32(clearance),
            OBS_OBSTACLES: _f32(nav.obstacle_gaps(pts, self.env_cfg)),
            OBS_PREV_MANOEUVRE: self.manoeuvre.one_hot(),
            OBS_GOAL: _f32(obs[OBS_GOAL]),
            OBS_STATE: _f32(state),
        }
        return record


# -- placing -----------------------------------------------------------------------------------------
class PlacePipeline:
    """Record of the placing expert (module docstring)."""

    expert = Expert.PLACE
    FILTER_GAIN = 0.4  # weight of a new perceived pose error in the low-pass filter

    def __init__(self, env_cfg: EnvConfig):
        self.dt = 1.0 / env_cfg.control_hz
        self.reset(None)

    def reset(self, goal: Pose2D | None) -> None:
        self.filtered: np.ndarray | None = None
        self.retreat = 0.0

    def decided(self, manoeuvre: int) -> None:
        raise ValueError("the placer has no manoeuvres")

    def update(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        err, state = obs[OBS_POSE_ERROR], obs[OBS_STATE]
        filtered = np.zeros(len(POSE_ERROR_NAMES), dtype=np.float64)
        if err[_VALID] > 0.5:
            e = err[:6].astype(np.float64)
            self.filtered = e if self.filtered is None else (1.0 - self.FILTER_GAIN) * self.filtered + self.FILTER_GAIN * e
            filtered[:6], filtered[_VALID] = self.filtered, 1.0
        else:
            self.filtered = None
        # The forks leave the load's pockets well before its footprint: count from the release.
        self.retreat = 0.0 if state[_CLAMP] > 0.5 else self.retreat - float(state[_V]) * self.dt
        return {
            OBS_POSE_ERROR: _f32(err),
            OBS_POSE_ERROR_FILTERED: _f32(filtered),
            OBS_STATE: _f32(state),
            OBS_PLACE_MEMORY: _f32((self.retreat,)),
        }


# -- picking -----------------------------------------------------------------------------------------
class PickPipeline:
    """Record of the picking expert: the image, the perceived pallet relative to the seated pose, ego.

    The pallet is perceived by ``planner.pick.PalletTracker`` (camera bearing + LiDAR face fit,
    averaged on the map while the face is farther than the tines' reach).
    """

    expert = Expert.PICK

    def __init__(self, env_cfg: EnvConfig):
        self.env_cfg = env_cfg
        self.tracker = pick.PalletTracker(env_cfg)
        self.manoeuvre = PreviousManoeuvre(len(PICK_MANOEUVRES), pick.SEARCH)

    def reset(self, goal: Pose2D | None) -> None:
        self.tracker.reset()
        self.manoeuvre.reset()

    def decided(self, manoeuvre: int) -> None:
        self.manoeuvre.decided(manoeuvre)

    def update(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        pose: Pose2D = tuple(float(v) for v in obs[LOCALISATION_POSE])  # type: ignore[assignment]
        image = obs.get(OBS_IMAGE_FRONT)
        image = np.zeros(IMAGE_SHAPE, np.uint8) if image is None else np.asarray(image, dtype=np.uint8)
        record = {
            OBS_IMAGE_FRONT: image,
            OBS_TARGET: _f32(self.tracker.update(image, obs[OBS_LIDAR], pose, loaded=bool(obs[OBS_STATE][_CLAMP] > 0.5))),
            OBS_PREV_MANOEUVRE: self.manoeuvre.one_hot(),
            OBS_STATE: _f32(obs[OBS_STATE]),
        }
        return record


def make_pipeline(expert: Expert, env_cfg: EnvConfig) -> Pipeline:
    return {Expert.NAV: NavPipeline, Expert.PICK: PickPipeline, Expert.PLACE: PlacePipeline}[Expert(expert)](env_cfg)
