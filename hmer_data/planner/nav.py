"""Rule-based navigation: pure pursuit along the planner's A* path, stop-and-wait, turn to the goal.

A function of the navigation record (``planner.pipeline.NavPipeline``) and nothing else: the path
ahead and the goal in the truck's frame, the scan of moving obstacles (``lidar_dynamic``), the
map's clearance around the truck, the ego state and the manoeuvre (``nav_mode``). Planning,
re-planning, the moving-obstacle view and the choice of manoeuvre (``next_mode``, with hysteresis)
belong to the pipeline; the action is a continuous law within each manoeuvre, so that neighbouring
records carry neighbouring labels and a learner that sees the manoeuvre can follow it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.envs.layout import DRIVE_AXLE_X
from hmer_data.keys import (
    CLEARANCE_NAMES,
    NAV_GOAL_NAMES,
    NAV_MODE_NAMES,
    OBS_CLEARANCE,
    OBS_LIDAR_DYNAMIC,
    OBS_NAV_GOAL,
    OBS_NAV_MODE,
    OBS_PATH,
    OBS_STATE,
    PATH_NAMES,
    STATE_NAMES,
    index,
)
from hmer_data.planner import motion
from hmer_data.planner.skill import SkillStatus

_V = index(STATE_NAMES, "v")
_LOAD = index(STATE_NAMES, "load_kg")
_GX, _GY, _GSIN, _GCOS = (index(NAV_GOAL_NAMES, n) for n in NAV_GOAL_NAMES)
_PATH_OK = index(PATH_NAMES, "valid")
_HERE, _AHEAD, _BEHIND = (index(CLEARANCE_NAMES, n) for n in CLEARANCE_NAMES)


@dataclass(frozen=True)
class NavConfig:
    """Tuning of the rule-based navigator (tuned on the tuning seed range)."""

    cruise_speed: float = 1.5  # [m/s] unloaded
    loaded_speed: float = 1.0  # [m/s] with a load on the forks
    turn_rate: float = 0.6  # in-place turns [rad/s]
    turn_in_place_deg: float = 35.0  # larger heading errors are turned out on the spot...
    turn_done_deg: float = 15.0  # ...until the path point is within this angle
    goal_tol_m: float = 0.12
    goal_tol_deg: float = 2.0
    stop_speed: float = 0.05  # [m/s] at the goal
    stop_gain: float = 0.8  # [1/s] approach speed per metre left to the goal
    corridor_half_width: float = 1.0  # stop for obstacles in this corridor ahead [m]
    front_extent: float = 1.75  # axle to the front of forks or load [m]
    sweep_radius: float = 2.3  # room an in-place turn needs from moving obstacles [m]
    turn_clearance: float = 2.0  # and from the static map: the rear corner sweeps 1.84 m [m]
    room_hysteresis: float = 0.1  # a creep out of a tight spot goes on until this much more room [m]
    align_exit_m: float = 0.25  # aligning to the goal heading goes on until pushed this far from the goal [m]
    reverse_within: float = 2.5  # a goal this close and behind is reached in reverse [m]
    stop_margin: float = 0.8  # beyond the braking distance [m]


NAV = NavConfig()


def goal_error(rec: dict[str, np.ndarray]) -> tuple[float, float]:
    """Distance to the goal's axle [m] and heading error to the goal heading [rad], from the record."""
    g = rec[OBS_NAV_GOAL].astype(np.float64)
    return math.hypot(g[_GX], g[_GY]), math.atan2(g[_GSIN], g[_GCOS])


def at_goal(rec: dict[str, np.ndarray], c: NavConfig = NAV) -> bool:
    dist, err = goal_error(rec)
    return dist < c.goal_tol_m and abs(err) < math.radians(c.goal_tol_deg) and abs(float(rec[OBS_STATE][_V])) < c.stop_speed


def nav_status(rec: dict[str, np.ndarray], c: NavConfig = NAV) -> SkillStatus:
    """Done at the goal pose, stopped; failed when the planner has no path."""
    if at_goal(rec, c):
        return SkillStatus(done=True)
    if rec[OBS_PATH][_PATH_OK] < 0.5 and goal_error(rec)[0] >= c.goal_tol_m:
        return SkillStatus(failed=True, reason="no_path")
    return SkillStatus()


DRIVE, TURN_LEFT, TURN_RIGHT, REVERSE, CREEP_FORWARD, CREEP_BACK, ALIGN = range(len(NAV_MODE_NAMES))
TURNS = (TURN_LEFT, TURN_RIGHT)


def mode_of(rec: dict[str, np.ndarray]) -> int:
    return int(np.argmax(rec[OBS_NAV_MODE]))


def next_mode(prev: int, rec: dict[str, np.ndarray], c: NavConfig = NAV) -> int:
    """The manoeuvre for this record, given the previous one (the planner's side: ``NavPipeline``).

    Each switch has hysteresis, so a manoeuvre does not flip with centimetres of motion: a turn keeps
    its direction while the path point lies behind, and the truck leaves a manoeuvre on a threshold
    away from the one that started it. Within a manoeuvre the navigator's law is continuous.
    """
    dist, _ = goal_error(rec)
    path = rec[OBS_PATH].astype(np.float64)
    alpha = math.atan2(float(path[1]), float(path[0]))
    turn_at, turn_done = math.radians(c.turn_in_place_deg), math.radians(c.turn_done_deg)
    if dist < c.goal_tol_m and (dist < 0.5 * c.goal_tol_m or abs(alpha) > turn_at):
        return ALIGN
    if prev == ALIGN and dist < c.align_exit_m:
        return ALIGN
    if path[_PATH_OK] < 0.5:
        return DRIVE
    if dist < c.reverse_within and abs(alpha) > math.radians(120):
        return REVERSE
    if prev == REVERSE and dist < c.reverse_within + 0.5 and abs(alpha) > math.radians(90):
        return REVERSE
    if prev in TURNS:
        if abs(alpha) < turn_done:
            return DRIVE
        # Keep the direction unless the point is now clearly on the other side and ahead of abeam.
        if abs(alpha) < math.pi / 2:
            return TURN_LEFT if alpha > 0 else TURN_RIGHT
        return prev
    room = rec[OBS_CLEARANCE].astype(np.float64)
    if prev in (CREEP_FORWARD, CREEP_BACK) and abs(alpha) > turn_done and room[_HERE] < c.turn_clearance + c.room_hysteresis:
        return prev
    if abs(alpha) > turn_at or (prev in (CREEP_FORWARD, CREEP_BACK) and abs(alpha) > turn_done):
        if room[_HERE] < c.turn_clearance:  # too close to racks or walls to turn on the spot
            return CREEP_BACK if room[_BEHIND] >= room[_AHEAD] else CREEP_FORWARD
        return TURN_LEFT if alpha > 0 else TURN_RIGHT
    return DRIVE


def nav_action(rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: NavConfig = NAV) -> np.ndarray:
    """The rule-based navigator's action on one record: the law of the record's manoeuvre."""
    state = rec[OBS_STATE]
    dyn = motion.lidar_points_body(rec[OBS_LIDAR_DYNAMIC], env_cfg.lidar_max_range)
    dist, err = goal_error(rec)
    stop = motion.action(env_cfg)
    path = rec[OBS_PATH].astype(np.float64)
    lx, ly = float(path[0]), float(path[1])
    alpha = math.atan2(ly, lx)
    mode = mode_of(rec)
    if mode == ALIGN:
        if at_goal(rec, c) or _sweep_blocked(dyn, c):
            return stop
        return motion.action(env_cfg, omega=motion.turn_rate(err, 1.5, c.turn_rate))
    if path[_PATH_OK] < 0.5:
        return stop
    if mode == REVERSE:
        return _reverse(env_cfg, lx, ly, dist, dyn, c)
    if mode == CREEP_BACK:
        return _reverse(env_cfg, -1.0, 0.0, 1.0, dyn, c)
    if mode == CREEP_FORWARD:
        return stop if _corridor_blocked(env_cfg, dyn, 0.0, c) else motion.action(env_cfg, v=0.3)
    if mode in TURNS:
        if _sweep_blocked(dyn, c):
            return stop
        # The angle still to turn in this direction (beyond 180 degrees when the point has passed behind).
        to_go = alpha % (2 * math.pi) if mode == TURN_LEFT else -((-alpha) % (2 * math.pi))
        return motion.action(env_cfg, omega=max(-c.turn_rate, min(c.turn_rate, 1.5 * to_go)))
    loaded = float(state[_LOAD]) > 50.0
    v_max = c.loaded_speed if loaded else c.cruise_speed
    # Slow down in proportion to the distance left, so the stop at the goal is no step a learner must time.
    v = min(v_max * max(0.2, 1.0 - abs(alpha) / math.radians(70)), c.stop_gain * dist + c.stop_speed)
    if _corridor_blocked(env_cfg, dyn, max(0.0, float(state[_V])), c):
        return stop
    omega = 2.0 * v * math.sin(alpha) / max(math.hypot(lx, ly), 0.3)
    return motion.action(env_cfg, v=v, omega=omega)


def _reverse(env_cfg: EnvConfig, lx: float, ly: float, dist: float, dyn: np.ndarray, c: NavConfig) -> np.ndarray:
    """Back onto a close goal behind: pure pursuit works unchanged with a negative speed."""
    if len(dyn) and np.any((dyn[:, 0] < DRIVE_AXLE_X) & (dyn[:, 0] > DRIVE_AXLE_X - 3.0) & (np.abs(dyn[:, 1]) < c.corridor_half_width)):
        return motion.action(env_cfg)
    v = -min(0.4, 0.1 + 0.4 * dist)
    return motion.action(env_cfg, v=v, omega=2.0 * v * ly / max(lx * lx + ly * ly, 0.09))


def _corridor_blocked(env_cfg: EnvConfig, dyn: np.ndarray, v_now: float, c: NavConfig) -> bool:
    if len(dyn) == 0:
        return False
    x = dyn[:, 0] - DRIVE_AXLE_X
    reach = c.front_extent + v_now**2 / (2 * env_cfg.accel_max) + c.stop_margin
    return bool(np.any((x > 0.0) & (x < reach) & (np.abs(dyn[:, 1]) < c.corridor_half_width)))


def _sweep_blocked(dyn: np.ndarray, c: NavConfig) -> bool:
    if len(dyn) == 0:
        return False
    return bool(np.any(np.hypot(dyn[:, 0] - DRIVE_AXLE_X, dyn[:, 1]) < c.sweep_radius))
