"""Rule-based navigation: pure pursuit along the planner's A* path, waits for moving obstacles, turn to the goal.

A function of the navigation record (``planner.pipeline.NavPipeline``) and nothing else: the path
ahead and the goal in the truck's frame, the gaps to the moving obstacles (``obstacles``, from the
scan without the static map's returns), the map's clearance around the truck, the ego state and
the previous step's manoeuvre (``previous_manoeuvre``, fed back from whichever controller acted).
Planning, re-planning and the moving-obstacle view belong to the pipeline. The decision is the
navigator's own: ``nav_decision`` chooses the manoeuvre (``next_mode``, with hysteresis on the
previous one) and applies that manoeuvre's continuous law (``nav_law``), so neighbouring records
carry neighbouring labels within a manoeuvre, and a learner predicts both (its manoeuvre head and
its action).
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
    NAV_MANOEUVRES,
    OBS_CLEARANCE,
    OBS_NAV_GOAL,
    OBS_OBSTACLES,
    OBS_PATH,
    OBS_PREV_MANOEUVRE,
    OBS_STATE,
    OBSTACLE_NAMES,
    PATH_NAMES,
    STATE_NAMES,
    index,
)
from hmer_data.planner import motion
from hmer_data.planner.status import SkillStatus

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
    align_gain: float = 0.8  # [1/s] while aligning, speed along the heading per metre the goal lies ahead or behind
    align_speed: float = 0.1  # [m/s] and at most this
    stop_margin: float = 0.8  # beyond the braking distance [m]
    # Driving, at most this speed per metre of the gap ahead beyond stop_margin [1/s]; 0: off. With it
    # the speed falls smoothly as a moving obstacle nears, so the stop is made from a crawl. Off: at 0.6
    # the demonstrator collided with moving obstacles in 2 of 100 tuning scenarios against 0 (results.md).
    obstacle_gain: float = 0.0
    wait_release_m: float = 0.5  # a wait ends once each gap it reads is this much wider than what started it [m]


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


DRIVE, TURN_LEFT, TURN_RIGHT, CREEP_FORWARD, CREEP_BACK, ALIGN_LEFT, ALIGN_RIGHT, WAIT = range(len(NAV_MANOEUVRES))
TURNS = (TURN_LEFT, TURN_RIGHT)
ALIGNS = (ALIGN_LEFT, ALIGN_RIGHT)
_AHEAD_GAP, _SWEEP_GAP, _BEHIND_GAP = (index(OBSTACLE_NAMES, n) for n in OBSTACLE_NAMES)
REVERSE_LOOK_M = 3.0  # backing up waits for moving obstacles this close behind the axle
_MIN_ALIGN_RATE = 0.05  # [rad/s]
_ENV = EnvConfig()


def obstacle_gaps(pts: np.ndarray, env_cfg: EnvConfig, c: NavConfig = NAV) -> np.ndarray:
    """``observation.obstacles``: the gaps the navigator's stops read.

    ``pts`` are the moving-obstacle returns in the body frame (``motion.lidar_points_body`` of
    ``lidar_dynamic``), which the pipeline has already computed for its standing check.
    """
    out = np.full(len(OBSTACLE_NAMES), env_cfg.lidar_max_range, dtype=np.float64)
    if len(pts) == 0:
        return out
    x, y = pts[:, 0] - DRIVE_AXLE_X, pts[:, 1]
    lane = np.abs(y) < c.corridor_half_width
    if np.any(ahead := lane & (x > 0.0)):
        out[_AHEAD_GAP] = float(np.min(x[ahead])) - c.front_extent
    out[_SWEEP_GAP] = float(np.min(np.hypot(x, y)))
    if np.any(behind := lane & (x < 0.0)):
        out[_BEHIND_GAP] = float(np.min(-x[behind]))
    return np.minimum(out, env_cfg.lidar_max_range)


def _turn_towards(to_go_ccw: float, left: bool, limit: float) -> float:
    """Yaw rate turning ``left`` (or right) through the angle still to go that way, proportional and saturated."""
    to_go = to_go_ccw % (2 * math.pi) if left else -((-to_go_ccw) % (2 * math.pi))
    return max(-limit, min(limit, 1.5 * to_go))


def _side(angle: float, prev: int, left: int, right: int) -> int:
    """Turn direction towards ``angle``: kept from ``prev`` while the angle is beyond 90 degrees."""
    if prev in (left, right) and abs(angle) >= math.pi / 2:
        return prev
    return left if angle > 0 else right


def previous_of(rec: dict[str, np.ndarray]) -> int:
    """The previous step's manoeuvre, as the record carries it."""
    return int(np.argmax(rec[OBS_PREV_MANOEUVRE]))


def next_mode(prev: int, rec: dict[str, np.ndarray], c: NavConfig = NAV, env_cfg: EnvConfig | None = None) -> int:
    """The manoeuvre for this record, given the previous one (the demonstrator's decision).

    Each switch has hysteresis, so a manoeuvre does not flip with centimetres of motion: a turn keeps
    its direction while the path point lies behind, and the truck leaves a manoeuvre on a threshold
    away from the one that started it. Within a manoeuvre the navigator's law is continuous.

    A moving obstacle where the chosen motion would meet it makes the manoeuvre ``WAIT``: the stop is
    a decision of its own, not a corner of the drive law. Inside one continuous law the stop is a
    step from cruise speed to zero on a few rare frames, which a regression averages into a crawl
    (BC's navigator commanded 0.2-0.4 m/s with the obstacle 0.1 m ahead, where this law stops); as
    a class the learner is trained on, class-balanced, it is as weighty as any other. A wait ends
    only once the gap it reads is ``wait_release_m`` wider than the one that started it: without
    that margin the stop's threshold, which grows with speed, let the truck go as it slowed and stop
    as it sped up, so most waits of the demonstrations lasted one frame, and a learner's head,
    trained on those alternations, alternated beside obstacles (docs/results.md, v6). A wait keeps
    no memory of the motion it interrupted: after it the motion is chosen afresh, as after ``DRIVE``.
    """
    chosen = _motion(DRIVE if prev == WAIT else prev, rec, c)
    release = c.wait_release_m if prev == WAIT else 0.0
    return WAIT if _waits(chosen, rec, env_cfg or _ENV, c, release) else chosen


def _waits(chosen: int, rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: NavConfig, release: float = 0.0) -> bool:
    """Whether a moving obstacle stops the motion ``chosen`` here (each gap ``release`` wider while waiting).

    In the corridor it drives or creeps into, behind a creep back, or inside the circle an
    on-the-spot turn or alignment sweeps.
    """
    if rec[OBS_PATH][_PATH_OK] < 0.5 and chosen not in ALIGNS:
        return False  # no path: the law stands still for that, not for an obstacle
    gaps = rec[OBS_OBSTACLES].astype(np.float64) - release
    if chosen in ALIGNS:
        return not at_goal(rec, c) and bool(gaps[_SWEEP_GAP] < c.sweep_radius)
    if chosen in TURNS:
        return bool(gaps[_SWEEP_GAP] < c.sweep_radius)
    if chosen == CREEP_BACK:
        return bool(gaps[_BEHIND_GAP] < REVERSE_LOOK_M)
    v_now = 0.0 if chosen == CREEP_FORWARD else max(0.0, float(rec[OBS_STATE][_V]))
    return _corridor_blocked(env_cfg, gaps, v_now, c)


def _motion(prev: int, rec: dict[str, np.ndarray], c: NavConfig) -> int:
    """The motion manoeuvre for this record (all but ``WAIT``), with hysteresis on ``prev``."""
    dist, err = goal_error(rec)
    path = rec[OBS_PATH].astype(np.float64)
    alpha = math.atan2(float(path[1]), float(path[0]))
    turn_at, turn_done = math.radians(c.turn_in_place_deg), math.radians(c.turn_done_deg)
    if (dist < c.goal_tol_m and (dist < 0.5 * c.goal_tol_m or abs(alpha) > turn_at)) or (prev in ALIGNS and dist < c.align_exit_m):
        return _side(err, prev, ALIGN_LEFT, ALIGN_RIGHT)
    if path[_PATH_OK] < 0.5:
        return DRIVE
    if prev in TURNS:
        # Keep the direction unless the point is now clearly on the other side and ahead of abeam.
        return DRIVE if abs(alpha) < turn_done else _side(alpha, prev, TURN_LEFT, TURN_RIGHT)
    room = rec[OBS_CLEARANCE].astype(np.float64)
    if prev in (CREEP_FORWARD, CREEP_BACK) and abs(alpha) > turn_done and room[_HERE] < c.turn_clearance + c.room_hysteresis:
        return prev
    if abs(alpha) > turn_at or (prev in (CREEP_FORWARD, CREEP_BACK) and abs(alpha) > turn_done):
        if room[_HERE] < c.turn_clearance:  # too close to racks or walls to turn on the spot
            return CREEP_BACK if room[_BEHIND] >= room[_AHEAD] else CREEP_FORWARD
        return TURN_LEFT if alpha > 0 else TURN_RIGHT
    return DRIVE


def nav_decision(rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: NavConfig = NAV) -> tuple[np.ndarray, int]:
    """The rule-based navigator's decision on one record: its manoeuvre, and that manoeuvre's action."""
    mode = next_mode(previous_of(rec), rec, c, env_cfg)
    return nav_law(mode, rec, env_cfg, c), mode


def nav_law(mode: int, rec: dict[str, np.ndarray], env_cfg: EnvConfig, c: NavConfig = NAV) -> np.ndarray:
    """The action of manoeuvre ``mode`` on one record: continuous within the manoeuvre."""
    state = rec[OBS_STATE]
    dist, err = goal_error(rec)
    stop = motion.action(env_cfg)
    if mode == WAIT:
        return stop
    path = rec[OBS_PATH].astype(np.float64)
    lx, ly = float(path[0]), float(path[1])
    alpha = math.atan2(ly, lx)
    if mode in ALIGNS:
        if at_goal(rec, c):
            return stop
        omega = _turn_towards(err, mode == ALIGN_LEFT, c.turn_rate)
        if abs(omega) < _MIN_ALIGN_RATE:  # a small floor, so that the last degree is turned out
            omega = math.copysign(_MIN_ALIGN_RATE, omega)
        # Creep onto the goal along the heading, forward or back: a truck that has drifted or overshot
        # inside the tolerance comes back without a manoeuvre of its own.
        gx = float(rec[OBS_NAV_GOAL][_GX])
        v = max(-c.align_speed, min(c.align_speed, c.align_gain * gx))
        return motion.action(env_cfg, v=v, omega=omega)
    if path[_PATH_OK] < 0.5:
        return stop
    if mode == CREEP_BACK:
        return motion.action(env_cfg, v=-0.4)
    if mode == CREEP_FORWARD:
        return motion.action(env_cfg, v=0.3)
    if mode in TURNS:
        # Through the angle still to turn this way (beyond 180 degrees once the point has passed behind).
        return motion.action(env_cfg, omega=_turn_towards(alpha, mode == TURN_LEFT, c.turn_rate))
    loaded = float(state[_LOAD]) > 50.0
    v_max = c.loaded_speed if loaded else c.cruise_speed
    # Slow down in proportion to the distance left, so the stop at the goal is no step a learner must time.
    v = min(v_max * max(0.2, 1.0 - abs(alpha) / math.radians(70)), c.stop_gain * dist + c.stop_speed)
    if c.obstacle_gain > 0.0:
        v = min(v, c.obstacle_gain * max(0.0, float(rec[OBS_OBSTACLES][_AHEAD_GAP]) - c.stop_margin))
    omega = 2.0 * v * math.sin(alpha) / max(math.hypot(lx, ly), 0.3)
    return motion.action(env_cfg, v=v, omega=omega)


def _corridor_blocked(env_cfg: EnvConfig, gaps: np.ndarray, v_now: float, c: NavConfig) -> bool:
    """A moving obstacle in the corridor within the braking distance plus a margin of the forks' front."""
    return bool(gaps[_AHEAD_GAP] < v_now**2 / (2 * env_cfg.accel_max) + c.stop_margin)
