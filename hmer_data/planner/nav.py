"""Rule-based navigation: A* on the static map, pure-pursuit tracking, stop-and-wait, re-plan."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.envs.geometry import to_frame, wrap_angle
from hmer_data.envs.layout import DRIVE_AXLE_X, V0_LAYOUT, Pose2D, WarehouseLayout
from hmer_data.keys import LOCALISATION_POSE, OBS_LIDAR, OBS_STATE, STATE_NAMES, Expert, index
from hmer_data.planner import motion
from hmer_data.planner.grid import OccupancyGrid, simplify
from hmer_data.planner.skill import SkillStatus

_V = index(STATE_NAMES, "v")
_LOAD = index(STATE_NAMES, "load_kg")


@dataclass(frozen=True)
class NavConfig:
    """Tuning of the rule-based navigator (tuned on the tuning seed range)."""

    cruise_speed: float = 1.5  # [m/s] unloaded
    loaded_speed: float = 1.0  # [m/s] with a load on the forks
    turn_rate: float = 0.6  # in-place turns [rad/s]
    lookahead: float = 1.4  # pure pursuit [m]
    turn_in_place_deg: float = 35.0  # larger heading errors are turned out on the spot
    goal_tol_m: float = 0.12
    goal_tol_deg: float = 2.0
    min_clearance: float = 0.9  # A*: axle never closer than this to the static map [m]
    pref_clearance: float = 2.2  # and penalised closer than this
    static_tol: float = 0.3  # returns this close to the static map are the map, not obstacles
    corridor_half_width: float = 1.0  # stop for obstacles in this corridor ahead [m]
    front_extent: float = 1.75  # axle to the front of forks or load [m]
    sweep_radius: float = 2.3  # room an in-place turn needs from moving obstacles [m]
    turn_clearance: float = 2.0  # and from the static map: the rear corner sweeps 1.84 m [m]
    reverse_within: float = 2.5  # a goal this close and behind is reached in reverse [m]
    stop_margin: float = 0.8  # beyond the braking distance [m]
    replan_after_s: float = 6.0  # waiting this long makes the blocker part of the map
    give_up_s: float = 60.0


class RuleNavigator:
    """Drives the axle along an A* path to the goal pose, then turns to the goal heading."""

    expert = Expert.NAV

    def __init__(
        self, env_cfg: EnvConfig, layout: WarehouseLayout = V0_LAYOUT, cfg: NavConfig | None = None, grid: OccupancyGrid | None = None
    ):
        self.env_cfg = env_cfg
        self.cfg = cfg or NavConfig()
        self.layout = layout
        self.grid = grid or OccupancyGrid(layout, resolution=0.2)
        self.dt = 1.0 / env_cfg.control_hz
        self.status = SkillStatus()
        self.goal: Pose2D | None = None
        self.path: np.ndarray | None = None
        self.planned_paths: list[np.ndarray] = []
        self.waited = 0.0
        self.elapsed = 0.0
        self.events: list[str] = []

    # -- Skill interface ----------------------------------------------------------------------------
    def reset(self, goal: Pose2D | None) -> None:
        self.goal = goal
        self.path = None
        self.status = SkillStatus()
        self.waited = 0.0
        self.elapsed = 0.0
        self.grid.clear_blocked()

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        assert self.goal is not None, "reset(goal) first"
        c = self.cfg
        self.elapsed += self.dt
        pose = tuple(float(v) for v in obs[LOCALISATION_POSE])
        loaded = float(obs[OBS_STATE][_LOAD]) > 50.0
        axle = motion.axle_of(pose)  # type: ignore[arg-type]
        goal_axle = motion.axle_of(self.goal)
        dyn = self._dynamic_points(pose, obs[OBS_LIDAR], loaded)  # type: ignore[arg-type]

        if self.elapsed > c.give_up_s:
            self.status = SkillStatus(failed=True, reason="nav_timeout")
            return motion.action(self.env_cfg)
        dist = math.dist(axle, goal_axle)
        if dist < c.goal_tol_m:
            err = wrap_angle(self.goal[2] - pose[2])
            if abs(err) < math.radians(c.goal_tol_deg) and abs(float(obs[OBS_STATE][_V])) < 0.05:
                self.status = SkillStatus(done=True)
                return motion.action(self.env_cfg)
            if self._sweep_blocked(dyn):
                return self._wait(pose, dyn)
            return motion.action(self.env_cfg, omega=motion.turn_rate(err, 1.5, c.turn_rate))

        if self.path is None and not self._plan(axle, goal_axle):
            self.status = SkillStatus(failed=True, reason="no_path")
            return motion.action(self.env_cfg)
        target = self._lookahead(axle, goal_axle)
        lx, ly = to_frame((axle[0], axle[1], pose[2]), *target)
        alpha = math.atan2(ly, lx)
        if dist < c.reverse_within and abs(alpha) > math.radians(120):
            return self._reverse(lx, ly, dist, dyn)
        if abs(alpha) > math.radians(c.turn_in_place_deg):
            if self.grid.clearance_at(*axle) < c.turn_clearance:
                return self._make_room(pose, axle, dyn)
            if self._sweep_blocked(dyn):
                return self._wait(pose, dyn)
            self.waited = 0.0
            return motion.action(self.env_cfg, omega=motion.turn_rate(alpha, 1.5, c.turn_rate))
        v_max = c.loaded_speed if loaded else c.cruise_speed
        v = v_max * min(1.0, 0.25 + dist / 3.0) * max(0.2, 1.0 - abs(alpha) / math.radians(70))
        v_now = max(0.0, float(obs[OBS_STATE][_V]))
        if self._corridor_blocked(dyn, v_now):
            return self._wait(pose, dyn)
        self.waited = 0.0
        omega = 2.0 * v * math.sin(alpha) / max(math.hypot(lx, ly), 0.3)
        return motion.action(self.env_cfg, v=v, omega=omega)

    # -- internals --------------------------------------------------------------------------------------
    def _reverse(self, lx: float, ly: float, dist: float, dyn: np.ndarray) -> np.ndarray:
        """Back onto a close goal behind: pure pursuit works unchanged with a negative speed."""
        if len(dyn) and np.any(
            (dyn[:, 0] < DRIVE_AXLE_X) & (dyn[:, 0] > DRIVE_AXLE_X - 3.0) & (np.abs(dyn[:, 1]) < self.cfg.corridor_half_width)
        ):
            return motion.action(self.env_cfg)
        v = -min(0.4, 0.1 + 0.4 * dist)
        return motion.action(self.env_cfg, v=v, omega=2.0 * v * ly / max(lx * lx + ly * ly, 0.09))

    def _make_room(self, pose: Pose2D, axle, dyn: np.ndarray) -> np.ndarray:
        """Too close to racks or walls to turn on the spot: move straight towards more room."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        ahead = self.grid.clearance_at(axle[0] + 0.6 * c, axle[1] + 0.6 * s)
        behind = self.grid.clearance_at(axle[0] - 0.6 * c, axle[1] - 0.6 * s)
        self.path = None  # re-plan from where there is room
        if behind >= ahead:
            return self._reverse(-1.0, 0.0, 1.0, dyn)
        if self._corridor_blocked(dyn, 0.0):
            return self._wait(pose, dyn)
        return motion.action(self.env_cfg, v=0.3)

    def _plan(self, axle, goal_axle) -> bool:
        c = self.cfg
        for min_clear in (c.min_clearance, c.min_clearance * 0.75):
            path = self.grid.astar(axle, goal_axle, min_clear, c.pref_clearance)
            if path is not None:
                self.path = simplify(path, spacing=0.25)
                self.path[-1] = goal_axle
                self.planned_paths.append(self.path.copy())
                return True
        return False

    def _lookahead(self, axle, goal_axle) -> tuple[float, float]:
        assert self.path is not None
        p = self.path
        d = np.hypot(p[:, 0] - axle[0], p[:, 1] - axle[1])
        i = int(np.argmin(d))
        self.path = p[i:]  # drop what is behind
        ahead = np.hypot(self.path[:, 0] - axle[0], self.path[:, 1] - axle[1])
        far = np.flatnonzero(ahead >= self.cfg.lookahead)
        if len(far) == 0:
            return goal_axle
        return float(self.path[far[0], 0]), float(self.path[far[0], 1])

    def _dynamic_points(self, pose: Pose2D, ranges: np.ndarray, loaded: bool) -> np.ndarray:
        """LiDAR returns (body frame) that are not the static map (nor the cargo in the pick zone)."""
        body = motion.lidar_points_body(ranges, self.env_cfg.lidar_max_range)
        if len(body) == 0:
            return body
        world = motion.body_to_world(pose, body)
        keep = ~self.grid.is_static(world, self.cfg.static_tol)
        if not loaded:
            cx, cy = self.layout.pick_zone_center
            hx, hy = self.layout.pick_zone_half
            in_zone = (np.abs(world[:, 0] - cx) < hx + 0.5) & (np.abs(world[:, 1] - cy) < hy + 0.5)
            keep &= ~in_zone
        return body[keep]

    def _corridor_blocked(self, dyn: np.ndarray, v_now: float) -> bool:
        if len(dyn) == 0:
            return False
        c = self.cfg
        x = dyn[:, 0] - DRIVE_AXLE_X
        brake = v_now**2 / (2 * self.env_cfg.accel_max)
        reach = c.front_extent + brake + c.stop_margin
        return bool(np.any((x > 0.0) & (x < reach) & (np.abs(dyn[:, 1]) < c.corridor_half_width)))

    def _sweep_blocked(self, dyn: np.ndarray) -> bool:
        if len(dyn) == 0:
            return False
        r = np.hypot(dyn[:, 0] - DRIVE_AXLE_X, dyn[:, 1])
        return bool(np.any(r < self.cfg.sweep_radius))

    def _wait(self, pose: Pose2D, dyn: np.ndarray) -> np.ndarray:
        self.waited += self.dt
        if self.waited > self.cfg.replan_after_s and len(dyn):
            self.events.append("replan")
            self.grid.set_blocked(motion.body_to_world(pose, dyn), radius=0.6)
            self.path = None
            self.waited = 0.0
        return motion.action(self.env_cfg)
